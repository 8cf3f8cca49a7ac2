"""TabularMDP: a gymnasium env built from transition and reward arrays, in pymdptoolbox's conventions.

``P`` has shape (A, S, S), each row ``P[a, s]`` a distribution over next states; ``R`` has shape (S,) (paid in a
state whatever the action), (S, A) or (A, S, S) (paid per transition). Optional: a start distribution (or one
start state; default state 0), terminal states (entering one ends the episode), goal states (entering one
counts as success; by default every terminal state), a mask of allowed (state, action) pairs, a time limit and
names for the actions. The env exposes the ``P`` table gymnasium's toy-text envs have, and its ``step`` samples
from it, so ``rltab solve``, exact evaluation and both training engines work on it.
Registered as ``rltab/MDP-v0``, whose kwargs take either ``file: path/to/mdp.npz`` (arrays ``P``, ``R``,
optional ``start``, ``terminal``, ``goal``, ``mask``) or the arrays inline as nested lists.

A masked-out action is a no-op: the state stays, the reward is 0, and the rows of ``P`` for it are ignored
(they may be all zeros). A terminal state may allow no action at all. ``info["action_mask"]`` reports the
current state's allowed actions.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.envs.toy_text.utils import categorical_sample

ROW_TOLERANCE = 1e-9  # how far a row of P may sum from 1 (pymdptoolbox allows 1e-10 relative; files round)
ARRAY_KEYS = ("P", "R", "start", "terminal", "goal", "mask")


def _where(name: str, index: tuple[int, ...]) -> str:
    return f"{name}[{', '.join(str(int(i)) for i in index)}]"


def _finite(name: str, value: Any) -> np.ndarray:
    """``value`` as a float array, or a ValueError naming its first non-numeric or non-finite entry."""
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a numeric array (nested lists of equal length), got {value!r:.60}") from None
    bad = np.argwhere(~np.isfinite(array))
    if len(bad):
        raise ValueError(
            f"{name} has a non-finite value at {_where(name, tuple(bad[0]))}: {float(array[tuple(bad[0])])!r}"
        )
    return array


def check_arrays(
    P: Any, R: Any, start: Any = None, terminal: Any = None, mask: Any = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """Validate MDP arrays; return P (A, S, S), R (A, S, S), start (S,), terminal (S,) bool and mask (S, A) or None.

    Every problem is a ValueError naming the array and its first bad index.
    """
    P = _finite("P", P)
    if P.ndim != 3 or P.shape[1] != P.shape[2] or 0 in P.shape:
        raise ValueError(f"P has shape {P.shape}; expected (A, S, S) with A, S >= 1")
    n_actions, n_states, _ = P.shape
    ends = states("terminal", terminal, n_states)
    mask_array = None
    if mask is not None:
        raw = _finite("mask", mask)
        if raw.shape != (n_states, n_actions):
            raise ValueError(f"mask has shape {raw.shape}; expected (S, A) = ({n_states}, {n_actions})")
        bad = np.argwhere((raw != 0) & (raw != 1))
        if len(bad):
            where = _where("mask", tuple(bad[0]))
            raise ValueError(f"mask must hold 0/1 or booleans; {where} is {_shown(raw[tuple(bad[0])])}")
        mask_array = raw.astype(bool)
        empty = np.flatnonzero(~mask_array.any(axis=1) & ~ends)
        if len(empty):
            state = int(empty[0])
            raise ValueError(f"mask allows no action in state {state} (mask[{state}] is all 0), which is not terminal")
    checked = np.ones((n_actions, n_states), dtype=bool) if mask_array is None else mask_array.T
    negative = np.argwhere((P < 0) & checked[:, :, None])
    if len(negative):
        where = _where("P", tuple(negative[0]))
        raise ValueError(f"P has a negative probability at {where}: {float(P[tuple(negative[0])])!r}")
    sums = P.sum(axis=2)
    off = np.argwhere((np.abs(sums - 1.0) > ROW_TOLERANCE) & checked)
    if len(off):
        a, s = off[0]
        raise ValueError(f"P row {_where('P', (a, s))} sums to {float(sums[a, s])!r}, not 1")
    R = _finite("R", R)
    if R.shape == (n_states,):
        R = np.broadcast_to(R[None, :, None], P.shape)
    elif R.shape == (n_states, n_actions):
        R = np.broadcast_to(R.T[:, :, None], P.shape)
    elif R.shape != P.shape:
        expected = f"(S,) = ({n_states},), (S, A) = ({n_states}, {n_actions}) or (A, S, S) = {P.shape}"
        raise ValueError(f"R has shape {R.shape}; expected {expected}")
    return P, R, _start(start, n_states), ends, mask_array


def _start(start: Any, n_states: int) -> np.ndarray:
    """A start distribution from None (state 0), one state index, or a distribution of shape (S,)."""
    distribution = np.zeros(n_states)
    if start is None:
        distribution[0] = 1.0
        return distribution
    array = _finite("start", start)
    if array.ndim == 0:
        if array != int(array) or not 0 <= array < n_states:
            raise ValueError(f"start must be a state in 0..{n_states - 1} or a distribution of shape (S,), got {start}")
        distribution[int(array)] = 1.0
        return distribution
    if array.shape != (n_states,):
        raise ValueError(f"start has shape {array.shape}; expected a state index or shape (S,) = ({n_states},)")
    negative = np.flatnonzero(array < 0)
    if len(negative):
        raise ValueError(
            f"start has a negative probability at start[{int(negative[0])}]: {float(array[negative[0]])!r}"
        )
    if abs(array.sum() - 1.0) > ROW_TOLERANCE:
        raise ValueError(f"start sums to {float(array.sum())!r}, not 1")
    return array


def states(name: str, value: Any, n_states: int) -> np.ndarray:
    """A set of states (``terminal``, ``goal``) as (S,) booleans, from None, state indices or S booleans."""
    flags = np.zeros(n_states, dtype=bool)
    if value is None:
        return flags
    if np.asarray(value).dtype == bool:
        if np.shape(value) != (n_states,):
            raise ValueError(f"{name} as booleans has shape {np.shape(value)}; expected (S,) = ({n_states},)")
        return np.asarray(value, dtype=bool).copy()
    indices = _finite(name, value).reshape(-1)
    bad = np.flatnonzero((indices != np.round(indices)) | (indices < 0) | (indices >= n_states))
    if len(bad):
        raise ValueError(
            f"{name} must list states in 0..{n_states - 1} (or be booleans of shape (S,)); "
            f"{name}[{int(bad[0])}] is {_shown(indices[bad[0]])}"
        )
    unique, counts = np.unique(indices, return_counts=True)
    if (counts > 1).any():
        twice = int(unique[np.argmax(counts > 1)])
        raise ValueError(f"{name} lists state {twice} more than once; to give S flags, use true/false")
    flags[indices.astype(np.int64)] = True
    return flags


def load_npz(path: str | Path) -> dict[str, np.ndarray]:
    """The MDP arrays of an ``.npz`` file; a ValueError for a missing file, a bad file or unknown arrays."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {key: data[key] for key in data.files}
    except FileNotFoundError:
        where = "" if path.is_absolute() else f" (a relative path is read from the current directory, {Path.cwd()})"
        raise ValueError(f"file {str(path)!r}: no such file{where}") from None
    except (OSError, ValueError) as exc:
        raise ValueError(f"file {str(path)!r}: not a readable .npz archive ({exc})") from None
    unknown = sorted(set(arrays) - set(ARRAY_KEYS))
    if unknown:
        raise ValueError(f"file {str(path)!r}: unknown arrays {unknown}; allowed: {', '.join(ARRAY_KEYS)}")
    if "P" not in arrays or "R" not in arrays:
        raise ValueError(f"file {str(path)!r}: needs arrays 'P' and 'R' (has {sorted(arrays)})")
    return arrays


