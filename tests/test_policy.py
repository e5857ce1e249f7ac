"""The deployable policy: pebl.load_policy, slim policy files, the OOD flag, pebl predict."""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from conftest import TINY, vector_transitions

import pebl
from pebl.cli import main


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "pebl.cli", *args], capture_output=True, text=True)


def one_line_error(proc, expect=""):
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 2 and len(lines) == 1, proc.stderr
    assert lines[0].startswith("pebl: error:") and expect in lines[0], lines[0]
    return lines[0]


# registered variants that take their base algorithm's tiny settings
VARIANT_OF = {"pebl_ddqn_support": "pebl_ddqn", "pebl_sac_bc": "pebl_sac"}


def build(algo, obs_shape, seed=0, n_actions=None):
    """A freshly initialised algorithm with tiny networks (no training needed)."""
    from pebl import algos
    from pebl.config import with_overrides

    cls, config_cls, kind = algos.lookup(algo)
    torch.manual_seed(seed)
    n = n_actions or (3 if kind == "discrete" else 2)
    tiny = TINY[VARIANT_OF.get(algo, algo)]
    return cls(obs_shape, n, with_overrides(config_cls(), tiny), device="cpu"), kind


def random_actions(kind, batch, seed=0):
    g = torch.Generator().manual_seed(seed)
    if kind == "discrete":
        return torch.randint(0, 3, (batch,), generator=g)
    return torch.rand((batch, 2), generator=g) * 2 - 1


@pytest.mark.parametrize("algo", sorted({*TINY, *VARIANT_OF}))
def test_inference_state_is_enough_to_act_and_value_like_the_algorithm(algo):
    """For every registered algorithm: the policy file's state (no targets, optimizers,
    counters or random streams) rebuilds the same actions and values in a fresh algorithm."""
    from pebl.algos import REGISTRY
    from pebl.policy import load_inference_state, policy_state

    assert set(REGISTRY) == {*TINY, *VARIANT_OF}  # every registered algorithm is tested here
    declared = REGISTRY[algo][0].inference_state
    assert declared, f"{algo} declares no inference_state"
    shapes = [(5,), (4, 10, 10)] if REGISTRY[algo][2] == "discrete" else [(5,)]
    for shape in shapes:
        trained, kind = build(algo, shape, seed=0)
        fresh, _ = build(algo, shape, seed=1)
        with torch.no_grad():  # also move what every seed initialises alike (C_pi, temperatures)
            for obj in trained.checkpointed.values():
                if isinstance(obj, torch.nn.Module):
                    for p in obj.parameters():
                        p.add_(0.1 * torch.randn_like(p))
                elif isinstance(obj, torch.Tensor) and obj.is_floating_point():
                    obj.add_(0.3)
        state = policy_state(trained)
        assert set(state) == set(declared) <= set(trained.checkpointed)
        for key in state:
            assert not key.endswith("_target") and "opt" not in key and key != "rng"
        load_inference_state(fresh, state, "test")
        obs = torch.rand((6, *shape))
        a, b = trained.act(obs), fresh.act(obs)
        assert torch.equal(a, b)
        va, vb = trained.value(obs, a), fresh.value(obs, b)
        if va is None:
            assert vb is None
            continue
        assert torch.equal(va.mean, vb.mean)
        if va.std is not None:
            assert torch.equal(va.std, vb.std) and torch.equal(va.lower, vb.lower)


def test_policy_file_is_slim_and_states_its_calibration(no_env_runs):
    from pebl.offline import holdout_split
    from pebl.policy import OOD_QUANTILE, POLICY_FORMAT
    from pebl.train import load_policy as load_algorithm

    blob = torch.load(no_env_runs["pebl_ddqn"] / "policy.pt", weights_only=True)
    assert blob["format"] == POLICY_FORMAT
    assert set(blob["algorithm"]) == {"q", "log_c_pi"}  # no q_target, opt, c_pi_opt, updates
    desc = json.loads(blob["policy_json"])
    assert desc["obs_shape"] == [5] and desc["action"] == {"kind": "discrete", "n": 3}
    assert desc["ensemble"] and desc["outputs"] == ["action", "mean", "std", "lower", "ood"]
    ood = desc["ood"]
    assert ood["quantile"] == OOD_QUANTILE == 0.99 and ood["rows"] == ood["of"] == 380
    # the threshold is the 99th percentile of sigma at the training data's own actions
    algo, identity = load_algorithm(no_env_runs["pebl_ddqn"] / "policy.pt", need_env=False)
    assert identity["env"] is None
    data = vector_transitions(True)  # the data set the run trained on (conftest)
    train_rows, _ = holdout_split(len(data), 0.05, seed=1)
    sigma = algo.value(data.observations[train_rows], data.actions[train_rows]).std
    assert ood["sigma_threshold"] == pytest.approx(
        float(torch.quantile(sigma.double(), 0.99)), rel=1e-5
    )
    # smaller than the whole algorithm state (targets and Adam moments)
    import io

    full = io.BytesIO()
    torch.save(algo.state_dict(), full)
    assert (no_env_runs["pebl_ddqn"] / "policy.pt").stat().st_size < 0.6 * len(full.getvalue())
    sac = torch.load(no_env_runs["pebl_sac"] / "policy.pt", weights_only=True)
    assert set(sac["algorithm"]) == {"actor", "critic", "c_pi"}
    assert json.loads(sac["policy_json"])["action"]["kind"] == "continuous"


