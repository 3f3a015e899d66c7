"""PSY-TaLiRo beside `iblf search`: the same objective, box and budget, in one run.

    python benchmarks/search_peer.py CONFIG [--out DIR] [--set NAME=VALUE ...] [--overwrite]

runs every method of the config's `[search]` table and then PSY-TaLiRo's uniform random
(`psytaliro_random`) and dual annealing (`psytaliro_annealing`, scipy's generalised
simulated annealing without local search) optimisers, with our rollout as the black-box
model: PSY-TaLiRo proposes one point of the unit box at a time, we map it into the box
(log ranges in log space, as for our methods), run one simulation (a batch of one,
jitted once) and return the objective as its cost. The table in `DIR/table.md` lists
our methods and the two peers side by side. Needs `pip install -e '.[bench]'`
(psy-taliro >= 3).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np


def psytaliro_peer(kind: str):
    """A `iblf_jax.search.run.Peer` running PSY-TaLiRo's `UniformRandom` or `DualAnnealing`."""

    def peer(ev, seed: int, budget: int, target: float, stop: bool):
        import staliro
        from staliro.optimizers import DualAnnealing, UniformRandom

        names = ev.box.names

        @staliro.costfunc
        def cost(inputs):
            unit = np.array([inputs.static[n] for n in names], dtype=np.float64)
            return float(ev.values(unit[None])[0][0])

        # PSY-TaLiRo stops at cost < min_cost; ours at objective <= target.
        min_cost = float(np.nextafter(target, np.inf)) if stop else None
        optimizer = (
            UniformRandom(min_cost=min_cost)
            if kind == "random"
            else DualAnnealing(min_cost=min_cost)
        )
        options = staliro.TestOptions(
            static_inputs={n: (0.0, 1.0) for n in names}, iterations=budget, runs=1,
            seed=seed + 1,  # PSY-TaLiRo needs a seed > 0
        )  # fmt: skip
        (run,) = staliro.test(cost, optimizer, options)
        values = np.array([e.cost for e in run.evaluations], dtype=np.float64)
        units = np.array([[e.inputs.static[n] for n in names] for e in run.evaluations])
        return values[:budget], units[:budget]

    return peer


PEERS = {"psytaliro_random": psytaliro_peer("random"),
         "psytaliro_annealing": psytaliro_peer("annealing")}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("config")
    ap.add_argument("--out")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="NAME=VALUE")
    ap.add_argument("--overwrite", action="store_true")
    ap.add_argument("--peers", default=",".join(PEERS), help="comma-separated subset of peers")
    args = ap.parse_args(argv)

    import iblf_jax

    iblf_jax.setup()  # x64, one CPU device per core (the script owns its process)
    from iblf_jax.config import load_config
    from iblf_jax.search.run import search

    try:
        cfg = load_config(args.config, args.overrides)
        peers = {k: PEERS[k] for k in args.peers.split(",") if k}
        search(cfg, args.out, overwrite=args.overwrite, peers=peers)
    except (ValueError, KeyError) as err:
        print(f"search_peer: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
