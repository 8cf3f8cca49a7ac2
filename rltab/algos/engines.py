"""The two ways a ``TabularAlgorithm.learn`` call trains, both over the same TD core (``rltab.engine.core``).

``PythonEngine`` steps the real (vectorised) gymnasium envs through SB3's standard loop and calls the core as
plain Python; ``CompiledEngine`` simulates the envs from their TabularModel in the numba kernel, a chunk of
episodes per call, with callbacks between chunks. Each has one method, ``run``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from rltab.algos.progress import is_chunk_safe, is_empty
from rltab.engine.compiled import ChunkInterrupted, ChunkResult, Dynamics, run_chunk
from rltab.engine.core import PYTHON as core
from rltab.engine.core import EnvState
from rltab.errors import EnvContractError, RltabError

if TYPE_CHECKING:
    from rltab.algos.base import TabularAlgorithm

EPISODE_STEP_CAP = 10_000  # compiled chunks of envs without a time limit: steps allowed per episode of the chunk


class VecStep(NamedTuple):
    """One ``env.step`` of the VecEnv: the actions taken and what SB3's ``step`` returned."""

    actions: list[int]
    new_obs: np.ndarray
    rewards: np.ndarray
    dones: np.ndarray
    infos: list[dict[str, Any]]


def _part(first: int, end: int, rewards: np.ndarray, dones: np.ndarray, infos: list[dict]) -> tuple:
    """What callbacks see of a VecEnv step learned only in part (envs ``first`` to ``end - 1``): the others show
    no reward, no episode end and no info, so each transition and episode end is reported once."""
    learned = np.zeros(len(dones), dtype=bool)
    learned[first:end] = True
    return np.where(learned, rewards, 0.0), dones & learned, [info if k else {} for info, k in zip(infos, learned)]


def _env_id(model: TabularAlgorithm) -> str:
    return (model.env_spec or {}).get("id") or "the env"


def _broken_step(model: TabularAlgorithm, state: int, reset_state: int, reward: float) -> EnvContractError:
    """The error for a step whose observation (or the next episode's first) or reward the env's spaces rule out."""
    env_id, n_states = _env_id(model), model.q_tables.shape[1]
    for observation in (state, reset_state):
        if not 0 <= observation < n_states:
            return EnvContractError.outside(env_id, observation, n_states)
    return EnvContractError.not_finite(env_id, reward)