@pytest.mark.parametrize("algo", ["pebl_ddqn", "ddqn", "bc", "pebl_sac", "sac"])
def test_policy_matches_the_algorithm_and_converts_types(no_env_runs, algo):
    from pebl.train import load_policy as load_algorithm

    policy = pebl.load_policy(no_env_runs[algo] / "policy.pt")
    trained, _ = load_algorithm(no_env_runs[algo] / "policy.pt", need_env=False)
    data = vector_transitions(not algo.endswith("sac"))
    obs = data.observations[:50]
    action = policy.act(obs)  # torch in, torch out
    assert isinstance(action, torch.Tensor) and torch.equal(action, trained.act(obs))
    np_action = policy.act(obs.numpy())  # numpy in, numpy out
    assert isinstance(np_action, np.ndarray) and np.array_equal(np_action, action.numpy())
    single = policy.act(obs[0].numpy())  # one observation, no batch axis
    assert np.allclose(single, np_action[0], atol=1e-6)  # (another batch size: rounding)
    pred = policy.uncertainty(obs)
    assert torch.equal(pred.action, action)
    at_data = policy.value(obs, data.actions[:50])
    want = trained.value(obs, data.actions[:50])
    assert pred.ood.dtype == torch.bool and pred.ood.shape == (50,)
    if want is None:  # BC: no critic
        assert torch.isnan(pred.mean).all() and torch.isnan(at_data.mean).all()
        assert not pred.ood.any()
        return
    assert torch.allclose(at_data.mean, want.mean, atol=1e-6)
    if want.std is None:  # no ensemble: sigma and the lower bound are NaN, never flagged
        assert torch.isnan(pred.std).all() and torch.isnan(pred.lower).all()
        assert not pred.ood.any() and policy.sigma_threshold is None
        return
    assert torch.allclose(at_data.std, want.std, atol=1e-6)
    assert torch.allclose(at_data.lower, want.lower, atol=1e-6)
    assert torch.equal(pred.ood, pred.std > policy.sigma_threshold)
    chosen = trained.value(obs, action)
    assert torch.allclose(pred.mean, chosen.mean, atol=1e-6)
    assert torch.allclose(pred.lower, chosen.lower, atol=1e-6)


@pytest.mark.parametrize("algo", ["pebl_ddqn", "pebl_sac"])
def test_ood_flag_fires_far_from_the_data_not_on_it(no_env_runs, algo):
    policy = pebl.load_policy(no_env_runs[algo] / "policy.pt")
    obs = vector_transitions(algo == "pebl_ddqn").observations.numpy()
    on_data = policy.uncertainty(obs).ood.mean()
    far = policy.uncertainty(obs * 50.0).ood.mean()
    assert on_data < 0.1 and far > 0.8, (on_data, far)


