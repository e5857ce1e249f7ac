"""Off-policy evaluation by fitted-Q evaluation (pebl.ope, ``pebl ope``)."""

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from pebl.cli import main
from pebl.data import Transitions
from pebl.ope import (
    FQEConfig,
    TargetPolicy,
    estimate_value,
    fit_fqe,
    initial_state_rows,
    load_target,
    resampled_rows,
    rollout_returns,
    t975,
)

GAMMA = 0.9
LENGTH = 4  # chain length: episodes s_0 -> s_1 -> ... -> s_3 -> terminal
# Tiny and fast: 1500 steps of a 32-unit head take about a second on one thread.
TINY_FQE = FQEConfig(
    steps=1500,
    batch_size=64,
    learning_rate=3e-3,
    target_update_every=10,
    hidden=(32,),
    loss="mse",
    trace_every=0,
)


def chain_data(episodes: int, discrete: bool, seed: int = 0) -> Transitions:
    """A deterministic chain: the observation is the one-hot time step t of an episode of
    ``LENGTH`` steps (terminal after the last); any action moves on. The reward is the action:
    ``a`` in {0, 1} (discrete, taken uniformly at random) or ``a`` in [-1, 1] (continuous,
    uniform). So ``Q(s_t, a) = a + gamma V(s_{t+1})`` and a policy that always takes action c
    has the value ``c (1 - gamma^L) / (1 - gamma)`` at s_0, in closed form."""
    rng = np.random.default_rng(seed)
    n = episodes * LENGTH
    t = np.tile(np.arange(LENGTH), episodes)
    eye = np.eye(LENGTH + 1, dtype=np.float32)
    if discrete:
        actions = rng.integers(0, 2, n)
        rewards = actions.astype(np.float32)
    else:
        actions = rng.uniform(-1, 1, (n, 1)).astype(np.float32)
        rewards = actions[:, 0]
    return Transitions.from_numpy(
        observations=eye[t],
        next_observations=eye[t + 1],
        actions=actions,
        rewards=rewards,
        terminals=t == LENGTH - 1,
        timeouts=np.zeros(n, dtype=bool),
        attrs={"name": "chain"},
    )


def constant_policy(discrete: bool, value: float, epsilon: float = 0.0) -> TargetPolicy:
    def act(obs: torch.Tensor) -> torch.Tensor:
        if discrete:
            return torch.full((obs.shape[0],), int(value), dtype=torch.long)
        return torch.full((obs.shape[0], 1), float(value))

    return TargetPolicy(act, (LENGTH + 1,), 2 if discrete else 1, discrete, epsilon, "const")


def closed_form(per_step_reward: float) -> float:
    return per_step_reward * (1 - GAMMA**LENGTH) / (1 - GAMMA)


# --------------------------------------------------------------------------- FQE recovers truth
@pytest.mark.parametrize(("action", "epsilon"), [(1, 0.0), (0, 0.0), (1, 0.5)])
def test_discrete_fqe_recovers_the_closed_form_value_of_a_chain(action, epsilon):
    """Always-1 (value 3.439), always-0 (value 0) and 0.5-greedy around 1 (expected reward
    0.75 per step): FQE's estimate at s_0 matches the closed form."""
    data = chain_data(200, discrete=True)
    expected_reward = (1 - epsilon) * action + epsilon * 0.5
    fit = fit_fqe(
        constant_policy(True, action, epsilon),
        data,
        gamma=GAMMA,
        steps=1500,
        seed=0,
        config=TINY_FQE,
    )
    assert fit.episodes == 200 and len(fit.initial_values) == 200
    assert fit.estimate == pytest.approx(closed_form(expected_reward), abs=0.03)


