"""Tabular TD control on SB3's BaseAlgorithm: the config names map to the classes here."""

from rltab.algos.base import TabularAlgorithm
from rltab.algos.double_q import DoubleQLearning
from rltab.algos.expected_sarsa import ExpectedSARSA
from rltab.algos.policy import TabularPolicy
from rltab.algos.q_learning import QLearning
from rltab.algos.sarsa import SARSA

ALGORITHMS: dict[str, type[TabularAlgorithm]] = {
    "q_learning": QLearning,
    "sarsa": SARSA,
    "double_q": DoubleQLearning,
    "expected_sarsa": ExpectedSARSA,
}

__all__ = ["ALGORITHMS", "SARSA", "DoubleQLearning", "ExpectedSARSA", "QLearning", "TabularAlgorithm", "TabularPolicy"]
