"""How likely is failure: estimators of small failure probabilities over a unit-cube box.

`intervals` (Clopper-Pearson, Wilson), `montecarlo` (plain estimate), `subset` (subset
simulation, Au and Beck 2001); `run` is `iblf probability` over a config's box.
"""

from iblf_jax.probability.intervals import Interval, clopper_pearson, wilson
from iblf_jax.probability.montecarlo import MonteCarloResult, montecarlo
from iblf_jax.probability.subset import SubsetResult, subset_simulation

__all__ = [
    "Interval",
    "MonteCarloResult",
    "SubsetResult",
    "clopper_pearson",
    "montecarlo",
    "subset_simulation",
    "wilson",
]