@pytest.mark.parametrize("action", [0.5, -0.8])
def test_continuous_fqe_recovers_the_closed_form_value_of_a_chain(action):
    """Q(s, a) is an MLP on [s, a]: it has to interpolate the data's random actions at the
    policy's fixed one."""
    data = chain_data(200, discrete=False)
    fit = fit_fqe(
        constant_policy(False, action), data, gamma=GAMMA, steps=1500, seed=0, config=TINY_FQE
    )
    assert fit.estimate == pytest.approx(closed_form(action), abs=0.06)


def test_clamped_targets_keep_a_runaway_fit_in_the_value_range():
    """A fit that extrapolates far off the data's actions (a policy action of 50 where the data
    has [-1, 1]) and steps too far (lr 0.3) runs away; clamped to the data's value range,
    [-1, 1] / (1 - gamma), its estimate stays inside, and on a well-behaved fit the clamp
    changes nothing at all."""
    data = chain_data(200, discrete=False)
    wild = FQEConfig(**{**TINY_FQE.__dict__, "learning_rate": 0.3, "lr_schedule": "constant"})
    bound = 1.0 / (1.0 - GAMMA)
    free = fit_fqe(
        constant_policy(False, 50.0),
        data,
        GAMMA,
        1500,
        0,
        config=FQEConfig(**{**wild.__dict__, "value_range": False}),
    )
    held = fit_fqe(constant_policy(False, 50.0), data, GAMMA, 1500, 0, config=wild)
    assert abs(free.estimate) > bound
    assert -bound <= held.estimate <= bound
    calm = [
        fit_fqe(
            constant_policy(False, 0.5),
            data,
            GAMMA,
            300,
            0,
            config=FQEConfig(**{**TINY_FQE.__dict__, "value_range": clip}),
        ).estimate
        for clip in (True, False)
    ]
    assert calm[0] == calm[1]


def test_timeouts_bootstrap_and_terminals_do_not():
    """One state, reward 1 every step, episodes of 5 steps. Cut by timeouts the episodes do
    not end (the state has a future): ``Q = 1 + gamma Q = 1 / (1 - gamma) = 10``. Ended by
    terminals, a fifth of the transitions do not bootstrap: ``Q = 1 + 0.8 gamma Q = 3.571``."""
    n = 500
    last = np.arange(n) % 5 == 4
    common = dict(
        observations=np.ones((n, 1), np.float32),
        next_observations=np.ones((n, 1), np.float32),
        actions=np.zeros(n, dtype=np.int64),
        rewards=np.ones(n, np.float32),
    )
    cut = Transitions.from_numpy(**common, terminals=np.zeros(n, bool), timeouts=last)
    ended = Transitions.from_numpy(**common, terminals=last, timeouts=np.zeros(n, bool))
    assert torch.equal(initial_state_rows(cut), initial_state_rows(ended))
    assert len(initial_state_rows(cut)) == 100
    policy = TargetPolicy(lambda o: torch.zeros(o.shape[0], dtype=torch.long), (1,), 1, True)
    assert fit_fqe(policy, cut, GAMMA, 1500, 0, config=TINY_FQE).estimate == pytest.approx(
        10.0, abs=0.2
    )
    assert fit_fqe(policy, ended, GAMMA, 1500, 0, config=TINY_FQE).estimate == pytest.approx(
        1 / (1 - 0.8 * GAMMA), abs=0.1
    )


# --------------------------------------------------------------------------- data structure
def test_initial_states_are_row_0_after_ends_and_at_seams():
    obs = np.arange(8, dtype=np.float32).reshape(8, 1)
    nxt = obs + 1
    nxt[4] = 99.0  # row 5 does not continue row 4: a seam (a dropped timeout row)
    data = Transitions.from_numpy(
        observations=obs,
        next_observations=nxt,
        actions=np.zeros(8, dtype=np.int64),
        rewards=np.zeros(8, dtype=np.float32),
        terminals=np.array([0, 1, 0, 0, 0, 0, 0, 0], dtype=bool),
        timeouts=np.array([0, 0, 0, 1, 0, 0, 0, 0], dtype=bool),
    )
    # obs[i + 1] == nxt[i] everywhere but row 4 -> 5: the flags and the seam start episodes
    assert initial_state_rows(data).tolist() == [0, 2, 4, 5]


