"""The checks of user input that several commands share, each a one-line :class:`PeblError`
raised before any work:

- settings: an algorithm config (:func:`check_config`: field types, and rules by field name
  that every algorithm shares), a :class:`pebl.train.TrainConfig` (:func:`check_train_config`),
  seeds (:func:`check_seed`), devices (:func:`check_device`);
- sizes against the machine: :func:`training_bytes` and :func:`parameter_bytes` (lower
  bounds, so a refusal never stops a run that would have fitted), for
  :func:`pebl.memory.check_fits` (memory that can be allocated now);
- data against what will use it: :func:`check_data_env` (an environment's observation and
  action spaces, and its acceptance of the evaluation seeds: :func:`check_env_seeds`) and
  :func:`check_no_env_data`;
- files: :func:`check_output_path`, :func:`json_object`, :func:`check_state` (a loaded
  state dict against the one a module expects, mismatches in one line).
"""

from __future__ import annotations

import dataclasses
import math
import os
import types
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, TypeGuard

import numpy as np
import torch
from torch import Tensor

from pebl.errors import PeblError, one_line

#: seeds reach numpy's legacy generator (MinAtar's) and Gymnasium, which take 32-bit seeds
SEED_MAX = 2**32 - 1


# --------------------------------------------------------------------------- settings
def _number(value: Any) -> TypeGuard[int | float]:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _integer(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


# Rules by field name, shared by every algorithm config that has the field: (test, wording).
# They state what the maths needs (a rate must move, a discount must be in (0, 1], ...), so a
# setting that parses but cannot train is refused before anything is built.
_POSITIVE_INT = (lambda v: v >= 1, "must be an integer >= 1")
_NON_NEGATIVE = (lambda v: v >= 0, "must be >= 0")
_POSITIVE = (lambda v: v > 0, "must be > 0")
_RULES: dict[str, tuple[Any, str]] = {
    "batch_size": _POSITIVE_INT,
    "heads": _POSITIVE_INT,
    "target_update_every": _POSITIVE_INT,
    "act_samples": _POSITIVE_INT,
    "target_samples": _POSITIVE_INT,
    "cql_samples": _POSITIVE_INT,
    "latent_dim": _POSITIVE_INT,
    "bc_steps": (lambda v: v >= 0, "must be an integer >= 0"),
    "gamma": (lambda v: 0 < v <= 1, "(the discount) must be in (0, 1]"),
    "mask_prob": (lambda v: 0 < v <= 1, "(the bootstrap mask probability) must be in (0, 1]"),
    "tau": (lambda v: 0 < v <= 1, "(the target-network step) must be in (0, 1]"),
    "lmbda": (lambda v: 0 <= v <= 1, "must be in [0, 1]"),
    "threshold": (lambda v: 0 <= v <= 1, "must be in [0, 1]"),
    "support_threshold": (lambda v: 0 <= v < 1, "must be in [0, 1)"),
    "grad_clip": (lambda v: v > 0, "(the gradient-norm clip) must be > 0"),
    "latent_clip": _POSITIVE,
    "cql_temperature": _POSITIVE,
    "prior_scale": _NON_NEGATIVE,
    "c_y": _NON_NEGATIVE,
    "c_pi": _NON_NEGATIVE,
    "alpha": _NON_NEGATIVE,
    "phi": _NON_NEGATIVE,
    "kl_weight": _NON_NEGATIVE,
    "cql_weight": _NON_NEGATIVE,
    "bc_weight": _NON_NEGATIVE,
    "imitation_regulariser": _NON_NEGATIVE,
    "logit_regulariser": _NON_NEGATIVE,
}
#: fields holding layer widths
WIDTH_FIELDS = ("hidden", "actor_hidden", "vae_hidden")


def _type_ok(value: Any, hint: Any) -> bool:
    """Whether ``value`` fits a config field's type hint (the hints configs use)."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        return any(_type_ok(value, h) for h in typing.get_args(hint))
    if hint is type(None):
        return value is None
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return _integer(value)
    if hint is float:
        return _number(value)
    if hint is str:
        return isinstance(value, str)
    if origin is tuple:
        (item, *_) = typing.get_args(hint)
        return isinstance(value, tuple) and all(_type_ok(v, item) for v in value)
    return True  # a type configs do not use: nothing to check


def check_config(config: Any, what: str | None = None) -> None:
    """Refuse an algorithm config whose fields have the wrong type, a float that is NaN or
    infinite, a rate that is not > 0, a zero-width layer, or a value outside its field's rule
    (:data:`_RULES`): the message names the field and what it must be."""
    name = what or type(config).__name__
    hints = typing.get_type_hints(type(config))
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        field = f"{name}.{f.name}"
        hint = hints[f.name]
        if not _type_ok(value, hint):
            expected = hint.__name__ if isinstance(hint, type) else str(hint)
            raise PeblError(f"{field}={value!r}: expected {expected.replace('typing.', '')}")
        if value is None or isinstance(value, bool | str):
            continue
        if f.name in WIDTH_FIELDS:
            if any(w < 1 for w in value):
                raise PeblError(
                    f"{field}={','.join(map(str, value))}: every layer needs a width >= 1"
                )
            continue
        if not _number(value):
            continue
        if not math.isfinite(value):
            raise PeblError(f"{field}={value}: must be a finite number")
        test, wording = _RULES.get(f.name, (None, ""))
        if f.name.endswith("learning_rate"):
            test, wording = _POSITIVE
        if test is not None and not test(value):
            raise PeblError(f"{field}={value}: {wording}")
    low, high = getattr(config, "log_std_min", None), getattr(config, "log_std_max", None)
    if _number(low) and _number(high) and not low < high:
        raise PeblError(f"{name}.log_std_min={low} must be below log_std_max={high}")


def check_seed(seed: Any, what: str = "seed") -> int:
    """A seed as an int in ``[0, SEED_MAX]``."""
    if not _integer(seed) or not 0 <= seed <= SEED_MAX:
        raise PeblError(f"{what} {seed!r}: must be an integer in [0, 2**32 - 1]")
    return int(seed)


def check_device(device: str | torch.device) -> torch.device:
    """``device`` as a torch device that exists here (``cpu``, ``cuda``, ``cuda:1``)."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise PeblError(f"device {device!r}: not a torch device (cpu, cuda, cuda:1, ...)") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise PeblError(f"device {device} requested but CUDA is not available")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise PeblError(
            f"device {device}: this machine has {torch.cuda.device_count()} CUDA device(s)"
        )
    return dev


