"""TabularModel: the exact dynamics of a tabular gymnasium environment, read from its ``unwrapped.P`` table.

One model serves planning (value and policy iteration), exact finite-horizon evaluation and the compiled
training engine's simulation. Transitions are kept twice: as lists per (state, action) in CSR layout, for
sampling, and as a (states x actions, states) matrix, dense for small models and scipy.sparse for large ones.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np

from rltab.errors import RltabError

# gymnasium's own bookkeeping wrappers: they check call order and cut episodes, and change no dynamics.
BOOKKEEPING_WRAPPERS = {"TimeLimit", "OrderEnforcing", "PassiveEnvChecker"}
# Envs whose step() is exactly a sample from their P table (any other env can say so: ``follows_p_table``).
P_TABLE_ENVS = {"FrozenLakeEnv", "CliffWalkingEnv", "TaxiEnv", "GridWorld"}
START_PROBES = 16  # resets that find the start state of an env without an initial_state_distrib
DENSE_LIMIT = 2_000_000  # entries of the (S*A, S) matrix below which a dense array is faster than sparse

# Arrows for each action by its meaning, per environment family (the unwrapped class name).
ACTION_LABELS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "FrozenLakeEnv": (("LEFT", "DOWN", "RIGHT", "UP"), ("←", "↓", "→", "↑")),
    "CliffWalkingEnv": (("UP", "RIGHT", "DOWN", "LEFT"), ("↑", "→", "↓", "←")),
    "GridWorld": (("UP", "RIGHT", "DOWN", "LEFT"), ("↑", "→", "↓", "←")),
    "TaxiEnv": (("SOUTH", "NORTH", "EAST", "WEST", "PICKUP", "DROPOFF"), ("↓", "↑", "→", "←", "P", "D")),
}


@dataclass(eq=False)
class TabularModel:
    """Transition probabilities, rewards, termination, start distribution and goals of a tabular MDP."""

    n_states: int
    n_actions: int
    offsets: np.ndarray  # (S*A + 1,) start of each (s, a)'s transitions in the arrays below
    next_states: np.ndarray  # (K,) int64
    probs: np.ndarray  # (K,) float64
    rewards: np.ndarray  # (K,) float64
    terminated: np.ndarray  # (K,) bool
    start: np.ndarray  # (S,) start-state distribution
    goal: np.ndarray  # (S,) bool: reaching one of these states counts as success
    time_limit: int | None = None
    env_id: str = ""
    action_names: tuple[str, ...] = ()
    action_arrows: tuple[str, ...] = ()
    grid_shape: tuple[int, int] | None = None
    cells: np.ndarray | None = None  # (rows, cols) cell-type letters for maps
    mask: np.ndarray | None = None  # (S, A) bool: the allowed actions per state; None allows every action
    _matrices: dict[str, Any] = field(default_factory=dict, repr=False)

    @property
    def expected_reward(self) -> np.ndarray:
        """R(s, a): the expected immediate reward, shape (S, A)."""
        if "R" not in self._matrices:
            rows = np.repeat(np.arange(self.n_states * self.n_actions), np.diff(self.offsets))
            flat = np.bincount(rows, weights=self.probs * self.rewards, minlength=self.n_states * self.n_actions)
            self._matrices["R"] = flat.reshape(self.n_states, self.n_actions)
        return self._matrices["R"]

    def _matrix(self, weights: np.ndarray) -> Any:
        rows = np.repeat(np.arange(self.n_states * self.n_actions), np.diff(self.offsets))
        shape = (self.n_states * self.n_actions, self.n_states)
        if shape[0] * shape[1] <= DENSE_LIMIT:
            dense = np.zeros(shape)
            np.add.at(dense, (rows, self.next_states), weights)
            return dense
        from scipy import sparse

        return sparse.csr_matrix((weights, (rows, self.next_states)), shape=shape)

    @property
    def continuing(self) -> Any:
        """P(s' | s, a) restricted to transitions that do not terminate: shape (S*A, S), dense or sparse."""
        if "C" not in self._matrices:
            self._matrices["C"] = self._matrix(np.where(self.terminated, 0.0, self.probs))
        return self._matrices["C"]

    @property
    def transitions(self) -> Any:
        """P(s' | s, a) over all transitions: shape (S*A, S), dense or sparse."""
        if "P" not in self._matrices:
            self._matrices["P"] = self._matrix(self.probs)
        return self._matrices["P"]

    @property
    def goal_entry(self) -> np.ndarray:
        """Probability that taking a in s lands in a goal state, shape (S, A)."""
        if "G" not in self._matrices:
            rows = np.repeat(np.arange(self.n_states * self.n_actions), np.diff(self.offsets))
            hits = self.probs * self.goal[self.next_states]
            flat = np.bincount(rows, weights=hits, minlength=self.n_states * self.n_actions)
            self._matrices["G"] = flat.reshape(self.n_states, self.n_actions)
        return self._matrices["G"]

    @property
    def allowed(self) -> np.ndarray:
        """The allowed (state, action) pairs, shape (S, A): the mask, or every pair."""
        if self.mask is None:
            return np.ones((self.n_states, self.n_actions), dtype=bool)
        return self.mask

    def to_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(P, R) in pymdptoolbox's conventions, for other solvers: P (A, S, S) row-stochastic, R (S, A) expected.

        An episode's end is not expressible in (P, R); the arrays are exact where terminating transitions enter
        absorbing zero-reward states, as in gymnasium's toy-text envs and ``rltab/MDP-v0``.
        """
        rows = np.repeat(np.arange(self.n_states * self.n_actions), np.diff(self.offsets))
        P = np.zeros((self.n_states * self.n_actions, self.n_states))
        np.add.at(P, (rows, self.next_states), self.probs)
        P = P.reshape(self.n_states, self.n_actions, self.n_states).transpose(1, 0, 2)
        return np.ascontiguousarray(P), self.expected_reward.copy()

    @property
    def has_goals(self) -> bool:
        return bool(self.goal.any())

    def arrows(self, policy: np.ndarray) -> list[str]:
        """The arrow (or label) of each state's action."""
        labels = self.action_arrows or tuple(str(a) for a in range(self.n_actions))
        return [labels[int(a)] for a in policy]


def time_limit_wrapper(env: gym.Env) -> gym.wrappers.TimeLimit | None:
    """The ``TimeLimit`` that cuts the env's episodes: of several in the wrapper chain, the one with the smallest
    limit (they all count the same steps), else None."""
    layer: Any = env
    found = None
    while isinstance(layer, gym.Wrapper):
        if isinstance(layer, gym.wrappers.TimeLimit) and (
            found is None or layer._max_episode_steps < found._max_episode_steps
        ):
            found = layer
        layer = layer.env
    return found


def time_limit_of(env: gym.Env) -> int | None:
    """The step at which the env's episodes are cut: the ``TimeLimit`` in the wrapper chain (else the spec's
    ``max_episode_steps``) or the env's own ``time_limit`` (an env that truncates by itself, as rltab/MDP-v0
    does), whichever comes first; None without either."""
    wrapper, spec = time_limit_wrapper(env), getattr(env, "spec", None)
    limits = []
    if wrapper is not None:
        limits.append(int(wrapper._max_episode_steps))
    elif spec is not None and spec.max_episode_steps:
        limits.append(int(spec.max_episode_steps))
    own = getattr(env.unwrapped, "time_limit", None)
    if isinstance(own, int) and not isinstance(own, bool) and own > 0:
        limits.append(own)
    return min(limits, default=None)


def _cells(unwrapped: Any, n_states: int) -> np.ndarray | None:
    """The map as cell-type letters (S start, F/. free, H hole, T trap, G goal, # wall), when states are cells."""
    desc = getattr(unwrapped, "desc", None)
    if desc is not None and np.size(desc) == n_states:
        desc = np.asarray(desc)
        return desc.astype(str) if desc.dtype.kind == "U" else np.char.decode(desc.astype("S1"), "ascii")
    if type(unwrapped).__name__ == "CliffWalkingEnv":
        rows, cols = unwrapped.shape
        cells = np.full((rows, cols), "F", dtype="<U1")
        cells[np.asarray(unwrapped._cliff, dtype=bool)] = "H"
        cells[unwrapped.start_state_index // cols, unwrapped.start_state_index % cols] = "S"
        cells[rows - 1, cols - 1] = "G"
        return cells
    return None


def _space(space: Any) -> str:
    """A space in a few words: ``Discrete(16)``, ``Box(shape=(4,), float32)``."""
    if isinstance(space, gym.spaces.Discrete):
        return f"Discrete({space.n})"
    if isinstance(space, gym.spaces.Box):
        return f"Box(shape={space.shape}, {space.dtype})"
    if isinstance(space, gym.spaces.Space):
        return type(space).__name__
    return "missing" if space is None else type(space).__name__


def check_tabular(
    env: gym.Env | Any, what: str = "environment", names: tuple[str, ...] = ("observation_space", "action_space")
) -> None:
    """Raise a clear ``RltabError`` unless the spaces named (both by default) are ``Discrete``."""
    for name in names:
        space = getattr(env, name, None)
        if not isinstance(space, gym.spaces.Discrete):
            raise RltabError(
                f"{what}: {name} is {_space(space)}; rltab needs Discrete observation and action spaces (a tabular env)"
            )
        if int(space.start) != 0:
            raise RltabError(f"{what}: {name} is Discrete(n={space.n}, start={space.start}); rltab needs start=0")


def action_labels(env: gym.Env, n_actions: int) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """Names and arrows of the actions: rltab's table for known envs, else the env's own ``action_names`` and
    ``action_arrows`` attributes (as rltab/MDP-v0 has), else the action numbers."""
    base = env.unwrapped
    own = tuple(getattr(base, "action_names", None) or ())
    names, arrows = ACTION_LABELS.get(type(base).__name__, (own, tuple(getattr(base, "action_arrows", None) or own)))
    if len(names) != n_actions:
        return tuple(str(a) for a in range(n_actions)), ()
    return names, arrows if len(arrows) == n_actions else ()


def no_model_reason(env_id: str) -> str:
    """Why exact planning and evaluation are not available for an env without a ``P`` table."""
    return f"{env_id} has no transition model"


def has_model(env: gym.Env) -> bool:
    """Whether the env exposes a ``P`` table (``unwrapped.P``) that rltab can read as a TabularModel."""
    return isinstance(getattr(env.unwrapped, "P", None), dict)


def follows_p_table(env: gym.Env) -> bool:
    """Whether the env's ``step`` is exactly a sample from its ``P`` table.

    True for gymnasium's toy-text envs and GridWorld (not Taxi with ``fickle_passenger``), and for any env whose
    unwrapped class or instance sets ``follows_p_table = True``: the opt-in for a user's own env.
    """
    base = env.unwrapped
    if getattr(base, "follows_p_table", None) is True:
        return True
    return type(base).__name__ in P_TABLE_ENVS and not getattr(base, "fickle_passenger", False)


MASK_SOURCES = ("auto", "info", "none")
"""Where a model's action mask comes from: ``auto``, the env's own table of allowed (state, action) pairs
(``unwrapped.state_action_mask``, as rltab/MDP-v0 has); ``info``, also the mask of envs that report
``info["action_mask"]`` and compute it with ``unwrapped.action_mask(state)`` (Taxi); ``none``, no mask."""


def env_action_mask(env: gym.Env, n_states: int, n_actions: int, source: str = "info") -> np.ndarray | None:
    """The allowed actions per state, shape (S, A), from ``unwrapped.state_action_mask`` (rltab/MDP-v0) or, with
    ``source="info"``, for envs that compute ``info["action_mask"]`` with ``unwrapped.action_mask(state)`` (Taxi),
    from that method; None when the env has neither, or with ``source="none"``."""
    if source not in MASK_SOURCES:
        raise ValueError(f"action_mask must be one of {', '.join(MASK_SOURCES)}, got {source!r}")
    base = env.unwrapped
    table = getattr(base, "state_action_mask", None) if source != "none" else None
    if table is None and source == "info" and callable(getattr(base, "action_mask", None)):
        table = np.stack([np.asarray(base.action_mask(s)) for s in range(n_states)])
    if table is None:
        return None
    mask = np.asarray(table).astype(bool)
    if mask.shape != (n_states, n_actions):
        raise RltabError(f"the action mask has shape {mask.shape}; expected (S, A) = ({n_states}, {n_actions})")
    return mask


def _check_mask(mask: np.ndarray, model: TabularModel) -> None:
    """A state without an allowed action is never acted in: refuse one that an episode can be running in (a start
    state, or one entered by an allowed transition that does not end the episode)."""
    empty = ~mask.any(axis=1)
    if not empty.any():
        return
    rows = np.repeat(np.arange(model.n_states * model.n_actions), np.diff(model.offsets))
    entered = model.next_states[mask.ravel()[rows] & ~model.terminated & (model.probs > 0)]
    live = model.start > 0
    live[entered] = True
    bad = np.flatnonzero(empty & live)
    if len(bad):
        raise RltabError(
            f"the action mask allows no action in state {int(bad[0])}, where an episode can be running "
            "(only a state that episodes end in may have none)"
        )


def from_env(env: gym.Env, env_id: str | None = None, action_mask: str = "auto") -> TabularModel:
    """Extract the TabularModel of a gymnasium env that exposes ``unwrapped.P``.

    The model carries the env's own state-action mask (``rltab/MDP-v0``'s ``mask``); with ``action_mask="info"``
    it also takes the mask of envs that only report ``info["action_mask"]``, such as Taxi (``MASK_SOURCES``).
    """
    name = env_id or (env.spec.id if getattr(env, "spec", None) else type(env.unwrapped).__name__)
    unwrapped = env.unwrapped
    table = getattr(unwrapped, "P", None)
    if not has_model(env) and isinstance(env.action_space, gym.spaces.Discrete):
        raise RltabError(f"{name}: {no_model_reason(name)} (no table unwrapped.P)")
    check_tabular(env, name)
    n_states, n_actions = int(env.observation_space.n), int(env.action_space.n)
    lengths = np.zeros(n_states * n_actions, dtype=np.int64)
    flat: list[tuple[float, int, float, bool]] = []
    for s in range(n_states):
        row = table.get(s, {})
        for a in range(n_actions):
            entries = row.get(a)
            if not entries:
                raise RltabError(f"{name}: P[{s}][{a}] is missing or empty")
            lengths[s * n_actions + a] = len(entries)
            flat.extend(entries)
    try:
        data = np.array([(p, n, r, d) for p, n, r, d in flat], dtype=np.float64).reshape(-1, 4)
    except (TypeError, ValueError):
        raise RltabError(f"{name}: P entries must be (probability, next_state, reward, terminated) tuples") from None
    offsets = np.concatenate([[0], np.cumsum(lengths)])

    def entry(k: int) -> str:  # the k-th entry of the flat table, as the env's P names it (numpy's as plain)
        s, a = divmod(int(np.searchsorted(offsets, k, side="right")) - 1, n_actions)
        shown = tuple(value.item() if isinstance(value, np.generic) else value for value in flat[k])
        return f"P[{s}][{a}] has the entry {shown!r}"

    bad = ~np.isfinite(data).all(axis=1)
    if bad.any():
        raise RltabError(f"{name}: {entry(int(np.argmax(bad)))}, with a value that is not finite")
    probs, next_states = data[:, 0], data[:, 1].astype(np.int64)
    bad = (probs < 0) | (next_states != data[:, 1]) | (next_states < 0) | (next_states >= n_states)
    if bad.any():
        raise RltabError(
            f"{name}: {entry(int(np.argmax(bad)))}; a probability must be >= 0 and a next state in 0..{n_states - 1}"
        )
    bad = (data[:, 3] != 0) & (data[:, 3] != 1)
    if bad.any():
        raise RltabError(f"{name}: {entry(int(np.argmax(bad)))}; terminated must be True or False")
    sums = np.add.reduceat(probs, offsets[:-1])
    worst = int(np.argmax(np.abs(sums - 1.0)))
    if abs(sums[worst] - 1.0) > 1e-9:
        s, a = divmod(worst, n_actions)
        raise RltabError(f"{name}: probabilities of P[{s}][{a}] sum to {float(sums[worst]):.12g}, not 1")
    terminated = data[:, 3].astype(bool)

    start = np.asarray(getattr(unwrapped, "initial_state_distrib", np.zeros(0)), dtype=np.float64).ravel()
    if start.shape != (n_states,):  # no distribution given: the state resets start in, from a fresh copy if we can
        spec = getattr(env, "spec", None)
        probe = gym.make(spec) if spec is not None else env
        seen = sorted({int(probe.reset(seed=seed)[0]) for seed in range(START_PROBES)})
        if probe is not env:
            probe.close()
        if len(seen) > 1:  # a random start: one state taken for it would make every exact figure wrong
            shown = ", ".join(map(str, seen[:8])) + (", ..." if len(seen) > 8 else "")
            raise RltabError(
                f"{name}: resets start in different states ({shown} in {START_PROBES} resets), and the env gives "
                "no initial_state_distrib (an array of S probabilities) to tell the model where"
            )
        start = np.zeros(n_states)
        start[seen[0]] = 1.0
    cells = _cells(unwrapped, n_states)
    declared = getattr(unwrapped, "goal_states", None)  # rltab/MDP-v0's goal array
    if declared is not None:
        goal = np.asarray(declared, dtype=bool).copy()
        if goal.shape != (n_states,):
            raise RltabError(f"{name}: goal_states has shape {goal.shape}; expected (S,) = ({n_states},) booleans")
    elif cells is not None:  # a map: its G cells are the goals; without one, holes and traps are no goals
        goal = (cells == "G").ravel()
    else:
        goal = np.zeros(n_states, dtype=bool)
        goal[next_states[terminated]] = True
    names, arrows = action_labels(env, n_actions)
    model = TabularModel(
        n_states=n_states,
        n_actions=n_actions,
        offsets=offsets,
        next_states=next_states,
        probs=probs,
        rewards=data[:, 2].copy(),
        terminated=terminated,
        start=start,
        goal=goal,
        time_limit=time_limit_of(env),
        env_id=name,
        action_names=names,
        action_arrows=arrows,
        grid_shape=tuple(cells.shape) if cells is not None else None,
        cells=cells,
    )
    try:
        model.mask = env_action_mask(env, n_states, n_actions, action_mask)
        if model.mask is not None:
            _check_mask(model.mask, model)
    except RltabError as exc:
        raise RltabError(f"{name}: {exc}") from None
    return model