class PythonEngine:
    """SB3's standard loop over a VecEnv: one ``env.step`` of all envs, the core's update per env, one callback call
    (chunk-safe callbacks only: one call after each step where an episode ends).

    The core runs on nested lists (plain Python indexes them fastest): a copy of the tables taken when ``run``
    starts, each update written through to the live tables the callbacks see.

    Budgets are exact, as in the compiled engine: a step's transitions are learned env by env, in order, and where
    the step or episode budget is reached partway through a VecEnv step (or, with ``n_envs > 1`` and chunk-safe
    callbacks only, the episode count reaches a multiple of ``chunk_episodes``, where the compiled engine ends its
    chunks) the callbacks are called there; the rest of that step is learned first thing next, in this call or the
    next ``learn`` call. A call for part of a step shows callbacks only that part's rewards, dones and infos.
    """

    name = "python"

    def run(self, model: TabularAlgorithm, callback: BaseCallback, total_timesteps: int, log_interval: int) -> None:
        env = model.env
        assert env is not None and model._last_obs is not None
        if model._env_state is None or model._env_state_engine != "python":
            if model._env_state is not None:  # the compiled engine ran last: the real envs must start afresh
                model._last_obs = env.reset()
            model._env_state, model._open_step = EnvState.start(model._last_obs), None
        arrays, model._env_state_engine = model._env_state, "python"
        state = EnvState(*(field.tolist() for field in arrays))
        n_envs = env.num_envs
        tables = model.q_tables
        lists, scratch = tables.tolist(), [0.0] * tables.shape[2]
        allowed = model.allowed_actions()
        mask = allowed.tolist() if allowed is not None else [[True] * tables.shape[2]] * tables.shape[1]
        # Without a model, the masks an env reports in info["action_mask"] are taken in as its states are seen.
        reported = model._reported_mask if allowed is model._reported_mask else None
        learner, exploration, clock = model.target.learner(model.gamma), model.exploration_schedule, model._clock()
        rng, history = model._rng, model.episode_history
        behaviour, acting_row, next_action, td_update = (
            core.behaviour,
            core.acting_row,
            core.next_action,
            core.td_update,
        )
        record_step, finish_episode = core.record_step, core.finish_episode
        goal = model.goal_states()
        obs, pending, cursor = state.obs, state.next_actions, state.cursor
        n_states = tables.shape[1]
        for first_obs in obs:
            if not 0 <= first_obs < n_states:
                raise _broken_step(model, first_obs, first_obs, 0.0)
        if reported is not None:
            for i in range(n_envs):
                self._report(reported, mask, obs[i], env.reset_infos[i])
        epsilon = model.exploration_rate
        constant_rate = model.constant_learning_rate()
        alpha = constant_rate if constant_rate is not None else model.lr_schedule(model._current_progress_remaining)
        episode_limit = model._episode_limit
        # Callbacks content with chunks (rltab's) are also called where the compiled engine would end a chunk.
        cut_every = model.chunk_episodes if n_envs > 1 and is_chunk_safe(callback) else 0
        silent = is_empty(callback)  # no callback at all: nobody to call after each step
        # Chunk-safe callbacks (rltab's) read the episode counters: they are called where an episode ends, not after
        # every step (a call per step cost a recorded run more than its recording).
        every_step = not silent and not is_chunk_safe(callback)
        steps = episodes = 0
        try:
            while model.num_timesteps < total_timesteps and model._episode_num < episode_limit:
                first = cursor[0]
                if first == 0:
                    actions = list(pending)
                    for i, a in enumerate(actions):
                        if a < 0:
                            acting_row(lists, obs[i], scratch)
                            actions[i] = behaviour(scratch, mask[obs[i]], epsilon, rng)
                            if actions[i] < 0:
                                raise RltabError(f"no action is allowed in state {obs[i]}, where an episode is running")
                    try:
                        new_obs, rewards, dones, infos = env.step(actions)
                    except EnvContractError as exc:  # an observation the state index cannot place
                        raise EnvContractError(f"{_env_id(model)}: {exc}") from None
                    if constant_rate is None:
                        alpha = model.lr_schedule(model._current_progress_remaining)
                else:  # the step the last call stopped in, partway through
                    actions, new_obs, rewards, dones, infos = model._open_step
                    model._open_step = None
                any_done = False
                next_states, reward_list, done_list = new_obs.tolist(), rewards.tolist(), dones.tolist()
                end = last = min(n_envs, first + total_timesteps - model.num_timesteps)  # the step budget
                for i in range(first, last):
                    s, a, r = obs[i], actions[i], reward_list[i]
                    if done_list[i]:
                        any_done = True
                        s2 = int(infos[i]["terminal_observation"])
                        terminated = not infos[i].get("TimeLimit.truncated", False)
                    else:
                        s2, terminated = next_states[i], False
                    if not (0 <= s2 < n_states and 0 <= next_states[i] < n_states and r - r == 0.0):  # r - r: nan, inf
                        raise _broken_step(model, s2, next_states[i], r)
                    if reported is not None:
                        self._report(reported, mask, s2, infos[i])
                        if done_list[i]:
                            self._report(reported, mask, next_states[i], env.reset_infos[i])
                    a2 = next_action(learner, lists, mask, s2, epsilon, rng, scratch)
                    k, td = td_update(learner, lists, mask, s, a, r, s2, terminated, a2, epsilon, alpha, rng)
                    tables[k, s, a] = lists[k][s][a]
                    record_step(state, i, r, td, goal is not None and goal[s2])
                    if done_list[i]:
                        model._episode_num += 1
                        episodes += 1
                        episode_return, length, td_mean, success = finish_episode(state, i)
                        history.append(episode_return, length, epsilon, alpha, td_mean)
                        if goal is not None and infos[i].get("is_success") is None:  # else SB3 takes the env's
                            model.ep_success_buffer.append(success)
                        epsilon = core.epsilon_after_episode(exploration, epsilon)
                        obs[i] = next_states[i]
                        if model._episode_num >= episode_limit or (cut_every and model._episode_num % cut_every == 0):
                            end = i + 1  # the episode budget, or where the compiled engine would end a chunk
                            break
                    else:
                        obs[i], pending[i] = s2, a2
                model.num_timesteps += end - first
                steps += end - first
                cursor[0] = end % n_envs
                done = core.progress(clock, steps, episodes)
                if cursor[0]:  # the rest of the step is learned next; the compiled engine would take these actions
                    pending[end:] = actions[end:]
                    model._open_step = VecStep(actions, new_obs, rewards, dones, infos)
                else:
                    epsilon = core.epsilon_at(exploration, epsilon, done)
                model._current_progress_remaining = 1.0 - done
                model.exploration_rate = epsilon
                model._last_obs = new_obs
                if every_step or (any_done and not silent):
                    whole = end - first == n_envs
                    shown = (rewards, dones, infos) if whole else _part(first, end, rewards, dones, infos)
                    # The names SB3's own loops expose to callbacks (``self.locals``), without copying every local.
                    callback.update_locals(
                        {"self": model, "actions": actions, "new_obs": new_obs, "rewards": shown[0], "dones": shown[1],
                         "infos": shown[2], "callback": callback, "total_timesteps": total_timesteps,
                         "log_interval": log_interval}
                    )  # fmt: skip
                    if not callback.on_step():
                        break
                if any_done:
                    model._update_info_buffer(infos[first:end], dones[first:end])
                    model._maybe_dump(log_interval)
        except BaseException:
            # Interrupted mid-step (Ctrl-C), the envs may be a step ahead of what was learned: start afresh next time.
            model._env_state, model._last_obs, model._open_step = None, None, None
            raise
        # Keep the running episodes (and the rest of a step) so the next learn call continues them.
        for field, values in zip(arrays, state):
            field[:] = values

    @staticmethod
    def _report(reported: np.ndarray, mask: list, state: int, info: dict) -> None:
        """Take in the allowed actions ``info["action_mask"]`` reports for ``state``, if it reports any."""
        row = info.get("action_mask")
        if row is not None:
            reported[state] = np.asarray(row, dtype=bool)
            mask[state] = reported[state].tolist()


