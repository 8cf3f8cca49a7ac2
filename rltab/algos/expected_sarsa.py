"""Expected SARSA: bootstraps from the epsilon-greedy expectation over next actions."""

from rltab.algos.base import TabularAlgorithm
from rltab.engine import core


class ExpectedSARSA(TabularAlgorithm):
    """Expected SARSA: bootstraps from the epsilon-greedy expectation over next actions."""

    target = core.EXPECTED_SARSA