class TabularMDP(gym.Env):
    """A finite MDP from arrays: states and actions are ``Discrete``; ``step`` samples the ``P`` table."""

    metadata = {"render_modes": ["ansi"]}
    follows_p_table = True  # step() is exactly a sample from self.P: the compiled engine may simulate it

    def __init__(
        self,
        P: Any = None,
        R: Any = None,
        start: Any = None,
        terminal: Any = None,
        mask: Any = None,
        time_limit: int | None = None,
        goal: Any = None,
        file: str | None = None,
        action_names: list[str] | None = None,
        render_mode: str | None = None,
    ) -> None:
        if file is not None:
            if P is not None or R is not None:
                raise ValueError("give either file or the arrays P and R, not both")
            arrays = load_npz(file)
            inline = {"start": start, "terminal": terminal, "goal": goal, "mask": mask}
            twice = [key for key, value in inline.items() if value is not None and key in arrays]
            if twice:
                raise ValueError(f"give {twice[0]} either in {file} or inline, not both")
            P, R = arrays["P"], arrays["R"]
            start, terminal, goal, mask = (arrays.get(key, value) for key, value in inline.items())
        if P is None or R is None:
            raise ValueError("needs the arrays P (A, S, S) and R, or file: path/to/mdp.npz")
        if time_limit is not None and (type(time_limit) is not int or time_limit < 1):
            raise ValueError(f"time_limit must be an integer >= 1, got {time_limit!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']}, got {render_mode!r}")
        probs, rewards, self.initial_state_distrib, self.terminal_states, self.state_action_mask = check_arrays(
            P, R, start, terminal, mask
        )
        n_actions, n_states, _ = probs.shape
        # what counts as success (rltab.model reads it): the given states, else every terminal state
        self.goal_states = None if goal is None else states("goal", goal, n_states)
        if action_names is not None and (
            len(action_names) != n_actions or not all(isinstance(n, str) and n for n in action_names)
        ):
            raise ValueError(f"action_names must be {n_actions} non-empty strings, got {action_names!r}")
        self.action_names = tuple(action_names) if action_names is not None else None
        self.observation_space = spaces.Discrete(n_states)
        self.action_space = spaces.Discrete(n_actions)
        self.time_limit = time_limit
        self.render_mode = render_mode
        self.P = {s: {a: self._transitions(probs, rewards, s, a) for a in range(n_actions)} for s in range(n_states)}
        self.s = 0
        self.elapsed = 0

    def _transitions(self, P: np.ndarray, R: np.ndarray, s: int, a: int) -> list[tuple[float, int, float, bool]]:
        if self.terminal_states[s] or (self.state_action_mask is not None and not self.state_action_mask[s, a]):
            return [(1.0, s, 0.0, bool(self.terminal_states[s]))]  # absorbing, or a masked-out no-op
        ends = self.terminal_states
        return [(float(P[a, s, n]), int(n), float(R[a, s, n]), bool(ends[n])) for n in np.flatnonzero(P[a, s])]

    def _info(self, prob: float) -> dict[str, Any]:
        info: dict[str, Any] = {"prob": prob}
        if self.state_action_mask is not None:
            info["action_mask"] = self.action_masks().astype(np.int8)
        return info

    def action_masks(self) -> np.ndarray:
        """The current state's allowed actions (sb3-contrib's ``MaskablePPO`` convention)."""
        if self.state_action_mask is None:
            return np.ones(self.action_space.n, dtype=bool)
        return self.state_action_mask[self.s].copy()

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[int, dict]:
        super().reset(seed=seed)
        self.s = int(categorical_sample(self.initial_state_distrib, self.np_random))
        self.elapsed = 0
        return self.s, self._info(1.0)

    def step(self, action: int) -> tuple[int, float, bool, bool, dict]:
        transitions = self.P[self.s][int(action)]
        index = 0 if len(transitions) == 1 else int(categorical_sample([t[0] for t in transitions], self.np_random))
        prob, nxt, reward, terminated = transitions[index]
        self.s = int(nxt)
        self.elapsed += 1
        truncated = self.time_limit is not None and self.elapsed >= self.time_limit and not terminated
        return self.s, float(reward), bool(terminated), bool(truncated), self._info(float(prob))

    def render(self) -> str | None:
        if self.render_mode != "ansi":
            return None
        return f"state {self.s}\n"


def _shown(value: Any) -> str:
    """A number as the user wrote it: 5 for a whole one, else its repr."""
    number = float(value)
    return str(int(number)) if number.is_integer() else repr(number)
