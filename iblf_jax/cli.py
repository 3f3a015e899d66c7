"""The `iblf` command: a thin layer over the documented Python functions."""

from __future__ import annotations

import argparse
import sys


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="iblf", description="IBLF neural control: single runs, sweeps, the paper's runs."
    )
    sub = ap.add_subparsers(dest="command", required=True)

    sim = sub.add_parser("simulate", help="one closed-loop run: trajectory, metrics, figures")
    sim.add_argument("config")
    sim.add_argument("--out", help="output folder (default results/NAME)")
    sim.add_argument("--set", dest="overrides", action="append", default=[],
                     metavar="NAME=VALUE", help="override a parameter or setting")  # fmt: skip

    sw = sub.add_parser("sweep", help="batched Monte-Carlo sweep to parquet and tables")
    sw.add_argument("config")
    sw.add_argument("--out", help="output folder (default results/NAME)")
    sw.add_argument("--samples", type=int, help="override sweep.samples")
    sw.add_argument("--set", dest="overrides", action="append", default=[], metavar="NAME=VALUE")
    mode = sw.add_mutually_exclusive_group()
    mode.add_argument("--resume", action="store_true", help="complete an interrupted sweep")
    mode.add_argument("--overwrite", action="store_true", help="replace a non-empty DIR")
    sw.add_argument("--quiet", action="store_true", help="no progress bar")

    sm = sub.add_parser("summarize", help="worst-case tables of a (partial) sweep folder")
    sm.add_argument("dir")

    rp = sub.add_parser("reproduce", help="the paper's four runs, Figs. 1-13, claims.md")
    rp.add_argument("--out", default="results/reproduce")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.command == "simulate":
            from iblf_jax.config import load_config
            from iblf_jax.run import simulate_config

            cfg = load_config(args.config, args.overrides)
            result = simulate_config(cfg, args.out)
            m = result.metrics
            print(f"{cfg.name}: status {m['status']}"
                  + (f" ({m['fail_var']} at t = {m['t_fail']:g} s)" if m["status"] != "ok" else "")
                  + f", max |z1| {m['z1_max']:.4g}, tail max |z1| {m['z1_tail_max']:.4g},"
                  f" smallest relative margin {m['margin_rel_min']:.3g}")  # fmt: skip
            print(f"wrote {result.out}/trajectory.parquet, metrics.json and figures")
        elif args.command == "sweep":
            from iblf_jax.config import load_config, with_samples
            from iblf_jax.sweep.runner import run_sweep

            cfg = load_config(args.config, args.overrides)
            if args.samples is not None:
                cfg = with_samples(cfg, args.samples)
            run_sweep(cfg, args.out, resume=args.resume, overwrite=args.overwrite,
                      quiet=args.quiet)  # fmt: skip
        elif args.command == "summarize":
            from iblf_jax.sweep.summary import summarize

            print(summarize(args.dir).markdown)
        elif args.command == "reproduce":
            from iblf_jax.reproduce import reproduce

            reproduce(args.out)
    except ValueError as err:
        print(f"iblf {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"iblf {args.command}: interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