def check_train_config(cfg: Any) -> None:
    """Refuse a :class:`pebl.train.TrainConfig` that cannot run: counts and intervals below 1
    (``eval_every`` below 0), a holdout fraction outside [0, 1), intervals that are not
    multiples of ``log_every``, a seed outside [0, 2**32 - 1], an unknown device or precision."""
    from pebl.speed import PRECISIONS

    for key in (
        "steps",
        "log_every",
        "checkpoint_every",
        "eval_episodes",
        "eval_episodes_during",
        "eval_num_envs",
    ):
        value = getattr(cfg, key)
        if not _integer(value) or value < 1:
            raise PeblError(f"{key}={value!r}: must be an integer >= 1")
    if not _integer(cfg.eval_every) or cfg.eval_every < 0:
        raise PeblError(
            f"eval_every={cfg.eval_every!r}: must be an integer >= 0 (0: final evaluation only)"
        )
    if cfg.eval_step_cap is not None and (not _integer(cfg.eval_step_cap) or cfg.eval_step_cap < 1):
        raise PeblError(f"eval_step_cap={cfg.eval_step_cap!r}: must be None or an integer >= 1")
    if not _number(cfg.holdout_fraction) or not 0.0 <= cfg.holdout_fraction < 1.0:
        raise PeblError(f"holdout_fraction must be in [0, 1), got {cfg.holdout_fraction}")
    if cfg.checkpoint_every % cfg.log_every:
        raise PeblError("checkpoint_every must be a multiple of log_every")
    if cfg.eval_every and cfg.eval_every % cfg.log_every:
        raise PeblError("eval_every must be a multiple of log_every")
    if cfg.precision not in PRECISIONS:
        raise PeblError(f"unknown precision {cfg.precision!r}; valid: {', '.join(PRECISIONS)}")
    check_seed(cfg.seed)
    check_device(cfg.device)


