"""pebl: uncertainty-aware offline deep reinforcement learning.

PEBL learns and acts on the lower bound ``mean - c * std`` of a bootstrap ensemble of Q-heads
with randomized priors. See README.md for a tour.

``pebl.load_policy(path)`` loads a trained policy for deployment (``pebl.policy.Policy``: act,
value and uncertainty with an out-of-distribution flag; no environment needed).
"""

from __future__ import annotations

from typing import Any

__version__ = "0.1.0"

# Imported on first use (module __getattr__), so that ``import pebl`` and ``pebl --help`` do
# not pay for importing torch.
_LAZY = {"load_policy": "pebl.policy", "Policy": "pebl.policy", "Prediction": "pebl.policy"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'pebl' has no attribute {name!r}")


__all__ = ["__version__", "load_policy", "Policy", "Prediction"]
