"""Off-policy evaluation by fitted-Q evaluation (FQE; Le, Voloshin & Yue 2019).

``pebl ope POLICY --dataset D`` estimates what a policy would earn, from logged data alone:
the expected discounted return ``J(pi) = E_{s0 ~ d0}[V^pi(s0)]`` at the data's initial states,
with a bootstrap confidence interval. No simulator is needed.

What FQE computes
-----------------
For a fixed target policy ``pi`` the action value ``Q^pi`` is the fixed point of the Bellman
evaluation operator

    (T^pi Q)(s, a) = E[ r + gamma (1 - d) sum_a' pi(a'|s') Q(s', a') | s, a ],

where ``d`` is 1 on true terminal transitions (``terminals``) and 0 otherwise. A ``timeout``
is not terminal: the episode was cut, the state still has a future, so it bootstraps. FQE
approximates the iteration ``Q_{k+1} = T^pi Q_k`` by regression on the data set
``{(s_i, a_i, r_i, s'_i, d_i)}``: with the previous iterate ``Q_k`` frozen as a target network,

    y_i     = r_i + gamma (1 - d_i) V_k(s'_i),
    V_k(s') = sum_a' pi(a'|s') Q_k(s', a')       (discrete actions; for a deterministic policy
                                                  the one-hot pi gives Q_k(s', pi(s')))
    V_k(s') = Q_k(s', pi(s'))                    (continuous actions, deterministic pi)
    Q_{k+1} = argmin_Q  mean_i  loss(Q(s_i, a_i) - y_i)         (Huber, delta 1, or squared)

Unlike Q-learning there is no max: the backup follows ``pi``, so FQE is policy *evaluation*
and each iterate is a regression onto fixed targets (Le et al.'s "Fitted Q Evaluation"). The
regression is not solved to convergence per iterate; as in DQN, Adam takes
``target_update_every`` minibatch steps on ``Q`` and then copies ``Q`` into the target
network (``Q_k <- Q``), so ``steps / target_update_every`` Bellman iterations are made.
Minibatches are drawn uniformly with replacement by indexing the data tensors with seeded
``torch.randint`` indices. ``pi(.|s')`` at every next state and ``pi(s0)`` at the initial states
are computed once before training (the policy is fixed), so the target policy costs nothing
per step.

The estimate is the mean over the data's initial states of ``V(s0) = sum_a pi(a|s0) Q(s0, a)``
(continuous: ``Q(s0, pi(s0))``), which is the discounted return ``G0 = sum_t gamma^t r_t``
that ``pebl evaluate`` measures at ``s0`` (pebl.evaluate). The initial states are row 0, every
row after a terminal or a timeout, and every row whose observation is not its predecessor's
``next_observation`` (a seam: an episode boundary whose timeout row a D4RL loader dropped).

Networks are pebl's own pieces (pebl.nets): discrete actions use ``QNetwork`` (``make_torso``:
the MinAtar conv torso for ``[C, 10, 10]`` grids, the MLP torso for vectors, then an MLP to one
output per action); continuous actions an MLP on ``[features(s), a] -> 1`` (the same torso for
images, the flattened observation otherwise). Everything is seeded: network initialisation
under a forked global RNG, sampling from its own ``torch.Generator``, so the same seed gives
the same numbers on the CPU.

Confidence interval
-------------------
The interval is an episode bootstrap: ``bootstrap`` extra fits (default 5), fit ``k`` on a
resample of the data's *episodes* (drawn with replacement, as many as the data has), its
estimate the mean over the resampled episodes' initial states. Episodes, not transitions,
are resampled because transitions within an episode are dependent, and because an episode
carries its initial state with it, so one resample varies both sources of error at once:
the Q-function fitted from finitely many transitions (and the optimiser's seed) and the
average over finitely many initial states. Resampling only the initial states around one fit
(the cheaper alternative) would ignore the first source, which dominates when the policy
differs from the data's behaviour. The point estimate is the fit on the full data set; the
interval is the normal-approximation bootstrap interval

    estimate +- t_{0.975, K-1} * sd(bootstrap estimates),

with Student's t quantile because a standard deviation from K = 5 fits is itself noisy (with
K = 5 the quantile is 2.776 instead of 1.96); a percentile interval would need far more fits
than the time budget allows. ``K + 1`` fits are made in all (reported as ``fits``).

Defaults and where they come from
---------------------------------
The defaults are sized so that ``pebl ope`` on a 50 000-transition MinAtar data set takes
2-3 minutes on one CPU thread: 6 fits (1 + ``bootstrap=5``) of 5 000 steps at batch 128 with
the conv torso, about 4.5 ms per step (22 s per fit, 135 s in all) on the project's 2-core
machine while it was shared with other jobs. Within that budget the binding constraint is
how far values propagate: each Bellman iteration carries reward information one step back,
and with gamma = 0.99 the value of an expert's long Breakout episodes needs a few hundred.
Hence

- ``steps=5000``, ``target_update_every=10`` (500 Bellman iterations): copies far more
  often than DQN's 1000 steps; it was stable in these runs (the backup has no max);
- ``learning_rate=3e-3`` with a half-cosine decay to 0 (``lr_schedule="cosine"``): the large
  step lets each iterate's regression keep up with its moving target; the decay removes most
  of the step-to-step noise of the final iterate, which is the one that is reported;
- ``batch_size=128``, ``hidden=(128,)`` (after the conv torso's 1024 features).

These were chosen on a *tuning* data set (Breakout, behaviour epsilon 0.5, 50 000 steps,
seed 1), not the validation one (seed 2024; results/ope/README.md), for the committed expert
acted greedily (true discounted value 7.06). There, lr 1e-3 with a copy every 10 steps
reached 4.0 in 4 000 steps and was still climbing, and 6.97 in 20 000 steps; the defaults
reach 7.07 in 5 000 (and 4.95, 1.76, 0.50 at epsilon 0.1, 0.5, 1 against 5.09, 1.46, 0.38).
DQN-like settings (lr 1e-3, a copy every 50 steps) reached 4.1 in 4 000 steps on another
data set (epsilon 0.2). Slow propagation biases FQE *down* for policies with long
returns, so a too-small ``--steps`` shows up as values that still rise along the fit's
trace (``trace_full_data_fit``: ``(step, estimate, mean loss)`` every 500 steps).

- Huber loss (delta 1), gradient-norm clip 10, gamma 0.99: as pebl's DDQN (pebl.algos.ddqn).
  Only the squared loss (``--loss mse``) regresses onto the conditional mean that ``T^pi``
  is, so Huber's fixed point is not exactly ``Q^pi`` where targets are noisy and skewed (a
  transition on which the ball may or may not be lost). On Breakout the choice matters for
  the greedy expert: Huber read 1.5-1.7 higher than MSE, and which one was closer to the
  truth depended on the data set (results/ope/README.md, "Sensitivity"). Huber is the
  default because it was the closer one on the tuning data; the validation ran with it only.
- ``value_range=True``: each target ``y``, and each value ``Q(s0, pi(s0))`` the estimate
  averages, is clamped to ``[min(0, r_min), max(0, r_max)] / (1 - gamma)`` (the data's reward
  range): every discounted return, and so ``Q^pi`` on the data, lies there, so the clamp never
  moves the fixed point and changes nothing while the fit behaves (the Breakout validation,
  made before the clamp existed, has every estimate and every traced value between 0.47 and
  6.6, far inside its range [0, 100]). It stops a divergent fit
  from running away: on maze2d (rewards in [0, 1], so values in [0, 100]) an unclamped fit
  for a policy that leaves the data's actions read -1 201 against a true 19.3
  (results/ope/maze2d/).
- ``bootstrap=5``: the smallest ensemble whose t quantile (2.776) is not dominated by the
  noise of the standard deviation itself (K = 3: 4.303, K = 2: 12.706).

Target policies
---------------
A target is anything :func:`as_target` accepts: a :class:`pebl.policy.Policy` (``pebl
load_policy``), a :class:`TargetPolicy`, or a file via :func:`load_target` (a policy file or
a committed MinAtar expert, ``src/pebl/assets/experts/*.pt``). A discrete target may be
epsilon-greedy: ``pi(a|s) = (1 - eps) 1[a = greedy(s)] + eps / |A|``, the policy a
``pebl make-data --epsilon`` data set was collected with.

Validation
----------
``python -m pebl.experiments.ope_validation`` checks FQE against the simulator on MinAtar
(``pebl.experiments.ope_validation``; results/ope/README.md).
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from pebl.arguments import bootstrap_count, fraction, positive_int
from pebl.data import Transitions
from pebl.errors import PeblError
from pebl.nets.qnets import QNetwork, mlp
from pebl.nets.torso import is_image_shape, make_torso

DEFAULT_STEPS = 5000
DEFAULT_BOOTSTRAP = 5
CHUNK = 4096  # rows per forward pass when precomputing over a whole data set
LOSSES = ("huber", "mse")
LR_SCHEDULES = ("cosine", "constant")
#: Student's t quantile t_{0.975, df} for df = 1..30 (beyond: a Cornish-Fisher expansion)
T975 = (
    12.706,
    4.303,
    3.182,
    2.776,
    2.571,
    2.447,
    2.365,
    2.306,
    2.262,
    2.228,
    2.201,
    2.179,
    2.160,
    2.145,
    2.131,
    2.120,
    2.110,
    2.101,
    2.093,
    2.086,
    2.080,
    2.074,
    2.069,
    2.064,
    2.060,
    2.056,
    2.052,
    2.048,
    2.045,
    2.042,
)


def t975(df: int) -> float:
    """Student's t quantile at 0.975 with ``df`` degrees of freedom: the table for df <= 30,
    beyond it the first two terms of the Cornish-Fisher expansion around the normal quantile
    1.959964 (error below 1e-4 there; no scipy needed)."""
    if df < 1:
        raise ValueError("t975 needs df >= 1")
    if df <= len(T975):
        return T975[df - 1]
    z = 1.959964
    return z + (z**3 + z) / (4 * df) + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * df**2)


def derived_seed(seed: int, *path: int) -> int:
    """A 63-bit seed for stream ``path`` of ``seed`` (numpy's SeedSequence: neighbouring seeds
    and streams do not share numbers, unlike ``seed + k``)."""
    state = np.random.SeedSequence([int(seed) & 0xFFFFFFFF, *path]).generate_state(2, np.uint32)
    return int((int(state[0]) << 31) ^ int(state[1])) & ((1 << 63) - 1)


# --------------------------------------------------------------------------- target policies
class TargetPolicy:
    """The policy FQE evaluates, as FQE needs it: ``probs(obs) -> [B, A]`` (discrete) or
    ``actions(obs) -> [B, dim]`` (continuous, deterministic), on float32 CPU observations.

    ``greedy`` maps a batch of observations to the base policy's actions (int64 ``[B]`` or float
    ``[B, dim]``); a discrete target is epsilon-greedy around it (``epsilon = 0``: the base
    policy itself)."""

    def __init__(
        self,
        greedy: Callable[[Tensor], Tensor],
        obs_shape: Sequence[int],
        n_actions: int,
        discrete: bool,
        epsilon: float = 0.0,
        name: str = "",
    ) -> None:
        if not 0.0 <= epsilon <= 1.0:
            raise PeblError(f"epsilon must be in [0, 1], got {epsilon}")
        if epsilon and not discrete:
            raise PeblError(
                "epsilon-greedy targets need discrete actions; this policy is continuous"
            )
        self.greedy = greedy
        self.obs_shape = tuple(int(d) for d in obs_shape)
        self.n_actions = int(n_actions)
        self.discrete = bool(discrete)
        self.epsilon = float(epsilon)
        self.name = name or "policy"

    @torch.no_grad()
    def actions(self, obs: Tensor) -> Tensor:
        """The deterministic base actions (continuous: the policy's action)."""
        return self.greedy(obs.to(torch.float32))

    @torch.no_grad()
    def probs(self, obs: Tensor) -> Tensor:
        """``pi(a|s)`` ``[B, A]``: ``(1 - eps) onehot(greedy) + eps / A`` (discrete only)."""
        if not self.discrete:
            raise PeblError("probs: a continuous policy has no action probabilities")
        greedy = self.actions(obs).long()
        onehot = F.one_hot(greedy, self.n_actions).to(torch.float32)
        return (1.0 - self.epsilon) * onehot + self.epsilon / self.n_actions

    def describe(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "discrete": self.discrete,
            "n_actions": self.n_actions,
            "epsilon": self.epsilon,
            "obs_shape": list(self.obs_shape),
        }


def as_target(policy: Any, epsilon: float = 0.0, name: str = "") -> TargetPolicy:
    """A :class:`TargetPolicy` from a :class:`pebl.policy.Policy` (its deterministic ``act``)
    or an existing target (returned as is when ``epsilon`` is 0)."""
    if isinstance(policy, TargetPolicy):
        if epsilon:
            return TargetPolicy(
                policy.greedy,
                policy.obs_shape,
                policy.n_actions,
                policy.discrete,
                epsilon,
                name or policy.name,
            )
        return policy
    from pebl.policy import Policy

    if not isinstance(policy, Policy):
        raise PeblError(
            f"cannot evaluate a {type(policy).__name__}; expected a pebl Policy or TargetPolicy"
        )
    module = policy.module

    def greedy(obs: Tensor) -> Tensor:
        return module.act(obs.to(policy.device)).cpu()

    return TargetPolicy(
        greedy, policy.obs_shape, policy.n_actions, policy.discrete, epsilon, name or policy.algo
    )


def expert_target(
    net: nn.Module,
    obs_shape: Sequence[int],
    n_actions: int,
    epsilon: float = 0.0,
    name: str = "expert",
) -> TargetPolicy:
    """An (epsilon-)greedy target from a MinAtar expert Q-network (pebl.collect.dqn_expert)."""
    net = net.eval()

    def greedy(obs: Tensor) -> Tensor:
        return net(obs).argmax(-1)

    return TargetPolicy(greedy, obs_shape, n_actions, True, epsilon, name)


def load_target(path: str | Path, epsilon: float = 0.0) -> TargetPolicy:
    """A target from a file: a pebl policy file (or checkpoint) or a MinAtar expert file."""
    from pebl.io import load_torch

    path = Path(path)
    blob = load_torch(path, "policy")  # raises the one-line error for missing/unsafe files
    if isinstance(blob, dict) and blob.get("kind") == "pebl-minatar-expert":
        from pebl.collect.dqn_expert import load_expert

        net, meta = load_expert(path)
        return expert_target(
            net, net.obs_shape, net.n_actions, epsilon, f"expert:{meta.get('game', path.stem)}"
        )
    from pebl.policy import load_policy

    return as_target(load_policy(path), epsilon)


def check_compatible(target: TargetPolicy, data: Transitions) -> None:
    """Raise :class:`PeblError` when ``target`` cannot be evaluated on ``data``."""
    if len(data) == 0:
        raise PeblError("data set: no transitions")
    if tuple(data.obs_shape) != target.obs_shape:
        raise PeblError(
            f"policy observations {list(target.obs_shape)} do not match the data "
            f"set's {list(data.obs_shape)}"
        )
    kind = "discrete" if target.discrete else "continuous"
    data_kind = "discrete" if data.is_discrete else "continuous"
    if kind != data_kind:
        raise PeblError(f"policy actions are {kind}, the data set's are {data_kind}")
    if target.discrete:
        top = int(data.actions.max())
        if top >= target.n_actions:
            raise PeblError(
                f"data set has action {top}; the policy has {target.n_actions} "
                f"actions (0..{target.n_actions - 1})"
            )
    elif int(data.actions.shape[1]) != target.n_actions:
        raise PeblError(
            f"policy actions have {target.n_actions} dimensions, the data set's "
            f"{int(data.actions.shape[1])}"
        )


# --------------------------------------------------------------------------- data structure
def initial_state_rows(data: Transitions) -> Tensor:
    """Rows that start an episode (int64, ascending): row 0, every row after a terminal or a
    timeout, and every row whose observation is not its predecessor's next observation (a
    seam in the stream: a boundary whose timeout row was dropped, as D4RL's loader does)."""
    n = len(data)
    if n == 0:
        return torch.zeros(0, dtype=torch.long)
    start = torch.zeros(n, dtype=torch.bool)
    start[0] = True
    if n > 1:
        ended = data.terminals[:-1] | data.timeouts[:-1]
        prev_next = data.next_observations[:-1].reshape(n - 1, -1)
        obs = data.observations[1:].reshape(n - 1, -1)
        seam = (prev_next != obs).any(1)
        start[1:] = ended.cpu() | seam.cpu()
    return torch.nonzero(start).squeeze(1)


def episode_bounds(data: Transitions) -> tuple[Tensor, Tensor]:
    """``(starts, lengths)`` of the data's episodes (the last one may be unfinished)."""
    starts = initial_state_rows(data)
    ends = torch.cat([starts[1:], torch.tensor([len(data)])])
    return starts, ends - starts


def resampled_rows(starts: Tensor, lengths: Tensor, picks: Tensor) -> Tensor:
    """The rows of the episodes ``picks`` (with repeats), concatenated: one bootstrap data set.
    Vectorised: each row is its episode's start plus its offset within the episode."""
    lens = lengths[picks]
    first = starts[picks]
    total = int(lens.sum())
    base = torch.repeat_interleave(first, lens)
    offset_of_episode = torch.repeat_interleave(torch.cumsum(lens, 0) - lens, lens)
    return base + (torch.arange(total) - offset_of_episode)


# --------------------------------------------------------------------------- networks
class ContinuousQNetwork(nn.Module):
    """``Q(s, a)`` for continuous actions: features of ``s`` (``make_torso`` for image-shaped
    observations, the flattened observation otherwise) concatenated with ``a``, then an MLP
    to one output."""

    def __init__(self, obs_shape: tuple[int, ...], act_dim: int, hidden: Sequence[int]) -> None:
        super().__init__()
        if is_image_shape(obs_shape):
            self.torso: nn.Module = make_torso(obs_shape)
            features = int(self.torso.out_features)
        else:
            self.torso = nn.Flatten()
            features = math.prod(obs_shape)
        self.head = mlp(features + act_dim, hidden, 1)

    def forward(self, obs: Tensor, action: Tensor) -> Tensor:
        x = self.torso(obs.to(torch.float32))
        return self.head(torch.cat([x, action.to(torch.float32)], 1)).squeeze(1)


def build_q(target: TargetPolicy, hidden: Sequence[int], seed: int) -> nn.Module:
    """The FQE network for ``target``, initialised from ``seed`` without touching the global
    torch RNG (a forked one is seeded instead)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        if target.discrete:
            return QNetwork(target.obs_shape, target.n_actions, tuple(hidden))
        return ContinuousQNetwork(target.obs_shape, target.n_actions, tuple(hidden))


# --------------------------------------------------------------------------- one FQE fit
@dataclass(frozen=True)
class FQEConfig:
    """FQE's settings; the defaults are explained in the module docstring."""

    gamma: float = 0.99
    steps: int = DEFAULT_STEPS
    batch_size: int = 128
    learning_rate: float = 3e-3
    target_update_every: int = 10
    hidden: tuple[int, ...] = (128,)
    loss: str = "huber"
    grad_clip: float = 10.0
    #: "constant", or "cosine": the step size decays to 0 along a half cosine over the fit
    lr_schedule: str = "cosine"
    #: record the estimate every this many steps (0: only at the end)
    trace_every: int = 500
    #: clamp each target, and the values at the initial states, to the range every discounted
    #: return lies in given the data's rewards: ``[min(0, r_min), max(0, r_max)] / (1 - gamma)``
    value_range: bool = True

    def validate(self) -> None:
        if not 0.0 <= self.gamma < 1.0:
            raise PeblError(f"gamma must be in [0, 1), got {self.gamma}")
        for name in ("steps", "batch_size", "target_update_every"):
            if int(getattr(self, name)) < 1:
                raise PeblError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not self.learning_rate > 0:
            raise PeblError(f"learning_rate must be > 0, got {self.learning_rate}")
        if self.loss not in LOSSES:
            raise PeblError(f"loss: unknown {self.loss!r}; choose from {', '.join(LOSSES)}")
        if not self.hidden or any(int(h) < 1 for h in self.hidden):
            raise PeblError(f"hidden: need one or more positive sizes, got {self.hidden}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise PeblError(
                f"lr_schedule: unknown {self.lr_schedule!r}; choose from {', '.join(LR_SCHEDULES)}"
            )
        if self.trace_every < 0:
            raise PeblError(f"trace_every must be >= 0, got {self.trace_every}")


@dataclass
class Prepared:
    """A data set with the fixed target policy evaluated on it once: what every fit reads."""

    target: TargetPolicy
    data: Transitions
    not_terminal: Tensor  # float32 [N]: 1 - d
    next_policy: Tensor  # discrete: pi(.|s') [N, A]; continuous: pi(s') [N, dim]
    starts: Tensor  # int64 [E]: initial-state rows (episode starts)
    lengths: Tensor  # int64 [E]: episode lengths
    start_policy: Tensor  # pi at the initial states: [E, A] or [E, dim]


def _over_rows(fn: Callable[[Tensor], Tensor], obs: Tensor) -> Tensor:
    return torch.cat([fn(obs[i : i + CHUNK].to(torch.float32)) for i in range(0, len(obs), CHUNK)])


def prepare(policy: Any, data: Transitions) -> Prepared:
    """Check ``policy`` against ``data`` and compute ``pi`` at every next state and at every
    initial state (once: the policy does not change during FQE)."""
    target = as_target(policy)
    data = data.to("cpu")
    check_compatible(target, data)
    fn = target.probs if target.discrete else target.actions
    starts, lengths = episode_bounds(data)
    return Prepared(
        target=target,
        data=data,
        not_terminal=1.0 - data.terminals.to(torch.float32),
        next_policy=_over_rows(fn, data.next_observations).to(torch.float32),
        starts=starts,
        lengths=lengths,
        start_policy=_over_rows(fn, data.observations[starts]).to(torch.float32),
    )


def _values(q: nn.Module, discrete: bool, obs: Tensor, pol: Tensor) -> Tensor:
    """``V(s) = sum_a pi(a|s) Q(s, a)`` (discrete) or ``Q(s, pi(s))`` (continuous), chunked."""
    out = []
    with torch.no_grad():
        for i in range(0, len(obs), CHUNK):
            o, p = obs[i : i + CHUNK], pol[i : i + CHUNK]
            out.append((q(o) * p).sum(1) if discrete else q(o, p))
    return torch.cat(out) if out else torch.zeros(0)


@dataclass
class FQEFit:
    """One FQE fit: the estimate (mean of ``initial_values``), the value at each initial state
    it averaged over (with repeats for a bootstrap fit), a trace of ``(step, estimate, loss)``,
    the trained network and the seconds it took."""

    estimate: float
    initial_values: np.ndarray
    trace: list[tuple[int, float, float]]
    q: nn.Module
    seconds: float
    seed: int
    episodes: int
    transitions: int


def fit_fqe(
    policy: Any,
    data: Transitions | Prepared,
    gamma: float = 0.99,
    steps: int = DEFAULT_STEPS,
    seed: int = 0,
    *,
    config: FQEConfig | None = None,
    episodes: Tensor | None = None,
) -> FQEFit:
    """One FQE fit of ``policy`` on ``data`` (a :class:`Transitions`, or a :class:`Prepared`
    from :func:`prepare` to share the policy's precomputed actions between fits).

    ``gamma`` and ``steps`` override ``config`` (default :class:`FQEConfig`). ``episodes``: the
    indices of the episodes to train on, with repeats (a bootstrap resample; see
    :func:`estimate_value`); None trains on the whole data set. The estimate averages over the
    initial states of those episodes. Seeded: the network from ``derived_seed(seed, 0)``, the
    minibatches from ``derived_seed(seed, 1)``."""
    cfg = config or FQEConfig()
    cfg = FQEConfig(**{**asdict(cfg), "gamma": float(gamma), "steps": int(steps)})
    cfg.validate()
    prep = data if isinstance(data, Prepared) else prepare(policy, data)
    target, d = prep.target, prep.data
    t0 = time.perf_counter()
    q = build_q(target, cfg.hidden, derived_seed(seed, 0))
    q_target = copy.deepcopy(q).requires_grad_(False)
    opt = torch.optim.Adam(q.parameters(), lr=cfg.learning_rate)
    gen = torch.Generator().manual_seed(derived_seed(seed, 1))
    if episodes is None:
        pool, starts = None, prep.starts
        start_policy, n_rows = prep.start_policy, len(d)
    else:
        episodes = episodes.long().cpu()
        pool = resampled_rows(prep.starts, prep.lengths, episodes)
        starts, start_policy, n_rows = prep.starts[episodes], prep.start_policy[episodes], len(pool)
    start_obs = d.observations[starts]
    loss_fn = F.huber_loss if cfg.loss == "huber" else F.mse_loss
    # every discounted return of rewards in [r_min, r_max] lies in [lo, hi]: so does Q^pi on
    # the data, and clamping the targets there never moves FQE's fixed point
    lo = min(0.0, float(d.rewards.min())) / (1.0 - cfg.gamma)
    hi = max(0.0, float(d.rewards.max())) / (1.0 - cfg.gamma)

    def in_range(v: Tensor) -> Tensor:
        return v.clamp(lo, hi) if cfg.value_range else v

    trace: list[tuple[int, float, float]] = []
    running, count = 0.0, 0
    for step in range(1, cfg.steps + 1):
        idx = torch.randint(n_rows, (cfg.batch_size,), generator=gen)
        if pool is not None:
            idx = pool[idx]
        with torch.no_grad():
            nxt, pol = d.next_observations[idx], prep.next_policy[idx]
            v_next = (q_target(nxt) * pol).sum(1) if target.discrete else q_target(nxt, pol)
            y = d.rewards[idx] + cfg.gamma * prep.not_terminal[idx] * v_next
            y = in_range(y)
        if target.discrete:
            pred = q(d.observations[idx]).gather(1, d.actions[idx].view(-1, 1)).squeeze(1)
        else:
            pred = q(d.observations[idx], d.actions[idx])
        loss = loss_fn(pred, y)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(q.parameters(), cfg.grad_clip)
        if cfg.lr_schedule == "cosine":
            for group in opt.param_groups:
                group["lr"] = cfg.learning_rate * 0.5 * (1 + math.cos(math.pi * step / cfg.steps))
        opt.step()
        running, count = running + float(loss.detach()), count + 1
        if step % cfg.target_update_every == 0:
            q_target.load_state_dict(q.state_dict())
        if (cfg.trace_every and step % cfg.trace_every == 0) or step == cfg.steps:
            est = float(in_range(_values(q, target.discrete, start_obs, start_policy)).mean())
            trace.append((step, est, running / max(count, 1)))
            running, count = 0.0, 0
    values = in_range(_values(q, target.discrete, start_obs, start_policy)).numpy()
    values = values.astype(np.float64)
    return FQEFit(
        estimate=float(values.mean()),
        initial_values=values,
        trace=trace,
        q=q,
        seconds=time.perf_counter() - t0,
        seed=int(seed),
        episodes=int(len(starts)),
        transitions=int(n_rows),
    )


# --------------------------------------------------------------------------- estimate + CI
@dataclass
class OPEResult:
    """FQE's estimate of ``J(pi)`` at the data's initial states with its bootstrap interval."""

    estimate: float
    ci_low: float
    ci_high: float
    bootstrap_estimates: list[float]
    bootstrap_std: float
    fits: int
    initial_states: int
    transitions: int
    seed: int
    config: FQEConfig
    policy: dict[str, Any]
    seconds: float
    traces: list[list[tuple[int, float, float]]] = field(default_factory=list)

    def to_json(self) -> dict[str, Any]:
        return {
            "estimate": self.estimate,
            "ci95": [self.ci_low, self.ci_high],
            "ci_method": "episode bootstrap, normal approximation: estimate +- "
            "t_{0.975,K-1} * sd(bootstrap estimates)",
            "bootstrap_estimates": self.bootstrap_estimates,
            "bootstrap_std": self.bootstrap_std,
            "fits": self.fits,
            "initial_states": self.initial_states,
            "transitions": self.transitions,
            "seed": self.seed,
            "settings": {**asdict(self.config), "hidden": list(self.config.hidden)},
            "policy": self.policy,
            "seconds": round(self.seconds, 3),
            "trace_full_data_fit": [list(t) for t in (self.traces[0] if self.traces else [])],
        }


def estimate_value(
    policy: Any,
    data: Transitions,
    gamma: float = 0.99,
    steps: int = DEFAULT_STEPS,
    seed: int = 0,
    bootstrap: int = DEFAULT_BOOTSTRAP,
    config: FQEConfig | None = None,
    progress: Callable[[str], None] | None = None,
) -> OPEResult:
    """FQE on the whole data set plus ``bootstrap`` fits on episode resamples (module
    docstring): the estimate, its 95 % interval and the bootstrap estimates. ``bootstrap=0``
    gives no interval (NaN bounds). Fit 0 uses ``derived_seed(seed, 100)``; bootstrap fit k
    draws its episodes from ``derived_seed(seed, 200 + k)`` and fits with
    ``derived_seed(seed, 100 + k)``."""
    if bootstrap < 0 or bootstrap == 1:
        raise PeblError(f"bootstrap: need 0 or at least 2 fits for an interval, got {bootstrap}")
    t0 = time.perf_counter()
    prep = prepare(policy, data)
    cfg = config or FQEConfig()
    main = fit_fqe(None, prep, gamma, steps, derived_seed(seed, 100), config=cfg)
    if progress:
        progress(f"fit 0 (full data): {main.estimate:.4f} ({main.seconds:.1f} s)")
    n_episodes = len(prep.starts)
    boots: list[FQEFit] = []
    for k in range(1, bootstrap + 1):
        gen = torch.Generator().manual_seed(derived_seed(seed, 200 + k))
        picks = torch.randint(n_episodes, (n_episodes,), generator=gen)
        fit = fit_fqe(
            None, prep, gamma, steps, derived_seed(seed, 100 + k), config=cfg, episodes=picks
        )
        boots.append(fit)
        if progress:
            progress(f"fit {k} (bootstrap): {fit.estimate:.4f} ({fit.seconds:.1f} s)")
    estimates = [b.estimate for b in boots]
    if bootstrap:
        sd = float(np.std(estimates, ddof=1))
        half = t975(bootstrap - 1) * sd
        low, high = main.estimate - half, main.estimate + half
    else:
        sd, low, high = float("nan"), float("nan"), float("nan")
    return OPEResult(
        estimate=main.estimate,
        ci_low=low,
        ci_high=high,
        bootstrap_estimates=estimates,
        bootstrap_std=sd,
        fits=1 + bootstrap,
        initial_states=n_episodes,
        transitions=len(prep.data),
        seed=int(seed),
        config=FQEConfig(**{**asdict(cfg), "gamma": float(gamma), "steps": int(steps)}),
        policy=prep.target.describe(),
        seconds=time.perf_counter() - t0,
        traces=[main.trace, *(b.trace for b in boots)],
    )


# --------------------------------------------------------------------------- simulator truth
def rollout_returns(
    target: TargetPolicy,
    make_env: Callable[[], Any],
    episodes: int,
    seed: int,
    gamma: float = 0.99,
    horizon: int = 1000,
    num_envs: int = 16,
) -> np.ndarray:
    """The discounted return ``G0`` of ``episodes`` simulator episodes of ``target``.

    Episode ``i`` resets its environment with seed ``seed + i`` (as pebl.evaluate does) and
    draws its epsilon-greedy coin flips from its own generator (``[seed, i]``), so the returns
    do not depend on ``num_envs``. Episodes stop at termination, at the environment's own
    limit, or after ``horizon`` steps: the discounted return lost by the cut is at most
    ``gamma^horizon * r_max / (1 - gamma)`` (0.43 % of ``r_max / (1 - gamma)`` at gamma = 0.99
    and horizon 1000). Discrete targets only take their actions from ``probs``'s definition:
    with probability epsilon a uniform action, else the greedy one (both draws every step, as
    pebl.collect.epsilon_greedy does); continuous targets act deterministically."""
    from pebl.evaluate import EpisodeSlots

    returns = np.zeros(episodes)
    slots_n = min(num_envs, episodes)
    discount = [1.0] * slots_n
    steps = [0] * slots_n
    rngs: list[np.random.Generator | None] = [None] * slots_n

    def on_start(slot: int, episode: int) -> None:
        rngs[slot] = np.random.default_rng([int(seed) & 0xFFFFFFFF, episode])
        discount[slot], steps[slot] = 1.0, 0

    slots = EpisodeSlots(make_env, episodes, num_envs, seed, on_start)
    while live := slots.live():
        greedy = target.actions(slots.observations(live)).numpy()
        for i, (s, ep) in enumerate(live):
            action = greedy[i]
            if target.discrete:
                rng = rngs[s]
                assert rng is not None
                u, random_action = rng.random(), int(rng.integers(target.n_actions))
                action = random_action if u < target.epsilon else int(action)
            reward, term, trunc = slots.step(s, action)
            returns[ep] += discount[s] * reward
            discount[s] *= gamma
            steps[s] += 1
            if term or trunc or steps[s] >= horizon:
                slots.start(s)
    slots.close()
    return returns


# --------------------------------------------------------------------------- the command


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "policy",
        help="policy.pt (or checkpoint.pt) of a training run, or a MinAtar "
        "expert file (src/pebl/assets/experts/*.pt)",
    )
    p.add_argument(
        "--dataset", required=True, help="pebl HDF5 file, d4rl:<file.hdf5> or minari:<dataset id>"
    )
    p.add_argument(
        "--steps",
        type=positive_int,
        default=DEFAULT_STEPS,
        help=f"gradient steps per FQE fit (default {DEFAULT_STEPS})",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--gamma", type=fraction(0.0, 1.0, True), default=0.99)
    p.add_argument(
        "--bootstrap",
        type=bootstrap_count,
        default=DEFAULT_BOOTSTRAP,
        help=f"episode-bootstrap fits for the 95%% interval (0: none; default {DEFAULT_BOOTSTRAP})",
    )
    p.add_argument(
        "--epsilon",
        type=fraction(0.0, 1.0, False),
        default=0.0,
        help="evaluate the epsilon-greedy version of the policy (discrete actions)",
    )
    p.add_argument("--loss", choices=LOSSES, default="huber")
    p.add_argument("--out", default=None, help="also write the result here (JSON, atomically)")
    p.add_argument("--quiet", action="store_true", help="no per-fit progress lines on stderr")


def provenance() -> dict[str, Any]:
    """Command line, package versions and machine (pebl.provenance)."""
    from pebl.provenance import command_line, machine_info, package_versions

    return {
        "command": command_line(),
        "versions": package_versions(),
        "machine": machine_info("cpu"),
    }


def main(args: argparse.Namespace) -> int:
    from pebl.data.loaders import load_dataset
    from pebl.io import write_json
    from pebl.predict import check_output_path

    out = check_output_path(args.out) if args.out else None
    data = load_dataset(args.dataset)
    target = load_target(args.policy, args.epsilon)
    check_compatible(target, data)

    def progress(line: str) -> None:
        if not args.quiet:
            print(f"pebl ope: {line}", file=sys.stderr, flush=True)

    result = estimate_value(
        target,
        data,
        gamma=args.gamma,
        steps=args.steps,
        seed=args.seed,
        bootstrap=args.bootstrap,
        config=FQEConfig(loss=args.loss),
        progress=progress,
    )
    report = {
        "policy_file": str(args.policy),
        "dataset": str(args.dataset),
        "dataset_attrs": {
            k: data.attrs[k] for k in ("env", "epsilon", "seed", "steps", "name") if k in data.attrs
        },
        **result.to_json(),
        **provenance(),
    }
    if out is not None:
        write_json(out, report)
    print(json.dumps(report, indent=2))
    return 0
