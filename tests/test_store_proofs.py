"""What a part proves, field by field; a config edited mid-sweep; a killed invocation.

One small in-process sweep (12 samples, 3 parts of 4) is the ground truth. Each part's
proof is forged one field at a time (the parquet metadata rewritten with pyarrow, the
data checksum recomputed for the rows written unless the checksum is the field), so
that exactly one check of `Store.verify_part` stands between the forged part and a
folder that mixes rows: every check has a case that only it catches.
"""

from __future__ import annotations

import json
import shutil
from datetime import datetime
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from iblf_jax.config import parse_config, to_toml
from iblf_jax.sweep.chunks import ChunkTask, execute
from iblf_jax.sweep.runner import run_sweep
from iblf_jax.sweep.store import META_KEY, Store, data_checksum, fingerprint

SIM = {"t_final": 0.5, "dt": 2e-3, "settle_time": 0.25, "dtype": "float64", "audit": 0}
VARY = {"k1": {"low": 0.2, "high": 2.0}, "x1_0": {"low": -0.4, "high": 0.4}}


def config(**params):
    sweep = {"samples": 12, "method": "sobol", "seed": 0, "chunk_size": 4, "vary": VARY}
    return parse_config({"name": "p", "plant": "case1", "params": params, "simulation": SIM,
                         "sweep": sweep})  # fmt: skip


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("proofs") / "D"
    run_sweep(config(), out, quiet=True, report=False)
    return out


def proof_of(path: Path) -> dict:
    return json.loads(pq.read_schema(path).metadata[META_KEY])


def forge(src: Path, dst: Path, table=None, **changes) -> None:
    """Write `table` (default: `src`'s rows) with `src`'s proof, `changes` applied; the
    proof stays consistent with itself and with the rows written in every other field."""
    table = pq.read_table(src) if table is None else table
    proof = {**proof_of(src), "checksum": data_checksum(table), **changes}
    proof["rows"] = proof["stop"] - proof["start"]
    meta = {**(pq.read_schema(src).metadata or {}), META_KEY: json.dumps(proof).encode()}
    pq.write_table(table.replace_schema_metadata(meta), dst)


def forged_parts(folder: Path) -> dict:
    """Per field: a part 1 (samples 4..7) that is right in everything but that field."""
    parts = folder / "samples"
    one, two = parts / "part-00001.parquet", parts / "part-00002.parquet"
    rows = pq.read_table(one)
    return {
        "index": lambda p: forge(one, p, part=2),
        "start": lambda p: forge(one, p, start=3),
        "stop": lambda p: forge(one, p, stop=9),
        "fingerprint": lambda p: forge(one, p, fingerprint=fingerprint("another config")),
        "rows": lambda p: forge(one, p, rows.slice(0, 3)),  # a row lost, proof kept
        # another part's rows under this part's proof: ids 8..11 instead of 4..7
        "sample_id": lambda p: forge(one, p, pq.read_table(two)),
        # a value changed after the write, the proof (and its checksum) kept
        "checksum": lambda p: forge(one, p, edited(rows), checksum=proof_of(one)["checksum"]),
    }


def edited(table):
    frame = table.to_pandas()
    frame.loc[2, "margin_rel_min"] += 0.25
    return pa.Table.from_pandas(frame, preserve_index=False)


WORDS = {"index": "claims part 2", "start": "claims part 1, samples 3..7",
         "stop": "claims part 1, samples 4..8", "fingerprint": "different config",
         "rows": "3 rows, expected 4", "sample_id": "sample_ids are not 4..7",
         "checksum": "checksum in its proof does not match"}  # fmt: skip


@pytest.mark.parametrize("field", list(WORDS))
def test_each_field_of_a_part_proof_is_checked_on_its_own(folder, tmp_path, field):
    out = tmp_path / "D"
    shutil.copytree(folder, out)
    store = Store(out)
    fp = fingerprint(store.read_config_text())
    assert store.verify_part(1, 4, 8, fp).problem is None  # the untouched part is valid
    forged_parts(out)[field](store.part_path(1))
    check = store.verify_part(1, 4, 8, fp)
    assert check.problem is not None and WORDS[field] in check.problem, check.problem


