"""PEBL DDQN: double DQN on the lower bound of a randomized-prior ensemble (docs/method.md).

Per gradient step on a batch (s, a, r, d, s', m):

    a*  = argmax_a [ mu_theta(s', a) - C_pi * sigma_theta(s', a) ]           (online network)
    y   = r + gamma (1 - d) [ mu_theta'(s', a*) - C_y * sigma_theta'(s', a*) ]  (target network)
    L   = mean_j  sum_k m_jk Huber(Q_k(s_j, a_j), y_j) / (sum_k m_jk + 1e-7)

All heads share the one target y (a per-head penalty feeds back on itself: thesis §5.1).
Acting: argmax_a [ mu(s, a) - C_pi * sigma(s, a) ].

``support_threshold`` tau > 0 (the named variant ``pebl_ddqn_support``; 0, the thesis's
method, by default) restricts both argmaxes to the actions the data supports. An imitation
head on the shared torso learns the behaviour policy G(a|s) (cross-entropy on the data's
actions plus ``imitation_regulariser`` times the mean squared logit, discrete BCQ's loss), and

    allowed(s) = { a : G(a|s) / max_a' G(a'|s) >= tau }
    a*  = argmax_{a in allowed(s')} [ mu_theta(s', a) - C_pi * sigma_theta(s', a) ]
    act = argmax_{a in allowed(s)}  [ mu(s, a) - C_pi * sigma(s, a) ]

Why (results/minatar/ablation/): on narrow data the ensemble's spread does not grow on the
actions the data never takes (the trained heads cancel their priors on every action at
once, since all actions share the torso and the heads' hidden layers), so the lower bound
alone cannot tell them apart; the filter removes them, and the lower bound chooses among the
rest. The learning target stays the ensemble's lower bound.

``imitation_torso = "own"`` gives the behaviour model G its own network (torso and MLP, its
own Adam and gradient clipping) and stops its training early: a fixed ``imitation_holdout``
share of the attached data set's transitions (the same rows for every run on that data set)
is kept out of its loss, its cross-entropy on them is measured every
``imitation_check_every`` updates, and once ``imitation_patience`` checks in a row have not
improved on the best, G goes back to its best weights and stays there. Why
(results/minatar/ablation-75k/): trained to the end on 50 000 transitions (384 passes at
75k steps), the shared head memorises the logged actions: on SpaceInvaders its
cross-entropy falls far below the behaviour policy's own entropy (0.25 against 0.72 at
epsilon 0.2), the filter then allows little more than the action logged at each state, and
the target becomes the logged behaviour's value. Tried at 75k and rejected by the selection
rule (over-estimation +0.11 on Breakout epsilon 0.8), the best learner measured on the
SpaceInvaders development cells. Without an attached data set (hand-made batches) G trains on
every row and never stops.

``cql_alpha`` alpha > 0 (0, off, by default) adds discrete CQL's regulariser to every head,
masked and normalised as its TD loss (pebl.algos.cql_discrete):

    R   = mean_j  sum_k m_jk [logsumexp_a Q_k(s_j, a) - Q_k(s_j, a_j)] / (sum_k m_jk + 1e-7)
    L  += alpha * R

It lowers each head's soft maximum over the actions while raising its value at the data's
action: the data's behaviour ranks the actions where the ensemble's spread cannot (on broad
data every action is supported and sigma is about the same on all of them). Acting and the
learning target stay the ensemble's lower bound. Tried at 75k and rejected
(results/minatar/ablation-75k/).

``cache_target`` (off by default): the target network changes only at its hard updates, so
its values at the data set's s' are constants in between. With it, they are computed for the
whole attached data set after each target update (chunks of 4096 states, under the same speed
options) and gathered per batch, instead of a target forward pass on every batch: the same
function, one forward pass of the data set per ``target_update_every`` steps (50 000 states per
1 000 steps on MinAtar against 256 000) in place of one per step. With ``imitation_torso =
"own"``, once G has stopped its logits at the data set's s and s' are constants too, and
``cache_target`` gathers them from a table built once (at the first update after the stop,
and again after a resume) instead of running G at s and s' every step (``benchmarks/README.md``:
a stopped G's update 8.8 % faster than a learning one's in compile+bf16). Rounding may differ
in the last bits (another batch size).

``prior_torso``: "shared" (default, the reference code) lets the priors read the trainable
torso's features; "frozen" gives them their own frozen torso (a named variant,
docs/method.md). Then each prior is a constant of the observation: its values on the data
set's s and s' are computed once (``attach_data``) and gathered per batch, which removes the
priors from the update's forward and backward.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from pebl.algos.base import (
    Algorithm,
    ValueEstimate,
    adam,
    clip_and_step,
    hard_update,
    huber,
    masked_ensemble_loss,
)
from pebl.data import Batch, Transitions
from pebl.errors import PeblError
from pebl.nets.ensemble import ensemble_mean_std
from pebl.nets.qnets import EnsembleQNetwork
from pebl.speed import chunked_table

#: seeds the held-out split of ``imitation_torso = "own"`` (fixed: the same rows every run)
IMITATION_SPLIT_SEED = 20261225


def imitation_heldout_rows(n: int, fraction: float) -> Tensor:
    """The rows of an ``n``-transition data set that ``imitation_torso = "own"`` keeps out of
    the behaviour model's loss: ``round(fraction * n)`` of them (at least one), the same for
    every run on a data set of that size."""
    rows = torch.randperm(n, generator=torch.Generator().manual_seed(IMITATION_SPLIT_SEED))
    return rows[: max(1, round(fraction * n))]


def supported(logits: Tensor, threshold: float) -> Tensor:
    """``G(a|s) / max_a' G(a'|s) >= threshold`` for imitation logits ``[B, A]`` (bool)."""
    probs = logits.float().softmax(-1)
    return probs >= threshold * probs.max(-1, keepdim=True).values


@dataclass(frozen=True)
class PeblDDQNConfig:
    heads: int = 10
    prior_scale: float = 10.0  # beta
    mask_prob: float = 0.8
    hidden: tuple[int, ...] = (128, 128)
    learning_rate: float = 2.5e-4
    batch_size: int = 256
    gamma: float = 0.99
    grad_clip: float = 10.0
    target_update_every: int = 1000  # the thesis table says 500; its code uses 1000
    c_y: float = 1.0  # pessimism of the learning target
    c_pi: float = 1.0  # pessimism of action selection (initial value when auto-tuned)
    auto_c_pi: bool = False  # Lagrangian tuning of C_pi (thesis appendix B.3: slightly worse)
    c_pi_learning_rate: float = 2.5e-4
    prior_torso: str = "shared"  # or "frozen": the priors' own frozen torso (see above)
    support_threshold: float = 0.0  # tau of the support filter; 0: no filter (see above)
    imitation_regulariser: float = 0.01  # the filter's imitation loss: lambda * mean(logit^2)
    imitation_torso: str = "shared"  # or "own": G on its own network, stopped early (above)
    imitation_holdout: float = 0.05  # "own": share of the data set held out of G's loss
    imitation_check_every: int = 1000  # "own": updates between checks of G's held-out loss
    imitation_patience: int = 5  # "own": checks without improvement before G stops; 0: never
    cql_alpha: float = 0.0  # weight of discrete CQL's regulariser on each head; 0: off (above)
    cache_target: bool = False  # the target net's values at the data's s' as a table (above)


@dataclass(frozen=True)
class PeblDDQNFrozenPriorConfig(PeblDDQNConfig):
    """The registry's ``pebl_ddqn_frozen``: PEBL DDQN whose priors have their own frozen torso
    (a named algorithm, so grids and result files keep it apart from ``pebl_ddqn``)."""

    prior_torso: str = "frozen"


@dataclass(frozen=True)
class PeblDDQNSupportConfig(PeblDDQNConfig):
    """The registry's ``pebl_ddqn_support``, the improved PEBL DDQN: the support filter (tau as
    discrete BCQ's 0.3) and priors of scale beta = 1, both chosen on the development cells of
    results/minatar/ablation/ (Breakout and SpaceInvaders at epsilon 0.2 and 0.8, seed 0):
    mean return relative to the best of BC / BCQ / DDQN there 0.96 with beta = 1 against 0.75
    with the thesis's beta = 10."""

    support_threshold: float = 0.3
    prior_scale: float = 1.0


