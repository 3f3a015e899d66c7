"""The `iblf` command: a thin layer over the documented Python functions.

Every error a user can cause (an `iblf_jax.errors.IblfError`, or an `OSError` the checks
could not foresee) is one line on stderr and exit code 2; any other exception is a bug and
shows its traceback. Ctrl-C at any moment exits with code 130, and SIGTERM (what a batch
scheduler sends) exits likewise with code 143: each records `interrupted` in the folder it
was writing (the process ends without running interpreter shutdown, during which XLA's
threads could crash it). Nothing heavy is imported before the arguments are read.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys

YES_HELP = "run even if estimated longer than execution.confirm_above_s (default 1 h)"


class _Parser(argparse.ArgumentParser):
    """argparse with its errors in the form of every other error: one line on stderr,
    `PROG: error: MESSAGE (see PROG --help)`, exit code 2 (subcommands inherit it)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def _parser() -> argparse.ArgumentParser:
    ap = _Parser(
        prog="iblf", description="IBLF neural control: single runs, sweeps, the paper's runs."
    )
    sub = ap.add_subparsers(dest="command", required=True)

    sim = sub.add_parser("simulate", help="one closed-loop run: trajectory, metrics, figures")
    sim.add_argument("config")
    sim.add_argument("--out", help="output folder (default results/NAME)")
    sim.add_argument("--set", dest="overrides", action="append", default=[],
                     metavar="NAME=VALUE", help="override a parameter or setting")  # fmt: skip
    sim.add_argument("--overwrite", action="store_true", help="replace a previous run in DIR")

    sw = sub.add_parser("sweep", help="batched Monte-Carlo sweep to parquet and tables")
    sw.add_argument("config")
    sw.add_argument("--out", help="output folder (default results/NAME)")
    sw.add_argument("--samples", type=int, help="override sweep.samples")
    sw.add_argument("--set", dest="overrides", action="append", default=[], metavar="NAME=VALUE")
    mode = sw.add_mutually_exclusive_group()
    mode.add_argument("--resume", action="store_true", help="complete an interrupted sweep")
    mode.add_argument("--overwrite", action="store_true", help="replace a non-empty DIR")
    sw.add_argument("--scheduler", metavar="ADDRESS",
                    help="run the chunks on Dask: local:N (N worker processes) or a "
                    "scheduler address such as tcp://HOST:8786")  # fmt: skip
    sw.add_argument("--yes", action="store_true", help=YES_HELP)
    sw.add_argument("--check", action="store_true",
                    help="judge the finished sweep by the config's [expect] rules (exit 1 "
                    "when one fails)")  # fmt: skip
    sw.add_argument("--junit", metavar="FILE", help="with --check: a JUnit XML report")
    sw.add_argument(
        "--quiet",
        action="store_true",
        help="no progress bar and no notes on re-run parts (the headline stays)",
    )

    se = sub.add_parser("sensitivity", help="Sobol' indices over the [sweep.vary] box")
    se.add_argument("config")
    se.add_argument("--out", help="output folder (default results/NAME/sensitivity)")
    se.add_argument("--set", dest="overrides", action="append", default=[], metavar="NAME=VALUE")
    se_mode = se.add_mutually_exclusive_group()
    se_mode.add_argument("--resume", action="store_true", help="complete an interrupted study")
    se_mode.add_argument("--overwrite", action="store_true", help="replace a non-empty DIR")
    se.add_argument("--quiet", action="store_true", help="no progress bar, no table")
    se.add_argument("--yes", action="store_true", help=YES_HELP)

    sr = sub.add_parser("search", help="worst-case search over the [sweep.vary] box")
    sr.add_argument("config")
    sr.add_argument("--out", help="output folder (default results/NAME/search)")
    sr.add_argument("--set", dest="overrides", action="append", default=[], metavar="NAME=VALUE")
    sr_mode = sr.add_mutually_exclusive_group()
    sr_mode.add_argument("--resume", action="store_true", help="complete an interrupted search")
    sr_mode.add_argument("--overwrite", action="store_true", help="replace a non-empty DIR")
    sr.add_argument(
        "--check",
        action="store_true",
        help="judge the result by the config's [expect] rules (exit 1 when one fails)",
    )
    sr.add_argument("--junit", metavar="FILE", help="with --check: a JUnit XML report")
    sr.add_argument("--quiet", action="store_true", help="no per-trial lines, no table")
    sr.add_argument("--yes", action="store_true", help=YES_HELP)

    pr = sub.add_parser("probability", help="how likely the [sweep.vary] box is to fail")
    pr.add_argument("config")
    pr.add_argument("--out", help="output folder (default results/NAME/probability)")
    pr.add_argument("--set", dest="overrides", action="append", default=[], metavar="NAME=VALUE")
    pr_mode = pr.add_mutually_exclusive_group()
    pr_mode.add_argument(
        "--resume",
        action="store_true",
        help="go on with an interrupted run in DIR from its last level",
    )
    pr_mode.add_argument("--overwrite", action="store_true", help="replace a non-empty DIR")
    pr.add_argument(
        "--check",
        action="store_true",
        help="judge the result by the config's [expect] rules (exit 1 when one fails)",
    )
    pr.add_argument("--junit", metavar="FILE", help="with --check: a JUnit XML report")
    pr.add_argument("--quiet", action="store_true", help="no per-level lines, no report")
    pr.add_argument("--yes", action="store_true", help=YES_HELP)

    sm = sub.add_parser("summarize", help="worst-case tables of a (partial) sweep folder")
    sm.add_argument("dir")

    ck = sub.add_parser("check", help="judge a finished result folder by [expect] rules")
    ck.add_argument("dir")
    ck.add_argument(
        "--expect",
        metavar="FILE",
        help="the [expect] table of this TOML file (default: DIR/expect.toml)",
    )
    ck.add_argument("--junit", metavar="FILE", help="also write a JUnit XML report")

    cp = sub.add_parser("compare", help="two sweep folders of the same design, sample by sample")
    cp.add_argument("a", metavar="A")
    cp.add_argument("b", metavar="B")
    cp.add_argument("--out", help="output folder (default B-vs-NAME, beside B)")
    cp.add_argument(
        "--expect",
        metavar="FILE",
        help="judge B by the [expect] table of this TOML file (rules may name A)",
    )
    cp.add_argument("--junit", metavar="FILE", help="with --expect: a JUnit XML report")

    rp = sub.add_parser("reproduce", help="the paper's four runs, Figs. 1-13, claims.md")
    rp.add_argument("--out", default="results/reproduce")
    rp.add_argument("--overwrite", action="store_true", help="replace a previous reproduce in DIR")
    return ap


