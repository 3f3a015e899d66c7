"""Worst-case search: find where the controller breaks with few simulations (`iblf search`).

`search(cfg, out)` runs the methods of the config's `[search]` table over the box of its
`[sweep.vary]` ranges (see `iblf_jax/search/run.py`). The `[search]` table itself is
`iblf_jax/schema/search.py`, which the config loader reads without loading JAX code.
"""


def search(cfg, out=None, *, overwrite: bool = False, resume: bool = False, quiet: bool = False):
    """`iblf search`: see `iblf_jax.search.run.search`."""
    from iblf_jax.search.run import search as run

    return run(cfg, out, overwrite=overwrite, resume=resume, quiet=quiet)
