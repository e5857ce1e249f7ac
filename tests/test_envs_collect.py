import numpy as np
import pytest
import torch

from pebl.envs import make_env
from pebl.envs.minatar import MinAtarEnv


@pytest.mark.parametrize("game,channels", [("breakout", 4), ("space_invaders", 6)])
def test_minatar_env_api(game, channels):
    env = MinAtarEnv(game, max_episode_steps=5)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (channels, 10, 10) and obs.dtype == bool
    assert env.action_space.n == 6  # full action set
    for t in range(5):
        obs, r, term, trunc, _ = env.step(0)
        assert trunc == (t == 4 and not term)  # capped at 5 steps: truncated, not terminal
        if term:
            break


def test_env_reset_seed_is_deterministic():
    a, b = make_env("minatar:breakout"), make_env("minatar:breakout")
    rng = np.random.default_rng(0)
    actions = rng.integers(0, 6, 200)
    oa, _ = a.reset(seed=11)
    ob, _ = b.reset(seed=11)
    for act in actions:
        oa, ra, ta, *_ = a.step(act)
        ob, rb, tb, *_ = b.step(act)
        assert np.array_equal(oa, ob) and ra == rb and ta == tb
        if ta:
            break


def test_epsilon_greedy_stream_deterministic_and_consistent(tiny_expert_file):
    from pebl.collect.dqn_expert import load_expert
    from pebl.collect.epsilon_greedy import generate_epsilon_greedy

    net, meta = load_expert(tiny_expert_file)
    assert meta["game"] == "breakout"
    a = generate_epsilon_greedy(net, "breakout", 0.3, steps=500, seed=5)
    b = generate_epsilon_greedy(net, "breakout", 0.3, steps=500, seed=5)
    c = generate_epsilon_greedy(net, "breakout", 0.3, steps=500, seed=6)
    assert torch.equal(a.actions, b.actions) and torch.equal(a.observations, b.observations)
    assert not torch.equal(a.actions, c.actions)
    # continuity: the next observation is the next step's observation unless an episode ended
    cont = ~(a.terminals | a.timeouts)[:-1]
    assert torch.equal(a.next_observations[:-1][cont], a.observations[1:][cont])
    assert a.terminals.any()
    assert a.attrs["epsilon"] == 0.3 and a.attrs["seed"] == 5


def test_epsilon_zero_is_greedy_and_one_is_uniform(tiny_expert_file):
    from pebl.collect.dqn_expert import load_expert
    from pebl.collect.epsilon_greedy import generate_epsilon_greedy

    net, _ = load_expert(tiny_expert_file)
    greedy = generate_epsilon_greedy(net, "breakout", 0.0, steps=300, seed=1)
    with torch.no_grad():
        expert_actions = net(greedy.observations).argmax(-1)
    assert torch.equal(greedy.actions, expert_actions)
    uniform = generate_epsilon_greedy(net, "breakout", 1.0, steps=3000, seed=1)
    counts = torch.bincount(uniform.actions, minlength=6).float() / 3000
    assert (counts - 1 / 6).abs().max() < 0.03


def test_evaluation_overestimation_is_estimate_minus_discounted_return():
    import gymnasium as gym

    from pebl.algos.base import Algorithm, ValueEstimate
    from pebl.evaluate import evaluate

    class ThreeSteps(gym.Env):
        observation_space = gym.spaces.Box(0, 1, (1,))
        action_space = gym.spaces.Discrete(2)

        def reset(self, *, seed=None, options=None):
            self.t = 0
            return np.zeros(1, dtype=np.float32), {}

        def step(self, action):
            self.t += 1
            return np.zeros(1, dtype=np.float32), 1.0, self.t == 3, False, {}

    class Const(Algorithm):
        def act(self, obs, deterministic=True):
            return torch.zeros(len(obs), dtype=torch.long)

        def value(self, obs, action):
            return ValueEstimate(
                mean=torch.full((len(obs),), 5.0),
                std=torch.ones(len(obs)),
                lower=torch.full((len(obs),), 4.0),
            )

    res = evaluate(Const(), ThreeSteps, episodes=4, seed=0, num_envs=3, gamma=0.5)
    s = res.summary()
    g0 = 1 + 0.5 + 0.25
    assert s["return_mean"] == 3.0 and s["episodes"] == 4
    assert s["overestimation"]["mean"] == pytest.approx(5.0 - g0)
    assert s["overestimation"]["lower_bound"] == pytest.approx(4.0 - g0)
    assert s["overestimation"]["mean_stderr"] == 0.0  # every episode the same