def test_resampled_rows_concatenates_the_picked_episodes():
    starts, lengths = torch.tensor([0, 3, 5]), torch.tensor([3, 2, 4])
    rows = resampled_rows(starts, lengths, torch.tensor([2, 0, 2]))
    assert rows.tolist() == [5, 6, 7, 8, 0, 1, 2, 5, 6, 7, 8]


# --------------------------------------------------------------------------- CI, seeds
def test_estimate_value_is_seeded_and_has_a_bootstrap_interval():
    data = chain_data(60, discrete=True, seed=1)
    policy = constant_policy(True, 1, 0.2)
    cfg = TINY_FQE
    a = estimate_value(policy, data, GAMMA, 150, seed=3, bootstrap=3, config=cfg)
    b = estimate_value(policy, data, GAMMA, 150, seed=3, bootstrap=3, config=cfg)
    c = estimate_value(policy, data, GAMMA, 150, seed=4, bootstrap=3, config=cfg)
    assert a.estimate == b.estimate and a.bootstrap_estimates == b.bootstrap_estimates
    assert a.estimate != c.estimate
    assert a.fits == 4 and len(a.bootstrap_estimates) == 3 and a.initial_states == 60
    sd = float(np.std(a.bootstrap_estimates, ddof=1))
    assert a.ci_high - a.estimate == pytest.approx(t975(2) * sd)
    assert a.ci_low < a.estimate < a.ci_high
    # the same seed gives the same numbers whatever ran before (no global RNG use)
    torch.manual_seed(12345)
    fit1 = fit_fqe(policy, data, GAMMA, 200, 7, config=cfg)
    torch.rand(10)
    fit2 = fit_fqe(policy, data, GAMMA, 200, 7, config=cfg)
    assert fit1.estimate == fit2.estimate
    assert np.array_equal(fit1.initial_values, fit2.initial_values)
    none = estimate_value(policy, data, GAMMA, 50, seed=0, bootstrap=0, config=cfg)
    assert none.fits == 1 and np.isnan(none.ci_low) and np.isnan(none.ci_high)


def test_t_quantile():
    assert t975(4) == 2.776 and t975(40) == pytest.approx(2.021075, abs=1e-4)


def test_epsilon_greedy_targets_and_expert_files(tiny_expert_file):
    target = load_target(tiny_expert_file, epsilon=0.3)
    obs = torch.rand(5, 4, 10, 10) < 0.2
    probs = target.probs(obs)
    assert probs.shape == (5, 6) and torch.allclose(probs.sum(1), torch.ones(5))
    assert probs.max(1).values.allclose(torch.full((5,), 0.7 + 0.05))
    with pytest.raises(Exception, match="epsilon"):
        constant_policy(False, 0.5, epsilon=0.1)


def test_rollouts_do_not_depend_on_the_number_of_environments(tiny_expert_file):
    from pebl.envs.minatar import make_minatar

    target = load_target(tiny_expert_file, epsilon=0.5)
    runs = [
        rollout_returns(
            target, lambda: make_minatar("breakout"), 5, seed=11, gamma=0.99, horizon=40, num_envs=k
        )
        for k in (1, 3)
    ]
    assert np.array_equal(runs[0], runs[1]) and runs[0].shape == (5,)


# --------------------------------------------------------------------------- the command
def ope_cli(*args):
    return main(["ope", *map(str, args), "--steps", "20", "--bootstrap", "2", "--quiet"])


