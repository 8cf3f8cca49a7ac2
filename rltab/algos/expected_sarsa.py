"""Expected SARSA: bootstraps from the epsilon-greedy expectation over next actions."""

from rltab.algos.base import TabularAlgorithm
from rltab.engine import targets


class ExpectedSARSA(TabularAlgorithm):
    """Expected SARSA: bootstraps from the epsilon-greedy expectation over next actions."""

    target = targets.EXPECTED_SARSA
