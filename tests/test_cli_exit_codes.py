"""The `iblf` command's exit code on each branch of `cli.main`, in-process.

0 when the command returns; 2 and one line `iblf CMD: error: ...` for an `IblfError`
(bad input, a busy folder) and for an `OSError` the checks could not foresee (with the
file it names); 130 and `iblf: interrupted` for Ctrl-C, also when a library swallowed
the KeyboardInterrupt on its way up; 143 and `iblf: interrupted (SIGTERM)` for SIGTERM;
argparse's 2 for a malformed command line. Each branch is reached through a stand-in
command, then the real commands' refusals.
"""

from __future__ import annotations

import errno
import signal

import pytest

from iblf_jax import cli
from iblf_jax.config import parse_config, to_toml
from iblf_jax.errors import IblfError
from iblf_jax.sweep.store import FolderBusy


def ok(args):
    print("done")


def bad_value(args):
    raise IblfError("sweep.samples = -1: must be a positive integer")


def bug(args):  # a ValueError that is not the user's: not disguised as bad input
    raise ValueError("operands could not be broadcast together")


def busy(args):
    raise FolderBusy("D is being written by pid 1; refusing (one writer at a time)")


def os_error(args):
    raise OSError(errno.ENOSPC, "No space left on device", "D/samples/part-00001.parquet")


def interrupted(args):
    raise KeyboardInterrupt


def swallowed(args):  # a library caught the KeyboardInterrupt; `_interrupt` remembers it
    cli._INTERRUPTED.append(signal.SIGINT)


def terminated(args):  # SIGTERM, turned into a KeyboardInterrupt by `_interrupt`
    cli._INTERRUPTED.append(signal.SIGTERM)
    raise KeyboardInterrupt


CASES = [
    (ok, 0, "", "done\n"),
    (bad_value, 2, "iblf summarize: error: sweep.samples = -1: must be a positive integer\n", ""),
    (busy, 2, "iblf summarize: error: D is being written by pid 1; refusing (one writer at a "
     "time)\n", ""),
    (os_error, 2, "iblf summarize: error: No space left on device "
     "(D/samples/part-00001.parquet)\n", ""),
    (interrupted, 130, "iblf: interrupted\n", ""),
    (swallowed, 130, "iblf: interrupted\n", ""),
    (terminated, 143, "iblf: interrupted (SIGTERM)\n", ""),
]  # fmt: skip


@pytest.mark.parametrize(
    ("command", "code", "err", "out"), CASES, ids=[c[0].__name__ for c in CASES]
)
def test_each_branch_of_main_has_its_exit_code(monkeypatch, capsys, command, code, err, out):
    monkeypatch.setitem(cli.COMMANDS, "summarize", command)
    monkeypatch.setattr(cli, "_INTERRUPTED", [])
    assert cli.main(["summarize", "D"]) == code
    cap = capsys.readouterr()
    assert (cap.err, cap.out) == (err, out)


def test_an_error_that_is_not_the_users_shows_its_traceback(monkeypatch, capsys):
    monkeypatch.setitem(cli.COMMANDS, "summarize", bug)
    with pytest.raises(ValueError, match="broadcast"):
        cli.main(["summarize", "D"])
    assert capsys.readouterr().err == ""


@pytest.mark.parametrize(
    ("argv", "start", "word"),
    [
        (["nonsense"], "iblf: error: ", "invalid choice"),
        (["sweep"], "iblf sweep: error: ", "config"),
        (["sweep", "c.toml", "--resume", "--overwrite"], "iblf sweep: error: ", "--resume"),
        (["probability", "c.toml", "--resume", "--overwrite"], "iblf probability: error: ",
         "--overwrite"),
        (["simulate", "c.toml", "--bogus"], "iblf: error: ", "--bogus"),
    ],
)  # fmt: skip
def test_a_malformed_command_line_is_one_line_and_exit_2(capsys, argv, start, word):
    with pytest.raises(SystemExit) as info:
        cli.main(argv)
    assert info.value.code == 2, argv
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1, err
    assert err.startswith(start) and word in err, err


def test_every_command_refuses_bad_input_with_2_before_any_work(tmp_path, capsys):
    raw = {"name": "c", "plant": "case1", "simulation": {"t_final": 0.5, "settle_time": 0.25},
           "sweep": {"samples": 4, "vary": {"k1": {"values": [0.5, 1.0]}}}}  # fmt: skip
    path = tmp_path / "c.toml"
    path.write_text(to_toml(parse_config(raw)))
    plain = tmp_path / "plain.toml"  # no [sweep] table
    plain.write_text(to_toml(parse_config({k: v for k, v in raw.items() if k != "sweep"})))
    out = str(tmp_path / "o")
    cases = [
        (["simulate", str(path), "--set", "k1=-1", "--out", out], "k1"),
        (["sweep", str(path), "--set", "nope=1", "--out", out], "nope"),
        (["sweep", str(path), "--samples", "0", "--out", out], "samples"),
        (["sensitivity", str(plain), "--out", out], "[sweep.vary]"),
        (["search", str(path), "--out", out], "[search]"),
        (["summarize", out], "does not exist"),
        (["sweep", str(path), "--out", ""], "an empty folder name"),
        (["search", str(path), "--out", " "], "an empty folder name"),
    ]
    for argv, word in cases:
        code = cli.main(argv)
        err = capsys.readouterr().err
        assert code == 2, (argv, err)
        assert word in err and len(err.strip().splitlines()) == 1, (argv, err)
        assert err.startswith(f"iblf {argv[0]}: error: "), err
    assert not (tmp_path / "o").exists()
