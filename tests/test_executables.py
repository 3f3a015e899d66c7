"""Single runs and sweep batches kept compiled (`iblf_jax/executables.py`).

A stored executable, loaded back, gives the traced program's outputs bit for bit; the
key changes with every setting that changes the program and with the package's sources;
a user's plant, a damaged entry and an executable JAX's own cache handed back are never
used or stored. `tests/test_cache.py` checks the same through two `iblf simulate`
processes (the second traces and compiles nothing).
"""

from __future__ import annotations

import os
from dataclasses import replace

import jax
import numpy as np
import pytest

import iblf_jax as ib
from iblf_jax import executables
from iblf_jax import metrics as mt
from iblf_jax.batching import batch_sharding, run_padded
from iblf_jax.errors import IblfWarning
from iblf_jax.integrate import compiled_simulate, recorded_program
from iblf_jax.params import program_key

EVERY = 10


def case(**spec_kw):
    spec = ib.Spec.from_times(ib.CASE1, 0.3, 1e-3, 0.1, step="reference", **spec_kw)
    key, traced = program_key(spec, horizon=False)
    return spec, key, (ib.as_params(ib.default_params(ib.CASE1), spec), traced)


def run(spec, key, args, every=EVERY):
    return executables.run_cached(
        key, every, args, make_jit=lambda name: recorded_program(key, every, name),
        traced_run=lambda: compiled_simulate(spec, every)(args[0]),
    )  # fmt: skip


def assert_same_bits(a, b):
    a, b = jax.tree.leaves(jax.device_get(a)), jax.tree.leaves(jax.device_get(b))
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        assert x.tobytes() == y.tobytes()


@pytest.fixture(scope="module")
def stored(tmp_path_factory):
    """One entry, compiled and stored once for the file: `(file name, bytes)`; and the
    traced program's outputs for the same arguments."""
    folder = tmp_path_factory.mktemp("kept")
    spec, key, args = case()
    mp = pytest.MonkeyPatch()
    mp.setattr(executables, "_folder", [folder])
    try:
        first = run(spec, key, args)
    finally:
        mp.undo()
    (entry,) = folder.iterdir()
    return entry.name, entry.read_bytes(), first, compiled_simulate(spec, EVERY)(args[0])


@pytest.fixture
def kept(tmp_path, monkeypatch):
    """The cache in a fresh folder for one test."""
    monkeypatch.setattr(executables, "_folder", [tmp_path])
    return tmp_path


@pytest.mark.slow
def test_a_stored_run_loads_back_bit_for_bit(stored, kept, monkeypatch):
    name, data, first, reference = stored
    spec, key, args = case()
    assert name == f"simulate_recorded-{executables.entry_key(key, EVERY, args)}.pkl"
    (kept / name).write_bytes(data)

    def no_compile(*a, **k):
        raise AssertionError("compiled although the executable is stored")

    monkeypatch.setattr(executables, "_compile_and_store", no_compile)
    assert_same_bits(first, reference)  # the first run, compiled under its own name
    os.utime(kept / name, (1, 1))
    assert_same_bits(run(spec, key, args), reference)  # loaded back
    assert (kept / name).stat().st_mtime > 1  # and marked used: the last to be evicted
    # Parameter values are arguments: other values run the same stored program.
    p = {**args[0], "k1": args[0]["k1"] * 2}
    assert executables.entry_key(key, EVERY, (p, args[1])) == executables.entry_key(
        key, EVERY, args
    )
    assert_same_bits(run(spec, key, (p, args[1])), compiled_simulate(spec, EVERY)(p))
    assert [p.name for p in kept.iterdir()] == [name]


@pytest.mark.parametrize(
    "change",
    [{"dt": 2e-3}, {"dtype": "float32"}, {"controller": "blf"}, {"projection": "located"},
     {"n_steps": 200}, "record_every", "sources"],
    ids=str,
)  # fmt: skip
def test_the_key_changes_with_the_program(change, monkeypatch):
    spec, key, args = case()
    base = executables.entry_key(key, EVERY, args)
    every = EVERY
    if change == "record_every":
        every = 5
    elif change == "sources":
        monkeypatch.setattr(executables, "source_digest", lambda: "another package")
    else:
        other = replace(spec, **change)
        key, traced = program_key(other, horizon=False)
        values = ib.default_params(ib.CASE1, other.controller)
        args = (ib.as_params(values, other), traced)
    assert executables.entry_key(key, every, args) not in (None, base)