def test_bad_policy_input_is_one_line_peblerror(no_env_runs):
    from pebl.errors import PeblError

    policy = pebl.load_policy(no_env_runs["pebl_ddqn"] / "policy.pt")
    good = np.zeros((4, 5), dtype=np.float32)
    for bad, expect in (
        (np.zeros((4, 6)), "shape"),
        (np.zeros((2, 4, 5)), "shape"),
        (np.full((2, 5), np.nan), "NaN"),
        (np.array([["a"] * 5]), "dtype"),
    ):
        with pytest.raises(PeblError, match=expect):
            policy.uncertainty(bad)
    with pytest.raises(PeblError, match="outside 0..2"):
        policy.value(good, np.array([0, 1, 2, 3]))
    with pytest.raises(PeblError, match="integer"):
        policy.value(good, np.zeros(4))
    with pytest.raises(PeblError, match="not a torch device"):
        pebl.load_policy(no_env_runs["pebl_ddqn"] / "policy.pt", "gpu")
    if not torch.cuda.is_available():
        with pytest.raises(PeblError, match="CUDA is not available"):
            pebl.load_policy(no_env_runs["pebl_ddqn"] / "policy.pt", "cuda")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_policy_on_cuda_matches_cpu(no_env_runs):
    for algo in ("pebl_ddqn", "pebl_sac"):
        cpu = pebl.load_policy(no_env_runs[algo] / "policy.pt")
        gpu = pebl.load_policy(no_env_runs[algo] / "policy.pt", "cuda")
        obs = vector_transitions(algo == "pebl_ddqn").observations[:64]
        a, b = cpu.uncertainty(obs), gpu.uncertainty(obs.cuda())
        assert b.mean.device.type == "cuda"
        assert torch.allclose(a.mean, b.mean.cpu(), atol=1e-4)
        assert torch.allclose(a.std, b.std.cpu(), atol=1e-4)


def test_old_format_policy_files_and_checkpoints_load(tmp_path):
    """policy.pt as written before the slim format (the whole algorithm state, spaces from
    the env it names) still loads, uncalibrated: the flag is then False."""
    from pebl.config import to_dict
    from pebl.train import CHECKPOINT_FORMAT
    from pebl.train import load_policy as load_algorithm

    algo, _ = build("pebl_ddqn", (4, 10, 10), n_actions=6)
    identity = {"algo": "pebl_ddqn", "config": to_dict(algo.config), "env": "minatar:breakout"}
    old = tmp_path / "old.pt"
    torch.save(
        {
            "format": CHECKPOINT_FORMAT + "-policy",
            "identity_json": json.dumps(identity),
            "algorithm": algo.state_dict(),
        },
        old,
    )
    # the full state with MinAtar's 6 actions: rebuild with the env's spaces
    policy = pebl.load_policy(old)
    assert policy.n_actions == 6 and policy.obs_shape == (4, 10, 10)
    assert policy.sigma_threshold is None
    obs = torch.rand(8, 4, 10, 10) > 0.5
    pred = policy.uncertainty(obs)
    assert not pred.ood.any() and torch.isfinite(pred.std).all()
    loaded, _ = load_algorithm(old)
    assert torch.equal(loaded.act(obs), pred.action)


def test_evaluate_and_ensemble_stats_still_read_policy_files(tiny_dataset_file, tmp_path):
    run = tmp_path / "run"
    assert (
        main(
            [
                "train",
                "--algo",
                "pebl_ddqn",
                "--dataset",
                str(tiny_dataset_file),
                "--run-dir",
                str(run),
                "--steps",
                "10",
                "--eval-episodes",
                "2",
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
            ]
        )
        == 0
    )
    result = json.loads((run / "result.json").read_text())
    assert set(result) >= {"return_mean", "overestimation"} and "offline_metrics" not in result
    ok = run_cli("evaluate", str(run / "policy.pt"), "--episodes", "2")
    assert ok.returncode == 0 and json.loads(ok.stdout)["episodes"] == 2
    ok = run_cli(
        "ensemble-stats",
        str(run / "policy.pt"),
        "--dataset",
        str(tiny_dataset_file),
        "--states",
        "64",
        "--out",
        str(tmp_path / "stats" / "e.json"),
    )
    assert ok.returncode == 0 and "sigma_data_actions" in json.loads(ok.stdout)
    record = json.loads((tmp_path / "stats" / "e.json").read_text())  # the same numbers, and
    assert record.items() >= json.loads(ok.stdout).items()  # where they come from
    assert " ensemble-stats " in record["command"] and record["versions"]["torch"]
    identity = json.loads((run / "result.json").read_text())["identity"]
    assert record["policy_identity"] == identity  # which run the policy file is
    bad = run_cli(
        "ensemble-stats", str(run / "policy.pt"), "--dataset", "x", "--out", str(tmp_path)
    )
    assert bad.returncode == 2 and "is a directory" in bad.stderr  # before any work
    desc = json.loads(torch.load(run / "policy.pt", weights_only=True)["policy_json"])
    assert desc["obs_dtype"] == "bool" and desc["ood"]["quantile"] == 0.99


