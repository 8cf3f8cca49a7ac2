"""Exact planning over a TabularModel: value iteration, policy iteration and finite-horizon evaluation.

These are the ground truth the learning algorithms are judged against. Everything is vectorised over the
model's (states x actions, states) matrix, which is dense for small models and scipy.sparse for large ones.
Where the model has an action mask, every max and every greedy choice is over the allowed actions only; a state
with no allowed action (one that episodes end in) is worth 0.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from rltab.errors import RltabError
from rltab.model import TabularModel

SweepCallback = Callable[[int, np.ndarray, float], None]
TIE_TOLERANCE = 1e-12  # relative: actions this close to the best are tied (rounding differs with summation order)
NEGLIGIBLE_MASS = 1e-12  # the exact optimum stops once no policy keeps the episode running with more
DENSE_BATCH_STATES = 32  # up to this many states, a batch of policies goes as dense (S, S) matrices (above: sparse)
BATCH_ENTRIES = 2**20  # ... in slices of at most this many matrix entries (8 MB)


@dataclass
class Solution:
    """The outcome of value or policy iteration."""

    values: np.ndarray  # V(s)
    q_values: np.ndarray  # Q(s, a)
    policy: np.ndarray  # greedy action per state, ties to the lowest index
    iterations: int
    converged: bool
    deltas: np.ndarray  # largest change of V in each sweep (value iteration) or policy changes (policy iteration)


@dataclass
class FiniteHorizonSolution:
    """Discounted backward induction over ``horizon`` steps (pymdptoolbox's ``FiniteHorizon``)."""

    values: np.ndarray  # (horizon + 1, S): values[t] is the optimal value with horizon - t steps to go
    policy: np.ndarray  # (horizon, S): the optimal action at step t, ties to the lowest index


@dataclass
class Evaluation:
    """Exact finite-horizon performance of a policy from the start distribution."""

    success: float  # probability of reaching a goal state within the horizon
    expected_return: float  # expected undiscounted return within the horizon
    # Steps iterated: the optimum stops short of the horizon once no policy keeps the episode running with
    # probability NEGLIGIBLE_MASS; a policy's evaluation always covers it (it extrapolates once it settles).
    steps: int = 0


def q_from_values(model: TabularModel, values: np.ndarray, gamma: float) -> np.ndarray:
    """Q(s, a) = R(s, a) + gamma * sum_s' P_continue(s' | s, a) V(s')."""
    return model.expected_reward + gamma * (model.continuing @ values).reshape(model.n_states, model.n_actions)


def masked(q_values: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    """Q with the disallowed actions at -inf, so that a max or an argmax never picks them."""
    return q_values if mask is None else np.where(mask, q_values, -np.inf)


def best_values(q_values: np.ndarray, mask: np.ndarray | None) -> np.ndarray:
    """max_a Q(s, a) over the allowed actions; 0 in a state with none (never acted in, like a terminal state)."""
    if mask is None:
        return q_values.max(axis=-1)
    return np.where(mask.any(axis=-1), masked(q_values, mask).max(axis=-1), 0.0)


def greedy(q_values: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """The greedy action per state over the allowed actions; ties go to the lowest action index.

    Actions whose values differ from the best only by rounding (a relative ``TIE_TOLERANCE``; exact equality at
    0) count as tied, so that the choice does not depend on the order in which a dense or a sparse product
    happened to add up the same numbers. The TD core (``rltab.engine.core.tie_floor``) uses the same definition.
    """
    return np.argmax(best_actions(q_values, mask), axis=-1)


def best_actions(q_values: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Which allowed actions tie for the best in each state, by ``greedy``'s definition of a tie (bool, like
    ``q_values``)."""
    q_values = masked(np.asarray(q_values, dtype=float), mask)
    best = q_values.max(axis=-1, keepdims=True)
    return q_values >= best - TIE_TOLERANCE * np.abs(best)


def value_iteration(
    model: TabularModel,
    gamma: float,
    threshold: float = 1e-6,
    max_iterations: int = 100_000,
    on_sweep: SweepCallback | None = None,
) -> Solution:
    """Synchronous value iteration; stops after the first sweep whose largest change is below ``threshold``.
    Values that pass float64's range (rewards near it) are an ``RltabError``, not sweeps of NaN."""
    values = np.zeros(model.n_states)
    reward, continuing = model.expected_reward, model.continuing
    shape = (model.n_states, model.n_actions)
    deltas = []
    converged = False
    for sweep in range(1, max_iterations + 1):
        with np.errstate(over="ignore", invalid="ignore"):  # checked below, once, with a message that says why
            new_values = best_values(reward + gamma * (continuing @ values).reshape(shape), model.mask)
            delta = float(np.max(np.abs(new_values - values)))
        if not np.isfinite(delta):
            raise _overflow("value iteration", f"sweep {sweep}", model, gamma)
        values = new_values
        deltas.append(delta)
        if on_sweep is not None:
            on_sweep(sweep, values, delta)
        if delta < threshold:
            converged = True
            break
    q_values = q_from_values(model, values, gamma)
    return Solution(values, q_values, greedy(q_values, model.mask), len(deltas), converged, np.asarray(deltas))


def _overflow(method: str, where: str, model: TabularModel, gamma: float) -> RltabError:
    largest = float(np.max(np.abs(model.expected_reward)))
    return RltabError(
        f"{method} diverged at {where}: the values passed float64's range (expected rewards up to {largest:.3g} "
        f"in size, gamma {gamma:g}); scale the rewards down"
    )


def evaluate_stationary(model: TabularModel, policy: np.ndarray, gamma: float) -> np.ndarray:
    """V^pi exactly, by solving (I - gamma P_pi) V = R_pi."""
    rows = np.arange(model.n_states) * model.n_actions + np.asarray(policy)
    reward = model.expected_reward[np.arange(model.n_states), policy]
    p_pi = model.continuing[rows]
    if isinstance(p_pi, np.ndarray):
        return np.linalg.solve(np.eye(model.n_states) - gamma * p_pi, reward)
    from scipy import sparse
    from scipy.sparse.linalg import spsolve

    return spsolve((sparse.identity(model.n_states, format="csc") - gamma * p_pi).tocsc(), reward)


def policy_iteration(
    model: TabularModel, gamma: float, max_iterations: int = 1000, on_sweep: SweepCallback | None = None
) -> Solution:
    """Howard's policy iteration; a state's action changes only on a strict improvement, so it terminates."""
    if gamma >= 1.0:
        raise ValueError("policy iteration needs gamma < 1 (the policy-evaluation system may be singular)")
    policy = np.argmax(model.allowed, axis=1)  # the lowest allowed action in each state
    changes = []
    converged = False
    for iteration in range(1, max_iterations + 1):
        with np.errstate(over="ignore", invalid="ignore"):
            values = evaluate_stationary(model, policy, gamma)
        if not np.isfinite(values).all():
            raise _overflow("policy iteration", f"iteration {iteration}", model, gamma)
        q_values = q_from_values(model, values, gamma)
        best = greedy(q_values, model.mask)
        current = q_values[np.arange(model.n_states), policy]
        improve = q_values[np.arange(model.n_states), best] > current + 1e-12 * np.maximum(1.0, np.abs(current))
        changes.append(int(improve.sum()))
        if on_sweep is not None:
            on_sweep(iteration, values, float(changes[-1]))
        if not improve.any():
            converged = True
            break
        policy = np.where(improve, best, policy)
    q_values = q_from_values(model, values, gamma)
    return Solution(
        values, q_values, greedy(q_values, model.mask), len(changes), converged, np.asarray(changes, dtype=float)
    )


def reachable(model: TabularModel, policy: np.ndarray) -> np.ndarray:
    """The states the policy acts in, from the start distribution on (mask of shape (S,)).

    States entered only by an episode's last transition are not acted in and do not count.
    """
    states = np.arange(model.n_states)
    step = model.continuing[states * model.n_actions + np.asarray(policy)] != 0
    seen = model.start > 0
    frontier = seen.copy()
    while frontier.any():
        arrived = np.asarray(step[frontier].sum(axis=0)).ravel() > 0
        frontier = arrived & ~seen
        seen |= frontier
    return seen


def _horizon(model: TabularModel, horizon: int | None) -> int:
    if horizon is None:
        horizon = model.time_limit
    if horizon is None:
        raise ValueError(f"{model.env_id} has no time limit: give a horizon")
    return int(horizon)


def evaluate_policy_exact(model: TabularModel, policy: np.ndarray, horizon: int | None = None) -> Evaluation:
    """Exact probability of reaching a goal, and expected undiscounted return, within ``horizon`` steps.

    Reaching a goal counts once, at the first visit; the policy is stationary and deterministic.
    """
    steps = _horizon(model, horizon)
    states = np.arange(model.n_states)
    rows = states * model.n_actions + np.asarray(policy)
    p_pi = model.continuing[rows]
    goal_entry = model.goal_entry[states, policy]
    reward = model.expected_reward[states, policy]
    not_goal = ~model.goal
    success, returns = _iterate_affine(
        lambda success, returns: (goal_entry + p_pi @ (success * not_goal), reward + p_pi @ returns),
        (np.zeros(model.n_states), np.zeros(model.n_states)),
        steps,
    )
    return Evaluation(float(model.start @ success), float(model.start @ returns), steps)


def _iterate_affine(
    step: Callable[..., tuple[np.ndarray, ...]], start: tuple[np.ndarray, ...], times: int
) -> tuple[np.ndarray, ...]:
    """``step`` applied ``times`` times from ``start``. ``step`` is affine (x -> b + M x), so once one application
    changes every array by exactly the increment of the one before, every later one does too: the rest is
    extrapolated instead of iterated (a deterministic policy that loops, or one that has settled, costs its path
    length, not the horizon)."""
    current, increment = start, None
    for done in range(1, times + 1):
        following = step(*current)
        change = tuple(b - a for a, b in zip(current, following, strict=True))
        current = following
        if increment is not None and all(np.array_equal(a, b) for a, b in zip(change, increment, strict=True)):
            return tuple(x + (times - done) * d for x, d in zip(current, change, strict=True))
        increment = change
    return current


def finite_horizon_optimum(model: TabularModel, horizon: int | None = None) -> Evaluation:
    """The best achievable success probability and expected return within ``horizon`` steps.

    Each is optimised separately by backward induction over non-stationary policies. Stops early once no
    policy keeps the episode running with probability ``NEGLIGIBLE_MASS`` or more.
    """
    steps = _horizon(model, horizon)
    shape = (model.n_states, model.n_actions)
    continuing = model.continuing
    goal_entry, reward, mask = model.goal_entry, model.expected_reward, model.mask
    not_goal = ~model.goal
    success = np.zeros(model.n_states)
    returns = np.zeros(model.n_states)
    alive = np.ones(model.n_states)  # the largest probability any policy has of still running
    evaluated = 0
    while evaluated < steps:
        evaluated += 1
        success = best_values(goal_entry + (continuing @ (success * not_goal)).reshape(shape), mask)
        returns = best_values(reward + (continuing @ returns).reshape(shape), mask)
        alive = best_values((continuing @ alive).reshape(shape), mask)
        if model.start @ alive < NEGLIGIBLE_MASS:
            break
    return Evaluation(float(model.start @ success), float(model.start @ returns), evaluated)


def finite_horizon(
    model: TabularModel, gamma: float, horizon: int, terminal_values: np.ndarray | None = None
) -> FiniteHorizonSolution:
    """Optimal discounted values and a per-step policy for ``horizon`` steps, by backward induction.

    The same as pymdptoolbox's ``FiniteHorizon(P, R, gamma, horizon, h=terminal_values)``: ``values[horizon]``
    is ``terminal_values`` (default 0), and ``values[t] = max_a R(s, a) + gamma * sum_s' P(s' | s, a)
    values[t + 1](s')``, where an episode's end contributes nothing after it.
    """
    if int(horizon) < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon!r}")
    steps = int(horizon)
    shape = (model.n_states, model.n_actions)
    values = np.zeros((steps + 1, model.n_states))
    if terminal_values is not None:
        values[steps] = np.asarray(terminal_values, dtype=float).reshape(model.n_states)
    policy = np.zeros((steps, model.n_states), dtype=np.int64)
    for t in range(steps - 1, -1, -1):
        q_values = model.expected_reward + gamma * (model.continuing @ values[t + 1]).reshape(shape)
        policy[t] = greedy(q_values, model.mask)
        values[t] = best_values(q_values, model.mask)
    return FiniteHorizonSolution(values, policy)


def evaluate_many_exact(
    model: TabularModel, policies: np.ndarray, horizon: int, cache: dict[bytes, tuple[float, float]] | None = None
) -> np.ndarray:
    """``evaluate_policy_exact`` for each row of ``policies``, in one batch: an array of (success, return) rows.

    Distinct policies are evaluated once (and remembered in ``cache``), all together. A small model's policies go
    as a stack of dense (S, S) matrices, in slices of ``BATCH_ENTRIES`` entries (which spares a short command
    scipy.sparse's import, about 0.2 s); a large model's as one sparse block-diagonal matrix of their
    non-terminating transitions, built from the model's per-(state, action) lists.
    """
    policies = np.asarray(policies, dtype=np.int64).reshape(-1, model.n_states)
    cache = {} if cache is None else cache
    keys = [policy.tobytes() for policy in policies]
    todo = list(dict.fromkeys(key for key in keys if key not in cache))
    if todo:
        fresh = np.stack([np.frombuffer(key, dtype=np.int64) for key in todo])  # (k, S)
        if model.n_states <= DENSE_BATCH_STATES and isinstance(model.continuing, np.ndarray):
            size = max(1, BATCH_ENTRIES // model.n_states**2)
            values = np.concatenate(
                [_evaluate_batch(model, fresh[i : i + size], horizon) for i in range(0, len(fresh), size)]
            )
        else:
            values = _evaluate_batch(model, fresh, horizon, dense=False)
        cache.update(zip(todo, ((float(a), float(b)) for a, b in values), strict=True))
    return np.array([cache[key] for key in keys]).reshape(-1, 2)


def _evaluate_batch(model: TabularModel, policies: np.ndarray, horizon: int, dense: bool = True) -> np.ndarray:
    """(success, return) of each of ``policies`` (k, S) from the model's start, through the policies'
    non-terminating transitions: stacked (k, S, S) matrices (``dense``) or one sparse block-diagonal matrix."""
    count, n_states = policies.shape
    states = np.arange(n_states)
    apply = _stacked_product(model, policies) if dense else _block_product(model, policies)
    goal_entry = model.goal_entry[states, policies]
    reward = model.expected_reward[states, policies]
    not_goal = ~model.goal
    success, returns = _iterate_affine(
        lambda success, returns: (goal_entry + apply(success * not_goal), reward + apply(returns)),
        (np.zeros((count, n_states)), np.zeros((count, n_states))),
        int(horizon),
    )
    return np.stack([success @ model.start, returns @ model.start], axis=1)


def _stacked_product(model: TabularModel, policies: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """x (k, S) -> each policy's P_pi @ its row of x, by the stacked dense (k, S, S) matrices."""
    p_pi = model.continuing[np.arange(model.n_states) * model.n_actions + policies]
    return lambda x: np.matmul(p_pi, x[..., None])[..., 0]


def _block_product(model: TabularModel, policies: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    """``_stacked_product`` by one sparse block-diagonal matrix, built from the model's per-(state, action) lists."""
    from scipy import sparse

    count, n_states = policies.shape
    pairs = (np.arange(n_states) * model.n_actions + policies).ravel()  # (k*S,) rows of the (s, pi(s)) transitions
    starts, lengths = model.offsets[pairs], np.diff(model.offsets)[pairs]
    rows = np.repeat(np.arange(count * n_states), lengths)
    entries = np.repeat(starts - np.cumsum(lengths) + lengths, lengths) + np.arange(lengths.sum())
    columns = model.next_states[entries] + (rows // n_states) * n_states
    weights = np.where(model.terminated[entries], 0.0, model.probs[entries])
    p_pi = sparse.csr_matrix((weights, (rows, columns)), shape=(count * n_states, count * n_states))
    return lambda x: (p_pi @ x.ravel()).reshape(count, n_states)


def exact_success_many(
    model: TabularModel, policies: np.ndarray, horizon: int, cache: dict[bytes, tuple[float, float]] | None = None
) -> np.ndarray:
    """The success column of ``evaluate_many_exact``."""
    return evaluate_many_exact(model, policies, horizon, cache)[:, 0]
