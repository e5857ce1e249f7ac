"""Generators of malformed ``pebl`` invocations for tests/test_malformed_sweep.py.

Each :class:`Case` has a name and ``make(tmp, shared) -> argv``: it builds the case's own input
files under ``tmp`` (a fresh directory, also the working directory while the case runs) and
returns the argument list. ``shared`` holds read-only inputs built once (:func:`build_shared`):
valid data sets and tiny trained policies, so that a case can be malformed in one place only.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace

import h5py
import numpy as np


@dataclass(frozen=True)
class Case:
    name: str
    make: Callable[[Path, SimpleNamespace], list[str]]


# --------------------------------------------------------------------------- shared inputs
def build_shared(root: Path) -> SimpleNamespace:
    """Valid data sets (no environment) and 30-step policies: pebl_ddqn (an ensemble), ddqn
    (not one) on discrete data; sac on continuous data."""
    import torch
    from conftest import TINY, vector_transitions

    from pebl import algos
    from pebl.config import with_overrides
    from pebl.data import load_hdf5, save_hdf5
    from pebl.train import TrainConfig, train

    torch.set_num_threads(1)
    root.mkdir(parents=True, exist_ok=True)
    s = SimpleNamespace(root=root)
    s.disc, s.cont = root / "discrete.hdf5", root / "continuous.hdf5"
    save_hdf5(vector_transitions(True), s.disc)
    save_hdf5(vector_transitions(False), s.cont)
    s.wide = root / "wide.hdf5"  # 7-dimensional observations: a mismatch for the policies
    save_hdf5(vector_transitions(True, obs_dim=7), s.wide)
    for algo in ("pebl_ddqn", "ddqn", "sac"):
        _, config_cls, kind = algos.lookup(algo)
        data = load_hdf5(s.disc if kind == "discrete" else s.cont)
        tc = TrainConfig(
            steps=30,
            log_every=10,
            checkpoint_every=10,
            eval_every=0,
            tensorboard=False,
            progress=False,
            seed=1,
        )
        train(algo, with_overrides(config_cls(), TINY[algo]), data, None, root / algo, tc)
        setattr(s, algo, root / algo / "policy.pt")
    s.obs = root / "obs.npy"
    np.save(s.obs, np.zeros((4, 5), np.float32))
    return s


# --------------------------------------------------------------------------- bad files
def _valid_arrays(n: int = 50, obs_dim: int = 5) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(n, obs_dim)).astype(np.float32)
    return {
        "observations": obs,
        "actions": rng.integers(0, 3, n),
        "rewards": rng.normal(size=n).astype(np.float32),
        "terminals": np.zeros(n, bool),
        "timeouts": np.zeros(n, bool),
        "next_observations": np.roll(obs, -1, 0),
    }


def _h5(path: Path, arrays: dict, attrs: dict | None = None, groups=()) -> None:
    with h5py.File(path, "w") as f:
        for k, v in arrays.items():
            f[k] = v
        for g in groups:
            f.create_group(g)
        for k, v in (
            attrs
            if attrs is not None
            else {"pebl_format": 1, "pebl_metadata": json.dumps({"name": "bad"})}
        ).items():
            f.attrs[k] = v


def _pebl_h5(path: Path, attrs: dict | None = None, drop=(), groups=(), **replace) -> None:
    arrays = {k: v for k, v in _valid_arrays().items() if k not in drop and k not in groups}
    arrays.update(replace)
    _h5(path, arrays, attrs, groups)


def _d4rl_h5(path: Path, drop=(), **replace) -> None:
    arrays = {k: v for k, v in _valid_arrays().items() if k != "next_observations"}
    arrays["actions"] = np.zeros((50, 2), np.float32)
    arrays = {k: v for k, v in arrays.items() if k not in drop}
    arrays.update(replace)
    _h5(path, arrays, attrs={})


def _common_file(kind: str, path: Path) -> bool:
    """Kinds that are bad for any input file; False when ``kind`` is not one of them."""
    if kind == "missing":
        pass
    elif kind == "directory":
        path.mkdir()
    elif kind == "empty":
        path.write_bytes(b"")
    elif kind == "random":
        path.write_bytes(np.random.default_rng(1).bytes(4096))
    elif kind == "text":
        path.write_text("hello\nworld\n")
    elif kind == "json":
        path.write_text(json.dumps({"algo": "ddqn", "policy": [1, 2, 3]}))
    elif kind == "nul":
        path.write_bytes(b"\0" * 1024)
    else:
        return False
    return True


COMMON_KINDS = ["missing", "directory", "empty", "random", "text", "json", "nul"]

DATA_KINDS = COMMON_KINDS + [
    "truncated_hdf5",
    "hdf5_no_keys",
    "hdf5_missing_actions",
    "hdf5_missing_rewards",
    "hdf5_missing_observations",
    "hdf5_obs_strings",
    "hdf5_rewards_short",
    "hdf5_next_obs_shape",
    "hdf5_obs_group",
    "hdf5_rewards_scalar",
    "hdf5_obs_nan",
    "hdf5_rewards_inf",
    "hdf5_actions_negative",
    "hdf5_actions_float_1d",
    "hdf5_zero_rows",
    "hdf5_metadata_not_json",
    "hdf5_metadata_list",
    "hdf5_format_99",
    "hdf5_terminals_strings",
    "d4rl_missing",
    "d4rl_random",
    "d4rl_no_actions",
    "d4rl_rewards_short",
]


def bad_data(kind: str, tmp: Path, shared: SimpleNamespace) -> str:
    """Build a malformed data set of ``kind`` in ``tmp``; return its ``--dataset`` spec."""
    path = tmp / "bad.hdf5"
    if _common_file(kind, path):
        return str(path)
    if kind == "truncated_hdf5":
        path.write_bytes(shared.disc.read_bytes()[:600])
    elif kind == "hdf5_no_keys":
        _h5(path, {})
    elif kind == "hdf5_missing_actions":
        _pebl_h5(path, drop=("actions",))
    elif kind == "hdf5_missing_rewards":
        _pebl_h5(path, drop=("rewards",))
    elif kind == "hdf5_missing_observations":
        _pebl_h5(path, drop=("observations",))
    elif kind == "hdf5_obs_strings":
        _pebl_h5(path, observations=np.array([b"abc"] * 50))
    elif kind == "hdf5_rewards_short":
        _pebl_h5(path, rewards=np.zeros(10, np.float32))
    elif kind == "hdf5_next_obs_shape":
        _pebl_h5(path, next_observations=np.zeros((50, 3), np.float32))
    elif kind == "hdf5_obs_group":
        _pebl_h5(path, groups=("observations",))
    elif kind == "hdf5_rewards_scalar":
        _pebl_h5(path, rewards=np.float32(1.0))
    elif kind == "hdf5_obs_nan":
        obs = _valid_arrays()["observations"]
        obs[3, 2] = np.nan
        _pebl_h5(path, observations=obs)
    elif kind == "hdf5_rewards_inf":
        rewards = np.zeros(50, np.float32)
        rewards[7] = np.inf
        _pebl_h5(path, rewards=rewards)
    elif kind == "hdf5_actions_negative":
        _pebl_h5(path, actions=np.full(50, -1))
    elif kind == "hdf5_actions_float_1d":
        _pebl_h5(path, actions=np.linspace(0, 1, 50))
    elif kind == "hdf5_zero_rows":
        _pebl_h5(path, **{k: v[:0] for k, v in _valid_arrays().items()})
    elif kind == "hdf5_metadata_not_json":
        _pebl_h5(path, attrs={"pebl_format": 1, "pebl_metadata": "{not json"})
    elif kind == "hdf5_metadata_list":
        _pebl_h5(path, attrs={"pebl_format": 1, "pebl_metadata": "[1, 2]"})
    elif kind == "hdf5_format_99":
        _pebl_h5(path, attrs={"pebl_format": 99, "pebl_metadata": "{}"})
    elif kind == "hdf5_terminals_strings":
        _pebl_h5(path, terminals=np.array([b"no"] * 50))
    elif kind == "d4rl_missing":
        return f"d4rl:{tmp / 'nope.hdf5'}"
    elif kind == "d4rl_random":
        path.write_bytes(np.random.default_rng(2).bytes(2048))
        return f"d4rl:{path}"
    elif kind == "d4rl_no_actions":
        _d4rl_h5(path, drop=("actions",))
        return f"d4rl:{path}"
    elif kind == "d4rl_rewards_short":
        _d4rl_h5(path, rewards=np.zeros(5, np.float32))
        return f"d4rl:{path}"
    else:
        raise ValueError(kind)
    return str(path)


POLICY_KINDS = COMMON_KINDS + [
    "hdf5",
    "truncated",
    "torch_empty_dict",
    "torch_list",
    "torch_tensor",
    "torch_bogus_algo",
    "torch_no_state",
]


def bad_policy(kind: str, tmp: Path, shared: SimpleNamespace) -> str:
    import torch

    path = tmp / "policy.pt"
    if _common_file(kind, path):
        return str(path)
    if kind == "hdf5":
        path.write_bytes(shared.disc.read_bytes())
    elif kind == "truncated":
        raw = shared.pebl_ddqn.read_bytes()
        path.write_bytes(raw[: len(raw) // 2])
    elif kind == "torch_empty_dict":
        torch.save({}, path)
    elif kind == "torch_list":
        torch.save([1, 2, 3], path)
    elif kind == "torch_tensor":
        torch.save(torch.zeros(3), path)
    elif kind in ("torch_bogus_algo", "torch_no_state"):
        obj = torch.load(shared.pebl_ddqn, map_location="cpu", weights_only=False)
        assert isinstance(obj, dict), type(obj)
        if kind == "torch_bogus_algo":  # the identity names an algorithm that is not one
            identity = json.loads(obj["identity_json"])
            obj["identity_json"] = json.dumps({**identity, "algo": "no_such_algo"})
        else:
            obj = {k: v for k, v in obj.items() if not isinstance(v, dict)}
        torch.save(obj, path)
    else:
        raise ValueError(kind)
    return str(path)


OBS_KINDS = COMMON_KINDS + [
    "wrong_width",
    "one_dim",
    "scalar",
    "three_dim",
    "strings",
    "object",
    "complex",
    "nan",
    "inf",
    "zero_rows",
    "npz",
    "truncated_npy",
    "huge_header",
    "fortran_garbage",
]


def bad_obs(kind: str, tmp: Path) -> str:
    path = tmp / "obs.npy"
    if _common_file(kind, path):
        return str(path)
    arrays = {
        "wrong_width": np.zeros((4, 4), np.float32),
        "one_dim": np.zeros(5, np.float32),
        "scalar": np.float32(1.0),
        "three_dim": np.zeros((4, 5, 2), np.float32),
        "strings": np.array([["a"] * 5] * 4),
        "complex": np.zeros((4, 5), np.complex64),
        "zero_rows": np.zeros((0, 5), np.float32),
        "nan": np.full((4, 5), np.nan, np.float32),
        "inf": np.full((4, 5), np.inf, np.float32),
    }
    if kind in arrays:
        np.save(path, arrays[kind])
    elif kind == "object":
        np.save(path, np.array([[object()] * 5] * 4, dtype=object), allow_pickle=True)
    elif kind == "npz":
        np.savez(tmp / "obs.npz", obs=np.zeros((4, 5), np.float32))
        return str(tmp / "obs.npz")
    elif kind == "truncated_npy":
        np.save(path, np.zeros((400, 5), np.float32))
        path.write_bytes(path.read_bytes()[:300])
    elif kind == "huge_header":  # claims 10**12 rows; the data is not there
        np.save(path, np.zeros((1, 5), np.float32))
        raw = path.read_bytes().replace(b"(1, 5)", b"(1000000000000, 5)")
        path.write_bytes(raw)
    elif kind == "fortran_garbage":
        path.write_bytes(b"\x93NUMPY\x01\x00" + b"\x40\x00" + b"{'descr': 'zz'}".ljust(64))
    else:
        raise ValueError(kind)
    return str(path)


# --------------------------------------------------------------------------- the cases
BAD_INTS = ["0", "-1", "abc", "1.5", "nan", "inf", ""]
BAD_FLOATS_UNIT = ["-0.1", "1.5", "nan", "inf", "abc"]


def _train(tmp, s, *extra, dataset=None, algo="ddqn"):
    from conftest import tiny_set_args

    return [
        "train",
        "--algo",
        algo,
        "--dataset",
        str(dataset or s.disc),
        "--run-dir",
        str(tmp / "run"),
        "--steps",
        "20",
        "--log-every",
        "10",
        "--checkpoint-every",
        "10",
        "--no-progress",
        *tiny_set_args(algo),
        *extra,
    ]


def _cmd_with_policy(cmd: str, policy: str, tmp: Path, s, dataset: str | None = None):
    ds = dataset or str(s.disc)
    return {
        "evaluate": ["evaluate", policy, "--episodes", "1", "--num-envs", "1"],
        "predict": ["predict", policy, "--obs", str(s.obs), "--out", str(tmp / "pred.npz")],
        "export": ["export", policy, "--format", "torchscript", "--out", str(tmp / "p.ts")],
        "ope": [
            "ope",
            policy,
            "--dataset",
            ds,
            "--steps",
            "5",
            "--bootstrap",
            "2",
            "--quiet",
            "--out",
            str(tmp / "ope.json"),
        ],
        "report": [
            "report",
            policy,
            "--dataset",
            ds,
            "--out",
            str(tmp / "report.html"),
            "--states",
            "16",
            "--no-fqe",
            "--quiet",
        ],
        "ensemble-stats": ["ensemble-stats", policy, "--dataset", ds, "--states", "16"],
    }[cmd]


POLICY_COMMANDS = ["evaluate", "predict", "export", "ope", "report", "ensemble-stats"]


def generate_cases() -> list[Case]:
    cases: list[Case] = []

    def add(name, make):
        cases.append(Case(name, make))

    def fixed(argv):
        return lambda tmp, s: list(argv)

    # ---- top level
    add("no command", fixed([]))
    add("unknown command", fixed(["frobnicate"]))
    add("unknown global option", fixed(["--bogus"]))
    for cmd in (
        "train",
        "inspect",
        "make-data",
        "evaluate",
        "predict",
        "export",
        "ope",
        "report",
        "ensemble-stats",
        "experiment",
        "plot",
        "queue",
        "train-expert",
    ):
        add(f"{cmd}: no arguments", fixed([cmd]))
    add("train: unknown option", lambda t, s: _train(t, s, "--bogus", "1"))

    # ---- malformed data sets, for every command that reads one
    for kind in DATA_KINDS:
        add(f"inspect: data {kind}", lambda t, s, k=kind: ["inspect", bad_data(k, t, s)])
        add(f"train: data {kind}", lambda t, s, k=kind: _train(t, s, dataset=bad_data(k, t, s)))
        for cmd, pol in (("ensemble-stats", "pebl_ddqn"), ("report", "pebl_ddqn"), ("ope", "ddqn")):
            add(
                f"{cmd}: data {kind}",
                lambda t, s, k=kind, c=cmd, p=pol: _cmd_with_policy(
                    c, str(getattr(s, p)), t, s, dataset=bad_data(k, t, s)
                ),
            )
    for cmd, pol in (("ensemble-stats", "pebl_ddqn"), ("report", "pebl_ddqn"), ("ope", "ddqn")):
        add(
            f"{cmd}: data of other obs width",
            lambda t, s, c=cmd, p=pol: _cmd_with_policy(
                c, str(getattr(s, p)), t, s, dataset=str(s.wide)
            ),
        )
        add(
            f"{cmd}: continuous data for a discrete policy",
            lambda t, s, c=cmd, p=pol: _cmd_with_policy(
                c, str(getattr(s, p)), t, s, dataset=str(s.cont)
            ),
        )
    add(
        "train: continuous algo on discrete data",
        lambda t, s: [*_train(t, s, algo="sac"), "--dataset", str(s.disc)],
    )
    add("train: discrete algo on continuous data", lambda t, s: _train(t, s, dataset=s.cont))

    # ---- malformed policy files, for every command that reads one
    for kind in POLICY_KINDS:
        for cmd in POLICY_COMMANDS:
            add(
                f"{cmd}: policy {kind}",
                lambda t, s, k=kind, c=cmd: _cmd_with_policy(c, bad_policy(k, t, s), t, s),
            )
    add(
        "evaluate: policy trained without env",
        lambda t, s: _cmd_with_policy("evaluate", str(s.ddqn), t, s),
    )
    add(
        "ensemble-stats: non-ensemble policy",
        lambda t, s: _cmd_with_policy("ensemble-stats", str(s.ddqn), t, s),
    )
    add(
        "predict: continuous policy, discrete --action",
        lambda t, s: [*_cmd_with_policy("predict", str(s.sac), t, s), "--action", "bogus"],
    )

    # ---- train options
    for opt in ("--steps", "--eval-episodes", "--checkpoint-every", "--log-every", "--seed"):
        for v in BAD_INTS:
            if opt == "--seed" and v == "0":
                continue
            add(f"train: {opt} {v!r}", lambda t, s, o=opt, v=v: _train(t, s, o, v))
    for v in ["-0.1", "1", "1.5", "nan", "inf", "abc"]:
        add(
            f"train: --holdout-fraction {v}",
            lambda t, s, v=v: _train(t, s, "--holdout-fraction", v),
        )
    for v in ["abc", "1.5", "nan"]:
        add(f"train: --eval-every {v}", lambda t, s, v=v: _train(t, s, "--eval-every", v))
    for spec in [
        "bogus=1",
        "heads",
        "=3",
        "hidden=abc",
        "hidden=16,,16",
        "learning_rate=abc",
        "learning_rate=inf",
        "batch_size=1.5",
        "batch_size=abc",
        "batch_size=-3",
        "batch_size=1000000000000",
        "gamma=nan",
        "gamma=abc",
        "hidden=1000000000",
        "grad_clip=nan",
        "target_update_every=abc",
        "hidden=16.5",
    ]:
        add(f"train: --set {spec}", lambda t, s, v=spec: _train(t, s, "--set", v))
    add("train: --set heads on ddqn", lambda t, s: _train(t, s, "--set", "heads=3"))
    add(
        "train: --set mask_prob=2",
        lambda t, s: _train(t, s, "--set", "mask_prob=2", algo="pebl_ddqn"),
    )
    add("train: --set heads=abc", lambda t, s: _train(t, s, "--set", "heads=abc", algo="pebl_ddqn"))
    for algo in ("bogus", "DDQN", ""):
        add(
            f"train: --algo {algo!r}",
            lambda t, s, a=algo: [
                "train",
                "--algo",
                a,
                "--dataset",
                str(s.disc),
                "--run-dir",
                str(t / "run"),
            ],
        )
    for env in ("bogus", "minatar:nogame", "maze2d:bogus", "mujoco:bogus", ":"):
        add(f"train: --env {env}", lambda t, s, e=env: _train(t, s, "--env", e))
    add("train: --precision bogus", lambda t, s: _train(t, s, "--precision", "bogus"))
    add("train: --device cuda:99", lambda t, s: _train(t, s, "--device", "cuda:99"))
    add("train: --device ''", lambda t, s: _train(t, s, "--device", ""))
    add(
        "train: run-dir under a file",
        lambda t, s: ((t / "f").write_text("x"), _train(t, s, "--run-dir", str(t / "f" / "run")))[
            1
        ],
    )

    # ---- evaluate options
    for opt in ("--episodes", "--num-envs", "--step-cap", "--seed"):
        for v in ("0", "-1", "abc", "nan"):
            if opt == "--seed" and v == "0":
                continue
            add(
                f"evaluate: {opt} {v}",
                lambda t, s, o=opt, v=v: [*_cmd_with_policy("evaluate", str(s.ddqn), t, s), o, v],
            )
    add(
        "evaluate: --device bogus",
        lambda t, s: [*_cmd_with_policy("evaluate", str(s.ddqn), t, s), "--device", "bogus"],
    )

    # ---- predict: malformed observations and outputs
    for kind in OBS_KINDS:
        for pol in ("pebl_ddqn", "sac"):
            add(
                f"predict {pol}: obs {kind}",
                lambda t, s, k=kind, p=pol: [
                    "predict",
                    str(getattr(s, p)),
                    "--obs",
                    bad_obs(k, t),
                    "--out",
                    str(t / "pred.npz"),
                ],
            )
    add(
        "predict: --out is a directory",
        lambda t, s: (
            (t / "d").mkdir(),
            ["predict", str(s.pebl_ddqn), "--obs", str(s.obs), "--out", str(t / "d")],
        )[1],
    )
    add(
        "predict: --out under a file",
        lambda t, s: (
            (t / "f").write_text("x"),
            ["predict", str(s.pebl_ddqn), "--obs", str(s.obs), "--out", str(t / "f" / "o.npz")],
        )[1],
    )
    add(
        "predict: --action bogus",
        lambda t, s: [*_cmd_with_policy("predict", str(s.pebl_ddqn), t, s), "--action", "bogus"],
    )
    add(
        "predict: --device bogus",
        lambda t, s: [*_cmd_with_policy("predict", str(s.pebl_ddqn), t, s), "--device", "bogus"],
    )

    # ---- export
    for fmt in ("bogus", "ONNX", ""):
        add(
            f"export: --format {fmt!r}",
            lambda t, s, f=fmt: ["export", str(s.pebl_ddqn), "--format", f, "--out", str(t / "p")],
        )
    add(
        "export: --out is a directory",
        lambda t, s: (
            (t / "d").mkdir(),
            ["export", str(s.pebl_ddqn), "--format", "torchscript", "--out", str(t / "d")],
        )[1],
    )
    add(
        "export: --out under a file",
        lambda t, s: (
            (t / "f").write_text("x"),
            ["export", str(s.pebl_ddqn), "--format", "torchscript", "--out", str(t / "f" / "p.ts")],
        )[1],
    )

    # ---- ope options
    def ope(t, s, *extra):
        return [*_cmd_with_policy("ope", str(s.ddqn), t, s), *extra]

    for opt, values in (
        ("--steps", BAD_INTS),
        ("--bootstrap", ["1", "-1", "abc", "nan"]),
        ("--gamma", ["-0.1", "1.5", "nan", "inf", "abc"]),
        ("--epsilon", ["-0.1", "1.5", "nan", "abc"]),
        ("--seed", ["abc", "1.5"]),
        ("--loss", ["bogus", ""]),
    ):
        for v in values:
            add(f"ope: {opt} {v!r}", lambda t, s, o=opt, v=v: ope(t, s, o, v))
    add(
        "ope: --out is a directory",
        lambda t, s: ((t / "d").mkdir(), ope(t, s, "--out", str(t / "d")))[1],
    )
    add(
        "ope: --out under a file",
        lambda t, s: ((t / "f").write_text("x"), ope(t, s, "--out", str(t / "f" / "o")))[1],
    )

    # ---- report options
    def report(t, s, *extra):
        return [*_cmd_with_policy("report", str(s.pebl_ddqn), t, s), *extra]

    for opt, values in (
        ("--states", ["0", "-1", "abc"]),
        ("--fqe-steps", ["0", "abc"]),
        ("--bootstrap", ["1", "-1", "abc"]),
        ("--gamma", ["1.5", "nan", "abc"]),
        ("--seed", ["abc"]),
    ):
        for v in values:
            add(f"report: {opt} {v!r}", lambda t, s, o=opt, v=v: report(t, s, o, v))
    add(
        "report: --out under a file",
        lambda t, s: ((t / "f").write_text("x"), report(t, s, "--out", str(t / "f" / "r.html")))[1],
    )
    add(
        "report: --out is a directory",
        lambda t, s: ((t / "d").mkdir(), report(t, s, "--out", str(t / "d")))[1],
    )

    # ---- ensemble-stats options
    for opt, v in (("--states", "0"), ("--states", "abc"), ("--seed", "-1"), ("--device", "bogus")):
        add(
            f"ensemble-stats: {opt} {v}",
            lambda t, s, o=opt, v=v: [
                *_cmd_with_policy("ensemble-stats", str(s.pebl_ddqn), t, s),
                o,
                v,
            ],
        )

    # ---- make-data
    def make_data(t, *extra, env="minatar:breakout", eps=("--epsilon", "0.1")):
        return [
            "make-data",
            "--env",
            env,
            *eps,
            "--steps",
            "10",
            "--out",
            str(t / "out.hdf5"),
            *extra,
        ]

    for env in (
        "bogus",
        "minatar:nogame",
        "maze2d:bogus",
        "mujoco:bogus",
        "mujoco:hopper-bogus",
        "",
        "minatar:",
    ):
        add(f"make-data: --env {env!r}", lambda t, s, e=env: make_data(t, env=e))
    add("make-data: minatar without --epsilon", lambda t, s: make_data(t, eps=()))
    for v in BAD_FLOATS_UNIT:
        add(f"make-data: --epsilon {v}", lambda t, s, v=v: make_data(t, eps=("--epsilon", v)))
    for v in ("0", "-1", "abc", "1e3"):
        add(f"make-data: --steps {v}", lambda t, s, v=v: make_data(t, "--steps", v))
    add("make-data: --seed -1", lambda t, s: make_data(t, "--seed", "-1"))
    for kind in COMMON_KINDS + ["torch_list"]:
        add(
            f"make-data: --expert {kind}",
            lambda t, s, k=kind: make_data(t, "--expert", bad_policy(k, t, s)),
        )
    add(
        "make-data: --expert is a policy.pt",
        lambda t, s: make_data(t, "--expert", str(s.pebl_ddqn)),
    )
    add(
        "make-data: --out is a directory",
        lambda t, s: ((t / "d").mkdir(), make_data(t, "--out", str(t / "d")))[1],
    )
    add(
        "make-data: --out under a file",
        lambda t, s: ((t / "f").write_text("x"), make_data(t, "--out", str(t / "f" / "o.hdf5")))[1],
    )

    # ---- train-expert
    def texp(t, *extra, target=("--game", "breakout")):
        return [
            "train-expert",
            *target,
            "--steps",
            "10",
            "--run-dir",
            str(t / "run"),
            "--no-progress",
            *extra,
        ]

    add("train-expert: --game bogus", lambda t, s: texp(t, target=("--game", "bogus")))
    add("train-expert: --env bogus", lambda t, s: texp(t, target=("--env", "bogus")))
    add("train-expert: --env mujoco:bogus", lambda t, s: texp(t, target=("--env", "mujoco:x")))
    add(
        "train-expert: --game and --env",
        lambda t, s: texp(t, target=("--game", "breakout", "--env", "mujoco:hopper")),
    )
    add("train-expert: neither --game nor --env", lambda t, s: texp(t, target=()))
    for opt, v in (
        ("--steps", "0"),
        ("--steps", "abc"),
        ("--threads", "0"),
        ("--threads", "-2"),
        ("--seed", "-1"),
        ("--seed", "abc"),
    ):
        add(f"train-expert: {opt} {v}", lambda t, s, o=opt, v=v: texp(t, o, v))
    add(
        "train-expert: --run-dir is a file",
        lambda t, s: ((t / "f").write_text("x"), texp(t, "--run-dir", str(t / "f")))[1],
    )
    add("train-expert: --compile for a MinAtar expert", lambda t, s: texp(t, "--compile"))
    add(
        "train-expert: --export-to without a run",
        lambda t, s: texp(t, "--export-to", str(t / "e.pt")),
    )

    # ---- demo
    for opt, v in (
        ("--algo", "bogus"),
        ("--algo", "ddqn"),
        ("--algo", "pebl_sac"),
        ("--steps", "0"),
        ("--steps", "-5"),
        ("--steps", "abc"),
        ("--episodes", "0"),
        ("--epsilon", "2"),
        ("--epsilon", "nan"),
        ("--epsilon", "-0.5"),
        ("--dataset-steps", "0"),
        ("--jobs", "0"),
        ("--seeds", ""),
        ("--seeds", "abc"),
        ("--seeds", "-1"),
        ("--seeds", "1,,2"),
    ):
        add(
            f"demo: {opt} {v!r}",
            lambda t, s, o=opt, v=v: ["demo", "--run-dir", str(t / "demo"), o, v],
        )

    # ---- experiment
    def exp(*extra, name="minatar", profile=("--profile", "thesis")):
        return lambda t, s: [
            "experiment",
            name,
            *profile,
            "--data-dir",
            str(t / "data"),
            "--runs-dir",
            str(t / "runs"),
            "--results",
            str(t / "res"),
            "--no-progress",
            *extra,
        ]

    add("experiment: unknown name", fixed(["experiment", "bogus"]))
    add("experiment: --profile bogus", exp(profile=("--profile", "bogus")))
    for opt, v in (
        ("--games", "bogus"),
        ("--algos", "bogus"),
        ("--epsilons", "abc"),
        ("--epsilons", "2"),
        ("--epsilons", "nan"),
        ("--seeds", "-1"),
        ("--seeds", "abc"),
        ("--steps", "0"),
        ("--steps", "-1"),
        ("--episodes", "0"),
        ("--jobs", "0"),
        ("--backend", "bogus"),
        ("--cpus-per-run", "0"),
        ("--gpus-per-run", "-1"),
        ("--gpus-per-run", "nan"),
        ("--set", "bogus=1"),
        ("--set", "learning_rate=abc"),
        ("--precision", "bogus"),
        ("--device", "bogus"),
        ("--games", ""),
        ("--algos", ""),
    ):
        add(f"experiment minatar: {opt} {v!r}", exp(opt, v))

    # ---- plot
    add("plot: unknown name", fixed(["plot", "bogus"]))
    add("plot: --results missing", lambda t, s: ["plot", "minatar", "--results", str(t / "nope")])
    add(
        "plot: --results is a file",
        lambda t, s: ((t / "f").write_text("x"), ["plot", "minatar", "--results", str(t / "f")])[1],
    )
    add(
        "plot: --results empty dir",
        lambda t, s: ((t / "r").mkdir(), ["plot", "minatar", "--results", str(t / "r")])[1],
    )
    for label, content in (
        ("random bytes", None),
        ("not json", "{oops"),
        ("json list", "[1, 2]"),
        ("json empty object", "{}"),
        ("json wrong types", json.dumps({"algo": 3, "seed": "x", "returns": "no"})),
    ):

        def make(t, s, c=content):
            (t / "r").mkdir()
            f = t / "r" / "breakout_ddqn_eps0.1_seed0.json"
            f.write_bytes(np.random.default_rng(3).bytes(512)) if c is None else f.write_text(c)
            return ["plot", "minatar", "--results", str(t / "r")]

        add(f"plot: result file {label}", make)
    add("plot: --profile bogus", fixed(["plot", "minatar", "--profile", "bogus"]))

    # ---- queue
    for kind in ("missing", "directory", "random", "nul"):

        def make(t, s, k=kind):
            path = t / "q.txt"
            _common_file(k, path)
            return ["queue", str(path), "--state", str(t / "state"), "--once"]

        add(f"queue: file {kind}", make)
    for label, text in (
        ("no separator", "just a command\n"),
        ("empty result", " :: echo hi\n"),
        ("empty command", "out.json :: \n"),
    ):

        def make(t, s, x=text):
            (t / "q.txt").write_text(x)
            return ["queue", str(t / "q.txt"), "--state", str(t / "state"), "--once"]

        add(f"queue: line with {label}", make)
    add(
        "queue: --state is a file",
        lambda t, s: (
            (t / "f").write_text("x"),
            (t / "q.txt").write_text("out.json :: true\n"),
            ["queue", str(t / "q.txt"), "--state", str(t / "f"), "--once"],
        )[2],
    )

    names = [c.name for c in cases]
    assert len(names) == len(set(names)), "case names must be unique"
    return cases


if __name__ == "__main__":  # list the cases
    for case in generate_cases():
        print(case.name)
    print(len(generate_cases()), "cases", file=os.sys.stderr)
