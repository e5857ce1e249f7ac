"""A trained policy for deployment: ``pebl.load_policy(path)`` -> :class:`Policy`.

A policy file (``policy.pt`` of a training run) holds what inference needs and nothing else:
the networks that act and value (each algorithm's ``inference_state``: no target networks,
no optimizer state, no counters, no random streams), the pessimism coefficient of an ensemble,
and a JSON description (``policy_json``): algorithm and config, observation shape, action
space, and the out-of-distribution calibration. Training checkpoints keep everything else.
Files written before this format (the whole algorithm state, ``pebl-checkpoint-v1-policy``)
and training checkpoints load too (older files take their spaces from the environment they
name); only policy files carry a calibration.

:class:`Policy` needs no environment. For a batch of observations (numpy or torch, or a single
observation without the batch axis) it gives

- ``act(obs)``: the algorithm's deterministic action (an ensemble's: argmax of the lower bound
  ``mean - C_pi * std``; continuous: ``tanh`` of the actor's mean);
- ``value(obs, action)``: the value estimate at given actions: ``mean``, ``std``, ``lower``;
- ``uncertainty(obs)``: the action with its ``mean``, ``std``, ``lower`` and the flag ``ood``.

``ood`` is calibrated on the training data: at the end of training, pebl computes the ensemble
spread sigma at the data's own actions over a seeded sample of the training transitions and
stores its 99th percentile (``OOD_QUANTILE``; the file states the quantile, the rows and the
seed); a state is flagged when sigma at the policy's chosen action exceeds it. So about 1 % of
the training data's own (state, action) pairs would be flagged, and a state the ensemble has not
seen, where the heads disagree, is.

Algorithms without an ensemble (DDQN, discrete CQL, BCQ, SAC, CQL, BCQ-VAE) have no sigma:
``std`` and ``lower`` are NaN and ``ood`` is always False; without a critic (BC, Gaussian BC)
``mean`` is NaN too. Everything runs without gradients, on the device given to
:func:`load_policy` (``cpu``, ``cuda``, ``cuda:1``).

The same computation is one ``nn.Module`` per algorithm family (:func:`inference_module`),
whose ``forward(obs)`` returns ``(action, mean, std, lower, ood)``: :class:`Policy` calls it, and
``pebl export`` writes it as TorchScript or ONNX, so an exported model is this policy.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor, nn

from pebl.errors import PeblError, one_line
from pebl.io import load_torch, save_torch

if TYPE_CHECKING:
    from pebl.nets.policies import VAE
    from pebl.nets.qnets import EnsembleQNetwork

POLICY_FORMAT = "pebl-policy-v2"
#: training checkpoints, and policy files before POLICY_FORMAT (``<this>-policy``)
LEGACY_FORMAT = "pebl-checkpoint-v1"
OOD_QUANTILE = 0.99
#: sigma is calibrated on at most this many training transitions (seeded sample)
CALIBRATION_ROWS = 16_384
OUTPUTS = ("action", "mean", "std", "lower", "ood")


def inference_keys(algo: Any) -> tuple[str, ...]:
    """The ``checkpointed`` entries inference needs (``Algorithm.inference_state``); for an
    algorithm that declares none, every module except ``*_target`` ones and every float tensor
    (a conservative default: it may keep a little more than needed, never less)."""
    if type(algo).inference_state:
        return type(algo).inference_state
    return tuple(
        k
        for k, v in algo.checkpointed.items()
        if (isinstance(v, nn.Module) and not k.endswith("_target"))
        or (isinstance(v, Tensor) and v.is_floating_point())
    )


def policy_state(algo: Any) -> dict[str, Any]:
    """The state dicts (modules) and copies (tensors) of :func:`inference_keys`."""
    out: dict[str, Any] = {}
    for key in inference_keys(algo):
        obj = algo.checkpointed[key]
        out[key] = obj.detach().clone() if isinstance(obj, Tensor) else obj.state_dict()
    return out


def load_inference_state(algo: Any, state: dict[str, Any], path: Any) -> None:
    """Load :func:`inference_keys` from ``state`` (a policy file's, or a whole algorithm
    state); the rest of the algorithm keeps its initial values (it is not used to act)."""
    from pebl.validate import check_state

    try:
        check_state(policy_state(algo), state, "")
    except PeblError as exc:
        raise PeblError(f"policy {path}: weights do not match the algorithm ({exc})") from None
    try:
        for key in inference_keys(algo):
            obj = algo.checkpointed[key]
            if isinstance(obj, Tensor):
                with torch.no_grad():
                    obj.copy_(state[key])
            else:
                obj.load_state_dict(state[key])
    except (KeyError, RuntimeError, ValueError, TypeError) as exc:
        raise PeblError(
            f"policy {path}: weights do not match the algorithm ({one_line(exc, 200) or repr(exc)})"
        ) from None
    algo._data_table = None  # tables built from earlier weights (none here, but be exact)


# --------------------------------------------------------------------------- inference modules
def _flat(obs: Tensor) -> Tensor:
    return obs.reshape(obs.shape[0], -1).to(torch.float32)


def _nan_like(t: Tensor) -> Tensor:
    return torch.full_like(t, float("nan"))


class InferenceModule(nn.Module):
    """Base: ``forward(obs [B, *obs_shape] float32) -> (action, mean, std, lower, ood)`` and
    ``value(obs, action) -> (mean, std, lower)``, each ``[B]`` (actions ``[B]`` int64 or
    ``[B, A]`` float32). ``ensemble``: whether ``std`` is the spread of an ensemble (else NaN).
    The OOD threshold is a buffer (+inf where there is none: the flag is then False)."""

    ensemble: bool = False
    sigma_threshold: Tensor  # a registered buffer

    def __init__(self, sigma_threshold: float | None = None) -> None:
        super().__init__()
        thr = math.inf if sigma_threshold is None else float(sigma_threshold)
        self.register_buffer("sigma_threshold", torch.tensor(thr, dtype=torch.float32))

    def flag(self, std: Tensor) -> Tensor:
        if not self.ensemble:
            return torch.zeros_like(std, dtype=torch.bool)
        return std > self.sigma_threshold

    def act(self, obs: Tensor) -> Tensor:
        raise NotImplementedError

    def value(self, obs: Tensor, action: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        raise NotImplementedError

    def forward(self, obs: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        action = self.act(obs)
        mean, std, lower = self.value(obs, action)
        return action, mean, std, lower, self.flag(std)


class EnsembleQPolicy(InferenceModule):
    """PEBL DDQN: heads ``[H, B, A]``; act by argmax of ``mean - C_pi std`` (one pass)."""

    ensemble = True
    c_pi: Tensor  # a registered buffer

    def __init__(
        self,
        q: EnsembleQNetwork,
        c_pi: float,
        sigma_threshold: float | None,
        support_threshold: float = 0.0,
    ) -> None:
        super().__init__(sigma_threshold)
        self.q = q
        self.support_threshold = float(support_threshold)  # PEBL DDQN's support filter
        self.register_buffer("c_pi", torch.tensor(float(c_pi), dtype=torch.float32))

    def _stats(self, obs: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Mean, std, lower bound ``[B, A]`` and the lower bound acting ranks (-inf on the
        actions the support filter removes, when it is on)."""
        q, logits = self.q.values_and_logits(obs)
        std, mean = torch.std_mean(q, dim=0, correction=1)  # [B, A]
        lower = mean - self.c_pi * std
        ranked = lower
        if logits is not None:
            from pebl.algos.pebl_ddqn import supported

            ranked = lower.masked_fill(~supported(logits, self.support_threshold), -torch.inf)
        return mean, std, lower, ranked

    def act(self, obs: Tensor) -> Tensor:
        return self._stats(obs)[3].argmax(-1)

    def value(self, obs: Tensor, action: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        idx = action.view(1, -1, 1)
        q = self.q(obs)
        per_head = q.gather(2, idx.expand(q.shape[0], -1, 1)).squeeze(2)  # [H, B]
        std, mean = torch.std_mean(per_head, dim=0, correction=1)
        return mean, std, mean - self.c_pi * std

    def forward(self, obs: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        mean, std, lower, ranked = self._stats(obs)  # the network runs once for act and value
        action = ranked.argmax(-1)
        idx = action.unsqueeze(1)
        mean, std, lower = (t.gather(1, idx).squeeze(1) for t in (mean, std, lower))
        return action, mean, std, lower, self.flag(std)


class QPolicy(InferenceModule):
    """DDQN, discrete CQL: one Q-network ``[B, A]``, greedy."""

    def __init__(self, q: nn.Module) -> None:
        super().__init__()
        self.q = q

    def act(self, obs: Tensor) -> Tensor:
        return self.q(obs).argmax(-1)

    def value(self, obs: Tensor, action: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        mean = self.q(obs).gather(1, action.view(-1, 1)).squeeze(1)
        return mean, _nan_like(mean), _nan_like(mean)


class LogitPolicy(InferenceModule):
    """Discrete BC: argmax of the logits; no value (NaN)."""

    def __init__(self, policy: nn.Module) -> None:
        super().__init__()
        self.policy = policy

    def act(self, obs: Tensor) -> Tensor:
        return self.policy(obs).argmax(-1)

    def value(self, obs: Tensor, action: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        nan = _nan_like(_flat(obs)[:, 0])
        return nan, nan, nan


class DiscreteBCQPolicy(InferenceModule):
    """Discrete BCQ: argmax of Q over the actions the imitation head allows."""

    def __init__(self, net: nn.Module, threshold: float) -> None:
        super().__init__()
        self.net, self.threshold = net, float(threshold)

    def act(self, obs: Tensor) -> Tensor:
        from pebl.algos.bcq_discrete import filtered_argmax

        q, logits = self.net(obs)
        return filtered_argmax(q, logits, self.threshold)

    def value(self, obs: Tensor, action: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        mean = self.net(obs)[0].gather(1, action.view(-1, 1)).squeeze(1)
        return mean, _nan_like(mean), _nan_like(mean)


class ActorCriticPolicy(InferenceModule):
    """SAC, CQL (``c_pi`` None: ``min(Q1, Q2)``) and PEBL SAC (per-head minimum over the two
    critics, then mean and std over the H heads): act ``tanh(actor mean)``."""

    c_pi: Tensor  # a registered buffer

    def __init__(
        self,
        actor: nn.Module,
        critic: nn.Module,
        c_pi: float | None = None,
        sigma_threshold: float | None = None,
    ) -> None:
        super().__init__(sigma_threshold)
        self.actor, self.critic = actor, critic
        self.ensemble = c_pi is not None
        self.register_buffer("c_pi", torch.tensor(0.0 if c_pi is None else float(c_pi)))

    def act(self, obs: Tensor) -> Tensor:
        return torch.tanh(self.actor(_flat(obs))[0])

    def value(self, obs: Tensor, action: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        per_head = self.critic(_flat(obs), action.to(torch.float32)).min(0).values  # [H, B]
        if not self.ensemble:
            mean = per_head[0]
            return mean, _nan_like(mean), _nan_like(mean)
        std, mean = torch.std_mean(per_head, dim=0, correction=1)
        return mean, std, mean - self.c_pi * std


class ActorPolicy(InferenceModule):
    """Gaussian BC: ``tanh(actor mean)``; no value (NaN)."""

    def __init__(self, actor: nn.Module) -> None:
        super().__init__()
        self.actor = actor

    def act(self, obs: Tensor) -> Tensor:
        return torch.tanh(self.actor(_flat(obs))[0])

    def value(self, obs: Tensor, action: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        nan = _nan_like(_flat(obs)[:, 0])
        return nan, nan, nan


class BCQPolicy(InferenceModule):
    """Continuous BCQ: the best (by Q1) of ``n`` perturbed generated actions per state.

    The ``n`` latents are a buffer drawn once, on the CPU, from the generator BCQ's
    deterministic ``act`` seeds (``ACT_SEED``): on the CPU this is exactly BCQ's action, and the
    policy is the same function on every device (BCQ's own ``act`` on a GPU draws its latents
    from the GPU's generator, other numbers)."""

    latents: Tensor  # a registered buffer

    def __init__(
        self, vae: VAE, actor: nn.Module, critic: nn.Module, samples: int, latent_dim: int
    ) -> None:
        from pebl.algos.bcq import ACT_SEED

        super().__init__()
        self.vae, self.actor, self.critic = vae, actor, critic
        gen = torch.Generator(device="cpu").manual_seed(ACT_SEED)
        self.register_buffer("latents", torch.randn((samples, latent_dim), generator=gen))

    def act(self, obs: Tensor) -> Tensor:
        n = self.latents.shape[0]
        s = _flat(obs).repeat_interleave(n, 0)
        noise = self.latents.repeat(obs.shape[0], 1)
        candidates = self.actor(s, self.vae.sample(s, noise))  # [B * n, A]
        q1 = self.critic(s, candidates)[0, 0].view(-1, n)
        best = q1.argmax(1) + torch.arange(q1.shape[0], device=s.device) * n
        return candidates[best]

    def value(self, obs: Tensor, action: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        mean = self.critic(_flat(obs), action.to(torch.float32))[0, 0]
        return mean, _nan_like(mean), _nan_like(mean)


def inference_module(algo: Any, sigma_threshold: float | None = None) -> InferenceModule:
    """The inference module of a built (and loaded) algorithm; it shares the algorithm's
    networks (no copy), in eval mode. ``sigma_threshold``: the OOD threshold (ensembles)."""
    from pebl.algos.bc import BC
    from pebl.algos.bc_continuous import GaussianBC
    from pebl.algos.bcq import BCQ
    from pebl.algos.bcq_discrete import DiscreteBCQ
    from pebl.algos.ddqn import DDQN
    from pebl.algos.pebl_ddqn import PeblDDQN
    from pebl.algos.pebl_sac import PeblSAC
    from pebl.algos.sac import SAC

    module: InferenceModule
    # Subclasses before their bases: PeblSAC and CQL are SACs, discrete CQL is a DDQN.
    if isinstance(algo, PeblDDQN):
        module = EnsembleQPolicy(
            algo.q, float(algo.c_pi), sigma_threshold, algo.config.support_threshold
        )
    elif isinstance(algo, DiscreteBCQ):
        module = DiscreteBCQPolicy(algo.net, algo.config.threshold)
    elif isinstance(algo, DDQN):
        module = QPolicy(algo.q)
    elif isinstance(algo, BC):
        module = LogitPolicy(algo.policy)
    elif isinstance(algo, PeblSAC):
        module = ActorCriticPolicy(algo.actor, algo.critic, float(algo.c_pi.value), sigma_threshold)
    elif isinstance(algo, SAC):
        module = ActorCriticPolicy(algo.actor, algo.critic)
    elif isinstance(algo, GaussianBC):
        module = ActorPolicy(algo.actor)
    elif isinstance(algo, BCQ):
        module = BCQPolicy(
            algo.vae, algo.actor, algo.critic, algo.config.act_samples, algo.vae.latent_dim
        )
    else:
        raise PeblError(f"{type(algo).__name__}: no inference module for this algorithm")
    return module.to(algo.device).eval()


# --------------------------------------------------------------------------- calibration
@torch.no_grad()
def sigma_calibration(
    module: InferenceModule,
    observations: Tensor,
    actions: Tensor,
    seed: int,
    quantile: float = OOD_QUANTILE,
    rows: int = CALIBRATION_ROWS,
    chunk: int = 4096,
) -> dict[str, Any] | None:
    """The OOD threshold: the ``quantile`` of sigma at the data's own actions, over at most
    ``rows`` transitions drawn without replacement (a generator seeded with ``seed``, so the
    numbers of a run never move). None for a module without an ensemble."""
    if not module.ensemble or observations.shape[0] == 0:
        return None
    n = observations.shape[0]
    index = torch.arange(n)
    if n > rows:
        gen = torch.Generator().manual_seed(int(seed))
        index = torch.randperm(n, generator=gen)[:rows].sort().values
    index = index.to(observations.device)
    sigmas = []
    for part in index.split(chunk):
        sigmas.append(module.value(observations[part].to(torch.float32), actions[part])[1])
    sigma = torch.cat(sigmas).double().cpu()
    return {
        "quantile": quantile,
        "sigma_threshold": float(torch.quantile(sigma, quantile)),
        "statistic": "ensemble std at the data's own actions (training transitions)",
        "method": "torch.quantile, linear interpolation",
        "rows": int(index.numel()),
        "of": int(n),
        "seed": int(seed),
        "sigma_mean": float(sigma.mean()),
    }


# --------------------------------------------------------------------------- files
def policy_description(
    algo_name: str,
    obs_shape: tuple[int, ...],
    n_actions: int,
    discrete: bool,
    obs_dtype: str,
    ensemble: bool,
    calibration: dict[str, Any] | None,
) -> dict[str, Any]:
    """The JSON part of a policy file: what a user of the policy needs to know."""
    if discrete:
        action = {"kind": "discrete", "n": int(n_actions)}
    else:
        action = {"kind": "continuous", "dim": int(n_actions), "low": -1.0, "high": 1.0}
    return {
        "algo": algo_name,
        "obs_shape": [int(d) for d in obs_shape],
        "obs_dtype": obs_dtype,
        "action": action,
        "ensemble": bool(ensemble),
        "ood": calibration,
        "outputs": list(OUTPUTS),
    }


def write_policy_file(
    path: str | Path,
    algo: Any,
    algo_name: str,
    identity: dict[str, Any],
    description: dict[str, Any],
) -> None:
    """Write a policy file (atomically): inference state, identity and description."""
    save_torch(
        path,
        {
            "format": POLICY_FORMAT,
            "identity_json": json.dumps(identity),
            "policy_json": json.dumps(description),
            "algorithm": policy_state(algo),
        },
    )


def _device(device: str | torch.device) -> torch.device:
    from pebl.validate import check_device

    return check_device(device)


def _description(raw: Any, kind: str, path: Any) -> tuple[dict[str, Any], tuple[int, ...], int]:
    """A policy file's ``policy_json``, checked: a JSON object with ``obs_shape`` (positive
    integers), ``action`` (of the algorithm's ``kind``, its ``n`` or ``dim`` a positive
    integer) and ``ood`` (None, or an object whose ``sigma_threshold`` is None or a number).
    Returns it, the shape and the action size."""
    from pebl.validate import json_object

    description = json_object(raw, f"policy {path}: policy_json")
    shape, action = description.get("obs_shape"), description.get("action")
    size_key = "n" if kind == "discrete" else "dim"
    size = action.get(size_key) if isinstance(action, dict) else None
    if isinstance(action, dict) and action.get("kind") != kind:
        size = None  # a description of the other action kind than the algorithm's
    if (
        not isinstance(shape, list)
        or not shape
        or not all(isinstance(d, int) and not isinstance(d, bool) and d >= 1 for d in shape)
    ):
        raise PeblError(f"policy {path}: obs_shape {shape!r} is not a list of sizes >= 1")
    if isinstance(size, bool) or not isinstance(size, int) or size < 1:
        raise PeblError(
            f"policy {path}: action {action!r} states no {kind} action size {size_key!r} >= 1"
        )
    ood = description.get("ood")
    threshold = ood.get("sigma_threshold") if isinstance(ood, dict) else None
    if (ood is not None and not isinstance(ood, dict)) or (
        threshold is not None
        and (isinstance(threshold, bool) or not isinstance(threshold, int | float))
    ):
        raise PeblError(f"policy {path}: ood {ood!r} is not a calibration")
    return description, tuple(shape), size


def read_algorithm(path: str | Path, device: str | torch.device = "cpu"):
    """Rebuild the trained algorithm of a policy file (or an older policy file, or a training
    checkpoint) on ``device``, with the inference state loaded.

    Returns ``(algo, identity, description)``; the description of an older file has no
    calibration (``ood`` None) and takes its spaces from the environment the file names."""
    from pebl import algos
    from pebl.config import from_dict
    from pebl.memory import check_fits
    from pebl.validate import check_config, json_object, parameter_bytes

    dev = _device(device)
    blob = load_torch(path, "policy")
    fmt = str(blob.get("format", "")) if isinstance(blob, dict) else ""
    if fmt != POLICY_FORMAT and not fmt.startswith(LEGACY_FORMAT):
        raise PeblError(f"policy {path}: not a pebl policy or checkpoint file")
    if "identity_json" not in blob:
        raise PeblError(f"policy {path}: lacks identity_json")
    identity = json_object(blob["identity_json"], f"policy {path}: identity_json")
    name = identity.get("algo")
    if not isinstance(name, str):
        raise PeblError(f"policy {path}: names no algorithm (algo {name!r})")
    cls, config_cls, kind = algos.lookup(name)
    if not isinstance(identity.get("config"), dict):
        raise PeblError(f"policy {path}: its config is not a JSON object")
    try:
        config = from_dict(config_cls, identity["config"])
    except TypeError as exc:
        raise PeblError(f"policy {path}: malformed config ({exc})") from None
    check_config(config, f"policy {path}: {name}")
    if "policy_json" in blob:  # policy files, and checkpoints written since they exist
        description, obs_shape, n_actions = _description(blob["policy_json"], kind, path)
    else:
        from pebl.envs import env_spaces

        env = identity.get("env")
        if not env:
            raise PeblError(f"policy {path}: states neither its spaces nor an environment")
        if not isinstance(env, str):
            raise PeblError(f"policy {path}: its environment {env!r} is not an id")
        obs_shape, n_actions = env_spaces(env)
        description = policy_description(
            name,
            obs_shape,
            n_actions,
            kind == "discrete",
            "unknown",
            cls.name in ("pebl_ddqn", "pebl_sac"),  # the ensembles, named variants included
            None,
        )
    check_fits(
        parameter_bytes(config, obs_shape, n_actions, kind == "discrete"),
        f"policy {path}'s networks",
        dev,
    )
    algo = cls(obs_shape, n_actions, config, device=dev)
    load_inference_state(algo, blob.get("algorithm", {}), path)
    algo.train_mode(False)
    return algo, identity, description


# --------------------------------------------------------------------------- the policy
@dataclass
class ValueOutput:
    """Value estimates at given (or chosen) actions; NaN where the algorithm has none."""

    mean: Any
    std: Any
    lower: Any


@dataclass
class Prediction:
    """:meth:`Policy.uncertainty`'s answer for each state: the action, its value estimate
    ``mean``, the ensemble spread ``std`` and ``lower = mean - C_pi std`` at that action, and
    ``ood``: ``std`` above the calibrated threshold (always False without an ensemble)."""

    action: Any
    mean: Any
    std: Any
    lower: Any
    ood: Any


class Policy:
    """A trained policy without an environment (see the module docstring)."""

    def __init__(
        self,
        module: InferenceModule,
        description: dict[str, Any],
        identity: dict[str, Any] | None = None,
    ) -> None:
        self.module = module.eval()
        self.description = description
        self.identity = identity or {}
        self.algo: str = description["algo"]
        self.obs_shape: tuple[int, ...] = tuple(description["obs_shape"])
        self.discrete: bool = description["action"]["kind"] == "discrete"
        self.n_actions: int = int(description["action"]["n" if self.discrete else "dim"])
        self.ensemble: bool = module.ensemble
        ood = description.get("ood") or {}
        self.ood_quantile: float | None = ood.get("quantile")
        #: the sigma above which a state is flagged; None: no calibration (flag always False)
        self.sigma_threshold: float | None = ood.get("sigma_threshold")

    @property
    def device(self) -> torch.device:
        return self.module.sigma_threshold.device

    def to(self, device: str | torch.device) -> Policy:
        """Move the policy to ``device`` (in place); returns it."""
        self.module.to(_device(device))
        return self

    # -- conversions -------------------------------------------------------------------------
    def _tensor(self, x: Any, what: str) -> tuple[Tensor, bool]:
        """``x`` as a tensor on the policy's device and whether it came as numpy."""
        if isinstance(x, Tensor):
            t, was_numpy = x.detach(), False
        else:
            arr = np.asarray(x)
            if arr.dtype.kind not in "biuf":
                raise PeblError(f"{what}: dtype {arr.dtype}; expected numbers")
            t, was_numpy = torch.from_numpy(np.ascontiguousarray(arr)), True
        if t.is_complex():
            raise PeblError(f"{what}: complex numbers; expected real ones")
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise PeblError(f"{what}: NaN or inf")
        return t.to(self.device), was_numpy

    def _obs(self, obs: Any) -> tuple[Tensor, bool, bool]:
        t, was_numpy = self._tensor(obs, "obs")
        shape = tuple(t.shape)
        if shape == self.obs_shape:
            return t.unsqueeze(0).to(torch.float32), was_numpy, True
        if len(shape) == len(self.obs_shape) + 1 and shape[1:] == self.obs_shape:
            return t.to(torch.float32), was_numpy, False
        want = ", ".join(str(d) for d in self.obs_shape)
        raise PeblError(f"obs: shape {list(shape)}; expected [batch, {want}] or [{want}]")

    def _action(self, action: Any, batch: int, single: bool) -> Tensor:
        t, _ = self._tensor(action, "action")
        if single:
            t = t.unsqueeze(0)
        if self.discrete:
            if t.is_floating_point() or t.dtype == torch.bool or tuple(t.shape) != (batch,):
                raise PeblError(
                    f"action: {t.dtype} {list(t.shape)}; expected integer "
                    f"actions of shape [{batch}]"
                )
            if batch and (int(t.min()) < 0 or int(t.max()) >= self.n_actions):
                raise PeblError(f"action: values outside 0..{self.n_actions - 1}")
            return t.long()
        if tuple(t.shape) != (batch, self.n_actions):
            raise PeblError(f"action: shape {list(t.shape)}; expected [{batch}, {self.n_actions}]")
        return t.to(torch.float32)

    @staticmethod
    def _out(t: Tensor, was_numpy: bool, single: bool) -> Any:
        if single:
            t = t[0]
        return t.cpu().numpy() if was_numpy else t

    # -- the interface -----------------------------------------------------------------------
    @torch.no_grad()
    def act(self, obs: Any) -> Any:
        """The deterministic action for each observation (int64, or float32 ``[A]``)."""
        t, was_numpy, single = self._obs(obs)
        return self._out(self.module.act(t), was_numpy, single)

    @torch.no_grad()
    def value(self, obs: Any, action: Any) -> ValueOutput:
        """``mean``, ``std`` and ``lower`` at the given actions (NaN where not defined)."""
        t, was_numpy, single = self._obs(obs)
        a = self._action(action, t.shape[0], single)
        return ValueOutput(*(self._out(v, was_numpy, single) for v in self.module.value(t, a)))

    @torch.no_grad()
    def uncertainty(self, obs: Any) -> Prediction:
        """The action for each observation with its value, spread, lower bound and OOD flag."""
        t, was_numpy, single = self._obs(obs)
        return Prediction(*(self._out(v, was_numpy, single) for v in self.module(t)))

    def __repr__(self) -> str:
        kind = f"{self.n_actions} actions" if self.discrete else f"{self.n_actions}-dim actions"
        return (
            f"Policy({self.algo}, obs {list(self.obs_shape)}, {kind}, "
            f"sigma_threshold={self.sigma_threshold}, device={self.device})"
        )


def load_policy(path: str | Path, device: str | torch.device = "cpu") -> Policy:
    """Load a policy file (``policy.pt``; older policy files and training checkpoints too) as a
    :class:`Policy` on ``device``. Needs no environment (older files: the one they name)."""
    algo, identity, description = read_algorithm(path, device)
    threshold = (description.get("ood") or {}).get("sigma_threshold")
    return Policy(inference_module(algo, threshold), description, identity)


__all__ = [
    "Policy",
    "Prediction",
    "ValueOutput",
    "load_policy",
    "inference_module",
    "sigma_calibration",
    "POLICY_FORMAT",
    "OOD_QUANTILE",
]
