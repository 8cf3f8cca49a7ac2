"""The TD core both engines run: behaviour policy, TD update, episode bookkeeping and exploration schedules.

Everything here is written in the subset of Python that numba compiles and that plain Python runs alike: loops,
indexing, ``len``, ``abs``, ``min``/``max`` and arithmetic, on arrays or on nested lists. The compiled engine's
kernel (``rltab.engine.compiled``) is a loop over these functions; the python engine calls the same code as
plain Python through ``PYTHON`` (each function's ``py_func``, calling the others' ``py_func``). Tables are
indexed ``tables[t][s][a]`` so the python engine can hand in nested lists, which plain Python indexes fastest.

One definition of a greedy tie serves every greedy choice (``tie_floor``): the behaviour policy breaks ties
uniformly at random, ``greedy_action`` (Double Q-learning's argmax, and ``planning.greedy`` behind ``predict``)
takes the lowest tied index.

Every choice and every target is over the allowed actions of a state: ``allowed`` is that state's row of a
boolean (S, A) mask. Where the env has none, the mask is all True, which gives exactly the unmasked arithmetic
and draws; the compiled engine then passes ``EVERY_ACTION``, which compiled code knows to allow everything, so
the checks cost nothing. A state with no allowed action is never acted in (the behaviour policy returns -1
there) and is worth 0. The functions only test an entry's truth (``if allowed[a]``), which both kinds support.
"""

from __future__ import annotations

import operator
import types
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numba import njit
from numba.core import types as numba_types
from numba.core.registry import CPUDispatcher
from numba.extending import NativeValue, models, overload, register_model, typeof_impl, unbox

from rltab.planning import TIE_TOLERANCE

UNLIMITED = 2**62  # "no budget" for step and episode counts


# ----------------------------------------------------------------------------------------------- no mask
# Defined in this file so that the compiled kernel's cache key, which hashes the files of the core functions it
# compiles in, also covers these overloads.
class EveryAction:
    """The mask of an env without one: indexed by a state or an action it gives itself, and it is true."""

    def __getitem__(self, index: int) -> EveryAction:
        return self

    def __bool__(self) -> bool:
        return True


EVERY_ACTION = EveryAction()


class EveryActionType(numba_types.Type):
    """``EveryAction`` in compiled code: no data, and every test of an entry is the constant True."""

    def __init__(self) -> None:
        super().__init__(name="EveryAction")


register_model(EveryActionType)(models.OpaqueModel)


@typeof_impl.register(EveryAction)
def _typeof_every_action(value: EveryAction, context: object) -> EveryActionType:
    return EveryActionType()


@unbox(EveryActionType)
def _unbox_every_action(typ: EveryActionType, obj: object, c: object) -> NativeValue:
    return NativeValue(c.context.get_dummy_value())


@overload(operator.getitem)
def _every_action_getitem(mask, index):  # noqa: ANN001, ANN202 (numba matches the signature with the lambda's)
    if isinstance(mask, EveryActionType):
        return lambda mask, index: mask
    return None


@overload(bool)
def _every_action_truth(mask):  # noqa: ANN001, ANN202
    if isinstance(mask, EveryActionType):
        return lambda mask: True
    return None


# ----------------------------------------------------------------------------------------------- typed groups
class Learner(NamedTuple):
    """What defines the update: which TD target, how many tables, whether it needs the next action, gamma."""

    target_id: int
    n_tables: int
    uses_next_action: bool
    gamma: float


class Exploration(NamedTuple):
    """Epsilon: multiplied by ``decay`` after each episode down to ``final``, or (``linear``) interpolated from
    ``initial`` to ``final`` over the first ``fraction`` of training, as SB3's DQN does."""

    initial: float
    final: float
    decay: float
    fraction: float
    linear: bool

    @classmethod
    def of(cls, initial: float, final: float, decay: float | None, fraction: float | None) -> Exploration:
        """From the algorithms' parameters: a ``fraction`` means the linear schedule, else ``decay``."""
        linear = fraction is not None
        return cls(float(initial), float(final), 1.0 if linear else float(decay), float(fraction or 1.0), linear)


