"""The compiled engine: the whole TD loop, environment dynamics included, in numba over a TabularModel.

The kernel is a loop over the TD core (``rltab.engine.core``), the very functions the python engine runs as plain
Python: it steps ``n_envs`` simulated copies of the environment in turn, exactly as the python engine steps a
``VecEnv``, sampling each transition from the model. One call runs until a step or episode budget is spent; the
caller chunks training into calls so SB3 callbacks, the logger and the progress bar run between chunks. The one
difference from the python engine: a learning-rate schedule is read once per chunk, not once per step.
"""

from __future__ import annotations

import functools
import hashlib
import inspect
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
from numba import njit
from numba.core.caching import FunctionCache
from numba.core.registry import CPUDispatcher
from numba.core.runtime import rtsys

from rltab import signals
from rltab.engine.core import (
    EVERY_ACTION,
    Q_LEARNING,
    Clock,
    EnvState,
    EveryAction,
    Exploration,
    Learner,
    TDTarget,
    acting_row,
    behaviour,
    epsilon_after_episode,
    epsilon_at,
    finish_episode,
    generators,
    next_action,
    progress,
    record_step,
    td_update,
)
from rltab.model import BOOKKEEPING_WRAPPERS, TabularModel, follows_p_table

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


_NO_ARRAY = np.zeros((0, 0), dtype=np.bool_)  # in place of ``Dynamics.allowed``, which the kernel takes apart


class Dynamics(NamedTuple):
    """The model's arrays in the layout the kernel samples from."""

    offsets: np.ndarray
    cumulative: np.ndarray  # cumulative probability within each (s, a) segment, last entry exactly 1
    next_states: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray
    start_cdf: np.ndarray
    goal: np.ndarray  # (S,) bool
    allowed: np.ndarray | EveryAction  # (S, A) bool: the actions the agent may take; EVERY_ACTION: no mask
    n_actions: int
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
            model.goal.astype(np.bool_),
            EVERY_ACTION if model.mask is None else np.ascontiguousarray(model.mask, dtype=np.bool_),
            model.n_actions,
            int(model.time_limit or 0),
        )


class Outputs(NamedTuple):
    """Per finished episode its return, length, epsilon and mean |TD|; ``counts`` = (steps, episodes, epsilon,
    done), written when the kernel returns."""

    returns: np.ndarray
    lengths: np.ndarray
    epsilons: np.ndarray
    td_errors: np.ndarray
    successes: np.ndarray
    counts: np.ndarray

    @classmethod
    def allocate(cls, episodes: int) -> Outputs:
        return cls(np.zeros(episodes), np.zeros(episodes, dtype=np.int64), np.zeros(episodes), np.zeros(episodes),
                   np.zeros(episodes, dtype=np.bool_), np.zeros(4))  # fmt: skip


@njit(cache=True, inline="always")
def sample_transition(dynamics, s, a, env_rng):
    """Draw (s2, r, terminated) for taking ``a`` in ``s`` from the env's own stream (one draw per step: a draw
    only where the transition is random would be cheaper to read but costs half the kernel's speed)."""
    sa = s * dynamics.n_actions + a
    k, last = dynamics.offsets[sa], dynamics.offsets[sa + 1] - 1
    u = env_rng.random()
    while k < last and u >= dynamics.cumulative[k]:
        k += 1
    return dynamics.next_states[k], dynamics.rewards[k], dynamics.terminated[k]


@njit(cache=True, inline="always")
def sample_start(dynamics, env_rng):
    """Draw a start state from the env's own stream: the first state whose cumulative probability exceeds the
    draw (a bisection written out: ``np.searchsorted`` would make loading the kernel import numba's array maths,
    and scipy.linalg with it)."""
    cdf = dynamics.start_cdf
    u = env_rng.random()
    low, high = 0, cdf.shape[0] - 1
    while low < high:
        middle = (low + high) // 2
        if u >= cdf[middle]:
            low = middle + 1
        else:
            high = middle
    return low


def _sources_digest(func: Callable) -> str:
    """A hash of every file whose functions ``func`` compiles in, and of the constants they read: numba freezes
    both into the machine code it caches."""
    digest, seen, files, stack = hashlib.sha256(), set(), set(), [func]
    while stack:
        py_func = stack.pop()
        if py_func in seen:
            continue
        seen.add(py_func)
        files.add(inspect.getsourcefile(py_func))
        for name in sorted(py_func.__code__.co_names):
            value = py_func.__globals__.get(name)
            if isinstance(value, CPUDispatcher):
                stack.append(value.py_func)
            elif isinstance(value, int | float | bool | str):
                digest.update(f"{name}={value!r};".encode())
    for path in sorted(files):
        digest.update(Path(path).read_bytes())
    return digest.hexdigest()


