"""Q-learning (Watkins): bootstraps from the greedy value of the next state."""

from rltab.algos.base import TabularAlgorithm
from rltab.engine import core


class QLearning(TabularAlgorithm):
    """Q-learning (Watkins): bootstraps from the greedy value of the next state."""

    target = core.Q_LEARNING
