"""What `meta.json` says of each invocation matches its parts; a folder of the wrong
shape and a bad scheduler setting are refused before anything runs, in the words of the
setting that was given."""

from __future__ import annotations

import json
import re
import subprocess
import tomllib
from datetime import datetime

import pytest

from iblf_jax import cli
from iblf_jax.config import parse_config, to_toml
from iblf_jax.errors import IblfError
from iblf_jax.sweep import chunks
from iblf_jax.sweep.executors import Outcome
from iblf_jax.sweep.runner import run_sweep
from iblf_jax.sweep.store import Store, fingerprint
from iblf_jax.sweep.summary import summarize

SIM = {"t_final": 0.5, "dt": 2e-3, "settle_time": 0.25, "dtype": "float64", "audit": 0}


def config(samples=16, chunk=4, **extra):
    return parse_config({
        "name": "rec", "plant": "case1", "simulation": SIM,
        "sweep": {"samples": samples, "method": "sobol", "seed": 0, "chunk_size": chunk,
                  "vary": {"k1": {"low": 0.5, "high": 2.0}}},
        **extra,
    })  # fmt: skip


class Unheard:
    """An executor whose workers write `writes` parts while the client hears of only the
    first `heard` of them before it is interrupted (what an interrupted Dask client sees)."""

    name = "unheard"

    def __init__(self, writes: int, heard: int):
        self.writes, self.heard = writes, heard

    def run(self, tasks):
        tasks = list(tasks)
        results = [chunks.execute(t) for t in tasks[: self.writes]]
        for task, result in zip(tasks[: self.heard], results, strict=False):
            yield Outcome(task, result)
        raise KeyboardInterrupt

    def close(self):
        pass


def invocation_rows(store: Store) -> dict[str, int]:
    return {k: v["samples"] for k, v in store.invocation_records().items()}


@pytest.mark.slow
def test_an_interrupted_invocation_is_credited_with_every_part_it_wrote(tmp_path):
    out = tmp_path / "D"
    with pytest.raises(KeyboardInterrupt):
        run_sweep(config(), out, quiet=True, report=False, executor=Unheard(3, 1))
    store = Store(out)
    meta = store.read_meta()
    (inv,) = meta["invocations"]
    assert inv["state"] == "interrupted"
    assert inv["samples_run"] == 12 == invocation_rows(store)[inv["id"]]
    assert meta["samples_run"] == 12
    assert inv["compute_s"] > 0


@pytest.mark.slow
def test_a_part_written_after_the_client_left_is_credited_on_the_next_run(tmp_path):
    out = tmp_path / "D"
    with pytest.raises(KeyboardInterrupt):
        run_sweep(config(), out, quiet=True, report=False, executor=Unheard(1, 1))
    store = Store(out)
    first = store.read_meta()["invocations"][0]["id"]
    # a worker of the first invocation finishes part 1 after its client wrote meta.json
    fp = store.read_meta()["fingerprint"]
    chunks.execute(chunks.ChunkTask(str(out), fp, 1, 4, 8, 4, first))
    run_sweep(config(), out, quiet=True, report=False, resume=True)
    meta = Store(out).read_meta()
    credited = invocation_rows(Store(out))
    assert [i["samples_run"] for i in meta["invocations"]] == [8, 8]
    assert credited == {i["id"]: 8 for i in meta["invocations"]}
    assert meta["samples_run"] == 16 and meta["complete"]


