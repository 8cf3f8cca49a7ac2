"""The compiled engine: the whole TD loop, environment dynamics included, in numba over a TabularModel.

The kernel steps ``n_envs`` simulated copies of the environment in turn, exactly as the python engine steps a
``VecEnv``: epsilon-greedy behaviour with random tie-breaking, the algorithm's TD target from
``rltab.engine.targets``, no bootstrap on termination, bootstrap from the true last state on time-limit
truncation. One call runs until a step or episode budget is spent; the caller chunks training into calls so
SB3 callbacks, the logger and the progress bar run between chunks. The one difference from the python engine:
a learning-rate schedule is read once per chunk, not once per step.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
from numba import njit

from rltab.engine.targets import bootstrap
from rltab.model import BOOKKEEPING_WRAPPERS, TabularModel, follows_p_table

UNLIMITED = 2**62  # "no budget" for step and episode counts
# TimeLimit is simulated from the model's time limit; Monitor only counts (unless it writes a file, which the
# simulation would not).
TRANSPARENT_WRAPPERS = BOOKKEEPING_WRAPPERS | {"Monitor"}


def why_not_simulable(envs: Sequence[gym.Env]) -> str | None:
    """Why simulating these envs from the first one's model would not be the same, or None when it would."""
    first_spec = getattr(envs[0], "spec", None)
    for env in envs:
        base = env.unwrapped
        if getattr(base, "fickle_passenger", False):
            return "Taxi with fickle_passenger changes the destination outside its P table"
        if not follows_p_table(env):
            return f"{type(base).__name__} is not known to follow its P table (see follows_p_table)"
        layer: Any = env
        while isinstance(layer, gym.Wrapper):
            name = type(layer).__name__
            if name not in TRANSPARENT_WRAPPERS or getattr(layer, "results_writer", None) is not None:
                return f"the wrapper {name} may change the dynamics or needs every real step"
            layer = layer.env
        if env is not envs[0] and not _same_spec(getattr(env, "spec", None), first_spec):
            return "the vectorised envs are not all made from the same spec"
    return None


def _same_spec(a: Any, b: Any) -> bool:
    """Whether two env specs make the same env (kwargs may hold arrays, which ``==`` cannot always compare)."""
    if a is None or b is None or (a.id, a.max_episode_steps) != (b.id, b.max_episode_steps):
        return False
    try:
        return bool(a.kwargs == b.kwargs)
    except (TypeError, ValueError):
        return repr(a.kwargs) == repr(b.kwargs)


@njit(cache=True)
def _segment_cumsum(probs, offsets):
    cumulative = np.empty_like(probs)
    for sa in range(offsets.shape[0] - 1):
        total = 0.0
        for k in range(offsets[sa], offsets[sa + 1]):
            total += probs[k]
            cumulative[k] = total
        cumulative[offsets[sa + 1] - 1] = 1.0
    return cumulative


@dataclass
class Dynamics:
    """The model's arrays in the layout the kernel samples from."""

    offsets: np.ndarray
    cumulative: np.ndarray  # cumulative probability within each (s, a) segment, last entry exactly 1
    next_states: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray
    start_cdf: np.ndarray
    time_limit: int  # 0: none

    @classmethod
    def from_model(cls, model: TabularModel) -> Dynamics:
        offsets = model.offsets.astype(np.int64)
        start_cdf = np.cumsum(model.start)
        start_cdf[-1] = 1.0
        return cls(
            offsets,
            _segment_cumsum(model.probs.astype(np.float64), offsets),
            model.next_states.astype(np.int64),
            model.rewards.astype(np.float64),
            model.terminated.astype(np.bool_),
            start_cdf,
            int(model.time_limit or 0),
        )


@dataclass
class Schedule:
    """Exploration: multiply by ``decay`` after each episode, or (``linear``) interpolate over ``fraction``."""

    initial: float
    final: float
    decay: float
    fraction: float
    linear: bool

    @classmethod
    def of(cls, initial: float, final: float, decay: float | None, fraction: float | None) -> Schedule:
        """From the algorithms' parameters: a ``fraction`` means the linear schedule, else ``decay``."""
        linear = fraction is not None
        return cls(initial, final, 1.0 if linear else float(decay), float(fraction or 1.0), linear)


