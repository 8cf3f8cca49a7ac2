"""SARSA: on-policy, bootstraps from the action the behaviour policy takes next."""

from rltab.algos import targets
from rltab.algos.base import TabularAlgorithm


class SARSA(TabularAlgorithm):
    """SARSA: on-policy, bootstraps from the action the behaviour policy takes next."""

    target_id = targets.TARGETS.index(targets.sarsa)
    n_tables = 1