class _KernelCache(FunctionCache):
    """numba's on-disk cache, keyed also on every file the kernel compiles in (and, as numba does for any
    closure, on the kernel's constants).

    numba keys a cached function on its own file only, so editing a function it calls from another file (the TD
    core) would leave the old machine code running, and the engines would silently disagree.
    """

    @functools.cached_property
    def _sources(self) -> str:
        return _sources_digest(self._py_func)

    def _index_key(self, sig: Any, codegen: Any) -> tuple:
        return (*super()._index_key(sig, codegen), self._sources)

    def load_overload(self, sig: Any, target_context: Any) -> Any:
        """Load cached machine code with only numba's runtime started. numba's own load first refreshes its
        compiler (imports and registers every typing and lowering module: most of a cached kernel's 0.5 s load),
        which running machine code never needs; a cache miss compiles, and compiling refreshes it."""
        rtsys.initialize(target_context)
        with self._guard_against_spurious_io_errors():
            overload = self._load_overload(sig, target_context)
        if overload is None:
            _announce_compile()
        return overload


def _announce_compile() -> None:
    """On a terminal, say once why the first run after installing pauses: numba compiles the kernel next."""
    global _compile_announced
    if not _compile_announced and sys.stderr.isatty():
        _compile_announced = True
        print("rltab: compiling the engine's kernel (once after installing, about 10 s)", file=sys.stderr, flush=True)


_compile_announced = False


_segment_cumsum._cache = _KernelCache(_segment_cumsum.py_func)  # keyed and loaded as the kernel is


@functools.cache
def kernel(target_id: int, n_tables: int, uses_next_action: bool) -> CPUDispatcher:
    """The kernel of one TD method. Its target, table count and next-action rule are compile-time constants, so
    numba keeps only the code that method runs: twice the speed of dispatching on them at run time."""

    def run_kernel(learner, tables, alpha, epsilon, dynamics, allowed, exploration, clock, state, out, rng, env_rng,
                   max_steps, max_episodes):  # fmt: skip
        """Train for exactly ``max_steps`` env steps or ``max_episodes`` episodes: a loop over the TD core.

        Writes (steps, episodes, epsilon, 1.0) into ``out.counts`` when done, so a caller interrupted right after
        the call (Ctrl-C is delivered when compiled code returns) can still account for the chunk.
        """
        learner = Learner(target_id, n_tables, uses_next_action, learner.gamma)
        # Work on private copies of the per-env state: these few bytes are written every step, and the caller's
        # small arrays of different threads may share a cache line (false sharing halves many-seed throughput).
        local = EnvState(
            state.obs.copy(), state.steps.copy(), state.next_actions.copy(), state.returns.copy(),
            state.td_sums.copy(), state.reached.copy(), state.cursor.copy(),
        )  # fmt: skip
        n_envs = local.obs.shape[0]
        scratch = np.zeros(tables.shape[2])
        steps, episodes = 0, 0
        while steps < max_steps and episodes < max_episodes:
            if local.cursor[0] == 0:  # a VecEnv step: every env's action first, from the same table and epsilon
                for i in range(n_envs):
                    if local.next_actions[i] < 0:
                        acting_row(tables, local.obs[i], scratch)
                        local.next_actions[i] = behaviour(scratch, allowed[local.obs[i]], epsilon, rng)
            for i in range(local.cursor[0], n_envs):
                s, a = local.obs[i], local.next_actions[i]
                s2, r, terminated = sample_transition(dynamics, s, a, env_rng)
                a2 = next_action(learner, tables, allowed, s2, epsilon, rng, scratch)
                _, td = td_update(learner, tables, allowed, s, a, r, s2, terminated, a2, epsilon, alpha, rng)
                record_step(local, i, r, td, dynamics.goal[s2])
                steps += 1
                if terminated or (dynamics.time_limit > 0 and local.steps[i] >= dynamics.time_limit):
                    episode = finish_episode(local, i)
                    out.returns[episodes], out.lengths[episodes], out.td_errors[episodes] = episode[:3]
                    out.successes[episodes] = episode[3]
                    out.epsilons[episodes] = epsilon
                    episodes += 1
                    epsilon = epsilon_after_episode(exploration, epsilon)
                    local.obs[i] = sample_start(dynamics, env_rng)
                else:
                    local.obs[i], local.next_actions[i] = s2, a2
                local.cursor[0] = (i + 1) % n_envs
                if episodes == max_episodes or steps == max_steps:  # exact budgets: the round goes on next call
                    break
            if local.cursor[0] == 0:
                epsilon = epsilon_at(exploration, epsilon, progress(clock, steps, episodes))
        state.obs[:], state.steps[:], state.next_actions[:] = local.obs, local.steps, local.next_actions
        state.returns[:], state.td_sums[:], state.cursor[:] = local.returns, local.td_sums, local.cursor
        state.reached[:] = local.reached
        out.counts[0], out.counts[1], out.counts[2], out.counts[3] = steps, episodes, epsilon, 1.0

    dispatcher = njit(nogil=True)(run_kernel)
    dispatcher._cache = _KernelCache(dispatcher.py_func)
    return dispatcher