class CompiledEngine:
    """Chunks of ``chunk_episodes`` episodes in the numba kernel, with callbacks between chunks."""

    name = "compiled"

    def run(self, model: TabularAlgorithm, callback: BaseCallback, total_timesteps: int, log_interval: int) -> None:
        tabular = model.tabular_model
        assert tabular is not None and model._last_obs is not None
        dynamics = Dynamics.from_model(tabular)
        if model._env_state is None:
            model._env_state = EnvState.start(model._last_obs)
        # Running episodes of the python engine continue here (same states); the reverse needs a reset.
        state, model._env_state_engine = model._env_state, "compiled"
        learner, exploration = model.target.learner(model.gamma), model.exploration_schedule
        tables = model.q_tables
        n_envs = len(state.obs)
        steps_per_episode = tabular.time_limit or EPISODE_STEP_CAP
        while model.num_timesteps < total_timesteps and model._episode_num < model._episode_limit:
            # Chunks end at multiples of chunk_episodes (episode callbacks count from 0, also after a resume).
            to_boundary = model.chunk_episodes - model._episode_num % model.chunk_episodes
            episodes = min(to_boundary, model._episode_limit - model._episode_num)
            steps = min(total_timesteps - model.num_timesteps, episodes * steps_per_episode * n_envs)
            alpha = model.lr_schedule(model._current_progress_remaining)
            try:
                chunk = run_chunk(
                    learner, tables, alpha, model.exploration_rate, dynamics, exploration, model._clock(), state,
                    model._rng, model._env_rng, steps, episodes,
                )  # fmt: skip
            except ChunkInterrupted as interrupted:  # the chunk ran: count it before stopping
                self._account(model, interrupted.chunk, alpha, state)
                raise KeyboardInterrupt from None
            self._account(model, chunk, alpha, state)
            callback.update_locals(locals())
            if not callback.on_step():
                break
            model._maybe_dump(log_interval)

    @staticmethod
    def _account(model: TabularAlgorithm, chunk: ChunkResult, alpha: float, state: EnvState) -> None:
        """Book a compiled chunk: counters, epsilon, episode history and SB3's episode buffer."""
        model.num_timesteps += chunk.steps
        model._episode_num += chunk.episodes
        model.exploration_rate = chunk.epsilon
        model.episode_history.extend(
            chunk.returns, chunk.lengths, chunk.epsilons, np.full(chunk.episodes, alpha), chunk.td_errors
        )
        window = model._stats_window_size
        model.ep_info_buffer.extend(
            {"r": r, "l": n} for r, n in zip(chunk.returns[-window:].tolist(), chunk.lengths[-window:].tolist())
        )
        if model.tabular_model.has_goals:
            model.ep_success_buffer.extend(chunk.successes[-window:].tolist())
        model._last_obs = state.obs.copy()
        model._current_progress_remaining = 1.0 - core.progress(model._clock(), 0, 0)
