"""Q-learning (Watkins): bootstraps from the greedy value of the next state."""

from rltab.algos import targets
from rltab.algos.base import TabularAlgorithm


class QLearning(TabularAlgorithm):
    """Q-learning (Watkins): bootstraps from the greedy value of the next state."""

    target_id = targets.TARGETS.index(targets.q_learning)
    n_tables = 1
