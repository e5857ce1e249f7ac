"""pebl export: TorchScript and ONNX models that give the Python policy's answers."""

import json

import numpy as np
import pytest
import torch
from conftest import TINY, vector_transitions

import pebl
from pebl.cli import main

OUTPUTS = ("action", "mean", "std", "lower", "ood")


def python_answers(policy, obs):
    pred = policy.uncertainty(obs)
    return [np.asarray(getattr(pred, k)) for k in OUTPUTS]


def assert_same(got, want, atol=1e-5):
    for key, g, w in zip(OUTPUTS, got, want, strict=True):
        g, w = np.asarray(g), np.asarray(w)
        assert g.shape == w.shape and g.dtype == w.dtype, (key, g.shape, w.shape, g.dtype)
        if w.dtype.kind in "biu":
            assert np.array_equal(g, w), key
        else:
            assert np.allclose(g, w, atol=atol, equal_nan=True), (key, np.abs(g - w).max())


def inputs(policy, discrete):
    """Random inputs (two batch sizes, one of them 1) and the data's own observations."""
    g = np.random.default_rng(5)
    shape = policy.obs_shape
    return [
        g.normal(size=(7, *shape)).astype(np.float32),
        g.normal(size=(1, *shape)).astype(np.float32),
        vector_transitions(discrete).observations[:64].numpy(),
    ]


@pytest.mark.parametrize("algo", ["pebl_ddqn", "ddqn", "pebl_sac", "sac"])
def test_exported_models_match_the_policy(no_env_runs, algo, tmp_path, capsys):
    import onnxruntime

    policy_path = no_env_runs[algo] / "policy.pt"
    policy = pebl.load_policy(policy_path)
    discrete = not algo.endswith("sac")
    ts, ox = tmp_path / "m.pt", tmp_path / "m.onnx"
    assert main(["export", str(policy_path), "--format", "torchscript", "--out", str(ts)]) == 0
    assert main(["export", str(policy_path), "--format", "onnx", "--out", str(ox)]) == 0
    summaries = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [s["format"] for s in summaries] == ["torchscript", "onnx"]
    assert all(s["checked_max_difference"] <= 1e-4 for s in summaries)

    extra = {"pebl.json": ""}
    scripted = torch.jit.load(str(ts), _extra_files=extra)
    meta = json.loads(extra["pebl.json"])
    assert meta["algo"] == algo and meta["outputs"] == list(OUTPUTS)
    session = onnxruntime.InferenceSession(str(ox), providers=["CPUExecutionProvider"])
    assert [o.name for o in session.get_outputs()] == list(OUTPUTS)
    assert [i.name for i in session.get_inputs()] == ["obs"]
    onnx_meta = json.loads(session.get_modelmeta().custom_metadata_map["pebl"])
    assert onnx_meta["ood"] == policy.description["ood"]
    for obs in inputs(policy, discrete):
        want = python_answers(policy, obs)
        with torch.no_grad():
            assert_same([t.numpy() for t in scripted(torch.from_numpy(obs))], want)
        assert_same(session.run(list(OUTPUTS), {"obs": obs}), want)
    if algo.startswith("pebl"):  # the flag is part of the model: far states are flagged
        far = inputs(policy, discrete)[2] * 50
        assert session.run(["ood"], {"obs": far})[0].mean() > 0.5


@pytest.mark.parametrize("algo", sorted(TINY))
def test_every_algorithm_exports_to_torchscript(algo, tmp_path):
    """Freshly initialised networks of every algorithm (image-shaped observations for the
    discrete ones: the conv torso) trace and give the policy's answers."""
    from test_policy import build

    from pebl.export import export_policy
    from pebl.policy import Policy, inference_module, policy_description

    shape = (4, 10, 10) if algo in ("pebl_ddqn", "ddqn", "bcq", "bc") else (5,)
    algo_obj, kind = build(algo, shape)
    module = inference_module(algo_obj, 0.5)
    desc = policy_description(
        algo,
        shape,
        3 if kind == "discrete" else 2,
        kind == "discrete",
        "float32",
        module.ensemble,
        None,
    )
    policy = Policy(module, desc)
    summary = export_policy(policy, "torchscript", tmp_path / "m.pt")
    assert summary["checked_max_difference"] == 0.0
    scripted = torch.jit.load(str(tmp_path / "m.pt"))
    obs = torch.rand(9, *shape)
    with torch.no_grad():
        assert_same([t.numpy() for t in scripted(obs)], python_answers(policy, obs.numpy()))


@pytest.mark.parametrize(
    "algo,extra",
    [("pebl_ddqn", []), ("pebl_ddqn_support", ["--set", "imitation_torso=own"])],
    ids=["pebl_ddqn", "support-own-imitation"],
)
def test_minatar_pebl_ddqn_exports_to_onnx(tiny_dataset_file, tmp_path, algo, extra):
    """The thesis's PEBL DDQN, and the support filter with its behaviour model on a network
    of its own (a second conv torso inside the exported model)."""
    import onnxruntime

    run = tmp_path / "run"
    assert (
        main(
            [
                "train",
                "--algo",
                algo,
                "--dataset",
                str(tiny_dataset_file),
                "--env",
                "none",
                "--run-dir",
                str(run),
                "--steps",
                "10",
                "--log-every",
                "10",
                "--checkpoint-every",
                "10",
                "--no-progress",
                "--set",
                "heads=3",
                "--set",
                "hidden=8",
                "--set",
                "batch_size=16",
                *extra,
            ]
        )
        == 0
    )
    assert (
        main(
            [
                "export",
                str(run / "policy.pt"),
                "--format",
                "onnx",
                "--out",
                str(tmp_path / "m.onnx"),
            ]
        )
        == 0
    )
    policy = pebl.load_policy(run / "policy.pt")
    session = onnxruntime.InferenceSession(
        str(tmp_path / "m.onnx"), providers=["CPUExecutionProvider"]
    )
    grids = (np.random.default_rng(0).random((6, 4, 10, 10)) > 0.7).astype(np.float32)
    assert_same(session.run(list(OUTPUTS), {"obs": grids}), python_answers(policy, grids))


def test_export_bad_input_gives_one_line_and_writes_nothing(
    no_env_runs, tmp_path, capsys, monkeypatch
):
    import importlib.util

    policy_path = str(no_env_runs["ddqn"] / "policy.pt")
    (tmp_path / "dir").mkdir()
    out = str(tmp_path / "m.onnx")

    def fails(args, expect):
        assert main(["export", *args]) == 2
        err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
        assert len(err) == 1 and err[0].startswith("pebl: error:") and expect in err[0], err

    fails([policy_path, "--format", "tflite", "--out", out], "invalid choice")
    fails([policy_path, "--format", "onnx", "--out", str(tmp_path / "dir")], "is a directory")
    fails([str(tmp_path / "missing.pt"), "--format", "torchscript", "--out", out], "no such file")
    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util,
        "find_spec",
        lambda name, *a: None if name == "onnxscript" else real(name, *a),
    )
    fails([policy_path, "--format", "onnx", "--out", out], "pip install 'pebl[export]'")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dir"]
    assert list((tmp_path / "dir").iterdir()) == []
