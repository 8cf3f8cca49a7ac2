"""Expected SARSA: bootstraps from the epsilon-greedy expectation over next actions."""

from rltab.algos import targets
from rltab.algos.base import TabularAlgorithm


class ExpectedSARSA(TabularAlgorithm):
    """Expected SARSA: bootstraps from the epsilon-greedy expectation over next actions."""

    target_id = targets.TARGETS.index(targets.expected_sarsa)
    n_tables = 1