@njit(cache=True)
def linear_epsilon(progress, initial, final, fraction):
    """SB3 DQN's schedule: from ``initial`` to ``final`` over the first ``fraction`` of training, then flat."""
    if progress >= fraction:
        return final
    return initial + (final - initial) * (progress / fraction)


@dataclass
class EnvState:
    """Where each env is in its running episode, carried from one learn call (or chunk) to the next."""

    obs: np.ndarray
    steps: np.ndarray = field(init=False)
    next_actions: np.ndarray = field(init=False)  # -1: draw at the next step
    returns: np.ndarray = field(init=False)
    td_sums: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        n = len(self.obs)
        self.obs = np.asarray(self.obs, dtype=np.int64).copy()
        self.steps = np.zeros(n, dtype=np.int64)
        self.next_actions = np.full(n, -1, dtype=np.int64)
        self.returns = np.zeros(n)
        self.td_sums = np.zeros(n)


@njit(cache=True, inline="always")
def _behaviour(tables, s, epsilon, rng):
    """Epsilon-greedy on the sum of the tables, greedy ties broken uniformly at random."""
    n_actions = tables.shape[2]
    if rng.random() < epsilon:
        return min(int(rng.random() * n_actions), n_actions - 1)
    best, count, choice = -np.inf, 0, 0
    for a in range(n_actions):
        value = 0.0
        for t in range(tables.shape[0]):
            value += tables[t, s, a]
        if value > best:
            best, count, choice = value, 1, a
        elif value == best:
            count += 1
            if rng.random() * count < 1.0:
                choice = a
    return choice


@njit(cache=True, nogil=True)
def run_kernel(
    target_id, uses_next_action, tables, offsets, cumulative, next_states, rewards, terminated, start_cdf,
    time_limit, obs, ep_steps, next_actions, ep_returns, ep_td,
    epsilon, eps_initial, eps_final, eps_decay, eps_fraction, eps_linear, progress_at, progress_per_step,
    progress_per_episode, alpha, gamma, rng, max_steps, max_episodes, out_return, out_length, out_epsilon, out_td,
    out_counts,
):  # fmt: skip
    """Train until ``max_steps`` env steps or ``max_episodes`` episodes.

    Writes (steps, episodes, epsilon, 1.0) into ``out_counts`` when done, so a caller interrupted right after the
    call (Ctrl-C is delivered when compiled code returns) can still account for the chunk.
    """
    # Work on private copies of the per-env state: these few bytes are written every step, and the caller's
    # small arrays of different threads may share a cache line (false sharing halves many-seed throughput).
    state_obs, state_steps, state_actions, state_returns, state_td = obs, ep_steps, next_actions, ep_returns, ep_td
    obs, ep_steps, next_actions = obs.copy(), ep_steps.copy(), next_actions.copy()
    ep_returns, ep_td = ep_returns.copy(), ep_td.copy()
    n_tables = tables.shape[0]
    n_actions = tables.shape[2]
    n_envs = obs.shape[0]
    steps, episodes = 0, 0
    while steps < max_steps and episodes < max_episodes:
        for i in range(n_envs):  # a VecEnv step: every env's action first, from the same table and epsilon
            if next_actions[i] < 0:
                next_actions[i] = _behaviour(tables, obs[i], epsilon, rng)
        for i in range(n_envs):
            s = obs[i]
            a = next_actions[i]
            sa = s * n_actions + a
            u = rng.random()
            k, last = offsets[sa], offsets[sa + 1] - 1
            while k < last and u >= cumulative[k]:
                k += 1
            s2, r, term = next_states[k], rewards[k], terminated[k]
            ep_steps[i] += 1
            ep_returns[i] += r
            truncated = (not term) and time_limit > 0 and ep_steps[i] >= time_limit
            # SARSA's target needs the action the behaviour policy takes next (drawn before the update); the
            # others draw their next action from the updated table at the next step.
            a2 = _behaviour(tables, s2, epsilon, rng) if uses_next_action else -1
            updated = 0
            if n_tables == 2 and rng.random() >= 0.5:
                updated = 1
            other = 1 - updated if n_tables == 2 else 0
            target = r
            if not term:
                target += gamma * bootstrap(target_id, tables[updated, s2], tables[other, s2], a2, epsilon)
            delta = target - tables[updated, s, a]
            tables[updated, s, a] += alpha * delta
            ep_td[i] += abs(delta)
            if term or truncated:
                out_return[episodes] = ep_returns[i]
                out_length[episodes] = ep_steps[i]
                out_td[episodes] = ep_td[i] / ep_steps[i]
                out_epsilon[episodes] = epsilon
                episodes += 1
                if not eps_linear:
                    epsilon = max(eps_final, epsilon * eps_decay)
                ep_steps[i], ep_returns[i], ep_td[i] = 0, 0.0, 0.0
                obs[i] = min(np.searchsorted(start_cdf, rng.random(), side="right"), start_cdf.shape[0] - 1)
                next_actions[i] = -1
            else:
                obs[i] = s2
                next_actions[i] = a2
        steps += n_envs
        if eps_linear:
            progress = progress_at + steps * progress_per_step + episodes * progress_per_episode
            epsilon = linear_epsilon(progress, eps_initial, eps_final, eps_fraction)
    state_obs[:], state_steps[:], state_actions[:] = obs, ep_steps, next_actions
    state_returns[:], state_td[:] = ep_returns, ep_td
    out_counts[0], out_counts[1], out_counts[2], out_counts[3] = steps, episodes, epsilon, 1.0


