"""Where the main job's step error comes from (docs/design.md §3.6).

Picks the stiffest samples (smallest `min_i tau_i`) of a 10^5-sample design of the main
job's box from the design alone, runs each in float64 at `dt`, `dt / 2` and a fine
reference step, recorded every 10 ms, and prints, state by state, the largest
difference against the reference (filter states, `u`, `x`, the weights' norms), the
margins and tail error, the projection switches, and how the error of `margin_u` scales
with `dt / min_i tau_i`:

    python experiments/step_size/run.py [--integrator rk4] [--samples 16] [--t-final 40]
"""

from __future__ import annotations

import argparse

import jax
import numpy as np

import iblf_jax as ib
from iblf_jax.config import load_config, with_samples
from iblf_jax.sweep.chunks import sample_table

CONFIG = "configs/case1_robustness.toml"
DESIGN = 100_000


def stiffest(cfg, k: int):
    """The `k` rows of the 10^5-sample design with the smallest `min_i tau_i`."""
    rows = sample_table(with_samples(cfg, DESIGN))
    taus = [c for c in rows.columns if c.startswith("tau")]
    return rows.loc[rows[taus].min(axis=1).nsmallest(k).index].reset_index(drop=True)


def run(cfg, rows, dt: float, integrator: str, t_final: float):
    """Metrics and the 10 ms record of every row, float64, at `dt`."""
    s = cfg.simulation
    spec = ib.Spec.from_times(
        cfg.plant_model, t_final, dt, min(s.settle_time, t_final / 2), projection=s.projection,
        dtype="float64", integrator=integrator,
    )  # fmt: skip
    params = {n: np.asarray(rows[n], np.float64) for n in spec.param_names}
    every = round(0.01 / dt)
    f = jax.jit(jax.vmap(lambda p: ib.simulate_recorded(p, spec, every)))
    metrics, rec = f(params)
    return jax.tree.map(np.asarray, metrics), jax.tree.map(np.asarray, rec)


def state_errors(rec, ref, alive):
    """Largest |difference| per state group over the recorded times both runs were alive."""

    def worst(a, b):
        d = np.abs(a - b)
        d = np.where(alive.reshape(alive.shape + (1,) * (d.ndim - 2)), d, 0.0)
        return d.reshape(d.shape[0], -1).max(axis=1)

    out = {
        "x1": worst(rec.state.x[..., 0], ref.state.x[..., 0]),
        "x2": worst(rec.state.x[..., 1], ref.state.x[..., 1]),
        "u": worst(rec.state.u, ref.state.u),
        "alpha1d": worst(rec.state.alpha_d[..., 0], ref.state.alpha_d[..., 0]),
        "alpha2d": worst(rec.state.alpha_d[..., 1], ref.state.alpha_d[..., 1]),
        "z3": worst(rec.out.z[..., 2], ref.out.z[..., 2]),
        "u_dot": worst(rec.out.u_dot, ref.out.u_dot),
    }
    for i, (a, b) in enumerate(zip(rec.state.theta, ref.state.theta, strict=True)):
        out[f"|theta{i + 1}|"] = worst(np.linalg.norm(a, axis=-1), np.linalg.norm(b, axis=-1))
    return out


def main() -> None:
    import iblf_jax

    iblf_jax.setup()  # x64, one CPU device per core (the script owns its process)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=16)
    ap.add_argument("--t-final", type=float, default=40.0)
    ap.add_argument("--integrator", default="rk4")
    ap.add_argument("--dts", default="2e-3,1e-3,5e-4")
    ap.add_argument("--ref-dt", type=float, default=1.25e-4)
    a = ap.parse_args()
    cfg = load_config(CONFIG)
    rows = stiffest(cfg, a.samples)
    tau_min = rows[["tau1", "tau2"]].min(axis=1).to_numpy()
    print(
        f"{a.samples} stiffest of {DESIGN}: tau2 {rows.tau2.min():.5f}..{rows.tau2.max():.5f}, "
        f"tau1 {rows.tau1.min():.4f}..{rows.tau1.max():.4f}; {a.t_final} s; {a.integrator}"
    )
    m_ref, r_ref = run(cfg, rows, a.ref_dt, "rk4", a.t_final)
    bounds = {"margin_x1": rows.kc1, "margin_x2": rows.kc2, "margin_u": rows.uc,
              "margin_alpha1d": rows.kc2, "margin_alpha2d": rows.uc}  # fmt: skip
    for dt in map(float, a.dts.split(",")):
        m, rec = run(cfg, rows, dt, a.integrator, a.t_final)
        alive = rec.alive & r_ref.alive
        errs = state_errors(rec, r_ref, alive)
        print(f"\ndt = {dt:g} against rk4 dt = {a.ref_dt:g} (float64); largest over the samples:")
        print("  states: " + ", ".join(f"{k} {v.max():.2e}" for k, v in errs.items()))
        rel = {k: np.abs(m[k] - m_ref[k]) / np.asarray(b) for k, b in bounds.items()}
        rel["z1_tail_max"] = np.abs(m["z1_tail_max"] - m_ref["z1_tail_max"]) / np.abs(
            m_ref["z1_tail_max"]
        )
        print("  metrics: " + ", ".join(f"{k} {np.nanmax(v):.2e}" for k, v in rel.items()))
        sw = [np.sum(np.diff(np.asarray(s, int), axis=1) != 0, axis=1) for s in rec.out.sliding]
        sw_ref = [np.sum(np.diff(np.asarray(s, int), axis=1) != 0, axis=1)
                  for s in r_ref.out.sliding]  # fmt: skip
        print(
            "  projection switches (10 ms record), largest |difference|: "
            + ", ".join(
                f"net{i + 1} {np.max(np.abs(x - y))}"
                for i, (x, y) in enumerate(zip(sw, sw_ref, strict=True))
            )
        )
        print(f"  status changed: {int(np.sum(m['status'] != m_ref['status']))}")
        ratio = dt / tau_min
        order = np.argsort(ratio)
        print("  per sample: dt/min tau, |d margin_u|/uc, |d alpha2d|, |d u|")
        for j in order[:: max(1, len(order) // 6)]:
            print(
                f"    {ratio[j]:.3f}  {rel['margin_u'][j]:.2e}  {errs['alpha2d'][j]:.2e}"
                f"  {errs['u'][j]:.2e}"
            )


if __name__ == "__main__":
    main()