# --------------------------------------------------------------------------- sizes
def _layer_weights(widths: Sequence[int], n_in: int, n_out: int) -> int:
    sizes = [n_in, *widths, n_out]
    return sum(a * b + b for a, b in zip(sizes, sizes[1:], strict=False))


def parameter_bytes(config: Any, obs_shape: Sequence[int], n_actions: int, discrete: bool) -> int:
    """A lower bound on the float32 bytes of a config's trainable weights. Discrete: the torso
    ``pebl.nets.torso.make_torso`` picks for ``obs_shape`` and ``heads`` MLPs of widths
    ``hidden`` from its features to the actions. Continuous: each width field
    (:data:`WIDTH_FIELDS`) as one MLP from the flattened observation to one output, ``heads``
    times for the critics (``hidden``). Priors, second critics, imitation heads and target
    networks come on top."""
    from pebl.nets.torso import MLP_TORSO_WIDTH, is_image_shape, minatar_feature_dim

    shape = tuple(int(d) for d in obs_shape)
    n_obs = math.prod(shape)
    heads = int(getattr(config, "heads", 1))
    if discrete:
        if is_image_shape(shape):  # Conv2d(C -> 16, 3x3)
            torso, features = shape[0] * 16 * 9 + 16, minatar_feature_dim(shape)
        else:
            torso, features = (n_obs + 1) * MLP_TORSO_WIDTH, MLP_TORSO_WIDTH
        return 4 * (torso + heads * _layer_weights(config.hidden, features, n_actions))
    total = 0
    for name in WIDTH_FIELDS:
        widths = getattr(config, name, None)
        if widths is not None:
            total += (heads if name == "hidden" else 1) * _layer_weights(widths, n_obs, 1)
    return 4 * total


def training_bytes(
    config: Any, obs_shape: Sequence[int], n_actions: int, rows: int, discrete: bool
) -> int:
    """A lower bound on the bytes training ``config`` allocates beyond the data set: the
    weights with their gradients and Adam's two moments (4 x :func:`parameter_bytes`), one
    batch of observations and next observations as float32, each width layer's activations
    for a batch (``heads`` times for the value networks), and the bootstrap masks
    (``rows x heads`` booleans, drawn in float32 chunks of ``MASK_CHUNK_ROWS`` rows)."""
    from pebl.data.transitions import MASK_CHUNK_ROWS

    batch = int(config.batch_size)
    heads = int(getattr(config, "heads", 1))
    total = 4 * parameter_bytes(config, obs_shape, n_actions, discrete)
    total += 2 * 4 * batch * math.prod(int(d) for d in obs_shape)
    for name in WIDTH_FIELDS:
        widths = getattr(config, name, None)
        if widths:
            total += 4 * batch * (heads if name == "hidden" else 1) * sum(widths)
    if hasattr(config, "mask_prob"):
        total += rows * heads + 4 * MASK_CHUNK_ROWS * heads
    return total