def test_the_source_digest_sees_every_file(tmp_path):
    (tmp_path / "sub").mkdir()
    (tmp_path / "a.py").write_text("x = 1\n")
    (tmp_path / "sub" / "b.py").write_text("y = 2\n")
    first = executables.digest_of(tmp_path)
    (tmp_path / "sub" / "b.py").write_text("y = 3\n")
    edited = executables.digest_of(tmp_path)
    (tmp_path / "sub" / "b.py").rename(tmp_path / "sub" / "c.py")
    renamed = executables.digest_of(tmp_path)
    assert len({first, edited, renamed}) == 3


@pytest.mark.slow
def test_a_users_plant_is_not_kept(kept):
    mine = replace(ib.CASE1, name="mine")  # the same functions, but not the package's
    spec = ib.Spec.from_times(mine, 0.3, 1e-3, 0.1, step="reference")
    key, traced = program_key(spec, horizon=False)
    args = (ib.as_params(ib.default_params(mine), spec), traced)
    assert executables.entry_key(key, EVERY, args) is None
    assert_same_bits(run(spec, key, args), compiled_simulate(spec, EVERY)(args[0]))
    assert list(kept.iterdir()) == []  # nothing kept


@pytest.mark.slow
def test_a_damaged_entry_is_deleted_and_compiled_again(stored, kept):
    """A damaged entry is deleted; JAX's own cache then still holds the program (the
    `stored` fixture compiled it in this process), and its copy serializes without its
    kernels (XLA:CPU): the program is compiled once more under a name JAX's cache has not
    seen, and that executable is kept."""
    name, _, _, reference = stored
    _spec, key, args = case()
    (kept / name).write_bytes(b"not a pickle")
    names = []

    def make_jit(program):
        names.append(program)
        return recorded_program(key, EVERY, program)

    with pytest.warns(IblfWarning, match="deleted the unusable cached executable"):
        out = executables.run_cached(key, EVERY, args, make_jit=make_jit, traced_run=None)
    assert_same_bits(out, reference)
    assert len(names) == 2 and names[1].startswith(names[0] + "_")
    assert_same_bits(executables._load(kept / name, jax.devices()[:1])(*args), reference)


@pytest.mark.slow
def test_an_entry_copied_to_another_key_is_not_run(stored, kept):
    """Another program's executable under this key's name (a copied or renamed file)
    is deleted with a warning, never run."""
    _, data, _, _ = stored
    _spec, key, args = case()
    other = kept / f"simulate_recorded-{executables.entry_key(key, 5, args)}.pkl"
    other.write_bytes(data)  # the executable recorded every 10 steps, named for every 5
    with pytest.warns(IblfWarning, match="deleted the unusable cached executable.*holds the entry"):
        assert executables._load(other, jax.devices()[:1]) is None
    assert not other.exists()


def test_the_least_recently_used_entries_go_beyond_the_limit(tmp_path):
    """Oldest first, down to the limit; the entry just stored stays even when it is the
    oldest; what is not an entry is left alone."""
    sizes = {"a": 300, "b": 200, "c": 100, "d": 400}  # used in this order, a first
    for age, (name, size) in enumerate(sizes.items()):
        path = tmp_path / f"simulate_recorded-{name}.pkl"
        path.write_bytes(b"x" * size)
        os.utime(path, (1000 + age, 1000 + age))
    (tmp_path / "notes.txt").write_bytes(b"y" * 5000)
    (tmp_path / "folder.pkl").mkdir()
    executables.evict(tmp_path, keep=tmp_path / "simulate_recorded-a.pkl", limit=750)
    left = sorted(p.name for p in tmp_path.iterdir())
    assert left == ["folder.pkl", "notes.txt", "simulate_recorded-a.pkl",
                    "simulate_recorded-d.pkl"]  # fmt: skip
    executables.evict(tmp_path, keep=tmp_path / "simulate_recorded-d.pkl", limit=750)
    assert len(list(tmp_path.iterdir())) == 4  # 700 bytes: nothing more to delete


