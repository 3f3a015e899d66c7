"""Verdicts as a JUnit XML report, the format GitHub Actions, GitLab CI and Jenkins show.

One `<testsuite>` per command, one `<testcase>` per expectation (its `name` is the
rule's key in `[expect]`), a `<failure>` in a failing one whose text lists the samples
on the wrong side of the rule with their `iblf simulate` re-run lines. The elements and
attributes are those of the Jenkins/Ant JUnit schema (`tests/data/junit.xsd`).
"""

from __future__ import annotations

import socket
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path

from iblf_jax.errors import IblfError
from iblf_jax.files import write_atomic


def _failure_text(v) -> str:
    lines = [v.line()]
    if v.failing:
        lines += ["", f"samples on the wrong side (first {len(v.failing)}):"]
        lines += [f"  sample {sid}: {cmd}" for sid, cmd in v.failing]
    return "\n".join(lines)


def junit_xml(suite: str, verdicts: Sequence) -> bytes:
    """The report as bytes (UTF-8, with its XML declaration)."""
    failures = sum(not v.passed for v in verdicts)
    root = ET.Element("testsuites", name="iblf", tests=str(len(verdicts)),
                      failures=str(failures), errors="0", time="0")  # fmt: skip
    ts = ET.SubElement(root, "testsuite", name=suite, tests=str(len(verdicts)),
                       failures=str(failures), errors="0", skipped="0", time="0",
                       timestamp=datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%S"),
                       hostname=socket.gethostname() or "localhost")  # fmt: skip
    for v in verdicts:
        case = ET.SubElement(ts, "testcase", name=v.rule.name, classname="iblf.expect",
                             time="0")  # fmt: skip
        if not v.passed:
            fail = ET.SubElement(case, "failure", message=v.line().splitlines()[0],
                                 type="expectation")  # fmt: skip
            fail.text = _failure_text(v)
        else:
            out = ET.SubElement(case, "system-out")
            out.text = v.line()
    return ET.tostring(root, encoding="utf-8", xml_declaration=True)


def write_junit(path: str | Path, suite: str, verdicts: Sequence) -> Path:
    """Write the report atomically to `path`."""
    data = junit_xml(suite, verdicts)
    try:
        return write_atomic(Path(path), lambda f: f.write(data))
    except OSError as err:
        raise IblfError(
            f"--junit {path}: cannot write the report ({err.strerror or err})"
        ) from None