def _load_config(args):
    """The command's config with its `--set` overrides: the one `_precheck` read before the
    process set-up imported JAX (a built-in plant and controller), else `load_config`'s."""
    if getattr(args, "prechecked", None) is not None:
        return args.prechecked
    from iblf_jax.config import load_config

    return load_config(args.config, args.overrides)


def _precheck(args) -> None:
    """`config.precheck` for a command that takes a config: a file that is not TOML, a bad
    top-level key, table, parameter or value of a built-in plant and controller (for a
    user's plant or controller: its top level) is refused before JAX is imported; so are
    a bad `--samples` and an empty `--out`."""
    from iblf_jax.errors import IblfError

    out = getattr(args, "out", None)
    if out is not None and not out.strip():  # "" would be the current folder
        raise IblfError(f"--out {out!r}: an empty folder name; give a folder (. for this one)")
    if COMMANDS.get(args.command) in _TAKES_CONFIG:
        from iblf_jax.config import precheck, with_samples

        args.prechecked = precheck(args.config, args.overrides)  # None: a user's models
        if args.prechecked is not None and getattr(args, "samples", None) is not None:
            with_samples(args.prechecked, args.samples)


def _simulate(args) -> None:
    cfg = _load_config(args)  # before the heavy imports: a refusal is quick
    from iblf_jax.run import simulate_config
    from iblf_jax.status import OK_LABEL

    result = simulate_config(
        cfg, args.out, overwrite=args.overwrite, drawer=getattr(args, "drawer", None)
    )
    m = result.metrics
    print(f"{cfg.name}: status {m['status']}"
          + (f" ({m['fail_var']} at t = {m['t_fail']:g} s)" if m["status"] != OK_LABEL else "")
          + f", max |z1| {m['z1_max']:.4g}, tail max |z1| {m['z1_tail_max']:.4g},"
          f" smallest relative margin {m['margin_rel_min']:.3g}")  # fmt: skip
    print(f"wrote {result.out}/trajectory.parquet, metrics.json and figures")