# --------------------------------------------------------------------------- data
def _first_outside(
    x: Tensor, low: np.ndarray, high: np.ndarray, integral: bool
) -> tuple[int, float] | None:
    """Row and value of the first entry of ``x [N, *shape]`` outside ``[low, high]`` (or not
    an integer, when ``integral``); None when all are inside."""
    if x.dtype == torch.bool and (low <= 0).all() and (high >= 1).all():
        return None  # booleans are 0 and 1: inside, and integers
    # torch.tensor copies: the bounds may be read-only views (np.broadcast_to)
    lo = torch.tensor(np.asarray(low, dtype=np.float32), device=x.device)
    hi = torch.tensor(np.asarray(high, dtype=np.float32), device=x.device)
    xf = x.float()
    bad = (xf < lo) | (xf > hi)
    if integral:
        bad |= xf != xf.round()
    if not bool(bad.any()):
        return None
    row = int(torch.nonzero(bad.reshape(bad.shape[0], -1).any(1))[0, 0])
    return row, float(xf[row][bad[row]][0])


def _check_in_space(key: str, x: Tensor, space: Any, env_id: str) -> None:
    import gymnasium as gym

    if not isinstance(space, gym.spaces.Box) or len(x) == 0:
        return
    low, high = np.broadcast_to(space.low, space.shape), np.broadcast_to(space.high, space.shape)
    integral = space.dtype is not None and np.dtype(space.dtype).kind in "biu"
    if not integral and np.isinf(low).all() and np.isinf(high).all():
        return
    found = _first_outside(x, low, high, integral)
    if found is not None:
        row, value = found
        kind = "boolean " if np.dtype(space.dtype).kind == "b" else ""
        raise PeblError(
            f"data set {key}[{row}] holds {value:g}, outside env {env_id}'s "
            f"{kind}space [{float(low.min()):g}, {float(high.max()):g}]"
        )


def _env_spaces(env_id: Any, seeds: Sequence[int] | None) -> tuple[Any, Any]:
    """The observation and action spaces of env ``env_id``, after resetting it with each of
    ``seeds`` (a seed the env rejects is one PeblError line)."""
    from pebl.envs import make_env

    if not isinstance(env_id, str) or not env_id:
        raise PeblError(f"environment {env_id!r}: expected an id such as minatar:breakout")
    env = make_env(env_id)
    try:
        for s in seeds or ():
            try:
                env.reset(seed=s)
            except Exception as exc:  # numpy and gymnasium raise assorted types here
                raise PeblError(
                    f"env {env_id} rejects evaluation seed {s} "
                    f"({one_line(exc, 120)}); use a smaller --seed"
                ) from None
        return env.observation_space, env.action_space
    finally:
        env.close()


def check_env_seeds(env_id: str, low: int, high: int) -> None:
    """Refuse evaluation seeds ``low..high`` where env ``env_id`` rejects either end (MinAtar
    takes seeds below 2**32; every env refuses negative ones)."""
    _env_spaces(env_id, (low, high))


def check_data_env(
    data: Any, env_id: str, seeds: tuple[int, int] | None = None
) -> tuple[tuple[int, ...], int]:
    """Refuse a data set that does not fit environment ``env_id``: observation shape,
    observations (and next observations) inside the env's observation space, discrete
    actions inside its action set, continuous ones of its dimension and inside its bounds.
    ``seeds``: the lowest and highest reset seed evaluation will use, which the env must
    accept. Returns the env's observation shape and action size (``pebl.envs.env_spaces``)."""
    import gymnasium as gym

    obs_space, act_space = _env_spaces(env_id, seeds)
    obs_shape = tuple(obs_space.shape)
    discrete_env = isinstance(act_space, gym.spaces.Discrete)
    n_actions = int(act_space.n) if discrete_env else int(act_space.shape[0])
    if tuple(data.obs_shape) != obs_shape:
        raise PeblError(
            f"data set observations have shape {tuple(data.obs_shape)}, env "
            f"{env_id} has {obs_shape}"
        )
    if data.is_discrete != discrete_env:
        have = "discrete" if data.is_discrete else "continuous"
        raise PeblError(f"data set actions are {have}; env {env_id}'s are not")
    for key in ("observations", "next_observations"):
        _check_in_space(key, getattr(data, key), obs_space, env_id)
    if data.is_discrete:
        low, high = int(data.actions.min()), int(data.actions.max())
        if low < 0 or high >= n_actions:
            raise PeblError(
                f"data set actions span {low}..{high}; env {env_id} has {n_actions} actions"
            )
    else:
        if data.actions.shape[1] != n_actions:
            raise PeblError(
                f"data set actions have dimension {data.actions.shape[1]}; env "
                f"{env_id} has {n_actions}"
            )
        _check_in_space("actions", data.actions, act_space, env_id)
    return obs_shape, n_actions


