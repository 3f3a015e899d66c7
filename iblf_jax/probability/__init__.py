"""How likely is failure: estimators of small failure probabilities over a unit-cube box.

`montecarlo` (plain estimate), `subset` (subset simulation, Au and Beck 2001),
`subset-is` (subset simulation, then importance sampling from a Gaussian mixture fitted
to its failure samples, `mixture`), `ce` (cross-entropy importance sampling, `crossentropy`);
`run` is
`iblf probability` over a config's box. The binomial intervals (Clopper-Pearson, Wilson)
are `iblf_jax/intervals.py`, which the sweep's summary uses too; the `[probability]` table
is `iblf_jax/schema/probability.py`. Importing this package imports none of them.
"""

_NAMES = {
    "MonteCarloResult": "montecarlo", "montecarlo": "montecarlo",
    "SubsetResult": "subset", "subset_simulation": "subset",
    "CrossEntropyResult": "crossentropy", "cross_entropy": "crossentropy",
    "MixtureResult": "mixture", "subset_importance": "mixture",
    "ProbabilityResult": "run",
}  # fmt: skip

__all__ = [*_NAMES, "probability"]


def probability(cfg, out=None, *, overwrite: bool = False, resume: bool = False,
                quiet: bool = False):  # fmt: skip
    """`iblf probability`: see `iblf_jax.probability.run.probability`."""
    from iblf_jax.probability.run import probability as run

    return run(cfg, out, overwrite=overwrite, resume=resume, quiet=quiet)


def __getattr__(name):
    if name in _NAMES:
        import importlib

        return getattr(importlib.import_module(f"iblf_jax.probability.{_NAMES[name]}"), name)
    raise AttributeError(f"module 'iblf_jax.probability' has no attribute {name!r}")
