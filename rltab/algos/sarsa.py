"""SARSA: on-policy, bootstraps from the action the behaviour policy takes next."""

from rltab.algos.base import TabularAlgorithm
from rltab.engine import core


class SARSA(TabularAlgorithm):
    """SARSA: on-policy, bootstraps from the action the behaviour policy takes next."""

    target = core.SARSA
