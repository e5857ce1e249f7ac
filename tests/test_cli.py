"""Bad input gets one line, exit code 2, and nothing written."""

import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from pebl.cli import COMMANDS, main


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "pebl.cli", *args], capture_output=True, text=True)


def one_line_error(proc):
    assert proc.returncode == 2, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("pebl: error:"), lines[0]
    assert "Traceback" not in proc.stderr
    return lines[0]


def test_help_on_every_command(capsys):
    proc = run_cli("--help")  # the real entry point once; each command's parser in-process
    assert proc.returncode == 0 and "usage:" in proc.stdout
    for name, _, _ in COMMANDS:
        with pytest.raises(SystemExit) as exit_info:
            main([name, "--help"])
        out, err = capsys.readouterr()
        assert exit_info.value.code == 0, (name, err)
        assert out.startswith("usage: pebl " + name), name


@pytest.mark.slow
def test_unknown_command_algorithm_and_option(tiny_dataset_file, vector_dataset_files, tmp_path):
    line = one_line_error(run_cli("frobnicate"))
    assert "train" in line

    def train_error(algo: str, dataset: Path, *extra: str) -> str:
        run = ("--run-dir", str(tmp_path / "r"))
        return one_line_error(
            run_cli("train", "--algo", algo, "--dataset", str(dataset), *run, *extra)
        )

    line = train_error("nope", tiny_dataset_file)
    assert "pebl_ddqn" in line and "bcq" in line
    line = train_error("ddqn", tiny_dataset_file, "--set", "headz=3")
    assert "headz" in line and "learning_rate" in line
    line = train_error("ddqn", tiny_dataset_file, "--set", "gamma=abc")
    assert "gamma" in line
    # an algorithm for the other kind of actions, with and without an environment
    line = train_error("pebl_sac", tiny_dataset_file)
    assert "pebl_sac is for continuous actions but the data set's are discrete" in line
    line = train_error("ddqn", vector_dataset_files["continuous"], "--env", "none")
    assert "ddqn is for discrete actions but the data set's are continuous" in line
    assert not (tmp_path / "r").exists()
    line = one_line_error(
        run_cli(
            "make-data",
            "--env",
            "minatar:pong",
            "--epsilon",
            "0.1",
            "--out",
            str(tmp_path / "x.hdf5"),
        )
    )
    assert "breakout" in line
    one_line_error(
        run_cli(
            "make-data",
            "--env",
            "minatar:breakout",
            "--epsilon",
            "1.5",
            "--out",
            str(tmp_path / "x.hdf5"),
        )
    )
    line = one_line_error(
        run_cli(
            "train",
            "--algo",
            "ddqn",
            "--dataset",
            str(tiny_dataset_file),
            "--run-dir",
            str(tmp_path / "r"),
            "--env",
            "atari:pong",
        )
    )
    assert "minatar" in line
    assert not (tmp_path / "r").exists()
    assert not (tmp_path / "x.hdf5").exists()


def _write(path, **arrays):
    with h5py.File(path, "w") as f:
        for key, value in arrays.items():
            f[key] = value


def good_arrays(n=20):
    rng = np.random.default_rng(0)
    return {
        "observations": rng.random((n, 4, 10, 10)) > 0.5,
        "actions": rng.integers(0, 6, n),
        "rewards": rng.random(n).astype(np.float32),
        "terminals": np.zeros(n, dtype=bool),
        "timeouts": np.zeros(n, dtype=bool),
        "next_observations": rng.random((n, 4, 10, 10)) > 0.5,
    }


def malformed(kind, path):
    arrays = good_arrays()
    if kind == "missing key":
        del arrays["rewards"]
    elif kind == "mismatched lengths":
        arrays["actions"] = arrays["actions"][:-3]
    elif kind == "NaN reward":
        arrays["rewards"][5] = np.nan
    elif kind == "wrong dtype":
        arrays["actions"] = np.array([b"up"] * 20)
    if kind == "not HDF5":
        path.write_text("this is not an HDF5 file\n")
    elif kind == "truncated":
        _write(path, **arrays)
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 3])
    else:
        _write(path, **arrays)


KINDS = {
    "missing key": "rewards",
    "mismatched lengths": "actions",
    "NaN reward": "rewards",
    "wrong dtype": "actions",
    "not HDF5": "HDF5",
    "truncated": "not a readable HDF5 file",
}


@pytest.mark.parametrize("kind", list(KINDS))
def test_malformed_data_set_gives_one_line_and_writes_nothing(kind, tmp_path):
    bad = tmp_path / "bad.hdf5"
    malformed(kind, bad)
    line = one_line_error(run_cli("inspect", str(bad)))
    assert KINDS[kind] in line
    run_dir = tmp_path / "run"
    one_line_error(
        run_cli(
            "train",
            "--algo",
            "ddqn",
            "--dataset",
            str(bad),
            "--env",
            "minatar:breakout",
            "--run-dir",
            str(run_dir),
            "--steps",
            "5",
        )
    )
    assert not run_dir.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.hdf5"]


def test_bad_policy_file_is_refused_safely(tmp_path):
    import pickle

    class Evil:
        def __reduce__(self):
            return (exec, ("open('%s', 'w').write('pwned')" % (tmp_path / "pwned"),))

    path = tmp_path / "policy.pt"
    import torch

    torch.save({"x": Evil()}, path, pickle_module=pickle)
    line = one_line_error(run_cli("evaluate", str(path)))
    assert "cannot be loaded safely" in line
    assert not (tmp_path / "pwned").exists()


def test_in_process_main_returns_2_on_bad_input(capsys):
    assert main(["train", "--algo"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1


def _options(parser, path=()):
    """(command path, parser, option) for every option of ``parser`` and its subcommands."""
    import argparse

    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _options(sub, (*path, name))
        elif action.option_strings:
            yield path, parser, action


def test_help_shows_every_default():
    import argparse

    from pebl.cli import build_parser

    checked = 0
    for name, _, _ in COMMANDS:
        for path, parser, action in _options(build_parser([name])):
            if action.default is None or action.default is argparse.SUPPRESS:
                continue
            if action.nargs == 0:  # a flag
                shown = "on" if action.default else "off"
            elif isinstance(action.default, tuple | list):
                shown = ",".join(map(str, action.default))
            else:
                shown = str(action.default)
            formatter = parser.formatter_class(prog=parser.prog, width=10_000)
            formatter.add_argument(action)
            text = " ".join(formatter.format_help().split())
            where = f"pebl {' '.join(path)} {action.option_strings[0]}"
            assert f"default: {shown}" in text or f"default {shown}" in text, (where, text)
            assert "(default: None)" not in text and "(default: False)" not in text, where
            checked += 1
    assert checked > 100


def test_run_script_exits_with_main_or_one_error_line(monkeypatch, capsys):
    from pebl.errors import PeblError, run_script

    monkeypatch.setattr(sys, "argv", ["script", "--x", "1"])
    seen = []

    def ok(argv):
        seen.append(argv)
        return 0

    def bad(argv):
        raise PeblError("--x: not\nusable")

    with pytest.raises(SystemExit) as done:
        run_script(ok)
    assert done.value.code == 0 and seen == [["--x", "1"]]
    with pytest.raises(SystemExit) as failed:
        run_script(bad)
    assert failed.value.code == 2
    assert capsys.readouterr().err == "pebl: error: --x: not usable\n"
