"""Networks: the vectorised ensemble block with randomized priors, torsos, policies."""

from pebl.nets.ensemble import (
    EnsembleLinear,
    EnsembleMLP,
    RandomizedPriorEnsemble,
    ensemble_mean_std,
)
from pebl.nets.torso import MinAtarTorso, MLPTorso, make_torso, minatar_feature_dim

__all__ = [
    "EnsembleLinear",
    "EnsembleMLP",
    "RandomizedPriorEnsemble",
    "ensemble_mean_std",
    "MinAtarTorso",
    "MLPTorso",
    "make_torso",
    "minatar_feature_dim",
]
