"""The status codes have one owner (`iblf_jax.status`), and it says what docs/design.md §3.3
documents: the code, the table value and the order (first match wins)."""

from __future__ import annotations

import re
from pathlib import Path

from iblf_jax import metrics as mt
from iblf_jax.status import LABELS, OK_LABEL, StatusCode

DESIGN = Path(__file__).resolve().parents[1] / "docs" / "design.md"


def documented() -> list[tuple[int, str]]:
    section = DESIGN.read_text().split("### 3.3")[1].split("###")[0]
    return [(int(c), s) for c, s in re.findall(r"^\| (\d) \| `(\w+)` \|", section, re.M)]


def test_codes_and_labels_are_the_documented_ones():
    assert [(int(s), s.label) for s in StatusCode] == documented()
    assert LABELS == tuple(s for _, s in documented()) and OK_LABEL == "ok"
    assert all(s.message for s in StatusCode)


def test_the_rollout_and_the_tables_read_the_owner():
    assert mt.STATUSES == LABELS
    assert (mt.OK, mt.STATE_VIOLATION, mt.INPUT_VIOLATION, mt.INFEASIBLE, mt.NONFINITE) == (
        0, 1, 2, 3, 4)  # fmt: skip
    assert all(type(c) is int for c in (mt.OK, mt.NONFINITE))  # plain ints in traced code
