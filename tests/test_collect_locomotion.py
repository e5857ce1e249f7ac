"""The online SAC collector of the locomotion data sets: exact resume, the buffer's recipe."""

import json

import numpy as np
import pytest
import torch

from pebl.collect import sac_online
from pebl.collect.sac_online import (
    OnlineSACConfig,
    ReplayBuffer,
    replay_trajectory,
    train_online_sac,
)
from pebl.errors import PeblError
from pebl.io import load_torch

TINY = OnlineSACConfig(
    task="hopper",
    total_steps=900,
    random_steps=200,
    hidden=(16, 16),
    batch_size=32,
    eval_every=300,
    eval_episodes=1,
    checkpoint_every=300,
    log_every=100,
)


TINY_WIDE = OnlineSACConfig(**{**TINY.__dict__, "snapshot_window": (0.0, 1.0)})


def _kill_at_evaluation(cfg, run, monkeypatch, step):
    """Run ``cfg`` in ``run`` and kill it at its evaluation of ``step``, as a SIGKILL would:
    the work since its last checkpoint (the first episode end from the previous checkpoint
    step on) is lost and redone on resume; returns the checkpoint's step."""
    real_evaluate = sac_online.evaluate_policy

    def die(actor, task, episodes, seed):
        if seed == 1_000_000 + step:
            raise KeyboardInterrupt
        return real_evaluate(actor, task, episodes, seed=seed)

    monkeypatch.setattr(sac_online, "evaluate_policy", die)
    with pytest.raises(KeyboardInterrupt):
        train_online_sac(cfg, run, progress=False)
    monkeypatch.setattr(sac_online, "evaluate_policy", real_evaluate)
    return int(load_torch(run / "state.pt")["step"])


def test_killed_run_resumes_bit_for_bit(tmp_path, monkeypatch):
    straight = train_online_sac(TINY, tmp_path / "a", progress=False)
    _kill_at_evaluation(TINY, tmp_path / "b", monkeypatch, 600)
    partial = load_torch(tmp_path / "b" / "state.pt")
    assert 300 <= int(partial["step"]) < 600
    logged = (tmp_path / "b" / "metrics.csv").read_text().splitlines()[1:]
    assert int(logged[-1].split(",")[0]) == 600 > int(partial["step"])  # rows past it exist
    resumed = train_online_sac(TINY, tmp_path / "b", progress=False)

    a, b = load_torch(straight), load_torch(resumed)
    for key in a["actor"]:
        assert torch.equal(a["actor"][key], b["actor"][key]), key
    la, lb = np.load(tmp_path / "a" / "trajectory.npz"), np.load(tmp_path / "b" / "trajectory.npz")
    for key in ("actions", "seeds", "reward_sum"):
        assert np.array_equal(la[key], lb[key]), key
    strip = [
        {k: v for k, v in h.items() if k != "elapsed_s"}
        for h in json.loads((tmp_path / "a" / "history.json").read_text())
    ]
    assert strip == [
        {k: v for k, v in h.items() if k != "elapsed_s"}
        for h in json.loads((tmp_path / "b" / "history.json").read_text())
    ]
    # the killed run's log, cut back to its checkpoint and continued, is the straight one's
    metrics_a = (tmp_path / "a" / "metrics.csv").read_text()
    assert metrics_a == (tmp_path / "b" / "metrics.csv").read_text()
    assert metrics_a.count("\n") == 1 + (TINY.total_steps - TINY.random_steps) // TINY.log_every
    assert len(list((tmp_path / "b" / "tb").glob("events.out.tfevents.*"))) == 2


def test_buffer_separates_timeouts_from_terminals(tmp_path, monkeypatch):
    monkeypatch.setattr(sac_online, "SELECT_EPISODES", 2)  # the expert's choice is not tested here
    cfg = OnlineSACConfig(
        task="halfcheetah",
        total_steps=1200,
        random_steps=1200,
        hidden=(8,),
        eval_every=1200,
        eval_episodes=1,
        checkpoint_every=1000,
        log_every=100,
    )
    train_online_sac(cfg, tmp_path, progress=False)
    log = np.load(tmp_path / "trajectory.npz")
    assert log["actions"].shape == (1200, 6) and len(log["seeds"]) == 2
    buffer = ReplayBuffer(1200, 17, 6)
    rewards, returns = replay_trajectory("halfcheetah", log["actions"], log["seeds"], buffer)
    assert float(np.cumsum(rewards)[-1]) == float(log["reward_sum"])  # the replay is exact
    # HalfCheetah never falls: its only episode end is the 1000-step limit, a timeout
    assert buffer.terminals.sum() == 0
    assert buffer.timeouts.nonzero().flatten().tolist() == [999]
    assert len(returns) == 1  # one complete episode; the second is still running
    # actions are the collector's own draws, inside the action box
    assert buffer.actions.abs().max() <= 1.0


