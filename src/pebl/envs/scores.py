"""D4RL normalised scores: ``100 · (R − R_min) / (R_max − R_min)``.

Reference returns as D4RL publishes them (``d4rl/infos.py`` and the ``ref_min_score`` /
``ref_max_score`` of its env registrations): maze2d-v1 (sparse and dense) and the MuJoCo
locomotion tasks, whose references are the same for every data set (random, medium,
medium-replay, medium-expert, expert) and version (v0, v1, v2). They are used as they are:
D4RL's maze2d R_max came from a controller whose waypoints went stale after its first episode,
so recomputing it gives other numbers (docs/data.md), and scores above 100 are normal on maze2d.

A check of pebl's re-created maze2d against R_min (uniform random actions, 200 episodes,
± standard error; measured 2026-12-12): sparse umaze 32.0 ± 4.3 (D4RL 23.85), medium
20.7 ± 4.0 (13.13), large 10.4 ± 3.0 (6.7); dense 76.6 ± 4.1 (68.5), 52.0 ± 6.0 (44.3),
45.1 ± 6.4 (30.6). Each gap is 1–2 standard errors, but all six are higher: a small dynamics
difference from D4RL's MuJoCo 2.x cannot be ruled out without its binaries.

Keys accepted by :func:`normalized_score`: pebl ids (``maze2d:umaze``, ``maze2d:medium-dense``,
``mujoco:hopper-medium``, ``hopper``), gymnasium ids (``Hopper-v4``) and D4RL names
(``maze2d-umaze-v1``, ``maze2d-large-dense-v1``, ``hopper-medium-v2``,
``walker2d-medium-replay-v0``). maze2d ``-v0``
names (shorter episodes, other references) and ``maze2d-eval-*`` are not covered: None.
"""

from __future__ import annotations

import math
import re

# (R_min, R_max) per task.
MAZE2D_REFERENCES: dict[str, tuple[float, float]] = {
    "umaze": (23.85, 161.86),
    "medium": (13.13, 277.39),
    "large": (6.7, 273.99),
    "umaze-dense": (68.537689, 193.66285642381482),
    "medium-dense": (44.264742, 297.4552547777125),
    "large-dense": (30.569041, 303.4857382709002),
}
LOCOMOTION_REFERENCES: dict[str, tuple[float, float]] = {
    "halfcheetah": (-280.178953, 12135.0),
    "hopper": (-20.272305, 3234.3),
    "walker2d": (1.629008, 4592.3),
}

# The mean episode return of D4RL's own -v2 locomotion files, for setting pebl's regenerated
# data sets beside them (pebl cannot download the files). Computed from the files by two
# public repositories that agree: YuweiYin/UBC_CPSC_533V (Project/log/get_offline_data/*.log,
# commit 9f2592a6) and RamiRibat/decision-transformer-ammi (gym/config/dt_gym_*.py, 0b559e1d).
D4RL_V2_DATASET_RETURNS: dict[str, float] = {
    "hopper-random": 18.4,
    "hopper-medium": 1422.1,
    "hopper-medium-replay": 467.3,
    "hopper-expert": 3511.4,
    "walker2d-random": 1.9,
    "walker2d-medium": 2852.1,
    "walker2d-medium-replay": 682.7,
    "walker2d-expert": 4920.5,
    "halfcheetah-random": -288.8,
    "halfcheetah-medium": 4770.3,
    "halfcheetah-medium-replay": 3093.3,
    "halfcheetah-expert": 10656.4,
}

_MAZE_ID = re.compile(r"^maze2d:(umaze|medium|large)(-dense|-sparse)?$")
_MAZE_D4RL = re.compile(r"^maze2d-(umaze|medium|large)(-dense|-sparse)?-v1$")
_LOCO = re.compile(
    r"^(?:(?:mujoco|d4rl|gym|gymnasium):)?(halfcheetah|hopper|walker2d)"
    r"(?:-(?:random|medium|medium-replay|medium-expert|expert|full-replay))?(?:-v[0-9]+)?$"
)


def reference_returns(env_id_or_dataset_name: str) -> tuple[float, float] | None:
    """``(R_min, R_max)`` for a pebl id or D4RL name, or None where D4RL has no reference."""
    key = str(env_id_or_dataset_name).strip().lower()
    m = _MAZE_ID.match(key) or _MAZE_D4RL.match(key)
    if m is not None:
        return MAZE2D_REFERENCES[m.group(1) + ("-dense" if m.group(2) == "-dense" else "")]
    m = _LOCO.match(key)
    if m is not None:
        return LOCOMOTION_REFERENCES[m.group(1)]
    return None


def normalized_score(env_id_or_dataset_name: str, raw_return: float) -> float | None:
    """D4RL's normalised score of ``raw_return`` (×100), or None without a reference.

    E.g. ``normalized_score("maze2d:umaze", 161.86) == 100.0``.
    """
    ref = reference_returns(env_id_or_dataset_name)
    if ref is None:
        return None
    lo, hi = ref
    value = 100.0 * (float(raw_return) - lo) / (hi - lo)
    return value if math.isfinite(value) else None
