"""The `[expect]` table: one-line rules that `iblf check` judges a result folder by.

Each key names a rule (the JUnit test case's name), each value is the rule as a string:

    [expect]
    margin = "margin_rel_min >= 0.02"          # the worst margin, over all samples
    tail = "z1_tail_max.q95 <= 0.05"           # a quantile, over the ok samples
    tail_all = "z1_tail_max.all <= 0.3"        # the worst over all samples
    feasible = "feasible >= 0.75"              # on the lower end of the exact 95 % interval
    inputs = "count.input_violation <= 10"     # a count of a status
    no_regression = "margin_rel_min >= A - 0.01"   # iblf compare: against folder A

Grammar: `QUANTITY OP VALUE`, `OP` one of `>= <= > < ==`.

- `METRIC[.POOL][.STAT]`: `POOL` is `all` or `ok` (default: the summary's, `all` for a
  margin `margin_*`, `ok` for an error or an effort); `STAT` is `worst` (default),
  `median` or `qNN` (`q95`, `q05`, `q99.9`: a quantile, the value of a sample, no
  interpolation). Direction: a margin is good when large (`>=`, `>`), everything else
  when small (`<=`, `<`); a rule the other way round is refused.
- `feasible` (`>=`): the fraction of `ok` samples, judged on the lower end of its exact
  (Clopper-Pearson) 95 % interval; `failed` (`<=`): the fraction of the others, judged on
  the upper end.
- `count.STATUS` (`<=`; `>=` for `count.ok`), `STATUS` a status or `failed`.
- `failure_probability` (`<=`): an `iblf probability` folder's upper 95 % bound (exact
  from the counts of plain Monte Carlo, whatever interval its config printed).
- `falsified == false` (or `true`): an `iblf search` folder's verdict.
- `VALUE` is a number (`true`/`false` for `falsified`), or `A`, `A + x`, `A - x`: the same
  quantity in folder A of `iblf compare A B` (the rule is judged on B).

Expectations judge results; they are not part of the simulation: the resolved
`config.toml` (whose SHA-256 names the parts) never holds them, so adding a rule never
invalidates a folder's parts (a sweep keeps them beside it in `expect.toml`).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from iblf_jax.errors import IblfError
from iblf_jax.status import LABELS, OK_LABEL

OPS = (">=", "<=", ">", "<", "==")
POOLS = ("all", "ok")
FOLDERS = ("sweep", "probability", "search")  # what a rule can be judged on
LEVEL = 0.95  # the level of every interval a rule is judged on
_RULE = re.compile(r"\s*([A-Za-z_][A-Za-z0-9_.]*)\s*(>=|<=|==|>|<)\s*(.+?)\s*")
_RELATIVE = re.compile(r"A(?:\s*([+-])\s*(.+))?")
_QUANTILE = re.compile(r"q(\d+(?:\.\d+)?)")


@dataclass(frozen=True)
class Rule:
    """One expectation, parsed.

    `kind`: `metric`, `feasible`, `failed`, `count`, `failure_probability` or `falsified`.
    For `metric`: `metric`, `pool` (`all`/`ok`) and `stat` (`worst`, `median` or a
    quantile `q`); for `count`: `status`. `value` is the threshold, or with `relative`
    the offset added to folder A's value (`A - 0.01`: `relative`, `value = -0.01`).
    """

    name: str
    text: str
    kind: str
    op: str
    value: float | bool
    metric: str = ""
    pool: str = ""
    stat: str = ""
    q: float | None = None
    status: str = ""
    relative: bool = False

    @property
    def folder(self) -> str:
        """The kind of result folder that can judge it (`FOLDERS`)."""
        if self.kind == "failure_probability":
            return "probability"
        return "search" if self.kind == "falsified" else "sweep"

    @property
    def quantity(self) -> str:
        """The left-hand side, as written in full: `z1_tail_max.ok.q95`, `count.ok`."""
        if self.kind == "metric":
            return f"{self.metric}.{self.pool}.{self.stat}"
        return f"count.{self.status}" if self.kind == "count" else self.kind

    def passes(self, measured: float | bool, reference: float | None = None) -> bool:
        """Does `measured` (the value the rule is judged on) pass? `reference`: folder A's
        value of a relative rule. A NaN never passes."""
        if self.kind == "falsified":
            return bool(measured) == bool(self.value)
        bound = (reference + self.value) if self.relative else self.value
        if bound is None or not (math.isfinite(measured) and math.isfinite(bound)):
            return False
        return {">=": measured >= bound, "<=": measured <= bound, ">": measured > bound,
                "<": measured < bound, "==": measured == bound}[self.op]  # fmt: skip


@dataclass(frozen=True)
class Expect:
    """The `[expect]` table: its rules in the order written."""

    rules: tuple[Rule, ...]

    def folders(self) -> set[str]:
        return {r.folder for r in self.rules}


def is_margin(metric: str) -> bool:
    """Margins are good when large (worst at their minimum); the rest when small."""
    return metric.startswith("margin_")


def _fail(name: str, text: str, why: str) -> IblfError:
    return IblfError(f"expect.{name} = {text!r}: {why}")


def _number(name: str, text: str, value: str) -> float:
    try:
        v = float(value)
    except ValueError:
        raise _fail(name, text, f"{value!r} is not a number, A, A + x or A - x") from None
    if not math.isfinite(v):
        raise _fail(name, text, f"{value!r}: the threshold must be a finite number")
    return v


def _value(name: str, text: str, raw: str) -> tuple[float, bool]:
    """`(threshold, relative)` from the right-hand side."""
    m = _RELATIVE.fullmatch(raw)
    if m is None:
        return _number(name, text, raw), False
    if m.group(1) is None:
        return 0.0, True
    offset = _number(name, text, m.group(2))
    return (offset if m.group(1) == "+" else -offset), True


def _direction(name: str, text: str, op: str, good_high: bool, what: str) -> None:
    allowed = (">=", ">") if good_high else ("<=", "<")
    if op not in allowed:
        raise _fail(name, text, f"{what} is good when {'large' if good_high else 'small'}: "
                    f"use {' or '.join(allowed)}")  # fmt: skip


def _metric_rule(name: str, text: str, parts: list[str], op: str,
                 metric_names: Sequence[str]) -> dict:  # fmt: skip
    metric, rest = parts[0], parts[1:]
    if metric not in metric_names:
        raise _fail(name, text, f"unknown quantity {metric!r}; metrics are "
                    f"{', '.join(metric_names)}; or feasible, failed, count.STATUS, "
                    "failure_probability, falsified")  # fmt: skip
    pool = "all" if is_margin(metric) else OK_LABEL
    stat, q = "worst", None
    if rest and rest[0] in POOLS:
        pool, rest = rest[0], rest[1:]
    if rest:
        stat, rest = rest[0], rest[1:]
        if stat == "median":
            q = 0.5
        elif m := _QUANTILE.fullmatch(stat):
            q = float(m.group(1)) / 100
            if not 0 < q < 1:
                raise _fail(name, text, f"quantile {stat!r}: must be strictly between q0 and q100")
        elif stat != "worst":
            raise _fail(name, text, f"{'.'.join(parts)}: after the metric come a pool "
                        "(all, ok) and a statistic (worst, median, qNN such as q95)")  # fmt: skip
    if rest:
        raise _fail(name, text, f"{'.'.join(parts)}: write METRIC[.all|.ok][.worst|.median|.qNN]")
    _direction(
        name,
        text,
        op,
        is_margin(metric),
        f"{metric} ({'a margin' if is_margin(metric) else 'an error or an effort'})",
    )
    return {"kind": "metric", "metric": metric, "pool": pool, "stat": stat, "q": q}


def parse_rule(name: str, text, metric_names: Sequence[str]) -> Rule:
    """One `[expect]` entry `name = text`, parsed and checked against the folder's metrics."""
    if not name or not name.isprintable() or name != name.strip():
        raise IblfError(f"[expect] key {name!r}: a rule's name (its line and its JUnit test "
                        "case) must be printable text, not empty, without surrounding "
                        "spaces")  # fmt: skip
    if not isinstance(text, str):
        raise IblfError(f"expect.{name} = {text!r}: must be a rule as a string, e.g. "
                        '"margin_rel_min >= 0.02" (a dotted key makes a table: quote '
                        "it)")  # fmt: skip
    m = _RULE.fullmatch(text)
    if m is None:
        raise _fail(name, text, "not a rule QUANTITY OP VALUE (OP one of "
                    f"{' '.join(OPS)}), e.g. \"margin_rel_min >= 0.02\"")  # fmt: skip
    quantity, op, raw = m.groups()
    parts = quantity.split(".")
    if parts[0] == "falsified" and len(parts) == 1:
        if op != "==" or raw not in ("true", "false"):
            raise _fail(name, text, "write falsified == false (or == true)")
        return Rule(name, text, "falsified", op, raw == "true")
    if raw in ("true", "false"):
        raise _fail(name, text, f"{quantity} is a number: compare it with a number")
    value, relative = _value(name, text, raw)
    if op == "==":
        raise _fail(name, text, "== is for falsified only; a measured number needs >=, <=, > or <")
    fields: dict = {}
    if parts[0] in ("feasible", "failed", "failure_probability") and len(parts) == 1:
        good_high = parts[0] == "feasible"
        _direction(name, text, op, good_high, parts[0])
        if not relative and not 0 <= value <= 1:
            raise _fail(name, text, f"{parts[0]} is a fraction: the threshold must be in [0, 1]")
        if relative and parts[0] == "failure_probability":
            raise _fail(name, text, "failure_probability is judged on one folder: no A")
        fields = {"kind": parts[0]}
    elif parts[0] == "count":
        statuses = (*LABELS, "failed")
        if len(parts) != 2 or parts[1] not in statuses:
            raise _fail(name, text, f"count.STATUS: STATUS is one of {', '.join(statuses)}")
        _direction(name, text, op, parts[1] == OK_LABEL, f"count.{parts[1]}")
        if not relative and not (value >= 0 and float(value).is_integer()):
            raise _fail(name, text, f"count.{parts[1]} is a count: the threshold must be a "
                        "whole number >= 0")  # fmt: skip
        fields = {"kind": "count", "status": parts[1]}
    elif parts[0] in ("falsified", "feasible", "failed", "failure_probability"):
        raise _fail(name, text, f"{parts[0]} takes no '.{'.'.join(parts[1:])}'")
    else:
        fields = _metric_rule(name, text, parts, op, metric_names)
    return Rule(name, text, op=op, value=value, relative=relative, **fields)


