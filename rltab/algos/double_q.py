"""Double Q-learning (van Hasselt): two tables, one picks the action, the other values it."""

from rltab.algos.base import TabularAlgorithm
from rltab.engine import core


class DoubleQLearning(TabularAlgorithm):
    """Double Q-learning (van Hasselt): two tables, one picks the action, the other values it."""

    target = core.DOUBLE_Q