@dataclass
class ChunkResult:
    """What one kernel call did: counts, and per finished episode its return, length, epsilon and mean |TD|."""

    steps: int
    episodes: int
    epsilon: float
    returns: np.ndarray
    lengths: np.ndarray
    epsilons: np.ndarray
    td_errors: np.ndarray


class ChunkInterrupted(KeyboardInterrupt):
    """Ctrl-C arrived as a kernel call returned: the chunk ran (tables and state advanced); here is its result."""

    def __init__(self, chunk: ChunkResult) -> None:
        super().__init__()
        self.chunk = chunk


def run_chunk(
    target_id: int,
    uses_next_action: bool,
    tables: np.ndarray,
    dynamics: Dynamics,
    state: EnvState,
    schedule: Schedule,
    epsilon: float,
    alpha: float,
    gamma: float,
    rng: np.random.Generator,
    max_steps: int,
    max_episodes: int,
    progress: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> ChunkResult:
    """Run the kernel once; ``progress`` is (now, per step, per episode) for linear exploration.

    Raises ``ChunkInterrupted`` (a KeyboardInterrupt) carrying the result when Ctrl-C lands after the kernel ran.
    """
    size = max_episodes + len(state.obs)
    out_return, out_length = np.zeros(size), np.zeros(size, dtype=np.int64)
    out_epsilon, out_td = np.zeros(size), np.zeros(size)
    counts = np.zeros(4)

    def result() -> ChunkResult:
        steps, episodes = int(counts[0]), int(counts[1])
        return ChunkResult(
            steps, episodes, float(counts[2]), out_return[:episodes], out_length[:episodes], out_epsilon[:episodes],
            out_td[:episodes],
        )  # fmt: skip

    try:
        run_kernel(
            target_id, uses_next_action, tables, dynamics.offsets, dynamics.cumulative, dynamics.next_states,
            dynamics.rewards, dynamics.terminated, dynamics.start_cdf, dynamics.time_limit,
            state.obs, state.steps, state.next_actions, state.returns, state.td_sums,
            epsilon, schedule.initial, schedule.final, schedule.decay, schedule.fraction, schedule.linear, *progress,
            alpha, gamma, rng, max_steps, max_episodes, out_return, out_length, out_epsilon, out_td, counts,
        )  # fmt: skip
    except KeyboardInterrupt:
        if counts[3]:
            raise ChunkInterrupted(result()) from None
        raise
    return result()


def load_kernel() -> None:
    """Load (or, on first use after installing, compile) the kernel now, so later timings measure training only."""
    one, offsets, zero = np.ones(1), np.array([0, 1]), np.zeros(1, dtype=np.int64)
    dynamics = Dynamics(offsets, _segment_cumsum(one, offsets), zero, one, np.zeros(1, dtype=np.bool_), one, 0)
    run_chunk(0, False, np.zeros((1, 1, 1)), dynamics, EnvState(np.zeros(1)), Schedule.of(1.0, 0.0, 1.0, None),
              0.0, 0.0, 0.0, np.random.default_rng(0), 0, 0)  # fmt: skip