def _sweep(args) -> None:
    from iblf_jax.config import with_samples

    cfg = _load_config(args)
    from iblf_jax.sweep.runner import run_sweep
    from iblf_jax.sweep.summary import written_headline

    if args.samples is not None:
        cfg = with_samples(cfg, args.samples)
    rules = _rules(args, cfg, "sweep")  # refused before anything runs
    if not getattr(args, "resume", False):
        _confirm(args, cfg, "sweep")
    out = run_sweep(cfg, args.out, resume=args.resume, overwrite=args.overwrite,
                    quiet=args.quiet, scheduler=args.scheduler)  # fmt: skip
    print(written_headline(out))
    _audit_warning(out)
    return _judge(args, out, rules)


def _check(args) -> int:
    from iblf_jax.gate import check

    result = check(args.dir, args.expect, junit=args.junit)
    print(result.text())
    return 0 if result.passed else 1


def _compare(args) -> int:
    from iblf_jax.gate import compare

    if args.junit and not args.expect:
        from iblf_jax.errors import IblfError

        raise IblfError("--junit reports the verdicts of --expect FILE: give both")
    cmp = compare(args.a, args.b, args.out, expect=args.expect, junit=args.junit)
    if cmp.check is not None:
        print(cmp.check.text())
    print(cmp.headline())
    return 0 if cmp.check is None or cmp.check.passed else 1


def _confirm(args, cfg, command: str) -> None:
    """Before a new run estimated longer than `execution.confirm_above_s`: ask at a
    terminal, go on with `--yes`, refuse otherwise (iblf_jax/estimate.py)."""
    from iblf_jax import estimate

    if command == "search":
        est = estimate.search(cfg) if cfg.search is not None else None
    elif command == "probability":
        est = estimate.probability(cfg) if cfg.sweep is not None else None
    elif command == "sensitivity":
        from iblf_jax.sensitivity.study import sensitivity_config

        est = estimate.sweep(sensitivity_config(cfg)) if cfg.sweep is not None else None
    else:
        est = estimate.sweep(cfg) if cfg.sweep is not None else None
    ask = _ask if sys.stdin is not None and sys.stdin.isatty() else None
    line = estimate.check(est, cfg.execution.confirm_above_s, args.yes, f"iblf {command}", ask)
    if line:
        print(line, file=sys.stderr)


def _ask(prompt: str) -> bool:
    print(prompt, end="", file=sys.stderr, flush=True)
    try:
        return input().strip().lower() in ("y", "yes")
    except EOFError:
        return False


def _audit_warning(out) -> None:
    from iblf_jax.sweep.audit import warning

    line = warning(out)
    if line:
        print(f"iblf: warning: {line}", file=sys.stderr)


def _sensitivity(args) -> None:
    cfg = _load_config(args)
    from iblf_jax.sensitivity import sensitivity

    if not getattr(args, "resume", False):
        _confirm(args, cfg, "sensitivity")
    result = sensitivity(cfg, args.out, resume=args.resume, overwrite=args.overwrite,
                         quiet=args.quiet)  # fmt: skip
    print(f"wrote {result.out}/sensitivity.md, sensitivity.parquet and sensitivity.png")
    _audit_warning(result.out)


def _search(args) -> None:
    cfg = _load_config(args)
    from iblf_jax.search import search

    rules = _rules(args, cfg, "search")
    if not getattr(args, "resume", False):
        _confirm(args, cfg, "search")
    result = search(cfg, args.out, overwrite=args.overwrite, resume=args.resume, quiet=args.quiet)
    print(f"wrote {result.out}/table.md, history.parquet, worst.md and best_so_far.png")
    return _judge(args, result.out, rules)


