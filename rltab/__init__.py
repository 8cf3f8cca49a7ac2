"""rltab: tabular reinforcement learning on Stable-Baselines3's interface, with exact planning and Rerun.

The algorithms (which import torch) load on first use, so ``import rltab`` and the CLI stay fast.
"""

from typing import Any

import rltab.envs  # noqa: F401  (registers rltab/GridWorld-v0)

__version__ = "0.1.0"
_LAZY = {
    "QLearning": "rltab.algos",
    "SARSA": "rltab.algos",
    "DoubleQLearning": "rltab.algos",
    "ExpectedSARSA": "rltab.algos",
    "TabularPolicy": "rltab.algos",
    "TabularAlgorithm": "rltab.algos",
    "RerunCallback": "rltab.callbacks",
    "train_many": "rltab.engine.many",
    "TabularModel": "rltab.model",
}
__all__ = [*_LAZY, "__version__"]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'rltab' has no attribute {name!r}")