def test_a_part_outside_the_plan_is_invalid(folder, tmp_path):
    out = tmp_path / "D"
    shutil.copytree(folder, out)
    store = Store(out)
    shutil.copy(store.part_path(2), store.part_path(7))
    fp = fingerprint(store.read_config_text())
    checks = {c.index: c.problem for c in store.check_parts([(0, 0, 4), (1, 4, 8), (2, 8, 12)],
                                                            fp)}  # fmt: skip
    assert checks == {0: None, 1: None, 2: None, 7: "not a part of this sweep's plan"}


def test_a_chunk_refuses_a_config_edited_during_the_sweep(folder, tmp_path):
    """A worker reads `config.toml` itself: edited mid-sweep, its fingerprint is no longer
    the sweep's, and the chunk must refuse rather than write rows of another config."""
    out = tmp_path / "D"
    shutil.copytree(folder, out)
    store = Store(out)
    fp = fingerprint(store.read_config_text())
    store.remove_part(1)
    task = ChunkTask(str(out), fp, 1, 4, 8, 4, "inv")
    store.write_config(to_toml(config(k2=5.0)))  # the user edits the folder's config
    with pytest.raises(RuntimeError, match="changed since the sweep started"):
        execute(task)
    assert 1 not in store.part_files()


def test_a_killed_invocation_is_recorded_with_its_samples_and_time(tmp_path):
    """A SIGKILL leaves the invocation "running" in meta.json (nothing else is written).
    The next run marks it killed, with the samples, compute time and wall time that the
    proofs of its parts record: its start to its last part's write."""
    out = tmp_path / "D"
    run_sweep(config(), out, quiet=True, report=False, max_parts=2)
    meta = json.loads((out / "meta.json").read_text())
    inv = meta["invocations"][-1]
    for key in ("end_time", "samples_run", "wall_time_s", "compute_s"):  # as a kill leaves it
        inv.pop(key, None)
    inv["state"] = "running"
    (out / "meta.json").write_text(json.dumps(meta))
    proofs = [proof_of(p) for p in Store(out).part_files().values()]
    assert [p["invocation"] for p in proofs] == [inv["id"]] * 2
    last = max(p["written"] for p in proofs)

    run_sweep(config(), out, quiet=True, report=False, resume=True)
    meta = json.loads((out / "meta.json").read_text())
    killed, resumed = meta["invocations"]
    assert killed["id"] == inv["id"] and killed["state"] == "killed"
    assert killed["samples_run"] == 8  # two parts of 4
    assert killed["compute_s"] == pytest.approx(sum(p["compute_s"] for p in proofs), rel=1e-12)
    assert killed["compute_s"] > 0
    assert killed["end_time"] == last
    wall = datetime.fromisoformat(last) - datetime.fromisoformat(inv["start_time"])
    assert killed["wall_time_s"] == pytest.approx(wall.total_seconds(), abs=1e-6)
    assert killed["wall_time_s"] > 0
    assert resumed["state"] == "finished" and resumed["samples_run"] == 4
    assert meta["samples_run"] == 12 and meta["complete"] is True
    assert meta["wall_time_s"] == pytest.approx(killed["wall_time_s"] + resumed["wall_time_s"])


def test_a_cli_sweep_verifies_each_part_twice_and_prints_its_summary_headline(
    tmp_path, monkeypatch, capsys
):
    """The plan is made once and passed down: a part is checked by its task (is it on
    disk already?) and once more when the sweep ends, and the summary counts the rows of
    that last check instead of verifying the folder a third time. The headline the CLI
    prints is the one `summarize` computes from the folder."""
    from iblf_jax import cli
    from iblf_jax.sweep.summary import summarize

    checked = []
    real = Store.verify_part
    monkeypatch.setattr(Store, "verify_part",
                        lambda self, i, *a: checked.append(i) or real(self, i, *a))  # fmt: skip
    cfg = tmp_path / "c.toml"
    cfg.write_text(to_toml(config()))
    out = tmp_path / "D"
    assert cli.main(["sweep", str(cfg), "--out", str(out), "--quiet", "--yes"]) == 0
    printed = capsys.readouterr().out.strip()
    assert sorted(checked) == [0, 0, 1, 1, 2, 2]
    assert (out / "summary.md").is_file()
    assert printed == summarize(out, figures=False).headline  # the figures: drawn above