def check_no_env_data(data: Any) -> tuple[tuple[int, ...], int]:
    """Refuse a data set that a run without an environment cannot use (continuous actions
    outside [-1, 1], the range of pebl's squashed actors and of its policy files); returns its
    observation shape and action size: discrete, ``attrs["n_actions"]`` when given (the data
    set's validation checked that it covers the actions) or the largest action + 1;
    continuous, the action dimension."""
    if not data.is_discrete:
        found = _first_outside(data.actions, np.array(-1.0), np.array(1.0), False)
        if found is not None:
            raise PeblError(
                f"data set actions[{found[0]}] holds {found[1]:g}, outside [-1, 1]: "
                "pebl's continuous policies act in [-1, 1] (rescale the actions)"
            )
        return tuple(data.obs_shape), int(data.actions.shape[1])
    stated = data.attrs.get("n_actions")
    needed = int(data.actions.max()) + 1 if len(data) else 1
    return tuple(data.obs_shape), needed if stated is None else int(stated)


# --------------------------------------------------------------------------- files
def check_output_path(path: str | os.PathLike, what: str = "output") -> Path:
    """Refuse, before any work, an output path that is a directory or lies below a file."""
    path = Path(path)
    if path.is_dir():
        raise PeblError(f"{what} {path}: is a directory; give a file name")
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise PeblError(f"{what} {path}: {parent} is not a directory")
    return path


def json_object(text: Any, what: str) -> dict[str, Any]:
    """Parse ``text`` as a JSON object; anything else is one PeblError line naming ``what``."""
    import json

    if not isinstance(text, str | bytes):
        raise PeblError(f"{what}: {type(text).__name__}, expected JSON text")
    try:
        value = json.loads(text)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise PeblError(f"{what}: malformed JSON ({one_line(exc, 120)})") from None
    if not isinstance(value, dict):
        raise PeblError(f"{what}: a JSON {type(value).__name__}, expected an object")
    return value


def check_state(expected: Mapping[str, Any], given: Any, where: str) -> None:
    """Refuse a loaded state (``given``) that lacks an entry of ``expected`` (a module's or an
    algorithm's ``state_dict()``, nested), or holds a tensor of another shape there, naming the
    first such entry: ``q.head.0.weight: shape [8, 1024] in the file, [16, 1024] here``.
    Entries only ``given`` has, and optimizer internals, are left to ``load_state_dict``."""
    if not isinstance(given, Mapping):
        raise PeblError(f"{where or 'state'}: {type(given).__name__}, expected a state dict")
    for key, want in expected.items():
        name = f"{where}.{key}" if where else str(key)
        if key not in given:
            raise PeblError(f"{name}: missing")
        have = given[key]
        if isinstance(want, Tensor):
            if not isinstance(have, Tensor):
                raise PeblError(f"{name}: {type(have).__name__}, expected a tensor")
            if have.shape != want.shape:
                raise PeblError(
                    f"{name}: shape {list(have.shape)} in the file, {list(want.shape)} here"
                )
        elif isinstance(want, Mapping) and key != "state":  # an optimizer's state fills later
            check_state(want, have, name)


__all__ = [
    "check_config",
    "check_train_config",
    "check_seed",
    "check_device",
    "parameter_bytes",
    "training_bytes",
    "check_data_env",
    "check_env_seeds",
    "check_no_env_data",
    "check_output_path",
    "json_object",
    "check_state",
    "SEED_MAX",
]
