"""Double Q-learning (van Hasselt): two tables, one picks the action, the other values it."""

from rltab.algos import targets
from rltab.algos.base import TabularAlgorithm


class DoubleQLearning(TabularAlgorithm):
    """Double Q-learning (van Hasselt): two tables, one picks the action, the other values it."""

    target_id = targets.TARGETS.index(targets.double_q)
    n_tables = 2