class Clock(NamedTuple):
    """How far training is, as SB3 counts it: ``steps / total`` timesteps, or episodes when only they are budgeted.

    ``steps`` and ``episodes`` are the counts when the current engine call began.
    """

    steps: int
    episodes: int
    total: float
    by_episodes: bool


class EnvState(NamedTuple):
    """Where each env is in its running episode, carried from one learn call (or chunk) to the next."""

    obs: object  # int64 arrays (the compiled engine) or lists (the python engine), one entry per env
    steps: object
    next_actions: object  # -1: draw at the next step
    returns: object
    td_sums: object
    reached: object  # whether the running episode has entered a goal state
    cursor: object  # one entry: the env that steps next in the current round (0: a new round begins)

    @classmethod
    def start(cls, obs: object) -> EnvState:
        """Fresh episodes starting in ``obs``."""
        obs = np.asarray(obs, dtype=np.int64).copy()
        n = len(obs)
        return cls(
            obs, np.zeros(n, dtype=np.int64), np.full(n, -1, dtype=np.int64), np.zeros(n), np.zeros(n),
            np.zeros(n, dtype=np.bool_), np.zeros(1, dtype=np.int64),
        )  # fmt: skip


# ----------------------------------------------------------------------------------------------- ties
@njit(cache=True, inline="always")
def tie_floor(best):
    """The lowest value that ties ``best``: equal up to a relative ``TIE_TOLERANCE`` (exact equality at 0).
    The one definition of a greedy tie (``planning.greedy`` applies the same to whole tables)."""
    return best - TIE_TOLERANCE * abs(best)


@njit(cache=True, inline="always")
def acting_row(tables, s, row):
    """Fill ``row`` with the values the behaviour policy acts on: Q(s, .) summed over the tables (Double
    Q-learning acts on the sum of its two)."""
    first = tables[0][s]
    for a in range(len(row)):
        row[a] = first[a]
    for t in range(1, len(tables)):
        other = tables[t][s]
        for a in range(len(row)):
            row[a] += other[a]


@njit(cache=True, inline="always")
def allowed_max(row, allowed):
    """The largest value of ``row`` over the allowed actions, and how many actions are allowed (-inf, 0: none)."""
    best, count = -np.inf, 0
    for a in range(len(row)):
        if allowed[a]:
            count += 1
            if row[a] > best:
                best = row[a]
    return best, count


@njit(cache=True, inline="always")
def allowed_count(allowed, n_actions):
    """How many of the ``n_actions`` actions are allowed."""
    count = 0
    for a in range(n_actions):
        if allowed[a]:
            count += 1
    return count


@njit(cache=True, inline="always")
def greedy_action(row, allowed):
    """The greedy action of one row of values over the allowed actions, ties to the lowest index; -1: none allowed."""
    best, count = allowed_max(row, allowed)
    if count == 0:
        return -1
    floor = tie_floor(best)
    for a in range(len(row)):
        if allowed[a] and row[a] >= floor:
            return a
    return -1


@njit(cache=True, inline="always")
def nth_allowed(allowed, pick, floor, row):
    """The ``pick``-th (from 0) allowed action whose value is at least ``floor`` (-inf: any allowed action)."""
    for a in range(len(row)):
        if allowed[a] and row[a] >= floor:
            if pick == 0:
                return a
            pick -= 1
    return len(row) - 1


@njit(cache=True, inline="always")
def behaviour(row, allowed, epsilon, rng):
    """Epsilon-greedy on one row of action values (see ``acting_row``) over the allowed actions: a uniform allowed
    action with probability epsilon, else a greedy one, ties broken uniformly at random (one draw, only when there
    is a tie). -1 where no action is allowed (after the one draw that decides whether to explore)."""
    if rng.random() < epsilon:
        count = allowed_count(allowed, len(row))
        if count == 0:
            return -1
        return nth_allowed(allowed, min(int(rng.random() * count), count - 1), -np.inf, row)
    best, count = allowed_max(row, allowed)
    if count == 0:
        return -1
    floor = tie_floor(best)
    ties, first = 0, 0
    for a in range(len(row)):
        if allowed[a] and row[a] >= floor:
            if ties == 0:
                first = a
            ties += 1
    if ties == 1:
        return first
    return nth_allowed(allowed, min(int(rng.random() * ties), ties - 1), floor, row)