@pytest.mark.parametrize("kind,algo", [("discrete", "ddqn"), ("continuous", "sac")])
def test_cli_prints_and_writes_the_estimate(
    no_env_runs, vector_dataset_files, tmp_path, capsys, kind, algo
):
    out = tmp_path / "sub" / "ope.json"
    code = ope_cli(
        no_env_runs[algo] / "policy.pt",
        "--dataset",
        vector_dataset_files[kind],
        "--seed",
        5,
        "--gamma",
        0.95,
        "--out",
        out,
    )
    assert code == 0
    printed = json.loads(capsys.readouterr().out)
    written = json.loads(out.read_text())
    for key in ("versions", "machine", "command", "seconds"):
        written.pop(key), printed.pop(key)
    assert printed == written
    assert written["ci95"][0] <= written["estimate"] <= written["ci95"][1]
    assert written["fits"] == 3 and len(written["bootstrap_estimates"]) == 2
    assert written["initial_states"] > 1 and written["transitions"] == 400
    assert written["settings"]["gamma"] == 0.95 and written["settings"]["steps"] == 20
    assert written["seed"] == 5 and written["policy"]["discrete"] == (kind == "discrete")
    # reproducible: the same command gives the same numbers
    assert (
        ope_cli(
            no_env_runs[algo] / "policy.pt",
            "--dataset",
            vector_dataset_files[kind],
            "--seed",
            5,
            "--gamma",
            0.95,
        )
        == 0
    )
    again = json.loads(capsys.readouterr().out)
    assert again["estimate"] == written["estimate"]
    assert again["bootstrap_estimates"] == written["bootstrap_estimates"]


def test_cli_bad_input_is_one_line_and_writes_nothing(
    no_env_runs, vector_dataset_files, tiny_dataset_file, tmp_path, capsys
):
    out = tmp_path / "ope.json"
    ddqn, sac = no_env_runs["ddqn"] / "policy.pt", no_env_runs["sac"] / "policy.pt"
    cases = [
        ((tmp_path / "missing.pt", "--dataset", vector_dataset_files["discrete"]), "no such file"),
        ((ddqn, "--dataset", tmp_path / "missing.hdf5"), "missing.hdf5"),
        ((ddqn, "--dataset", tiny_dataset_file), "observations"),  # [5] vs [4, 10, 10]
        ((ddqn, "--dataset", vector_dataset_files["continuous"]), "continuous"),
        ((sac, "--dataset", vector_dataset_files["discrete"]), "discrete"),
        ((sac, "--dataset", vector_dataset_files["continuous"], "--epsilon", 0.1), "epsilon"),
        ((ddqn, "--dataset", vector_dataset_files["discrete"], "--gamma", 1.0), "gamma"),
        ((ddqn, "--dataset", vector_dataset_files["discrete"], "--out", tmp_path), "directory"),
    ]
    for args, expect in cases:
        target = out if "--out" not in args else None
        extra = ("--out", target) if target else ()
        assert ope_cli(*args, *extra) == 2, args
        err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
        assert len(err) == 1 and err[0].startswith("pebl: error:") and expect in err[0], err
        assert not out.exists()
    # and from the shell: one line on stderr, exit 2
    proc = subprocess.run(
        [sys.executable, "-m", "pebl.cli", "ope", str(ddqn), "--dataset", str(tiny_dataset_file)],
        capture_output=True,
        text=True,
    )
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode == 2 and len(lines) == 1 and lines[0].startswith("pebl: error:")


def test_validation_writes_its_report_and_figure(tmp_path):
    from pebl.experiments.ope_validation import validate

    report = validate(
        tmp_path,
        steps=10,
        bootstrap=2,
        seed=0,
        progress=False,
        settings={
            "data_steps": 400,
            "episodes": 3,
            "epsilons": (0.0, 1.0),
            "bc_steps": 3,
            "horizon": 30,
        },
    )
    assert (tmp_path / "estimate_vs_truth.png").stat().st_size > 1000
    written = json.loads((tmp_path / "validation.json").read_text())
    assert written["summary"] == report["summary"] and written["summary"]["policies"] == 3
    for row in written["policies"]:
        assert {"estimate", "ci95", "true_value", "true_value_se", "fits"} <= set(row)
    assert {"versions", "machine", "command", "seconds", "scale"} <= set(written)
