"""A user-defined strict-feedback plant of order 3, defined in a few lines.

    x1' = a1 sin(x1) + x2
    x2' = a2 x1 x2 + x3
    x3' = a3 x2^2 x3 + b u + d(t),   b = 1.5

The controller does not know f_i: three raised-cosine networks approximate them. Run
with `python examples/order3/plant.py` (writes results/order3_example/; `--short` for an
8 s horizon, as tests/test_order3.py runs it), or use `register(ORDER3)` to make
`plant = "order3"` available to configs.
"""

from __future__ import annotations

# --8<-- [start:plant]
import jax.numpy as jnp
import numpy as np

from iblf_jax import Plant, RBFNetwork


def drift(x, p):
    return jnp.stack([p["a1"] * jnp.sin(x[0]), p["a2"] * x[0] * x[1], p["a3"] * x[1] ** 2 * x[2]])


ORDER3 = Plant(
    name="order3",
    order=3,
    drift=drift,
    input_gain=lambda p: p["b"],
    networks=(
        RBFNetwork.grid([np.linspace(-1, 1, 9)], [0.5]),
        RBFNetwork.grid([np.linspace(-1, 1, 5), np.linspace(-2, 2, 5)], [0.75, 1.5]),
        RBFNetwork.grid(
            [np.linspace(-1, 1, 3)] + [np.linspace(-b, b, 3) for b in (2, 4)], [1.0, 2.0, 4.0]
        ),
    ),
    constants=(("a1", 0.5), ("a2", 0.3), ("a3", 0.1), ("b", 1.5)),
    defaults=(
        ("kc1", 1.0),
        ("kc2", 2.0),
        ("kc3", 4.0),
        ("uc", 20.0),
        ("k1", 1.0),
        ("k2", 4.0),
        ("k3", 8.0),
        ("k4", 8.0),
        ("tau1", 0.02),
        ("tau2", 0.01),
        ("tau3", 0.005),
        ("x1_0", 0.0),
        ("x2_0", 0.0),
        ("x3_0", 0.0),
    ),
    # With an initial tracking error (x1_0 = 0.2) this chain of three fast filters drives
    # u to its bound within milliseconds: a sweep over x1_0 shows where it breaks.
    description="an order-3 example plant (examples/order3/plant.py)",
)
# --8<-- [end:plant]


# --8<-- [start:run]
def main(out=None, short: bool = False):
    """Register the plant and run it once from a config written in Python."""
    from iblf_jax.config import parse_config
    from iblf_jax.plants import register
    from iblf_jax.run import simulate_config

    register(ORDER3)
    sim = {"t_final": 8.0, "settle_time": 4.0} if short else {"t_final": 20.0, "settle_time": 10.0}
    cfg = parse_config({"name": "order3_example", "plant": "order3", "simulation": sim})
    result = simulate_config(cfg, out, figures=not short)
    m = result.metrics
    print(f"status {m['status']}, tail max |z1| {m['z1_tail_max']:.3g}, wrote {result.out}")
    return result


# --8<-- [end:run]
if __name__ == "__main__":
    import sys

    import iblf_jax

    iblf_jax.setup()  # x64, one CPU device per core (the script owns its process)
    main(short="--short" in sys.argv[1:])