# ----------------------------------------------------------------------------------------------- TD targets
# Each returns the value bootstrapped from the next state: ``q_next`` is the next state's row of the table being
# updated, ``q_other`` the same row of the other table (Double Q-learning; the same row for the others),
# ``allowed`` the next state's allowed actions, ``next_action`` the behaviour policy's action in the next state
# (-1: none allowed), ``epsilon`` the exploration rate. A next state with no allowed action is worth 0.


@njit(cache=True, inline="always")
def q_learning(q_next, q_other, allowed, next_action, epsilon):
    """Off-policy control: the greedy value max_a Q(s', a) over the allowed actions."""
    best, count = allowed_max(q_next, allowed)
    return best if count else 0.0


@njit(cache=True, inline="always")
def sarsa(q_next, q_other, allowed, next_action, epsilon):
    """On-policy control: the value of the action the behaviour policy takes next, Q(s', a')."""
    return q_next[next_action] if next_action >= 0 else 0.0


@njit(cache=True, inline="always")
def expected_sarsa(q_next, q_other, allowed, next_action, epsilon):
    """The expectation of Q(s', .) under the epsilon-greedy behaviour policy, epsilon spread over the allowed
    actions."""
    best, count, total = -np.inf, 0, 0.0
    for a in range(len(q_next)):
        if allowed[a]:
            count += 1
            total += q_next[a]
            if q_next[a] > best:
                best = q_next[a]
    if count == 0:
        return 0.0
    return (1.0 - epsilon) * best + epsilon * total / count


@njit(cache=True, inline="always")
def double_q(q_next, q_other, allowed, next_action, epsilon):
    """Double Q-learning: the updated table picks argmax_a Q_A(s', a) over the allowed actions, the other table
    evaluates it."""
    best = greedy_action(q_next, allowed)
    return q_other[best] if best >= 0 else 0.0


@njit(cache=True, inline="always")
def bootstrap(target_id, q_next, q_other, allowed, next_action, epsilon):
    """``TARGETS[target_id].function``, dispatched on a literal so compiled code can call it."""
    if target_id == 0:
        return q_learning(q_next, q_other, allowed, next_action, epsilon)
    if target_id == 1:
        return sarsa(q_next, q_other, allowed, next_action, epsilon)
    if target_id == 2:
        return expected_sarsa(q_next, q_other, allowed, next_action, epsilon)
    return double_q(q_next, q_other, allowed, next_action, epsilon)


# ----------------------------------------------------------------------------------------------- the update
@njit(cache=True, inline="always")
def next_action(learner, tables, mask, s2, epsilon, rng, scratch):
    """The action to take in ``s2``, when the target needs it before the update (SARSA); else -1: the next step
    draws it from the updated table."""
    if learner.uses_next_action:
        acting_row(tables, s2, scratch)
        return behaviour(scratch, mask[s2], epsilon, rng)
    return -1


@njit(cache=True, inline="always")
def td_update(learner, tables, mask, s, a, r, s2, terminated, a2, epsilon, alpha, rng):
    """One TD update of Q(s, a) after the transition (s, a, r, s2); returns the updated table's index and |delta|.

    No bootstrap when the episode terminated; on truncation the caller passes the true last state as ``s2`` with
    ``terminated`` false. ``mask`` holds the allowed actions per state (the target is over ``mask[s2]``). Double
    Q-learning updates one table, chosen by a fair coin, from the other's value.
    """
    updated, other = 0, 0
    if learner.n_tables == 2:
        if rng.random() >= 0.5:
            updated = 1
        other = 1 - updated
    target = r
    if not terminated:
        target += learner.gamma * bootstrap(
            learner.target_id, tables[updated][s2], tables[other][s2], mask[s2], a2, epsilon
        )
    row = tables[updated][s]
    delta = target - row[a]
    row[a] += alpha * delta
    return updated, abs(delta)


