"""Double Q-learning (van Hasselt): two tables, one picks the action, the other values it."""

from rltab.algos.base import TabularAlgorithm
from rltab.engine import targets


class DoubleQLearning(TabularAlgorithm):
    """Double Q-learning (van Hasselt): two tables, one picks the action, the other values it."""

    target = targets.DOUBLE_Q