def test_bad_settings_are_refused_before_any_work(tmp_path):
    with pytest.raises(PeblError, match="task"):
        train_online_sac(OnlineSACConfig(task="ant"), tmp_path / "x", progress=False)
    with pytest.raises(PeblError, match="total_steps"):
        train_online_sac(OnlineSACConfig(total_steps=0), tmp_path / "y", progress=False)
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def test_changed_configuration_is_refused_on_resume(tmp_path):
    train_online_sac(TINY, tmp_path, progress=False)
    other = OnlineSACConfig(**{**TINY.__dict__, "learning_rate": 1e-3})
    with pytest.raises(PeblError, match="another configuration"):
        train_online_sac(other, tmp_path, progress=False)
    # how often it checkpoints is no part of a run: another schedule resumes
    denser = OnlineSACConfig(**{**TINY.__dict__, "checkpoint_every": TINY.checkpoint_every // 3})
    train_online_sac(denser, tmp_path, progress=False)


def _mutate_state(key, value):
    def mutate(run):
        ck = torch.load(run / "state.pt", weights_only=True)
        if value is KeyError:
            ck.pop(key)
        else:
            ck[key] = value
        torch.save(ck, run / "state.pt")

    return mutate


def _mutate_log(key, change):
    def mutate(run):
        with np.load(run / "trajectory.npz") as z:
            log = dict(z)
        if change is KeyError:
            log.pop(key)
        else:
            log[key] = change(log[key])
        with open(run / "trajectory.npz", "wb") as f:
            np.savez(f, **log)

    return mutate


@pytest.mark.parametrize(
    "mutate, message",
    [
        (_mutate_state("step", KeyError), "step None is not an integer"),
        (_mutate_state("step", "300"), "is not an integer"),
        (_mutate_state("step", -1), "is not an integer in"),
        (_mutate_state("step", 10**12), "is not an integer in"),
        (_mutate_state("history_json", "{not json"), "'history_json' missing or not JSON"),
        (_mutate_state("episode_returns_json", "5"), "'episode_returns_json' is not a list"),
        (_mutate_state("algo", KeyError), "field 'algo'"),
        (_mutate_state("algo", {"x": torch.zeros(1)}), "do not fit"),
        (_mutate_state("sample_gen", torch.zeros(3)), "random-stream state"),
        (lambda run: torch.save([1], run / "state.pt"), "not an online SAC checkpoint"),
        (lambda run: (run / "trajectory.npz").unlink(), "action log the checkpoint resumes"),
        (lambda run: (run / "trajectory.npz").write_bytes(b"junk"), "not an action log"),
        (_mutate_log("seeds", KeyError), "no array"),
        (_mutate_log("seeds", lambda x: x.astype(np.float64)), "1-D int64"),
        (_mutate_log("seeds", lambda x: x[:1]), "fewer episode seeds"),
        (_mutate_log("actions", lambda x: x[:, :1]), "expected float32"),
        (_mutate_log("actions", lambda x: x * 3), "outside \\[-1, 1\\]"),
        (_mutate_log("reward_sum", lambda x: np.float64("nan")), "one finite number"),
        (lambda run: (run / "metrics.csv").write_text("a,b\n1,2\n"), "a 'step' column"),
    ],
)
def test_malformed_checkpoints_are_one_line_errors(tmp_path_factory, mutate, message):
    """A crafted or damaged state.pt / trajectory.npz / metrics.csv is refused in one line
    (nothing trained further) instead of a traceback or a silent resume."""
    base = tmp_path_factory.getbasetemp() / "finished_tiny_run"
    if not (base / "state.pt").exists():
        train_online_sac(TINY, base, progress=False)
    run = tmp_path_factory.mktemp("run")
    for f in base.iterdir():
        if f.is_file() and f.name != "expert.pt":  # a run that was killed before its end
            (run / f.name).write_bytes(f.read_bytes())
    mutate(run)
    before = (run / "state.pt").read_bytes() if (run / "state.pt").exists() else None
    with pytest.raises(PeblError, match=message):
        train_online_sac(TINY, run, progress=False)
    assert not (run / "expert.pt").exists()
    if before is not None:
        assert (run / "state.pt").read_bytes() == before


def test_a_damaged_history_file_is_rebuilt_from_the_checkpoint(tmp_path):
    train_online_sac(TINY, tmp_path, progress=False)
    curve = (tmp_path / "history.json").read_text()
    (tmp_path / "expert.pt").unlink()
    (tmp_path / "history.json").write_text("{")
    train_online_sac(TINY, tmp_path, progress=False)
    assert (tmp_path / "history.json").read_text() == curve


# --------------------------------------------------------------------------- data-set recipe
def _policy_dir(tmp_path, task="hopper", steps=(1000, 2000)):
    """A run directory with expert.pt and medium.pt written by the collector's own code."""
    from pebl.collect.sac_online import save_policy
    from pebl.nets.policies import SquashedGaussianActor

    cfg = OnlineSACConfig(task=task, hidden=(16, 16))
    torch.manual_seed(0)
    for name, step in zip(("medium", "expert"), steps, strict=True):
        actor = SquashedGaussianActor(
            11 if task == "hopper" else 17, 3 if task == "hopper" else 6, (16, 16), "relu"
        )
        save_policy(tmp_path / f"{name}.pt", actor.state_dict(), cfg, {"step": step})
    return tmp_path


def test_sampled_data_set_follows_d4rls_recipe(tmp_path):
    from pebl.collect.locomotion import generate_locomotion
    from pebl.collect.sac_online import load_actor
    from pebl.envs.scores import normalized_score

    run = _policy_dir(tmp_path)
    data = generate_locomotion("hopper-expert", seed=3, policy_dir=run, size=3000, progress=False)
    ends = (data.terminals | data.timeouts).numpy()
    assert 2000 < len(data) <= 3000 and ends[-1]  # complete episodes only, at most `size`
    assert not (data.terminals & data.timeouts).any()  # a fall or a time limit, never both
    assert data.terminals.any()  # a random hopper falls
    # consecutive rows chain within an episode: s' of row t is s of row t+1
    inside = ~ends[:-1]
    assert torch.equal(
        data.next_observations[:-1][torch.from_numpy(inside)],
        data.observations[1:][torch.from_numpy(inside)],
    )
    # actions are sampled from the stochastic policy, not its mode tanh(mean)
    actor, _ = load_actor(run / "expert.pt")
    with torch.no_grad():
        mode = actor.mode(data.observations[:100])
    assert (data.actions[:100] - mode).abs().mean() > 0.05
    assert data.actions.abs().max() <= 1.0
    attrs = data.attrs
    assert attrs["env"] == "mujoco:hopper" and attrs["env_version"] == "Hopper-v4"
    assert attrs["seed"] == 3 and attrs["policy"].endswith("expert.pt")
    assert len(attrs["policy_sha256"]) == 64
    assert attrs["normalized_score"] == pytest.approx(
        normalized_score("mujoco:hopper", attrs["episode_return_mean"])
    )
    # same seed, same data; another seed, other data
    again = generate_locomotion("hopper-expert", seed=3, policy_dir=run, size=3000, progress=False)
    assert torch.equal(again.actions, data.actions)
    other = generate_locomotion("hopper-expert", seed=4, policy_dir=run, size=3000, progress=False)
    assert not torch.equal(other.actions[:50], data.actions[:50])


def test_normalisation_uses_d4rls_reference_returns():
    from pebl.envs.scores import normalized_score

    assert normalized_score("mujoco:hopper", 3234.3) == pytest.approx(100.0)
    assert normalized_score("mujoco:hopper", -20.272305) == pytest.approx(0.0)
    assert normalized_score("mujoco:halfcheetah", 12135.0) == pytest.approx(100.0)
    assert normalized_score("mujoco:walker2d", (1.629008 + 4592.3) / 2) == pytest.approx(50.0)


def test_medium_replay_is_the_runs_own_transitions_replayed(tmp_path):
    from pebl.collect.locomotion import generate_locomotion
    from pebl.collect.sac_online import save_policy
    from pebl.nets.policies import SquashedGaussianActor

    train_online_sac(TINY, tmp_path, progress=False)  # writes trajectory.npz for 900 steps
    actor = SquashedGaussianActor(11, 3, (16, 16), "relu")
    save_policy(tmp_path / "medium.pt", actor.state_dict(), TINY, {"step": 600})
    data = generate_locomotion("hopper-medium-replay", seed=0, policy_dir=tmp_path, progress=False)
    log = np.load(tmp_path / "trajectory.npz")
    assert len(data) <= 600 and (data.terminals | data.timeouts)[-1]
    np.testing.assert_array_equal(data.actions.numpy(), log["actions"][: len(data)])


def test_make_data_cli_refuses_bad_names_and_paths(tmp_path, capsys):
    from pebl.cli import main

    assert main(["make-data", "--env", "mujoco:ant-medium", "--out", str(tmp_path / "x")]) == 2
    assert "unknown locomotion data set" in capsys.readouterr().err
    assert main(["make-data", "--env", "mujoco:hopper-expert", "--out", str(tmp_path)]) == 2
    assert "is a directory" in capsys.readouterr().err
    run = _policy_dir(tmp_path / "run")
    out = tmp_path / "d.hdf5"
    assert (
        main(
            [
                "make-data",
                "--env",
                "mujoco:hopper-expert",
                "--steps",
                "1500",
                "--seed",
                "1",
                "--policy-dir",
                str(run),
                "--out",
                str(out),
            ]
        )
        == 0
    )
    from pebl.data import load_hdf5

    loaded = load_hdf5(out)
    assert loaded.attrs["dataset"] == "hopper-expert" and len(loaded) <= 1500


def test_the_expert_is_the_best_late_candidate_re_evaluated(tmp_path, monkeypatch):
    """Every actor evaluated from CANDIDATES_FROM on is kept; the expert is the one with the
    best mean over fresh episodes; the medium comes from the earlier snapshots, nearest a third
    of the expert's return; without any candidate the choice is a one-line error."""
    from dataclasses import replace

    from pebl.collect.sac_online import load_actor

    monkeypatch.setattr(sac_online, "CANDIDATES_FROM", 0.5)
    monkeypatch.setattr(sac_online, "SELECT_EPISODES", 3)
    cfg = replace(TINY, snapshot_window=(0.0, 1.0))  # every evaluation a medium candidate
    expert = train_online_sac(cfg, tmp_path, progress=False)
    report = json.loads((tmp_path / "expert.json").read_text())
    steps = [row["step"] for row in report["candidates"]]
    assert steps == [600, 900]  # from 450 on; the final actor is the last candidate
    assert report["evaluated_without_a_saved_actor"] == []
    best = max(report["candidates"], key=lambda r: r["return_mean"])
    assert report["chosen"] == best
    assert expert.read_bytes() == (tmp_path / best["file"]).read_bytes()
    assert (tmp_path / "final.pt").is_file()
    actor, _ = load_actor(expert)  # the chosen mean is reproducible from the file alone
    again = sac_online.evaluate_policy(actor, "hopper", 3, seed=sac_online.SELECT_SEED)
    assert float(np.mean(again)) == pytest.approx(best["return_mean"])
    medium = json.loads((tmp_path / "medium.json").read_text())
    assert medium["step"] == 300  # the only snapshot before the expert's candidates
    assert medium["expert_return"] == best["return_mean"]
    assert medium["target_return"] == pytest.approx(best["return_mean"] / 3)
    assert (tmp_path / "medium_replay.npz").is_file()
    for p in [*(tmp_path / "snapshots").glob("step*.pt"), tmp_path / "final.pt"]:
        p.unlink()
    with pytest.raises(PeblError, match="no actor from step 450 on"):
        sac_online.select_expert(tmp_path, cfg, progress=False)


def test_make_data_summary_sets_the_data_beside_d4rls_average(tmp_path):
    """--summary writes the data set's record with D4RL's -v2 average of the same name and
    rebuilds the folder's table; a --summary that is not a .json file is refused first."""
    from pebl.cli import main
    from pebl.envs.scores import D4RL_V2_DATASET_RETURNS, normalized_score

    out, record = tmp_path / "d.hdf5", tmp_path / "sets" / "hopper-random.json"
    args = ["make-data", "--env", "mujoco:hopper-random", "--steps", "1500", "--out", str(out)]
    assert main([*args, "--summary", str(tmp_path / "r.txt")]) == 2
    assert not out.exists()
    assert main([*args, "--summary", str(record)]) == 0
    r = json.loads(record.read_text())
    assert r["dataset"] == "hopper-random" and r["command"] and r["size"] <= 1500
    assert r["d4rl_v2_episode_return_mean"] == D4RL_V2_DATASET_RETURNS["hopper-random"]
    assert r["d4rl_v2_normalized_score"] == pytest.approx(normalized_score("hopper", 18.4))
    table = (record.parent / "summary.md").read_text()
    row = next(line for line in table.splitlines() if line.startswith("| hopper-random"))
    assert f"{r['episode_return_mean']:.1f}" in row and "18.4" in row
    # the data's own discounted returns to go, what pessimism.md sets a value estimate beside
    from pebl.data import load_dataset

    data = load_dataset(out)
    assert r["return_to_go_gamma"] == 0.99
    assert r["return_to_go_max"] >= r["return_to_go_mean"] > 0  # hopper's reward is > 0
    assert f"{r['return_to_go_mean']:.1f} / {r['return_to_go_max']:.1f} |" in row
    record.write_text(json.dumps({k: v for k, v in r.items() if "return_to_go" not in k}))
    from pebl.collect.datasets import add_return_to_go

    assert add_return_to_go(record)["return_to_go_mean"] == r["return_to_go_mean"]
    again = json.loads(record.read_text())
    assert again["return_to_go_added_by"] and again["size"] == len(data) == r["size"]


def test_discounted_returns_to_go_restart_at_terminals_and_timeouts():
    """Each transition's discounted return to its episode's end, against a loop over the
    rows: episodes end at a terminal or a timeout, and the last one with the data."""
    from pebl.collect.locomotion import discounted_returns_to_go

    rng = np.random.default_rng(0)
    rewards = rng.normal(size=3000)
    ends = rng.random(3000) < 0.01
    ends[-1] = False  # the data stops inside an episode
    expected, acc = np.zeros(3000), 0.0
    for i in range(2999, -1, -1):
        acc = rewards[i] + (0.0 if ends[i] else 0.99 * acc)
        expected[i] = acc
    got = discounted_returns_to_go(rewards, ends, 0.99)
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-9)
    tiny = discounted_returns_to_go(np.array([1.0, 2, 3, 4]), np.array([0, 1, 0, 0], bool), 0.5)
    np.testing.assert_allclose(tiny, [2.0, 2.0, 5.0, 4.0])
    # one 20 000-step episode (a MinAtar stream has no ends): exact far past 1 000 steps
    long = discounted_returns_to_go(np.ones(20_000), np.zeros(20_000, bool), 0.99)
    np.testing.assert_allclose(long, (1 - 0.99 ** np.arange(20_000, 0, -1)) / 0.01, rtol=1e-12)


def test_medium_replay_regenerates_from_the_committed_log_prefix(tmp_path):
    """medium_replay.npz (the log's prefix to the medium step, the seeds and the logged
    returns) regenerates medium-replay without the run's whole action log, checked against
    the returns training logged."""
    from pebl.collect.locomotion import generate_locomotion
    from pebl.collect.sac_online import save_policy, write_medium_replay_log
    from pebl.nets.policies import SquashedGaussianActor

    train_online_sac(TINY, tmp_path, progress=False)
    actor = SquashedGaussianActor(11, 3, (16, 16), "relu")
    save_policy(tmp_path / "medium.pt", actor.state_dict(), TINY, {"step": 600})
    (tmp_path / "medium.json").write_text(json.dumps({"step": 600}))
    full = generate_locomotion("hopper-medium-replay", 0, tmp_path, progress=False)
    log = write_medium_replay_log(tmp_path)
    (tmp_path / "trajectory.npz").unlink()
    again = generate_locomotion("hopper-medium-replay", 0, tmp_path, progress=False)
    assert torch.equal(full.observations, again.observations)
    assert torch.equal(full.actions, again.actions) and torch.equal(full.rewards, again.rewards)
    with np.load(log) as saved:
        arrays = dict(saved)
    assert len(arrays["actions"]) == 600
    arrays["episode_returns"] = arrays["episode_returns"] + 1.0  # another build's dynamics
    np.savez(log, **arrays)
    with pytest.raises(PeblError, match="do not score what training logged"):
        generate_locomotion("hopper-medium-replay", 0, tmp_path, progress=False)


def test_a_long_log_prefix_is_committed_in_parts(tmp_path, monkeypatch):
    """A log prefix whose actions pass LOG_PART_BYTES goes to part files (each under the
    limit) beside medium_replay.npz; medium-replay regenerates from them exactly, a missing
    part is a one-line error, and a shorter rewrite leaves no stale part behind."""
    from pebl.collect.locomotion import generate_locomotion
    from pebl.collect.sac_online import read_action_log, save_policy, write_medium_replay_log
    from pebl.nets.policies import SquashedGaussianActor

    train_online_sac(TINY, tmp_path, progress=False)
    actor = SquashedGaussianActor(11, 3, (16, 16), "relu")
    save_policy(tmp_path / "medium.pt", actor.state_dict(), TINY, {"step": 600})
    (tmp_path / "medium.json").write_text(json.dumps({"step": 600}))
    full = generate_locomotion("hopper-medium-replay", 0, tmp_path, progress=False)
    with np.load(tmp_path / "trajectory.npz") as log:
        expected = log["actions"][:600]
    monkeypatch.setattr(sac_online, "LOG_PART_BYTES", 1200)  # 100 actions of 3 floats a part
    log = write_medium_replay_log(tmp_path)
    parts = sorted(tmp_path.glob("medium_replay.part*.npz"))
    assert [p.name for p in parts] == [f"medium_replay.part{i:02d}.npz" for i in range(6)]
    with np.load(log) as header:
        assert "actions" not in header.files and int(header["action_parts"]) == 6
    assert np.array_equal(read_action_log(log)[0], expected)
    (tmp_path / "trajectory.npz").rename(tmp_path / "kept.npz")
    again = generate_locomotion("hopper-medium-replay", 0, tmp_path, progress=False)
    assert torch.equal(full.observations, again.observations)
    assert torch.equal(full.actions, again.actions) and torch.equal(full.rewards, again.rewards)
    parts[2].unlink()
    with pytest.raises(PeblError, match=r"medium_replay.part02.npz: part 3 of 6 of the action"):
        generate_locomotion("hopper-medium-replay", 0, tmp_path, progress=False)
    (tmp_path / "kept.npz").rename(tmp_path / "trajectory.npz")
    monkeypatch.setattr(sac_online, "LOG_PART_BYTES", 3600)  # 300 actions a part: two parts
    write_medium_replay_log(tmp_path)
    assert len(list(tmp_path.glob("medium_replay.part*.npz"))) == 2
    assert np.array_equal(read_action_log(log)[0], expected)


def test_a_long_run_log_is_written_in_parts_and_resumes_from_them(tmp_path, monkeypatch):
    """A run's action log longer than LOG_PART_BYTES is written as trajectory.npz plus part
    files (each under the limit, so the whole log can be committed); a run killed and resumed
    from them ends bit for bit as a straight run, and a later checkpoint leaves the full parts
    it already wrote untouched."""
    from pebl.collect.sac_online import read_action_log

    monkeypatch.setattr(sac_online, "LOG_PART_BYTES", 1200)  # 100 actions of 3 floats a part
    straight = train_online_sac(TINY, tmp_path / "a", progress=False)
    run = tmp_path / "b"
    step = _kill_at_evaluation(TINY, run, monkeypatch, 600)
    parts = sorted(run.glob("trajectory.part*.npz"))
    assert len(parts) == -(-step // 100) and all(p.stat().st_size < 4096 for p in parts)
    first = parts[0].stat().st_mtime_ns
    resumed = train_online_sac(TINY, run, progress=False)
    assert parts[0].stat().st_mtime_ns == first  # a full part is not written again
    a, b = load_torch(straight), load_torch(resumed)
    for key in a["actor"]:
        assert torch.equal(a["actor"][key], b["actor"][key]), key
    (la, xa), (lb, xb) = (read_action_log(tmp_path / d / "trajectory.npz") for d in "ab")
    assert np.array_equal(la, lb) and len(la) == TINY.total_steps
    assert np.array_equal(xa["seeds"], xb["seeds"]) and xa["reward_sum"] == xb["reward_sum"]
    (run / "trajectory.part03.npz").unlink()
    (run / "expert.pt").unlink()  # a run not yet finished reads its log again
    with pytest.raises(PeblError, match="part 4 of 9 of the action log trajectory.npz"):
        train_online_sac(TINY, run, progress=False)


def _killed_late(tmp_path, monkeypatch, run):
    """A TINY run killed at its last evaluation (step 900), its checkpoint at the first
    episode end from step 600 on; then its action log is lost, as with the machine."""
    step = _kill_at_evaluation(TINY_WIDE, run, monkeypatch, 900)
    (run / "trajectory.npz").unlink()
    return step


def test_a_run_without_its_action_log_ends_at_its_checkpoint(tmp_path, monkeypatch, capsys):
    """--end-at-checkpoint: the expert is chosen among the candidates up to the checkpoint
    (its actor the final one), expert.json says where the run ended, and medium-replay's log
    prefix, regenerated by rerunning the start, is the straight run's own."""
    from pebl.cli import main
    from pebl.collect.locomotion import generate_locomotion

    monkeypatch.setattr(sac_online, "CANDIDATES_FROM", 0.5)
    monkeypatch.setattr(sac_online, "SELECT_EPISODES", 2)
    train_online_sac(TINY_WIDE, tmp_path / "straight", progress=False)
    run = tmp_path / "lost"
    ended = _killed_late(tmp_path, monkeypatch, run)
    assert 600 <= ended < 900
    with pytest.raises(PeblError, match="--end-at-checkpoint ends it where it is"):
        train_online_sac(TINY_WIDE, run, progress=False)
    expert = sac_online.end_at_checkpoint(TINY_WIDE, run, progress=False)
    report = json.loads((run / "expert.json").read_text())
    assert report["ended_at_step"] == ended and report["planned_steps"] == 900
    assert f"ended at its checkpoint at step {ended} of 900" in report["protocol"]
    assert [row["step"] for row in report["candidates"]] == [600, ended]
    assert expert.is_file() and sac_online.load_actor(run / "final.pt")[1]["step"] == ended
    assert json.loads((run / "medium.json").read_text())["step"] == 300
    with np.load(tmp_path / "straight" / "trajectory.npz") as log:
        straight_actions = log["actions"][:300]
    with np.load(run / "medium_replay.npz") as log:
        assert np.array_equal(log["actions"], straight_actions)
    assert not (run / "recovery").exists()  # the rerun's scratch directory is gone
    data = generate_locomotion("hopper-medium-replay", 0, run, progress=False)
    assert len(data) > 0
    rows = (run / "metrics.csv").read_text().splitlines()[1:]
    assert int(rows[-1].split(",")[0]) <= ended  # the log cut back to where the run ended
    # an ended run is finished, with or without the flag; no checkpoint is a one-line error
    assert train_online_sac(TINY_WIDE, run, progress=False) == expert
    assert sac_online.end_at_checkpoint(TINY_WIDE, run, progress=False) == expert
    args = ["train-expert", "--env", "mujoco:hopper", "--steps", "900", "--no-progress"]
    assert main([*args, "--run-dir", str(tmp_path / "empty"), "--end-at-checkpoint"]) == 2
    assert "holds no checkpoint (state.pt)" in capsys.readouterr().err


def test_a_rerun_that_scores_other_episodes_is_refused(tmp_path, monkeypatch):
    """The regenerated log prefix is checked against the run's logged episode returns: a
    mismatch (another machine or build) is a one-line error, and no medium_replay.npz."""
    from pebl.io import save_torch

    monkeypatch.setattr(sac_online, "CANDIDATES_FROM", 0.5)
    monkeypatch.setattr(sac_online, "SELECT_EPISODES", 2)
    run = tmp_path / "lost"
    _killed_late(tmp_path, monkeypatch, run)
    state = load_torch(run / "state.pt")
    returns = json.loads(state["episode_returns_json"])
    state["episode_returns_json"] = json.dumps([returns[0] + 1.0, *returns[1:]])
    save_torch(run / "state.pt", state)
    with pytest.raises(PeblError, match="scores episode 0 .* the action log cannot be recovered"):
        sac_online.end_at_checkpoint(TINY_WIDE, run, progress=False)
    assert not (run / "medium_replay.npz").exists() and not (run / "expert.pt").exists()


def test_a_rerun_stops_at_its_first_episode_that_differs(tmp_path, monkeypatch):
    """The rerun checks each episode as it ends: one whose first logged return differs stops
    before any evaluation (step 300), not at the medium step, and leaves no folder behind."""
    run = tmp_path / "lost"
    _killed_late(tmp_path, monkeypatch, run)
    logged = json.loads(load_torch(run / "state.pt")["episode_returns_json"])
    evaluations = []
    real_evaluate = sac_online.evaluate_policy
    monkeypatch.setattr(
        sac_online,
        "evaluate_policy",
        lambda *a, **k: evaluations.append(k.get("seed")) or real_evaluate(*a, **k),
    )
    with pytest.raises(PeblError, match="scores episode 0 "):
        sac_online.recover_action_prefix(
            run, TINY_WIDE, 900, [logged[0] + 1.0, *logged[1:]], progress=False
        )
    assert evaluations == [] and not (run / "recovery").exists()


def test_a_checkpoint_before_the_candidates_cannot_end_the_run(tmp_path, monkeypatch):
    run = tmp_path / "lost"
    ended = _killed_late(tmp_path, monkeypatch, run)
    monkeypatch.setattr(sac_online, "CANDIDATES_FROM", 0.99)  # candidates from step 891 on
    with pytest.raises(PeblError, match=f"checkpoint \\(step {ended}\\) is before the expert"):
        sac_online.end_at_checkpoint(TINY_WIDE, run, progress=False)
    assert not (run / "final.pt").exists()


def test_a_rerun_ending_with_another_actor_than_the_medium_snapshot_is_refused(
    tmp_path, monkeypatch
):
    """Beside the episode returns, the rerun's actor at the medium step must be medium.pt's;
    a refused rerun's folder is removed, so that a retry starts afresh."""
    from pebl.collect.sac_online import save_policy
    from pebl.nets.policies import SquashedGaussianActor

    run = tmp_path / "lost"
    _killed_late(tmp_path, monkeypatch, run)
    torch.manual_seed(123)
    other = SquashedGaussianActor(11, 3, (16, 16), "relu")
    save_policy(run / "medium.pt", other.state_dict(), TINY_WIDE, {"step": 300})
    logged = json.loads(load_torch(run / "state.pt")["episode_returns_json"])
    with pytest.raises(PeblError, match="with another actor than medium.pt"):
        sac_online.recover_action_prefix(run, TINY_WIDE, 300, logged, progress=False)
    assert not (run / "recovery").exists()


def test_medium_replay_without_any_action_log_reruns_the_start_from_the_checkpoint(
    tmp_path, monkeypatch
):
    """A checkout without either log (a run whose logs were not committed): medium-replay then
    rebuilds the prefix by rerunning the run's start with the configuration and speed options
    its checkpoint and history record, and replays the same transitions as from the log."""
    from pebl.collect.locomotion import generate_locomotion

    monkeypatch.setattr(sac_online, "CANDIDATES_FROM", 0.5)
    monkeypatch.setattr(sac_online, "SELECT_EPISODES", 2)
    train_online_sac(TINY_WIDE, tmp_path, progress=False)
    from_log = generate_locomotion("hopper-medium-replay", 0, tmp_path, progress=False)
    for name in ("trajectory.npz", "medium_replay.npz"):
        (tmp_path / name).unlink(missing_ok=True)
    rebuilt = generate_locomotion("hopper-medium-replay", 0, tmp_path, progress=False)
    assert (tmp_path / "medium_replay.npz").is_file()
    assert not (tmp_path / "recovery").exists()
    assert torch.equal(from_log.observations, rebuilt.observations)
    assert torch.equal(from_log.actions, rebuilt.actions)
    (tmp_path / "medium_replay.npz").unlink()
    (tmp_path / "state.pt").unlink()
    with pytest.raises(PeblError, match="no medium_replay.npz, trajectory.npz or state.pt"):
        generate_locomotion("hopper-medium-replay", 0, tmp_path, progress=False)


def test_a_run_killed_between_its_log_and_its_checkpoint_resumes_bit_for_bit(tmp_path, monkeypatch):
    """The action log is written before ``state.pt``: a kill in between leaves a log that runs
    ahead of the checkpoint; the resume cuts it back to the checkpoint's step and ends as a
    straight run does."""
    straight = train_online_sac(TINY, tmp_path / "a", progress=False)
    run, real_save, calls = tmp_path / "b", sac_online.save_torch, []

    def die_on_second_state(path, obj):
        if path.name == "state.pt":
            calls.append(obj["step"])
            if len(calls) == 2:
                raise KeyboardInterrupt  # the log of this checkpoint is already written
        return real_save(path, obj)

    monkeypatch.setattr(sac_online, "save_torch", die_on_second_state)
    with pytest.raises(KeyboardInterrupt):
        train_online_sac(TINY, run, progress=False)
    monkeypatch.setattr(sac_online, "save_torch", real_save)
    ahead, _ = sac_online.read_action_log(run / "trajectory.npz")
    assert len(ahead) == calls[1] > int(load_torch(run / "state.pt")["step"]) == calls[0]
    resumed = train_online_sac(TINY, run, progress=False)
    a, b = load_torch(straight), load_torch(resumed)
    for key in a["actor"]:
        assert torch.equal(a["actor"][key], b["actor"][key]), key
    la, lb = np.load(tmp_path / "a" / "trajectory.npz"), np.load(run / "trajectory.npz")
    for key in ("actions", "seeds", "reward_sum"):
        assert np.array_equal(la[key], lb[key]), key