def _rules(args, cfg, command: str):
    """`--check`'s rules, refused before the command runs (None without `--check`)."""
    if not (args.check or args.junit):
        return None
    from iblf_jax.gate.check import sweep_rules

    return sweep_rules(cfg, args.check, args.junit, command)


def _judge(args, out, rules) -> int:
    """`--check` at the end of a command: the verdicts, exit 1 when one fails."""
    if rules is None:
        return 0
    from iblf_jax.gate import check

    result = check(out, rules, junit=args.junit)
    print(result.text())
    return 0 if result.passed else 1


def _probability(args) -> None:
    cfg = _load_config(args)
    from iblf_jax.probability import probability
    from iblf_jax.probability.run import summary_line

    rules = _rules(args, cfg, "probability")
    if not args.resume:
        _confirm(args, cfg, "probability")
    result = probability(cfg, args.out, overwrite=args.overwrite, resume=args.resume,
                         quiet=args.quiet)  # fmt: skip
    print(summary_line(result))
    return _judge(args, result.out, rules)


def _summarize(args) -> None:
    from iblf_jax.sweep.summary import summarize

    print(summarize(args.dir).headline)


def _reproduce(args) -> None:
    from iblf_jax.reproduce import reproduce

    reproduce(args.out, overwrite=args.overwrite)


COMMANDS = {"simulate": _simulate, "sweep": _sweep, "summarize": _summarize,
            "reproduce": _reproduce, "sensitivity": _sensitivity, "search": _search,
            "probability": _probability, "check": _check, "compare": _compare}  # fmt: skip
_TAKES_CONFIG = (_simulate, _sweep, _sensitivity, _search, _probability)  # `_load_config`


_INTERRUPTED = []  # set by `_interrupt`: a KeyboardInterrupt that some library swallowed
_REDELIVER_S = 0.05  # a deferred Ctrl-C is sent again this long after


def _in_finalizer(frame) -> bool:
    """Is `frame`, or a frame below it, a `__del__`, a `gc.callbacks` entry (JAX's
    `_xla_gc_callback`) or `_unraisable`? Python cannot raise out of those: it prints
    "Exception ignored in ..." with a traceback and drops the exception."""
    import gc

    codes = {getattr(cb, "__code__", None) for cb in gc.callbacks} | {_unraisable.__code__}
    while frame is not None:
        if frame.f_code in codes or frame.f_code.co_name == "__del__":
            return True
        frame = frame.f_back
    return False


def _redeliver(signum: int) -> None:
    """Send the signal again shortly, from another thread, once the finalizer has returned."""
    import threading

    timer = threading.Timer(_REDELIVER_S, os.kill, (os.getpid(), signum))
    timer.daemon = True
    timer.start()


def _interrupt(signum, frame):
    """Ctrl-C as usual (KeyboardInterrupt), remembered; inside a finalizer it is deferred
    (re-sent once the finalizer returns), so the user never sees an ignored traceback."""
    _INTERRUPTED.append(signum)
    if _in_finalizer(frame):
        _redeliver(signum)
        return
    raise KeyboardInterrupt


def _unraisable(hook) -> None:
    """`sys.unraisablehook`: a KeyboardInterrupt dropped by a finalizer `_in_finalizer`
    does not recognise (a weakref callback) is re-sent quietly; the rest as Python does."""
    if issubclass(hook.exc_type, KeyboardInterrupt):
        _redeliver(_INTERRUPTED[-1] if _INTERRUPTED else signal.SIGINT)
        return
    sys.__unraisablehook__(hook)


def _early_interrupt(signum, frame) -> None:
    """Ctrl-C or SIGTERM while the command starts (importing JAX takes seconds): end at
    once, one line."""
    os.write(
        2, b"iblf: interrupted (SIGTERM)\n" if signum == signal.SIGTERM else b"iblf: interrupted\n"
    )
    os._exit(_exit_code([signum]))


def _exit_code(signals) -> int:
    """130 for Ctrl-C, 143 (128 + 15) once a SIGTERM came, as a shell reports them."""
    return 128 + signal.SIGTERM if signal.SIGTERM in signals else 130