class PeblDDQN(Algorithm):
    name = "pebl_ddqn"
    inference_state = ("q", "log_c_pi")

    def __init__(
        self,
        obs_shape: tuple[int, ...],
        n_actions: int,
        config: PeblDDQNConfig,
        device: str | torch.device = "cpu",
    ) -> None:
        super().__init__()
        if config.heads < 2:
            raise PeblError(
                f"pebl_ddqn: heads must be >= 2 for a standard deviation, got {config.heads}"
            )
        if config.c_pi <= 0 and config.auto_c_pi:
            raise PeblError(
                f"pebl_ddqn: auto_c_pi needs c_pi > 0 (log-parameterised), got {config.c_pi}"
            )
        if config.c_pi < 0 or config.c_y < 0:
            raise PeblError("pebl_ddqn: c_pi and c_y must be >= 0")
        if not config.cql_alpha >= 0:
            raise PeblError(f"pebl_ddqn: cql_alpha must be >= 0, got {config.cql_alpha}")
        if not 0.0 <= config.support_threshold < 1.0:
            raise PeblError(
                f"pebl_ddqn: support_threshold must be in [0, 1), got {config.support_threshold}"
            )
        if config.imitation_torso == "own":
            if config.support_threshold <= 0:
                raise PeblError("pebl_ddqn: imitation_torso='own' needs support_threshold > 0")
            if not 0.0 < config.imitation_holdout < 1.0:
                raise PeblError(
                    "pebl_ddqn: imitation_holdout must be in (0, 1), "
                    f"got {config.imitation_holdout}"
                )
            if config.imitation_check_every < 1 or config.imitation_patience < 0:
                raise PeblError(
                    "pebl_ddqn: imitation_check_every must be >= 1 and imitation_patience "
                    f">= 0, got {config.imitation_check_every} and {config.imitation_patience}"
                )
        self.config = cfg = config
        self.device = torch.device(device)
        self.mask_heads, self.mask_prob = cfg.heads, cfg.mask_prob
        self.q = EnsembleQNetwork(
            obs_shape,
            n_actions,
            cfg.heads,
            cfg.hidden,
            cfg.prior_scale,
            prior_torso=cfg.prior_torso,
            imitation=cfg.support_threshold > 0,
            imitation_torso=cfg.imitation_torso,
        )
        self.q.to(self.device)
        self.q_target = copy.deepcopy(self.q).requires_grad_(False)
        self.params = self.q.trainable_parameters()
        self.own_imitation = self.q.own_imitation
        if self.own_imitation:  # G learns apart: its own Adam, clipping and early stop
            assert self.q.imitation is not None
            own = {id(p) for p in self.q.imitation.parameters()}
            self.params = [p for p in self.params if id(p) not in own]
            self.imitation_params = list(self.q.imitation.parameters())
            self.imitation_opt = adam(self.imitation_params, lr=cfg.learning_rate)
            self.imitation_best = copy.deepcopy(self.q.imitation).requires_grad_(False)
            self.imitation_best_loss = torch.tensor(torch.inf)  # on the held-out rows
            self.imitation_bad_checks = torch.zeros((), dtype=torch.long)
            self.imitation_stopped = torch.zeros((), dtype=torch.bool)
        self._imitation_weight: Tensor | None = None  # "own": 1 on G's rows, 0 held out
        self._imitation_heldout: Tensor | None = None  # "own": the held-out rows
        self.opt = adam(self.params, lr=cfg.learning_rate)
        c_pi = torch.tensor(float(cfg.c_pi), device=self.device)
        self.log_c_pi = c_pi.log().requires_grad_(cfg.auto_c_pi)
        self.c_pi_opt = adam([self.log_c_pi], lr=cfg.c_pi_learning_rate)
        self.updates = torch.zeros((), dtype=torch.long)
        self._target_table: Tensor | None = None  # cache_target: [H, N, A] at the data's s'
        self._target_version: int | None = None  # the target update the table belongs to
        self._logits_table: Tensor | None = None  # cache_target, stopped G: [2, N, A] at s, s'
        self.checkpointed = {
            "q": self.q,
            "q_target": self.q_target,
            "opt": self.opt,
            "log_c_pi": self.log_c_pi,
            "c_pi_opt": self.c_pi_opt,
            "updates": self.updates,
        }
        if self.own_imitation:
            self.checkpointed |= {
                "imitation_opt": self.imitation_opt,
                "imitation_best": self.imitation_best,
                "imitation_best_loss": self.imitation_best_loss,
                "imitation_bad_checks": self.imitation_bad_checks,
                "imitation_stopped": self.imitation_stopped,
            }

    @property
    def c_pi(self) -> Tensor:
        return self.log_c_pi.detach().exp()

    def pessimistic(
        self, q_heads: Tensor, c: Tensor | float, logits: Tensor | None = None
    ) -> Tensor:
        """``mu - c * sigma`` over the head axis of ``[H, B, A]`` values; with imitation
        ``logits`` (the support filter), -inf on the actions the data does not support."""
        mean, std = ensemble_mean_std(q_heads)
        lower = mean - c * std
        if logits is None:
            return lower
        return lower.masked_fill(~supported(logits, self.config.support_threshold), -torch.inf)

    @torch.no_grad()
    def next_state_values(
        self,
        next_obs: Tensor,
        c_pi: Tensor,
        prior_next: Tensor | None = None,
        target_next: Tensor | None = None,
        logits_next: Tensor | None = None,
    ) -> Tensor:
        """Target heads' values ``[H, B]`` at ``a* = argmax_a [mu - C_pi sigma]`` (online net).
        ``prior_next``: the frozen priors' values at s' (the target net's priors are the same
        constants), when known; ``target_next``: the target net's values ``[H, B, A]`` at s',
        when known (``cache_target``); ``logits_next``: G's logits at s', when known (a
        stopped G's, ``cache_target``)."""
        next_online, next_logits = self.q.values_and_logits(next_obs, prior_next, logits_next)
        next_action = self.pessimistic(next_online, c_pi, next_logits).argmax(-1)
        next_q = self.q_target(next_obs, prior_next) if target_next is None else target_next
        idx = next_action.view(1, -1, 1).expand(next_q.shape[0], -1, 1)
        return next_q.gather(2, idx).squeeze(2)

    @torch.no_grad()
    def target_from(self, reward: Tensor, terminal: Tensor, next_q: Tensor) -> Tensor:
        next_mean, next_std = ensemble_mean_std(next_q)
        bound = next_mean - self.config.c_y * next_std
        return reward + self.config.gamma * (1.0 - terminal) * bound

    def td_target(self, batch: Batch) -> Tensor:
        next_q = self.next_state_values(batch.next_obs, self.c_pi)
        return self.target_from(batch.reward, batch.terminal, next_q)

    def forward_terms(
        self,
        obs: Tensor,
        next_obs: Tensor,
        c_pi: Tensor,
        prior: Tensor | None = None,
        prior_next: Tensor | None = None,
        target_next: Tensor | None = None,
        logits: Tensor | None = None,
        logits_next: Tensor | None = None,
    ) -> tuple[Tensor, Tensor | None, Tensor]:
        """Every network evaluation of one step (compilable): Q(s, .) ``[H, B, A]`` and the
        imitation logits at s (None without the support filter) with their graph, and the
        target heads' values at s' ``[H, B]`` without. ``logits`` / ``logits_next``: a
        stopped G's logits at s and s', when known (``cached_logits``)."""
        q_all, logits = self.q.values_and_logits(obs, prior, logits)
        next_q = self.next_state_values(next_obs, c_pi, prior_next, target_next, logits_next)
        return q_all, logits, next_q

    def target_values(self, next_obs: Tensor, prior_next: Tensor | None) -> Tensor:
        """The target network's values ``[H, B, A]`` (compilable: one chunk of the table)."""
        return self.q_target(next_obs, prior_next)

    @torch.no_grad()
    def cached_target(self, index: Tensor | None) -> Tensor | None:
        """The target net's values at the batch's s' ``[H, B, A]``, gathered from a table of
        the attached data set that is rebuilt after every target update (``cache_target``);
        None where not cached (off, no data attached, hand-made batch)."""
        if not self.config.cache_target or index is None or self._data is None:
            return None
        # the target was last copied from the online net after update number version * T
        version = int(self.updates) // self.config.target_update_every
        if self._target_version != version:
            self._target_table = None  # free the old table before building the new one
            _, prior_next = self.cached_priors(torch.arange(len(self._data)))
            data, target = self._data, self.fast(self.target_values)

            def compute(rows: slice) -> Tensor:
                prior = None if prior_next is None else prior_next[:, rows]
                return target(data.next_observations[rows].to(self.device), prior)

            table = chunked_table(compute, len(data), 4096)
            self._target_table, self._target_version = table, version
        assert self._target_table is not None
        return self._target_table[:, index]

    @torch.no_grad()
    def cached_logits(self, index: Tensor | None) -> tuple[Tensor | None, Tensor | None]:
        """A stopped G's logits at the batch's s and s' ``[B, A]`` each, from a table of the
        attached data set built once G has stopped (``cache_target`` with ``imitation_torso
        = "own"``); ``(None, None)`` while G learns, and where not cached (option off, no data
        attached, hand-made batch)."""
        if (
            not (self.config.cache_target and self.own_imitation)
            or index is None
            or self._data is None
            or not bool(self.imitation_stopped)
        ):
            return None, None
        if self._logits_table is None:
            data, net = self._data, self.fast(self.behaviour_logits)

            def compute(rows: slice) -> Tensor:
                obs = data.observations[rows].to(self.device)
                next_obs = data.next_observations[rows].to(self.device)
                return torch.stack((net(obs), net(next_obs)))

            self._logits_table = chunked_table(compute, len(data), 4096)
        return self._logits_table[0, index], self._logits_table[1, index]

    def behaviour_logits(self, obs: Tensor) -> Tensor:
        """G's logits ``[B, A]`` (compilable: one chunk of the stopped G's table)."""
        logits = self.q.logits(obs)
        assert logits is not None
        return logits

    def attach_data(self, data: Transitions) -> None:
        super().attach_data(data)
        self._target_table = self._target_version = None
        self._logits_table = None
        if self.own_imitation:
            # A fixed split (the same rows for every run on this data set), so a resumed run
            # holds out the rows it held out before.
            n = len(data)
            self._imitation_heldout = imitation_heldout_rows(n, self.config.imitation_holdout)
            self._imitation_heldout = self._imitation_heldout.to(self.device)
            weight = torch.ones(n, device=self.device)
            weight[self._imitation_heldout] = 0.0
            self._imitation_weight = weight
            if bool(self.imitation_best_loss.isinf()):
                self.check_imitation()  # the untrained G's held-out loss is the first best

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        self._target_table = self._target_version = None  # another target network
        self._logits_table = None  # another G
        if self.own_imitation:
            assert self.q.imitation is not None
            self.q.imitation.requires_grad_(not bool(self.imitation_stopped))

    def imitation_terms(self, logits: Tensor, batch: Batch) -> tuple[Tensor, Tensor]:
        """G's cross-entropy on the batch's actions and its regulariser lambda * mean(logit^2),
        both over the rows G trains on (all of them, but for the held-out rows of ``own``)."""
        logits = logits.float()
        per_row = F.cross_entropy(logits, batch.action, reduction="none")
        squares = logits.pow(2).mean(-1)
        if self._imitation_weight is None or batch.index is None:
            return per_row.mean(), self.config.imitation_regulariser * squares.mean()
        weight = self._imitation_weight[batch.index]
        total = weight.sum().clamp_min(1.0)
        return (
            (weight * per_row).sum() / total,
            self.config.imitation_regulariser * (weight * squares).sum() / total,
        )

    @torch.no_grad()
    def heldout_imitation_loss(self) -> Tensor:
        """G's mean cross-entropy on the held-out rows of the attached data set (float32)."""
        assert self._data is not None and self._imitation_heldout is not None
        assert self.q.imitation is not None
        rows, data, net = self._imitation_heldout.cpu(), self._data, self.q.imitation

        def per_row(part: slice) -> Tensor:
            index = rows[part]
            logits = net(data.observations[index].to(self.device)).float()
            actions = data.actions[index].to(self.device)
            return F.cross_entropy(logits, actions, reduction="none").unsqueeze(0)

        return chunked_table(per_row, len(rows), 4096).mean()

    @torch.no_grad()
    def check_imitation(self) -> None:
        """The early stop of ``own``: keep G's best weights by held-out loss; after
        ``imitation_patience`` checks without improvement, restore them and stop G (with a
        patience of 0 the held-out loss is still tracked, and G never stops)."""
        assert self.q.imitation is not None
        loss = self.heldout_imitation_loss()
        if loss < self.imitation_best_loss:
            self.imitation_best_loss.copy_(loss)
            self.imitation_best.load_state_dict(self.q.imitation.state_dict())
            self.imitation_bad_checks.zero_()
            return
        self.imitation_bad_checks += 1
        patience = self.config.imitation_patience
        if patience > 0 and int(self.imitation_bad_checks) >= patience:
            self.q.imitation.load_state_dict(self.imitation_best.state_dict())
            self.q.imitation.requires_grad_(False)
            self.imitation_stopped.fill_(True)

    @torch.no_grad()
    def cached_priors(self, index: Tensor | None) -> tuple[Tensor | None, Tensor | None]:
        """The frozen priors' values at the batch's s and s' ``[H, B, A]``, gathered from a
        table computed once per data set (``Algorithm.data_table``; float32, chunks of 4096
        states); ``(None, None)`` where they are not cacheable (shared torso, no data
        attached, hand-made batch)."""
        if self.q.prior_torso is None or index is None:
            return None, None

        def table(observations: Tensor) -> Tensor:
            return chunked_table(
                lambda rows: self.q.prior_values(observations[rows]), len(observations), 4096
            )

        tables = self.data_table(
            lambda data: (table(data.observations), table(data.next_observations))
        )
        if tables is None:
            return None, None
        prior_obs, prior_next = tables
        return prior_obs[:, index], prior_next[:, index]

    def update(self, batch: Batch) -> dict[str, Tensor]:
        cfg = self.config
        prior, prior_next = self.cached_priors(batch.index)
        target_next = self.cached_target(batch.index)
        logits_obs, logits_next = self.cached_logits(batch.index)
        q_all, logits, next_q = self.fast(self.forward_terms)(
            batch.obs,
            batch.next_obs,
            self.c_pi,
            prior,
            prior_next,
            target_next,
            logits_obs,
            logits_next,
        )
        y = self.target_from(batch.reward, batch.terminal, next_q)
        idx = batch.action.view(1, -1, 1).expand(q_all.shape[0], -1, 1)
        q_data = q_all.gather(2, idx).squeeze(2)  # [H, B]
        loss = masked_ensemble_loss(huber(q_data, y.expand_as(q_data)), batch.mask)
        conservative = None
        if cfg.cql_alpha > 0:
            per_head = torch.logsumexp(q_all.float(), dim=2) - q_data.float()  # [H, B], >= 0
            conservative = masked_ensemble_loss(per_head, batch.mask)
            loss = loss + cfg.cql_alpha * conservative
        imitation_loss = None
        learn_imitation = logits is not None and not (
            self.own_imitation and bool(self.imitation_stopped)
        )
        if logits is not None:  # a stopped G's loss is only reported (no graph then)
            imitation_loss, regulariser = self.imitation_terms(logits, batch)
            if learn_imitation:  # with "own", G's graph is apart: each net gets its own grads
                loss = loss + imitation_loss + regulariser
        self.opt.zero_grad(set_to_none=True)
        if self.own_imitation:
            self.imitation_opt.zero_grad(set_to_none=True)
        loss.backward()
        grad_norm = clip_and_step(self.opt, self.params, cfg.grad_clip)
        if self.own_imitation and learn_imitation:
            clip_and_step(self.imitation_opt, self.imitation_params, cfg.grad_clip)

        metrics = {"loss": loss.detach(), "grad_norm": grad_norm, "target_mean": y.mean()}
        if imitation_loss is not None:
            metrics["imitation_loss"] = imitation_loss.detach()
        if self.own_imitation:
            metrics["imitation_heldout_best"] = self.imitation_best_loss.clone()
            metrics["imitation_stopped"] = self.imitation_stopped.float()
        if conservative is not None:
            metrics["cql_regulariser"] = conservative.detach()
        with torch.no_grad():
            q_det = q_all.detach()
            sigma_data = q_data.detach().std(0).mean()
            metrics["q_data_mean"] = q_data.detach().mean()
            metrics["sigma_data"] = sigma_data
        if cfg.auto_c_pi:
            # C_pi grows while the policy's actions are more uncertain than the data's.
            with torch.no_grad():
                _, std = ensemble_mean_std(q_det)
                pi = (q_det.mean(0) - self.c_pi * std).argmax(-1)
                sigma_pi = std.gather(1, pi.unsqueeze(1)).mean()
            c_pi_loss = -self.log_c_pi.exp() * (sigma_pi - sigma_data)
            self.c_pi_opt.zero_grad(set_to_none=True)
            c_pi_loss.backward()
            self.c_pi_opt.step()
            metrics["sigma_policy"] = sigma_pi
        metrics["c_pi"] = self.c_pi

        self.updates += 1
        if int(self.updates) % cfg.target_update_every == 0:
            hard_update(self.q_target, self.q)
        if (
            self.own_imitation
            and self._imitation_heldout is not None
            and not bool(self.imitation_stopped)
            and int(self.updates) % cfg.imitation_check_every == 0
        ):
            self.check_imitation()
        return metrics

    @torch.no_grad()
    def act(self, obs: Tensor, deterministic: bool = True) -> Tensor:
        q, logits = self.q.values_and_logits(obs)
        return self.pessimistic(q, self.c_pi, logits).argmax(-1)

    @torch.no_grad()
    def behaviour(self, obs: Tensor) -> tuple[Tensor, Tensor] | None:
        """The support filter's behaviour model G(.|s) ``[B, A]`` and the actions it allows
        (bool ``[B, A]``); None without the filter (``pebl ensemble-stats``)."""
        logits = self.q.logits(obs)
        if logits is None:
            return None
        return logits.float().softmax(-1), supported(logits, self.config.support_threshold)

    @torch.no_grad()
    def value_parts(self, obs: Tensor, action: Tensor) -> tuple[Tensor, Tensor]:
        """Each head's value at ``action`` split into its trained head's and its prior's
        terms, ``[H, B]`` each (``pebl ensemble-stats``: which of the two the spread comes
        from)."""
        idx = action.view(1, -1, 1).expand(self.config.heads, -1, 1)
        trainable, prior = self.q.parts(obs)
        return trainable.gather(2, idx).squeeze(2), prior.gather(2, idx).squeeze(2)

    @torch.no_grad()
    def value(self, obs: Tensor, action: Tensor) -> ValueEstimate:
        q = self.q(obs)
        idx = action.view(1, -1, 1).expand(q.shape[0], -1, 1)
        mean, std = ensemble_mean_std(q.gather(2, idx).squeeze(2))
        return ValueEstimate(mean=mean, std=std, lower=mean - self.c_pi * std)
