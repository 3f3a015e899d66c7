"""The input law of `iblf probability`: the unit cube of the estimators -> the box's.

A parameter of `[probability.normal]` is normal with that mean and standard deviation,
truncated to its `[sweep.vary]` range `[lo, hi]`; every other is uniform (log-uniform on
a log range: `failure.Box` maps it). `input_map` sends the unit coordinate `w` of a
normal parameter to the `w`-quantile of its truncated law, in the box's unit coordinate.

The quantile is accurate in either tail for every mean and standard deviation the config
accepts (`schema.probability` refuses a range more than `MAX_DISTANCE` = 10^6 standard
deviations from the mean, where the law is numerically a point mass at the nearer end);
tested against `scipy.stats.truncnorm` to 1e-13 of the range, means 40 and 50 standard
deviations beyond either end included. A range much narrower than a standard deviation
(a law nearly uniform on it) is mapped to within 2e-7 of the range at `std` = 10^9 times
its width. In standard units `z = (x - mean) / std`, truncated to `[a, b]`:

- `b <= 0` (the range below the mean): in log space,
  `log F(z) = log Phi(b) + log(w + (1 - w) Phi(a) / Phi(b))` with `log_ndtr`, inverted by
  `ndtri_exp`, so that `Phi(a)` and `Phi(b)` may both underflow (a mean 50 standard
  deviations above the range);
- `a >= 0` (above the mean): the same by symmetry, `z = -Q(1 - w; -b, -a)` (the survival
  function's side, where `Phi` rounds to 1 beyond about 8 standard deviations);
- `a < 0 < b`: the range split at the mean, each half by the rule of its side, with the
  share of the lower half `erf(-a / sqrt 2) / (erf(-a / sqrt 2) + erf(b / sqrt 2))`.

Then `x = (z - a) / (b - a)` in the box's unit coordinate, without `mean + std z` (whose
cancellation loses the digits of a mean far from the range).
"""

from __future__ import annotations

import math

import numpy as np
from scipy import special


def _lower(w: np.ndarray, a: float, b: float) -> np.ndarray:
    """The `w`-quantile of the standard normal truncated to `[a, b]`, `b <= 0`."""
    la, lb = special.log_ndtr(a), special.log_ndtr(b)
    with np.errstate(divide="ignore"):  # log(0) = -inf at w = 0 or 1: the ends, exactly
        log_w = np.logaddexp(np.log(w), np.log1p(-w) + (la - lb))
    return special.ndtri_exp(lb + log_w)


def standard_quantile(w, a: float, b: float) -> np.ndarray:
    """The `w`-quantile of the standard normal truncated to `[a, b]` (module doc), in
    `[a, b]`, accurate in either tail."""
    w = np.clip(np.asarray(w, dtype=np.float64), 0.0, 1.0)
    if b <= 0:
        z = _lower(w, a, b)
    elif a >= 0:
        z = -_lower(1.0 - w, -b, -a)
    else:
        lo, hi = special.erf(-a / math.sqrt(2)), special.erf(b / math.sqrt(2))
        m = lo / (lo + hi)  # the share of [a, 0]
        below = w <= m
        with np.errstate(divide="ignore", invalid="ignore"):
            z_lo = _lower(np.clip(w / m, 0.0, 1.0), a, 0.0)
            z_hi = -_lower(np.clip((1.0 - w) / (1.0 - m), 0.0, 1.0), -b, 0.0)
        z = np.where(below, z_lo, z_hi)
    return np.where(w <= 0.0, a, np.where(w >= 1.0, b, np.clip(z, a, b)))  # the ends exactly


def truncated_normal_unit(w, mean: float, std: float, lo: float, hi: float) -> np.ndarray:
    """The `w`-quantile of normal(mean, std) truncated to `[lo, hi]`, as `(x - lo) / (hi - lo)`."""
    a, b = (lo - mean) / std, (hi - mean) / std
    z = standard_quantile(w, a, b)
    return np.clip((z - a) / (b - a), 0.0, 1.0)


def input_map(box, settings):
    """Unit cube of the input law -> unit cube of the box (identity for uniform inputs;
    the truncated-normal quantile for the parameters of `[probability.normal]`)."""
    normal = settings.normal or {}
    cols = [(j, box.low[j], box.high[j], normal[name])
            for j, name in enumerate(box.names) if name in normal]  # fmt: skip

    def to_box(w: np.ndarray) -> np.ndarray:
        x = np.array(w, dtype=np.float64, copy=True)
        for j, lo, hi, n in cols:
            x[:, j] = truncated_normal_unit(x[:, j], n.mean, n.std, lo, hi)
        return x

    return to_box