def test_overestimation_stderr_is_over_the_episodes():
    """The standard error of the over-estimation: the sample standard deviation of the
    episodes' (estimate - G0) over the square root of their number."""
    from pebl.evaluate import EvalResult

    res = EvalResult([1.0, 2.0, 4.0], [1, 1, 1], [1.0, 2.0, 4.0], [False] * 3, [3.0, 3.0, 3.0])
    over = res.summary()["overestimation"]
    gaps = np.array([2.0, 1.0, -1.0])
    assert over["mean"] == pytest.approx(2 / 3)
    assert over["mean_stderr"] == pytest.approx(gaps.std(ddof=1) / np.sqrt(3))
    one = EvalResult([1.0], [1], [1.0], [False], [3.0]).summary()["overestimation"]
    assert one["mean_stderr"] is None


# --------------------------------------------------------------------------- the DQN expert
def _tiny_expert_config():
    from pebl.collect.dqn_expert import ExpertConfig

    return ExpertConfig(
        total_steps=300,
        buffer_size=500,
        learning_starts=100,
        batch_size=8,
        eval_every=300,
        eval_episodes=1,
        checkpoint_every=100,
        epsilon_decay_steps=200,
    )


@pytest.mark.parametrize(
    "key, value, message",
    [
        ("step", None, "must be integers"),
        ("step", "300", "must be integers"),
        ("step", 10**9, "do not fit"),
        ("pos", -1, "do not fit"),
        ("buf_obs", torch.zeros(3), "'buf_obs' missing or not torch.bool"),
        ("buf_act", torch.zeros(500), "'buf_act' missing or not torch.int64"),
        ("history_json", "{", "'history_json' missing or not JSON"),
        ("history_json", "3", "is not a list"),
        ("net", {"x": torch.zeros(1)}, "do not fit"),
        ("gen_state", torch.zeros(2), "random-stream state"),
        ("config_json", "{}", "another configuration"),
    ],
)
def test_expert_checkpoint_fields_are_checked_on_resume(tmp_path_factory, key, value, message):
    import shutil

    from pebl.collect.dqn_expert import train_expert
    from pebl.errors import PeblError

    base = tmp_path_factory.getbasetemp() / "tiny_dqn_expert"
    if not (base / "checkpoint.pt").exists():
        train_expert(_tiny_expert_config(), base, progress=False)
    run = tmp_path_factory.mktemp("expert_run")
    shutil.copy(base / "checkpoint.pt", run / "checkpoint.pt")
    ck = torch.load(run / "checkpoint.pt", weights_only=True)
    if value is None:
        ck.pop(key)
    else:
        ck[key] = value
    torch.save(ck, run / "checkpoint.pt")
    with pytest.raises(PeblError, match=message):
        train_expert(_tiny_expert_config(), run, progress=False)


@pytest.mark.parametrize(
    "change, message",
    [
        ({"obs_shape": "x"}, "malformed"),
        ({"n_actions": 10**6}, "malformed"),
        ({"state_dict": {"x": torch.zeros(1)}}, "do not fit"),
        ({"meta_json": "{"}, "do not fit"),
        ({"meta_json": "[1]"}, "not a JSON object"),
    ],
)
def test_crafted_expert_files_are_one_line_errors(tiny_expert_file, tmp_path, change, message):
    from pebl.collect.dqn_expert import load_expert
    from pebl.errors import PeblError

    blob = torch.load(tiny_expert_file, weights_only=True)
    torch.save({**blob, **change}, tmp_path / "expert.pt")
    with pytest.raises(PeblError, match=message):
        load_expert(tmp_path / "expert.pt")
