"""The quick tier and the full one (`tests/conftest.py`): which tests a run selects."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
from conftest import _quick_tier


class _Item(SimpleNamespace):
    def get_closest_marker(self, name):
        return name if name in self.marks else None


class _Config:
    def __init__(self, full=False, markexpr="", named=False):
        self._options = {"full": full, "markexpr": markexpr}
        self.workerinput = {"iblf_names_its_tests": named}  # as an xdist worker is told
        self.deselected = []
        self.hook = SimpleNamespace(pytest_deselected=lambda items: self.deselected.extend(items))

    def getoption(self, name):
        return self._options[name]


ITEMS = [
    _Item(name="a", marks={"slow"}),
    _Item(name="b", marks=set()),
    _Item(name="c", marks={"slow", "parametrize"}),
    _Item(name="d", marks={"parametrize"}),
]


@pytest.mark.parametrize(
    ("full", "markexpr", "named", "kept", "deselected"),
    [
        (False, "", False, ["b", "d"], ["a", "c"]),  # plain pytest: the quick tier
        (True, "", False, ["a", "b", "c", "d"], []),  # --full: everything
        (False, "slow", False, ["a", "b", "c", "d"], []),  # -m slow: pytest's own -m decides
        (False, "", True, ["a", "b", "c", "d"], []),  # pytest FILE or NODEID: all it names
    ],
)
def test_a_plain_run_leaves_out_the_full_tier_and_reports_it(
    full, markexpr, named, kept, deselected
):
    config = _Config(full, markexpr, named)
    got = _quick_tier(config, list(ITEMS))
    assert [item.name for item in got] == kept
    assert [item.name for item in config.deselected] == deselected