@pytest.mark.parametrize("name", ["samples", "figures"])
@pytest.mark.parametrize("mode", ["--resume", "--overwrite"])
def test_a_folder_whose_samples_is_a_file_is_refused_before_compute(
    tmp_path, capsys, monkeypatch, name, mode
):
    cfg = config()
    out = tmp_path / "D"
    run_sweep(cfg, out, quiet=True, report=False, max_parts=1)
    path = tmp_path / "c.toml"
    path.write_text(to_toml(cfg))
    target = out / name
    if target.is_dir():
        for q in target.iterdir():
            q.unlink()
        target.rmdir()
    target.write_text("not a folder")
    ran = []
    monkeypatch.setattr(chunks, "run_chunk", lambda *a, **k: ran.append(1))
    code = cli.main(["sweep", str(path), "--out", str(out), mode, "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and not ran
    assert f"{target} is a file" in err and len(err.strip().splitlines()) == 1
    assert target.read_text() == "not a folder"


def test_execution_scheduler_errors_name_the_config_key_not_the_flag(tmp_path, capsys):
    for value in ("local:0", "nonsense", ""):
        with pytest.raises(ValueError, match=r"^execution\.scheduler = ") as err:
            config(execution={"scheduler": value})
        assert "--scheduler" not in str(err.value)


def test_an_empty_scheduler_flag_is_refused(tmp_path, capsys):
    path = tmp_path / "c.toml"
    path.write_text(to_toml(config()))
    code = cli.main(["sweep", str(path), "--out", str(tmp_path / "o"), "--scheduler", ""])
    err = capsys.readouterr().err
    assert code == 2 and "--scheduler ''" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_meta_json_is_valid_json_with_every_invocation(tmp_path):
    out = tmp_path / "D"
    run_sweep(config(), out, quiet=True, report=False, max_parts=2)
    run_sweep(config(), out, quiet=True, report=False, resume=True)
    meta = json.loads((out / "meta.json").read_text())
    assert [i["samples_run"] for i in meta["invocations"]] == [8, 8]
    assert meta["samples_run"] == 16


def test_the_sensitivity_memory_refusal_names_its_own_settings(tmp_path, monkeypatch):
    from iblf_jax.sensitivity import sensitivity
    from iblf_jax.sweep import runner

    monkeypatch.setattr(runner, "_mem_available", lambda: 1024)
    with pytest.raises(ValueError, match=r"^sensitivity\.base = 64 \(192 runs\)") as err:
        sensitivity(config(sensitivity={"base": 64}), tmp_path / "S", quiet=True)
    assert "method" not in str(err.value) and "sensitivity.base" in str(err.value)
    assert not (tmp_path / "S").exists()


def test_a_parameter_of_another_controller_names_its_owner():
    for where in ({"params": {"kb1": 0.3}}, {}):
        raw = {"name": "x", "plant": "case1", "simulation": SIM, **where}
        if not where:
            raw["sweep"] = {"samples": 4, "vary": {"kb1": {"low": 0.1, "high": 0.3}}}
        with pytest.raises(ValueError, match=r"kb1 .*controller = 'iblf' .*belongs to "
                           r"simulation\.controller = 'blf'"):  # fmt: skip
            parse_config(raw)


@pytest.mark.parametrize("damage", ["truncated", "a list", "no ids", "deleted", "emptied"])
def test_a_damaged_meta_json_is_kept_aside_and_its_record_rebuilt_from_the_proofs(
    tmp_path, capsys, damage
):
    """`summarize` warns in one line and leaves `meta.json` as it is; `--resume` keeps
    the damaged file aside and lists the earlier invocations again (ids, pids, start
    times and samples of the record they wrote themselves); `--overwrite` removes it."""
    out = tmp_path / "D"
    run_sweep(config(), out, quiet=True, report=False, max_parts=1)
    run_sweep(config(), out, quiet=True, report=False, resume=True, max_parts=2)
    raw = (out / "meta.json").read_text()
    before = json.loads(raw)["invocations"]  # as the two runs recorded themselves
    text = {"truncated": raw[: len(raw) // 2], "a list": "[]", "deleted": None, "emptied": "{}",
            "no ids": json.dumps({"invocations": [{"pid": 1}]})}[damage]  # fmt: skip
    if text is None:
        (out / "meta.json").unlink()
    else:
        (out / "meta.json").write_text(text)
    capsys.readouterr()
    summarize(out, figures=False)  # a partial sweep: 12 of 16 samples
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert str(out / "meta.json") in line and "--resume" in line
    said = {None: "is missing", "{}": "does not list 2 invocation(s)"}.get(text, "is damaged")
    assert said in line
    assert (out / "meta.json").exists() is (text is not None)
    run_sweep(config(), out, quiet=True, report=False, resume=True)
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "record of 2 earlier invocation(s) is rebuilt from the proofs of their 3 part(s)" in line
    meta = json.loads((out / "meta.json").read_text())
    invs = meta["invocations"]
    assert [i["id"] for i in invs[:2]] == [i["id"] for i in before]
    assert [i["samples_run"] for i in invs] == [4, 8, 4]
    assert [i["state"] for i in invs] == ["recovered", "recovered", "finished"]
    for got, want in zip(invs, before, strict=False):
        assert got["pid"] == want["pid"]
        start, t0 = (datetime.fromisoformat(i["start_time"]) for i in (got, want))
        assert abs((start - t0).total_seconds()) < 5
    assert meta["samples_run"] == 16 and meta["complete"] is True
    kept = sorted(out.glob("meta.json.damaged-*"))
    assert [p.read_text() for p in kept] == ([] if text in (None, "{}") else [text])
    run_sweep(config(), out, quiet=True, report=False, overwrite=True)
    assert not list(out.glob("meta.json.damaged-*"))


def test_a_hand_edited_config_toml_is_named_and_the_fix_given(tmp_path, capsys):
    """Every part proves the config they were written by, `config.toml` has another:
    `summarize` says it changed (not "written by a different config"), a `--resume` with
    the edited config is refused (it would re-run every part), and each fix offered
    works: the line that puts it back from `meta.json`, run by bash, or `--resume` with
    the config the sweep was run with."""
    out = tmp_path / "D"
    run_sweep(config(), out, quiet=True, report=False, max_parts=2)
    original = (out / "config.toml").read_text()
    edited = original.replace("x2_0 = 0.2\n", "x2_0 = 0.1\n")
    assert edited != original
    (out / "config.toml").write_text(edited)
    with pytest.raises(IblfError) as refused:
        summarize(out, figures=False)
    msg = str(refused.value)
    assert f"{out / 'config.toml'} was changed after its parts were written" in msg
    assert "the 2 part(s) all prove" in msg and "different config" not in msg
    assert fingerprint(original)[:12] in msg and fingerprint(edited)[:12] in msg
    assert "'x2_0 = 0.2'" in msg and "'x2_0 = 0.1'" in msg  # what was edited
    with pytest.raises(IblfError, match="was changed after its parts were written"):
        run_sweep(parse_config(tomllib.loads(edited)), out, quiet=True, report=False,
                  resume=True)  # fmt: skip
    assert len(Store(out).part_files()) == 2
    fix = re.search(r"put it back with `([^`]*)`", msg).group(1)
    subprocess.run(["bash", "-c", fix], check=True, cwd=tmp_path)
    assert (out / "config.toml").read_text() == original
    summarize(out, figures=False)
    (out / "config.toml").write_text(edited)
    capsys.readouterr()
    run_sweep(config(), out, quiet=True, report=False, resume=True)
    assert "the given config, which wrote them, is put back" in capsys.readouterr().err
    assert (out / "config.toml").read_text() == original
    assert json.loads((out / "meta.json").read_text())["complete"] is True
    summarize(out, figures=False)


def test_a_config_toml_that_no_longer_loads_is_named_as_edited(tmp_path):
    """Garbage written over `config.toml` after its parts: `summarize` says it was
    changed after the parts were written, why it does not load now, and the line that
    puts the original back (which, run by bash, makes the folder whole again)."""
    out = tmp_path / "G"
    run_sweep(config(), out, quiet=True, report=False, max_parts=1)
    original = (out / "config.toml").read_text()
    (out / "config.toml").write_text("garbage [[[\n")
    with pytest.raises(IblfError) as refused:
        summarize(out, figures=False)
    msg = str(refused.value)
    assert "was changed after its parts were written" in msg and "does not load" in msg
    fix = re.search(r"put it back with `([^`]*)`", msg).group(1)
    subprocess.run(["bash", "-c", fix], check=True, cwd=tmp_path)
    assert (out / "config.toml").read_text() == original
    summarize(out, figures=False)
