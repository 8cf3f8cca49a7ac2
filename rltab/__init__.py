"""rltab: tabular reinforcement learning on Stable-Baselines3's interface, with exact planning and Rerun.

The algorithms (which import torch) load on first use, so ``import rltab`` and the CLI stay fast.
"""

import sys
from pathlib import Path
from typing import Any


def _launched_as_command() -> bool:
    """Whether this process is the ``rltab`` command (its console script, or ``python -m rltab``)."""
    argv = sys.orig_argv
    as_module = "-m" in argv[:-1] and argv[argv.index("-m") + 1] == "rltab"
    return as_module or Path(sys.argv[0]).stem == "rltab"


if _launched_as_command():  # a Ctrl-C while the command imports exits quietly
    from rltab import signals as _signals

    _signals.exit_at_once_on_signal()
    _signals.pause_for_test("import")
else:  # the command registers the envs where it makes them (rltab.envs), so --help and bad input skip gymnasium
    import rltab.envs  # noqa: F401  (registers rltab/GridWorld-v0 and rltab/MDP-v0)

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