@dataclass
class ChunkResult:
    """What one kernel call did: counts, and per finished episode its return, length, epsilon, mean |TD| and
    whether it reached a goal."""

    steps: int
    episodes: int
    epsilon: float
    returns: np.ndarray
    lengths: np.ndarray
    epsilons: np.ndarray
    td_errors: np.ndarray
    successes: np.ndarray


class ChunkInterrupted(KeyboardInterrupt):
    """Ctrl-C arrived as a kernel call returned: the chunk ran (tables and state advanced); here is its result."""

    def __init__(self, chunk: ChunkResult) -> None:
        super().__init__()
        self.chunk = chunk


def run_chunk(
    learner: Learner,
    tables: np.ndarray,
    alpha: float,
    epsilon: float,
    dynamics: Dynamics,
    exploration: Exploration,
    clock: Clock,
    state: EnvState,
    rng: np.random.Generator,
    env_rng: np.random.Generator,
    max_steps: int,
    max_episodes: int,
) -> ChunkResult:
    """Run the kernel once, with room for ``max_episodes`` finished episodes.

    Raises ``ChunkInterrupted`` (a KeyboardInterrupt) carrying the result when Ctrl-C arrived during the call: the
    signal's handler runs once the kernel has returned (``signals.held``).
    """
    out = Outputs.allocate(max_episodes)

    def result() -> ChunkResult:
        steps, episodes = int(out.counts[0]), int(out.counts[1])
        return ChunkResult(
            steps, episodes, float(out.counts[2]), out.returns[:episodes], out.lengths[:episodes],
            out.epsilons[:episodes], out.td_errors[:episodes], out.successes[:episodes],
        )  # fmt: skip

    run = kernel(learner.target_id, learner.n_tables, learner.uses_next_action)
    # The mask goes on its own: numba types a tuple holding EVERY_ACTION in Python on every call (about 85 µs, most
    # of a call's cost), a tuple of arrays and numbers in C.
    arrays_only = dynamics._replace(allowed=_NO_ARRAY)
    try:
        with signals.held():  # a KeyboardInterrupt while numba unboxes the generators would crash the process
            run(learner, tables, alpha, epsilon, arrays_only, dynamics.allowed, exploration, clock, state, out, rng,
                env_rng, max_steps, max_episodes)  # fmt: skip
    except KeyboardInterrupt:
        if out.counts[3]:
            raise ChunkInterrupted(result()) from None
        raise
    return result()


def load_kernel(target: TDTarget = Q_LEARNING, masked: bool = False) -> None:
    """Load (or, on first use after installing, compile) ``target``'s kernel now, so later timings measure
    training only; ``masked``: its variant for models with an action mask (a kernel of its own)."""
    one, offsets, zero, no = np.ones(1), np.array([0, 1]), np.zeros(1, dtype=np.int64), np.zeros(1, dtype=np.bool_)
    allowed = np.ones((1, 1), dtype=np.bool_) if masked else EVERY_ACTION
    dynamics = Dynamics(offsets, _segment_cumsum(one, offsets), zero, one, no, one, no, allowed, 1, 0)
    run_chunk(target.learner(0.0), np.zeros((target.n_tables, 1, 1)), 0.0, 0.0, dynamics,
              Exploration.of(1.0, 0.0, 1.0, None),
              Clock(0, 0, 1.0, False), EnvState.start(np.zeros(1)), *generators(0)[:2], 0, 0)  # fmt: skip
