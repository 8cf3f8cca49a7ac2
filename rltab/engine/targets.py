"""The TD targets, one small function per algorithm, shared by both engines.

Each target returns the value bootstrapped from the next state: ``target = r + gamma * bootstrap(...)``
unless the episode terminated. ``q_next`` is the next state's row of the table being updated, ``q_other`` the
same row of the other table (Double Q-learning; the same table for the others), ``next_action`` the
behaviour policy's action in the next state, ``epsilon`` the exploration rate.

The compiled engine runs them through numba; the python engine calls the very same functions as plain Python
on lists (``TARGETS[i].py_func``). They are therefore written in the subset both understand: loops, indexing,
``len`` and arithmetic.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from numba import njit


@njit(cache=True, inline="always")
def q_learning(q_next, q_other, next_action, epsilon):
    """Off-policy control: the greedy value max_a Q(s', a)."""
    best = q_next[0]
    for a in range(1, len(q_next)):
        if q_next[a] > best:
            best = q_next[a]
    return best


@njit(cache=True, inline="always")
def sarsa(q_next, q_other, next_action, epsilon):
    """On-policy control: the value of the action the behaviour policy takes next, Q(s', a')."""
    return q_next[next_action]


@njit(cache=True, inline="always")
def expected_sarsa(q_next, q_other, next_action, epsilon):
    """The expectation of Q(s', .) under the epsilon-greedy behaviour policy."""
    best = q_next[0]
    total = 0.0
    for a in range(len(q_next)):
        total += q_next[a]
        if q_next[a] > best:
            best = q_next[a]
    return (1.0 - epsilon) * best + epsilon * total / len(q_next)


@njit(cache=True, inline="always")
def double_q(q_next, q_other, next_action, epsilon):
    """Double Q-learning: the updated table picks argmax_a Q_A(s', a), the other table evaluates it."""
    best = 0
    for a in range(1, len(q_next)):
        if q_next[a] > q_next[best]:
            best = a
    return q_other[best]


@dataclass(frozen=True)
class TDTarget:
    """What defines a tabular TD method: its bootstrap function, its number of tables, and whether the
    behaviour policy's next action must be drawn before the update (SARSA: it is part of the target)."""

    name: str
    function: Callable
    n_tables: int = 1
    uses_next_action: bool = False

    @property
    def index(self) -> int:
        """The position in ``TARGETS``, on which the compiled engine dispatches."""
        return TARGETS.index(self)


Q_LEARNING = TDTarget("q_learning", q_learning)
SARSA = TDTarget("sarsa", sarsa, uses_next_action=True)
EXPECTED_SARSA = TDTarget("expected_sarsa", expected_sarsa)
DOUBLE_Q = TDTarget("double_q", double_q, n_tables=2)
# The compiled engine dispatches on the position in this tuple (a literal branch keeps numba's cache valid).
TARGETS = (Q_LEARNING, SARSA, EXPECTED_SARSA, DOUBLE_Q)
BY_NAME = {target.name: target for target in TARGETS}


@njit(cache=True, inline="always")
def bootstrap(target_id, q_next, q_other, next_action, epsilon):
    """Call ``TARGETS[target_id].function`` inside compiled code."""
    if target_id == 0:
        return q_learning(q_next, q_other, next_action, epsilon)
    if target_id == 1:
        return sarsa(q_next, q_other, next_action, epsilon)
    if target_id == 2:
        return expected_sarsa(q_next, q_other, next_action, epsilon)
    return double_q(q_next, q_other, next_action, epsilon)