# ----------------------------------------------------------------------------------------------- bookkeeping
@njit(cache=True, inline="always")
def record_step(state, i, r, td, goal):
    """Add one step of env ``i`` to its running episode's statistics; ``goal``: it entered a goal state."""
    state.steps[i] += 1
    state.returns[i] += r
    state.td_sums[i] += td
    state.reached[i] |= goal


@njit(cache=True, inline="always")
def finish_episode(state, i):
    """End env ``i``'s episode: its return, length, mean |TD error| and success (it reached a goal); its statistics
    start afresh."""
    episode_return, length, td_mean = state.returns[i], state.steps[i], state.td_sums[i] / state.steps[i]
    success = state.reached[i]
    state.returns[i], state.steps[i], state.td_sums[i], state.reached[i] = 0.0, 0, 0.0, False
    state.next_actions[i] = -1
    return episode_return, length, td_mean, success


@njit(cache=True, inline="always")
def progress(clock, steps, episodes):
    """The fraction of training done after ``steps`` steps and ``episodes`` episodes of this call: SB3's
    ``1 - _current_progress_remaining``."""
    if clock.by_episodes:
        return (clock.episodes + episodes) / clock.total
    return (clock.steps + steps) / clock.total


@njit(cache=True, inline="always")
def epsilon_after_episode(exploration, epsilon):
    """The multiplicative schedule: after each episode epsilon *= decay, never below ``final``."""
    if exploration.linear:
        return epsilon
    return max(exploration.final, epsilon * exploration.decay)


@njit(cache=True, inline="always")
def epsilon_at(exploration, epsilon, done):
    """The linear schedule at progress ``done`` (SB3's ``LinearSchedule``); the multiplicative one is unchanged."""
    if not exploration.linear:
        return epsilon
    if done >= exploration.fraction:
        return exploration.final
    return exploration.initial + (exploration.final - exploration.initial) * (done / exploration.fraction)


# ----------------------------------------------------------------------------------------------- registry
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
        """The position in ``TARGETS``, on which ``bootstrap`` dispatches."""
        return TARGETS.index(self)

    def learner(self, gamma: float) -> Learner:
        """The typed group the update functions take."""
        return Learner(self.index, self.n_tables, self.uses_next_action, float(gamma))


Q_LEARNING = TDTarget("q_learning", q_learning)
SARSA = TDTarget("sarsa", sarsa, uses_next_action=True)
EXPECTED_SARSA = TDTarget("expected_sarsa", expected_sarsa)
DOUBLE_Q = TDTarget("double_q", double_q, n_tables=2)
TARGETS = (Q_LEARNING, SARSA, EXPECTED_SARSA, DOUBLE_Q)  # ``bootstrap`` dispatches on the position here
BY_NAME = {target.name: target for target in TARGETS}


def generators(seed: int | None) -> tuple[np.random.Generator, np.random.Generator, np.random.Generator]:
    """Independent streams for one seed: training (behaviour policy, Double Q's coin), the simulated env's
    dynamics (compiled engine; a real env has its own), and ``predict``. Every engine and ``train_many`` use these."""
    return tuple(np.random.default_rng(child) for child in np.random.SeedSequence(seed).spawn(3))


def env_seeds(seed: int, n_envs: int) -> list[int]:
    """The reset seeds of the ``n_envs`` envs of a run with ``seed``: disjoint for different seeds (SB3's
    ``seed + i`` gives seed 0's second env the stream of seed 1's first); one env gets ``seed`` itself."""
    return [seed * n_envs + i for i in range(n_envs)]


def _plain_python(namespace: dict[str, object]) -> types.SimpleNamespace:
    """The module's compiled functions as plain Python: each one's ``py_func`` code, calling the others' plain
    versions (a ``py_func`` alone would call the compiled ones)."""
    compiled = {name: value for name, value in namespace.items() if isinstance(value, CPUDispatcher)}
    scope = dict(namespace)
    for name, dispatcher in compiled.items():
        func = dispatcher.py_func
        scope[name] = types.FunctionType(func.__code__, scope, name, func.__defaults__, func.__closure__)
    return types.SimpleNamespace(**{name: scope[name] for name in compiled})


PYTHON = _plain_python(globals())