def test_predict_command_writes_the_policy_answers(no_env_runs, tmp_path):
    policy_path = no_env_runs["pebl_ddqn"] / "policy.pt"
    obs = vector_transitions(True).observations[:30].numpy()
    np.save(tmp_path / "obs.npy", obs)
    out = tmp_path / "out" / "pred"  # no .npz suffix: the name is kept as given
    ok = run_cli("predict", str(policy_path), "--obs", str(tmp_path / "obs.npy"), "--out", str(out))
    assert ok.returncode == 0, ok.stderr
    summary = json.loads(ok.stdout)
    assert summary["rows"] == 30 and summary["algo"] == "pebl_ddqn"
    got = np.load(out)
    want = pebl.load_policy(policy_path).uncertainty(obs)
    for key in ("action", "mean", "std", "lower", "ood"):
        assert np.allclose(got[key], getattr(want, key), atol=1e-6), key
    assert float(got["sigma_threshold"]) == pytest.approx(
        pebl.load_policy(policy_path).sigma_threshold
    )
    actions = np.zeros(30, dtype=np.int64)
    np.save(tmp_path / "act.npy", actions)
    ok = run_cli(
        "predict",
        str(policy_path),
        "--obs",
        str(tmp_path / "obs.npy"),
        "--action",
        str(tmp_path / "act.npy"),
        "--out",
        str(tmp_path / "at.npz"),
    )
    assert ok.returncode == 0, ok.stderr
    at = np.load(tmp_path / "at.npz")
    assert np.array_equal(at["action"], actions)
    assert np.allclose(at["std"], pebl.load_policy(policy_path).value(obs, actions).std)


def test_commands_that_need_an_env_refuse_a_policy_without_one(
    no_env_runs, tiny_dataset_file, tmp_path
):
    policy_path = str(no_env_runs["pebl_ddqn"] / "policy.pt")
    one_line_error(run_cli("evaluate", policy_path, "--episodes", "1"), "without an environment")
    for command in (
        ["ensemble-stats", policy_path, "--dataset", str(tiny_dataset_file)],
        [
            "uncertainty-map",
            policy_path,
            "--dataset",
            str(tiny_dataset_file),
            "--out",
            str(tmp_path / "map.png"),
        ],
    ):
        assert main(command) == 2
    assert not (tmp_path / "map.png").exists()


def test_predict_bad_input_gives_one_line_and_writes_nothing(no_env_runs, tmp_path, capsys):
    policy_path = str(no_env_runs["pebl_ddqn"] / "policy.pt")
    np.save(tmp_path / "wrong.npy", np.zeros((3, 7), dtype=np.float32))
    np.save(tmp_path / "obj.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    np.savez(tmp_path / "arch.npz", obs=np.zeros((3, 5)))
    np.save(tmp_path / "good.npy", np.zeros((3, 5), dtype=np.float32))
    (tmp_path / "outdir").mkdir()
    out = str(tmp_path / "pred.npz")
    cases = [
        (
            (str(tmp_path / "missing.pt"), "--obs", str(tmp_path / "good.npy"), "--out", out),
            "no such file",
        ),
        ((policy_path, "--obs", str(tmp_path / "missing.npy"), "--out", out), "no such file"),
        ((policy_path, "--obs", str(tmp_path / "wrong.npy"), "--out", out), "shape"),
        ((policy_path, "--obs", str(tmp_path / "obj.npy"), "--out", out), "not a numeric .npy"),
        ((policy_path, "--obs", str(tmp_path / "arch.npz"), "--out", out), ".npz"),
        (
            (policy_path, "--obs", str(tmp_path / "good.npy"), "--out", str(tmp_path / "outdir")),
            "is a directory",
        ),
        (
            (policy_path, "--obs", str(tmp_path / "good.npy"), "--out", out, "--device", "cuda:7"),
            "cuda",
        ),
    ]
    one_line_error(run_cli("predict", *cases[2][0]), "shape")  # the real command, no traceback
    for args, expect in cases:  # and in process (faster)
        assert main(["predict", *args]) == 2
        err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
        assert len(err) == 1 and err[0].startswith("pebl: error:") and expect in err[0], err
    assert not (tmp_path / "pred.npz").exists()
    assert list((tmp_path / "outdir").iterdir()) == []


def test_package_exports_load_policy():
    from pebl import Policy, load_policy

    assert pebl.load_policy is load_policy and Policy.__name__ == "Policy"
    with pytest.raises(AttributeError):
        pebl.no_such_thing  # noqa: B018
