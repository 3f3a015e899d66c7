"""How many programs an `iblf` command compiles, and how long XLA takes over them.

    python benchmarks/compiles.py [--json FILE] -- sweep configs/smoke.toml --out /tmp/x

Runs the `iblf` command given after `--` in this process, with JAX's own monitoring
events counted (`jax.monitoring`): every XLA backend compile
(`/jax/core/compile/backend_compile_duration`: one per program compiled, with its
seconds), the tracing time (`/jax/core/compile/jaxpr_trace_duration`) and the
persistent cache's hits. The persistent compilation cache is off unless
`--cache DIR` names one (a second run with the same DIR measures what the cache saves).
Prints one JSON line (and writes it to `--json`): `programs`, `compile_s`, `trace_s`,
`cache_hits`, `wall_s`, the command and the `iblf_jax` it ran. With `PYTHONPATH` set to
another checkout the same command measures that checkout's code.

The figures of docs/guide/performance.md ("How many programs a command compiles") come
from this script; the machine's load moves the seconds, not the counts.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections import defaultdict

COMPILE = "/jax/core/compile/backend_compile_duration"
TRACE = "/jax/core/compile/jaxpr_trace_duration"
HIT = "/jax/compilation_cache/cache_hits"


def main() -> int:
    argv = sys.argv[1:]
    if "--" not in argv:
        print("usage: compiles.py [--json FILE] [--cache DIR] -- IBLF-ARGS...", file=sys.stderr)
        return 2
    cut = argv.index("--")
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", help="also write the JSON line to this file")
    ap.add_argument("--cache", help="a persistent compilation cache folder (default: none)")
    args = ap.parse_args(argv[:cut])
    command = argv[cut + 1 :]
    os.environ["JAX_COMPILATION_CACHE_DIR"] = args.cache or ""
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    os.environ.setdefault("IBLF_CACHE_DIR", args.cache or "off")

    import jax

    durations: dict[str, list[float]] = defaultdict(list)
    counts: dict[str, int] = defaultdict(int)
    jax.monitoring.register_event_duration_secs_listener(
        lambda event, secs, **_: durations[event].append(secs)
    )
    jax.monitoring.register_event_listener(
        lambda event, **_: counts.__setitem__(event, counts[event] + 1)
    )

    import iblf_jax
    from iblf_jax.cli import main as iblf

    t0 = time.perf_counter()
    rc = iblf(command)
    wall = time.perf_counter() - t0
    compiles = sorted(durations[COMPILE], reverse=True)
    record = {
        "command": "iblf " + " ".join(command),
        "code": os.path.dirname(iblf_jax.__file__),
        "rc": rc,
        "programs": len(compiles),
        "compile_s": round(sum(compiles), 2),
        "largest_s": [round(s, 2) for s in compiles[:5]],
        "trace_s": round(sum(durations[TRACE]), 2),
        "cache_hits": counts[HIT],
        "wall_s": round(wall, 2),
    }
    line = json.dumps(record)
    print(line)
    if args.json:
        with open(args.json, "a") as f:
            f.write(line + "\n")
    return rc


if __name__ == "__main__":
    sys.exit(main())