@pytest.mark.parametrize("kind", ["folder", "fifo"])
def test_an_entry_that_is_no_file_is_never_read(tmp_path, kind):
    """A folder or a FIFO where an entry belongs: one warning, no hang, no crash."""
    path = tmp_path / "simulate_recorded-0.pkl"
    path.mkdir() if kind == "folder" else os.mkfifo(path)
    with pytest.warns(IblfWarning, match="cached executable"):
        assert executables._load(path, jax.devices()[:1]) is None
    assert path.is_dir() if kind == "folder" else not path.exists()


def test_off_without_a_folder(monkeypatch):
    monkeypatch.setattr(executables, "_folder", [None])
    _spec, key, args = case()
    out = executables.run_cached(key, EVERY, args, make_jit=None, traced_run=lambda: "traced")
    assert out == "traced"


# ---------------------------------------------------------------------------------------
# A sweep's batch (`batching.run_padded`, the one-scan path).


def sweep_batch(n=32):
    """Case 1 samples over the gains and initial states, some failing at the start."""
    rng = np.random.default_rng(1)
    values = {k: np.full(n, v) for k, v in ib.default_params(ib.CASE1).items()}
    values["k1"] = rng.uniform(0.2, 2.0, n)
    values["x1_0"] = rng.uniform(-0.9, 0.9, n)
    return values


@pytest.mark.slow
def test_a_sweeps_batch_is_kept_and_loads_back_bit_for_bit(kept, monkeypatch):
    """The batch over both devices, traced without the cache, stored, then loaded (once a
    process): the same columns bit for bit, with other parameter values and a shorter
    horizon on the same entry; another batch size or mesh is another key."""
    spec = ib.Spec.from_times(ib.CASE1, 0.3, 1e-3, 0.1)
    values = sweep_batch()
    monkeypatch.setattr(executables, "_folder", [None])
    want = run_padded(spec, values, 32)
    assert (want["status"] != mt.OK).any() and (want["status"] == mt.OK).any()
    monkeypatch.setattr(executables, "_folder", [kept])
    assert_same_bits(run_padded(spec, values, 32), want)  # compiled under its entry's name
    (entry,) = kept.iterdir()
    assert entry.name.startswith("batched_rollout-")

    def no_compile(*a, **k):
        raise AssertionError("compiled although the executable is stored")

    monkeypatch.setattr(executables, "_compile_and_store", no_compile)
    monkeypatch.setattr(executables, "_in_process", {})  # as in a new process
    assert_same_bits(run_padded(spec, values, 32), want)  # loaded back
    loads = []
    monkeypatch.setattr(executables, "_load", lambda *a: loads.append(a))
    other = {**values, "k1": values["k1"][::-1].copy()}
    shorter = ib.Spec.from_times(ib.CASE1, 0.2, 1e-3, 0.1)
    monkeypatch.setattr(executables, "_folder", [None])
    want_other = run_padded(shorter, other, 32)
    monkeypatch.setattr(executables, "_folder", [kept])
    assert_same_bits(run_padded(shorter, other, 32), want_other)
    assert [p.name for p in kept.iterdir()] == [entry.name] and loads == []  # loaded once

    key, traced = program_key(spec)
    sharding, _ = batch_sharding(32)
    batch = jax.device_put({k: np.asarray(v, spec.jnp_dtype) for k, v in values.items()},
                           sharding)  # fmt: skip
    base = executables.program_digest(key, (executables.mesh_text(sharding.mesh),), (batch, traced))
    one, _ = batch_sharding(32, jax.devices()[:1])
    alone = jax.device_put(batch, one)
    assert len(jax.devices()) == 2
    assert (
        executables.program_digest(key, (executables.mesh_text(one.mesh),), (alone, traced)) != base
    )
    wider = jax.device_put({k: np.concatenate([v, v]) for k, v in jax.device_get(batch).items()},
                           sharding)  # fmt: skip
    assert executables.program_digest(
        key, (executables.mesh_text(sharding.mesh),), (wider, traced)
    ) not in (None, base)