# The signals the console script turns into KeyboardInterrupt (SIGTERM: what a batch
# scheduler sends), each only while it still has Python's default handling.
_HANDLED = {signal.SIGINT: signal.default_int_handler, signal.SIGTERM: signal.SIG_DFL}


def _early_handlers(console: bool) -> list[int]:
    """The console script's start-up handling (before anything is imported or parsed): a
    Ctrl-C or SIGTERM ends at once with one line. The signals so handled are returned."""
    handled = [s for s, default in _HANDLED.items() if console and signal.getsignal(s) is default]
    try:  # not a signal a parent ignores
        for signum in handled:
            signal.signal(signum, _early_interrupt)
    except ValueError:  # not the main thread
        handled = []
    return handled


def _one_line_warnings() -> None:
    """The package's own warnings (`IblfWarning`) as `iblf: warning: MESSAGE`; any
    other as Python shows it."""
    import warnings

    from iblf_jax.errors import IblfWarning

    shown = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):
        if issubclass(category, IblfWarning):
            print(f"iblf: warning: {message}", file=sys.stderr)
        else:
            shown(message, category, filename, lineno, file, line)

    warnings.showwarning = show


def _setup_process(handled: list[int]) -> None:
    """The command's process, once its arguments are read: `iblf_jax.setup()` (CPU
    devices, float64), the user's compilation cache (`iblf_jax/cache.py`), then the
    interrupt handling of the signals `_early_handlers` took (the console script only)."""
    from iblf_jax.cache import use_compilation_cache
    from iblf_jax.process import setup

    setup(compilation_cache=False)
    _one_line_warnings()
    problem = use_compilation_cache()
    if problem:
        print(f"iblf: warning: {problem}", file=sys.stderr)
    for signum in handled:
        signal.signal(signum, _interrupt)  # Ctrl-C as usual from here, SIGTERM likewise
    if handled:
        sys.unraisablehook = _unraisable


def main(argv: list[str] | None = None) -> int:
    """The `iblf` command. It owns its process: it reads its arguments (no JAX imported
    yet: `--help` is instant), then sets the process up (`_setup_process`)."""
    handled = _early_handlers(console=argv is None)
    from iblf_jax.errors import IblfError

    args = None
    try:
        args = _parser().parse_args(argv)
        try:
            _precheck(args)
            args.drawer = _start_drawer(args, console=argv is None)
            _setup_process(handled)
            code = COMMANDS[args.command](args) or 0  # 1: an expectation failed (check)
            if _INTERRUPTED:  # the interrupt was swallowed on its way up: still an interrupt
                raise KeyboardInterrupt
        except IblfError as err:
            print(f"iblf {args.command}: error: {err}", file=sys.stderr)
            return 2
        except OSError as err:  # a filesystem error the checks could not foresee
            where = f" ({err.filename})" if err.filename else ""
            print(f"iblf {args.command}: error: {err.strerror or err}{where}", file=sys.stderr)
            return 2
    except KeyboardInterrupt as err:  # a command may say what it kept (`; ...`)
        term = " (SIGTERM)" if signal.SIGTERM in _INTERRUPTED else ""
        print(f"iblf: interrupted{term}" + (f"; {err}" if str(err) else ""), file=sys.stderr)
        code = _exit_code(_INTERRUPTED)
        if argv is None:  # the console script: end now, before XLA's threads are torn down
            _end_drawer(args)
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(code)
        return code
    finally:
        _end_drawer(args)
    return code


def _start_drawer(args, console: bool):
    """`iblf simulate`'s figure process (`iblf_jax/drawer.py`), forked before JAX loads:
    the console command only, and a config already read (the built-in models)."""
    if not console or args.command != "simulate" or getattr(args, "prechecked", None) is None:
        return None
    from iblf_jax import drawer

    return drawer.start(args.prechecked)


def _end_drawer(args) -> None:
    helper = getattr(args, "drawer", None)
    if helper is not None:
        helper.close()


if __name__ == "__main__":
    sys.exit(main())
