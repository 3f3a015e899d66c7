"""What a config needs of the built-in controllers, without importing them (or JAX).

Their names, their own flat parameters with their defaults, and whether they bound the
errors: enough to check a config's `[params]`, `[sweep.vary]` and metric names before
the process loads JAX (`iblf_jax.config`). Each controller module takes these members
from here, so there is one source of them; `get_controller` gives the whole module.
"""

from __future__ import annotations

NAMES = ("iblf", "blf", "quadratic")
ERROR_BOUNDED = {"iblf": False, "blf": True, "quadratic": False}


def no_param_names(n: int) -> tuple[str, ...]:
    """Flat parameters beyond docs/design.md §5.1 that the controller needs: none."""
    return ()


def no_defaults(values: dict[str, float], n: int) -> dict[str, float]:
    return {}


def blf_param_names(n: int) -> tuple[str, ...]:
    """`kb1..kb{n+1}`: bounds on `z_1..z_n` and, in units of u, on `z_{n+1} / b_hat`."""
    return tuple(f"kb{i}" for i in range(1, n + 2))


def blf_defaults(values: dict[str, float], n: int) -> dict[str, float]:
    """The transformed-constraint rule (B6) of `docs/baselines.md` from the nominal values.

    `kb_1 = kc_1 - |yd_amp|` (then `|z_1| < kb_1` gives `|x_1| < kc_1` for every `t`);
    `kb_i = kc_i / 2` for `2 <= i <= n` and `kb_{n+1} = uc / 2`: half of each bound for the
    error, half for the filtered virtual control it tracks (`|x_i| < kc_i` holds while
    `|alpha_{i-1,d}| < kc_i - kb_i`).
    """
    out = {"kb1": values["kc1"] - abs(values["yd_amp"])}
    for i in range(2, n + 1):
        out[f"kb{i}"] = 0.5 * values[f"kc{i}"]
    out[f"kb{n + 1}"] = 0.5 * values["uc"]
    return {k: round(v, 12) for k, v in out.items()}  # 0.3, not 0.30000000000000004


# controller -> (extra_param_names, extra_defaults)
EXTRA = {
    "iblf": (no_param_names, no_defaults),
    "blf": (blf_param_names, blf_defaults),
    "quadratic": (no_param_names, no_defaults),
}