def parse_expect(table, metric_names: Sequence[str]) -> Expect:
    """The `[expect]` table: `name = "RULE"` entries, each parsed (`parse_rule`)."""
    if not isinstance(table, Mapping):
        raise IblfError(f'[expect] must be a table of name = "RULE" entries, got {table!r}')
    if not table:
        raise IblfError("[expect] is empty: give at least one rule, e.g. "
                        'margin = "margin_rel_min >= 0.02"')  # fmt: skip
    return Expect(tuple(parse_rule(str(k), v, metric_names) for k, v in table.items()))


def check_judgeable(expect: Expect, folder: str, where: str, compare: bool = False) -> None:
    """Refuse (before any long computation) a rule that `where` cannot judge: a folder of
    another kind's rule, or a rule against folder A outside `iblf compare`."""
    for r in expect.rules:
        if r.folder != folder:
            raise _fail(r.name, r.text, f"{where} cannot judge it: it needs an `iblf "
                        f"{r.folder}` result folder, this is a {folder} folder")  # fmt: skip
        if r.relative and not compare:
            raise _fail(r.name, r.text, f"{where} cannot judge it: a rule against folder A "
                        "is judged by `iblf compare A B`")  # fmt: skip


def expect_items(expect: Expect) -> list[tuple[str, str]]:
    """The table to write back (`DIR/expect.toml`): `(name, rule text)` in order."""
    return [(r.name, r.text) for r in expect.rules]


def _quoted(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def expect_toml(expect: Expect) -> str:
    """The `[expect]` table as TOML (`DIR/expect.toml`); it loads back to the same rules."""
    lines = ["[expect]"] + [f"{_quoted(k)} = {_quoted(v)}" for k, v in expect_items(expect)]
    return "\n".join(lines) + "\n"
