"""TabularAlgorithm: the one learn loop of every tabular TD method, on SB3's ``BaseAlgorithm``.

A subclass only names its TD target (``rltab.engine.targets``). Training runs on one of two engines with the
same semantics: ``"python"`` steps the real (vectorised) gymnasium envs through SB3's standard loop, calling
callbacks after every env step; ``"compiled"`` simulates the env from its TabularModel in numba
(``rltab.engine.compiled``) and calls callbacks once per chunk of ``chunk_episodes`` episodes. ``"auto"`` picks
the compiled engine when the env is fully described by its model and every callback is chunk-safe.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any, ClassVar, Literal

import gymnasium as gym
import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ConvertCallback
from stable_baselines3.common.save_util import load_from_zip_file
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import ConstantSchedule
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from rltab import planning
from rltab.algos.history import EpisodeHistory
from rltab.algos.policy import TabularPolicy
from rltab.algos.progress import TabularProgressBar, is_chunk_safe, is_empty
from rltab.engine import targets
from rltab.engine.compiled import (
    UNLIMITED,
    ChunkInterrupted,
    ChunkResult,
    Dynamics,
    EnvState,
    linear_epsilon,
    run_chunk,
    why_not_simulable,
)
from rltab.engine.compiled import Schedule as Exploration
from rltab.engine.vec_env import TabularVecEnv
from rltab.errors import RltabError
from rltab.model import TabularModel, check_tabular, from_env, no_model_reason
from rltab.spaces import StateIndex, batch_size, is_single, make_index, needs_index

Engine = Literal["auto", "python", "compiled"]
EPISODE_STEP_CAP = 10_000  # compiled chunks of envs without a time limit: steps allowed per episode of the chunk
MAX_STATES = 100_000  # default cap of the growing state index (observations that are not finite)


def _constant_value(schedule: Schedule) -> float | None:
    """The value of an SB3 constant schedule (so the loop need not call it every step), else None."""
    inner = getattr(schedule, "value_schedule", schedule)
    return float(inner.val) if isinstance(inner, ConstantSchedule) else None


class TabularAlgorithm(BaseAlgorithm):
    """Epsilon-greedy tabular TD control with SB3's interface (learn, predict, save/load, callbacks, logger).

    :param policy: ``"TabularPolicy"`` or the class
    :param env: a gymnasium env with Discrete spaces and a ``P`` table, its id, or a VecEnv of them
    :param learning_rate: step size alpha, a float or an SB3 schedule of the progress remaining
    :param gamma: discount factor
    :param exploration_initial_eps: epsilon at the start
    :param exploration_final_eps: the floor of epsilon
    :param exploration_decay: multiply epsilon by this (in (0, 1]) after every episode (the chapter's schedule)
    :param exploration_fraction: instead, decay linearly over this fraction of training (SB3 DQN's schedule)
    :param engine: ``"auto"``, ``"python"`` or ``"compiled"``
    :param chunk_episodes: compiled engine: episodes between callback calls
    :param max_states: rows of the table for observations indexed as they are seen (``rltab.spaces``)

    Observations that are not ``Discrete(n)`` states (tuples, dicts, images, ...) are turned into table rows by a
    ``StateIndex`` (``state_index``), saved with the model; an observation never seen acts as on an all-zero row.
    """

    policy_aliases: ClassVar[dict[str, type[TabularPolicy]]] = {"TabularPolicy": TabularPolicy}
    policy: TabularPolicy
    target: ClassVar[targets.TDTarget] = targets.Q_LEARNING
    n_tables: ClassVar[int] = 1

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        cls.n_tables = cls.target.n_tables

    def __init__(
        self,
        policy: str | type[TabularPolicy] = "TabularPolicy",
        env: GymEnv | str | None = None,
        learning_rate: float | Schedule = 0.1,
        gamma: float = 0.99,
        exploration_initial_eps: float = 1.0,
        exploration_final_eps: float = 0.01,
        exploration_decay: float | None = 0.999,
        exploration_fraction: float | None = None,
        engine: Engine = "auto",
        chunk_episodes: int = 100,
        max_states: int = MAX_STATES,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: str = "cpu",
        _init_setup_model: bool = True,
    ) -> None:
        if isinstance(env, str):
            env = gym.make(env)
        env = self._indexed(env, max_states)
        if env is not None:
            check_tabular(env, type(self).__name__)
        if engine not in ("auto", "python", "compiled"):
            raise ValueError(f"engine must be 'auto', 'python' or 'compiled', got {engine!r}")
        if exploration_fraction is not None:
            exploration_decay = None
            if not 0.0 < exploration_fraction <= 1.0:
                raise ValueError(f"exploration_fraction must be in (0, 1], got {exploration_fraction}")
        elif exploration_decay is None or not 0.0 < exploration_decay <= 1.0:
            raise ValueError(f"exploration_decay must be in (0, 1], got {exploration_decay}")
        if chunk_episodes < 1:
            raise ValueError(f"chunk_episodes must be at least 1, got {chunk_episodes}")
        super().__init__(
            policy,
            env,
            learning_rate,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            support_multi_env=True,
            seed=seed,
            supported_action_spaces=(gym.spaces.Discrete,),
        )
        self.gamma = gamma
        self.exploration_initial_eps = exploration_initial_eps
        self.exploration_final_eps = exploration_final_eps
        self.exploration_decay = exploration_decay
        self.exploration_fraction = exploration_fraction
        self.exploration_rate = exploration_initial_eps
        self.engine = engine
        self.chunk_episodes = chunk_episodes
        self.max_states = max_states
        self.state_index: StateIndex | None = getattr(self.env, "index", None) if self.env is not None else None
        self.engine_used: str | None = None
        self.algorithm = type(self).__name__  # saved with the model, so rltab.algos.load_model finds the class
        self.env_spec = self._spec_of(self.env)
        self.episode_history = EpisodeHistory()
        self._rng: np.random.Generator | None = None
        self._tabular_model: TabularModel | None = None
        self._env_state: EnvState | None = None  # the running episodes, carried across learn calls
        self._env_state_engine: str | None = None
        self._episode_budget = 0
        if engine == "compiled" and self.env is not None:
            reason = self.simulable()
            if reason:
                raise RltabError(f"engine='compiled' cannot be used: {reason}")
        if _init_setup_model:
            self._setup_model()

    # ----------------------------------------------------------------------------------------------- set-up
    @staticmethod
    def _wrap_env(env: GymEnv, verbose: int = 0, monitor_wrapper: bool = True) -> VecEnv:
        """A plain env goes into rltab's lean ``TabularVecEnv`` (which keeps episode statistics itself)."""
        return env if isinstance(env, VecEnv) else TabularVecEnv([env])

    @staticmethod
    def _indexed(env: GymEnv | None, max_states: int, index: StateIndex | None = None) -> GymEnv | None:
        """An env whose observations are not integer states, in a ``TabularVecEnv`` that indexes them."""
        if env is None:
            return None
        if isinstance(env, VecEnv):
            if isinstance(env, DummyVecEnv) and needs_index(env.observation_space):
                return TabularVecEnv(env.envs, index or make_index(env.observation_space, max_states))
            return env
        if needs_index(env.observation_space):
            return TabularVecEnv([env], index or make_index(env.observation_space, max_states))
        return env

    @classmethod
    def load(cls, path: Any, env: GymEnv | None = None, **kwargs: Any) -> TabularAlgorithm:  # type: ignore[override]
        """SB3's ``load``; an env with observations to index is indexed by the saved model's ``state_index``."""
        if env is not None and needs_index(env.observation_space):
            data, _, _ = load_from_zip_file(path, device=kwargs.get("device", "auto"))
            env = cls._indexed(env, data.get("max_states", MAX_STATES), data.get("state_index"))
        return super().load(path, env=env, **kwargs)

    @staticmethod
    def _spec_of(env: VecEnv | None) -> dict[str, Any] | None:
        """The first env's gymnasium id and kwargs, saved with the model so ``rltab eval`` can rebuild it."""
        if env is None:
            return None
        try:
            spec = env.get_attr("spec", [0])[0]
        except AttributeError:
            return None
        if spec is None:
            return None
        return {"id": spec.id, "kwargs": dict(spec.kwargs), "max_episode_steps": spec.max_episode_steps}

    def _setup_model(self) -> None:
        self._setup_lr_schedule()
        BaseAlgorithm.set_random_seed(self, self.seed)
        if self._rng is None:
            self._rng = np.random.default_rng(self.seed)
        self.policy = self.policy_class(
            self.observation_space, self.action_space, self.lr_schedule, n_tables=self.n_tables, **self.policy_kwargs
        ).to(self.device)
        if getattr(self, "state_index", None) is not None and isinstance(self.env, TabularVecEnv):
            self.env.index = self.state_index  # after load: the env grows the index the table was saved with

    def set_random_seed(self, seed: int | None = None) -> None:
        """Seed SB3's generators, the env and rltab's own generator (behaviour policy and simulation)."""
        super().set_random_seed(seed)
        if seed is not None:
            self._rng = np.random.default_rng(seed)

    def _excluded_save_params(self) -> list[str]:
        # The running episodes belong to the env they ran in, which is not saved.
        transient = ["_tabular_model", "_env_state", "_env_state_engine", "episode_history"]
        return [*super()._excluded_save_params(), *transient]

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        env = self._indexed(env, self.max_states, self.state_index)
        check_tabular(env, type(self).__name__)
        super().set_env(env, force_reset)
        self._tabular_model, self._env_state, self._env_state_engine = None, None, None
        self.env_spec = self._spec_of(self.env) or self.env_spec

    # ----------------------------------------------------------------------------------------------- tables
    @property
    def q_tables(self) -> np.ndarray:
        """All tables, shape (n_tables, S, A), a live NumPy view of the policy's parameter."""
        return self.policy.numpy_tables

    @property
    def q_table(self) -> np.ndarray:
        """The Q estimate, shape (S, A): the table, or the mean of Double Q-learning's two."""
        return self.q_tables.mean(axis=0)

    def greedy_policy(self) -> np.ndarray:
        """The greedy action per state, ties to the lowest index."""
        return planning.greedy(self.q_tables.sum(axis=0))

    @property
    def tabular_model(self) -> TabularModel | None:
        """The exact model of the training env, or of the env the model was saved with when loaded without one.

        None when the env exposes no ``P`` table (or none is known).
        """
        if self._tabular_model is None and self.env is not None:
            first = self.env.envs[0] if hasattr(self.env, "envs") else None
            if first is not None and isinstance(getattr(first.unwrapped, "P", None), dict):
                self._tabular_model = from_env(first)
        elif self._tabular_model is None and self.env_spec is not None:
            spec = self.env_spec
            env = gym.make(spec["id"], max_episode_steps=spec["max_episode_steps"], **spec["kwargs"])
            if isinstance(getattr(env.unwrapped, "P", None), dict):
                self._tabular_model = from_env(env)
            env.close()
        return self._tabular_model

    # ----------------------------------------------------------------------------------------------- acting
    def _behaviour_policy(self) -> Callable[[int, float], int]:
        """Epsilon-greedy on the sum of the tables, greedy ties broken uniformly at random.

        Returned as a closure over the tables and the generator: the python engine calls it every step.
        """
        random, n_actions, tables = self._rng.random, int(self.action_space.n), self.q_tables
        single = tables[0] if self.n_tables == 1 else None

        def behaviour(state: int, epsilon: float) -> int:
            if random() < epsilon:
                return min(int(random() * n_actions), n_actions - 1)
            row = single[state].tolist() if single is not None else tables[:, state].sum(0).tolist()
            best = max(row)
            if row.count(best) == 1:
                return row.index(best)
            ties = [a for a, value in enumerate(row) if value == best]
            return ties[min(int(random() * len(ties)), len(ties) - 1)]

        return behaviour

    def predict(
        self,
        observation: np.ndarray | int,
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """Greedy (``deterministic=True``, ties to the lowest index) or the epsilon-greedy behaviour policy.

        With a ``state_index``, ``observation`` is the env's own (one, or a VecEnv's batch); one never seen acts
        as on an all-zero row: action 0 when greedy, a uniformly random action otherwise.
        """
        if self.state_index is not None:
            return self._predict_indexed(observation, deterministic), state
        if deterministic:
            return self.policy.predict(observation, state, episode_start, deterministic=True)
        behaviour = self._behaviour_policy()
        states = np.asarray(observation, dtype=np.int64)
        actions = np.array([behaviour(int(s), self.exploration_rate) for s in states.reshape(-1)])
        return (actions.reshape(states.shape) if states.ndim else actions[0:1].reshape(())), state

    def _predict_indexed(self, observation: Any, deterministic: bool) -> np.ndarray:
        index = self.state_index
        assert index is not None
        single = is_single(index.space, observation)
        if single:
            rows = np.array([index.find(observation)])
        else:
            rows = index.lookup(observation, batch_size(index.space, observation))
        if deterministic:
            actions = planning.greedy(self.q_tables.sum(axis=0)[np.maximum(rows, 0)])
            actions[rows < 0] = 0
        else:
            behaviour, n_actions = self._behaviour_policy(), int(self.action_space.n)
            explore = self._rng.integers
            actions = np.array([behaviour(r, self.exploration_rate) if r >= 0 else explore(n_actions) for r in rows])
        return actions.reshape(()) if single else actions

    # ----------------------------------------------------------------------------------------------- engines
    def _init_callback(self, callback: MaybeCallback, progress_bar: bool = False) -> BaseCallback:
        if isinstance(callback, list):
            callback = CallbackList(callback)
        if not isinstance(callback, BaseCallback):
            callback = ConvertCallback(callback)
        if progress_bar:
            callback = CallbackList([callback, TabularProgressBar()])
        callback.init_callback(self)
        return callback

    def simulable(self) -> str | None:
        """Why the compiled engine cannot stand in for this env, or None when it can."""
        if self.tabular_model is None:
            name = self.env_spec["id"] if self.env_spec else "the env"
            return no_model_reason(name) + " (no P table) to simulate"
        if not isinstance(self.env, TabularVecEnv | DummyVecEnv):
            return f"{type(self.env).__name__} is not a TabularVecEnv or DummyVecEnv"
        return why_not_simulable(self.env.envs)

    def _select_engine(self, callback: BaseCallback) -> str:
        if self.engine == "python":
            return "python"
        reason = self.simulable()
        if self.engine == "compiled":
            if reason:
                raise RltabError(f"engine='compiled' cannot be used: {reason}")
            return "compiled"
        return "python" if reason or not is_chunk_safe(callback) else "compiled"

    def _progress(self) -> float:
        """Fraction of training done, as SB3 counts it: by episodes under an episode budget, else by timesteps.

        ``learn(reset_num_timesteps=False)`` continues the fraction (and so the schedules) where it was.
        """
        if self._episode_budget:
            return min(1.0, self._episode_num / self._episode_budget)
        return min(1.0, self.num_timesteps / max(1, self._total_timesteps))

    def _progress_rates(self) -> tuple[float, float]:
        """How much one step and one episode advance ``_progress``."""
        if self._episode_budget:
            return 0.0, 1.0 / self._episode_budget
        return 1.0 / max(1, self._total_timesteps), 0.0

    def _exploration(self) -> Exploration:
        return Exploration.of(
            self.exploration_initial_eps, self.exploration_final_eps, self.exploration_decay, self.exploration_fraction
        )

    def learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 100,
        tb_log_name: str | None = None,
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
        max_episodes: int | None = None,
    ) -> TabularAlgorithm:
        """Train for ``total_timesteps`` env steps, or ``max_episodes`` episodes if that comes first.

        ``log_interval`` is in episodes. Returns ``self`` like every SB3 algorithm.
        """
        if max_episodes is not None and max_episodes < 1:
            raise ValueError(f"max_episodes must be at least 1, got {max_episodes}")
        env_resets = reset_num_timesteps or self._last_obs is None
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name or type(self).__name__, progress_bar
        )
        if env_resets:  # _setup_learn reset the envs: no episode is running
            self._env_state, self._env_state_engine = None, None
        if reset_num_timesteps:
            self.exploration_rate = self.exploration_initial_eps
            self.episode_history = EpisodeHistory()
        self._episode_budget = self._episode_num + max_episodes if max_episodes is not None else 0
        self._current_progress_remaining = 1.0 - self._progress()
        self.engine_used = self._select_engine(callback)
        self._last_dump = self._episode_num
        callback.on_training_start(locals(), globals())
        try:
            if self.engine_used == "compiled":
                self._learn_compiled(callback, total_timesteps, log_interval)
            else:
                self._learn_python(callback, total_timesteps, log_interval)
        finally:  # also on Ctrl-C: callbacks flush and close what they hold
            callback.on_training_end()
        return self

    def _learn_python(self, callback: BaseCallback, total_timesteps: int, log_interval: int) -> None:
        """SB3's standard loop over a VecEnv: one ``env.step`` of all envs, then one callback call."""
        env = self.env
        assert env is not None and self._last_obs is not None
        if self._env_state is None or self._env_state_engine != "python":
            if self._env_state is not None:  # the compiled engine ran last: the real envs must start afresh
                self._last_obs = env.reset()
            self._env_state = EnvState(np.asarray(self._last_obs))
        state, self._env_state_engine = self._env_state, "python"
        n_envs = env.num_envs
        tables = self.q_tables
        views = list(tables)  # one (S, A) view per table, made once
        two_tables = self.n_tables == 2
        target, uses_next_action = self.target.function.py_func, self.target.uses_next_action
        random, gamma, behaviour = self._rng.random, self.gamma, self._behaviour_policy()
        decay, final_eps, linear = self.exploration_decay, self.exploration_final_eps, self.exploration_decay is None
        schedule = self._exploration()
        history = self.episode_history
        obs, pending = state.obs.tolist(), state.next_actions.tolist()
        returns, lengths, td_sums = state.returns.tolist(), state.steps.tolist(), state.td_sums.tolist()
        epsilon = self.exploration_rate
        progress_step, progress_episode = self._progress_rates()
        progress = self._progress()
        constant_rate = _constant_value(self.lr_schedule)
        alpha = constant_rate
        silent = is_empty(callback)  # no callback at all: nobody to call after each step
        episode_budget = self._episode_budget or UNLIMITED
        try:
            while self.num_timesteps < total_timesteps and self._episode_num < episode_budget:
                actions = [a if a >= 0 else behaviour(s, epsilon) for s, a in zip(obs, pending)]
                new_obs, rewards, dones, infos = env.step(actions)
                self.num_timesteps += n_envs
                if constant_rate is None:
                    alpha = self.lr_schedule(self._current_progress_remaining)
                any_done = False
                next_states, reward_list, done_list = new_obs.tolist(), rewards.tolist(), dones.tolist()
                for i in range(n_envs):
                    s, a, r = obs[i], actions[i], reward_list[i]
                    if done_list[i]:
                        any_done = True
                        s2 = int(infos[i]["terminal_observation"])
                        terminated = not infos[i].get("TimeLimit.truncated", False)
                    else:
                        s2, terminated = next_states[i], False
                    # SARSA's target needs the action taken next, drawn before the update; the others draw it
                    # from the updated table at the next step.
                    a2 = behaviour(s2, epsilon) if uses_next_action else -1
                    k = 1 if two_tables and random() >= 0.5 else 0
                    updated = views[k]
                    value = r
                    if not terminated:
                        row = updated[s2].tolist()
                        value += gamma * target(row, views[1 - k][s2].tolist() if two_tables else row, a2, epsilon)
                    delta = value - updated[s, a]
                    updated[s, a] += alpha * delta
                    returns[i] += r
                    lengths[i] += 1
                    td_sums[i] += abs(delta)
                    if done_list[i]:
                        self._episode_num += 1
                        history.append(returns[i], lengths[i], epsilon, alpha, td_sums[i] / lengths[i])
                        returns[i], lengths[i], td_sums[i] = 0.0, 0, 0.0
                        if not linear:
                            epsilon = max(final_eps, epsilon * decay)
                        obs[i], pending[i] = next_states[i], -1
                        progress += progress_episode
                    else:
                        obs[i], pending[i] = s2, a2
                progress += progress_step * n_envs
                self._current_progress_remaining = max(0.0, 1.0 - progress)
                if linear:
                    epsilon = linear_epsilon.py_func(progress, schedule.initial, schedule.final, schedule.fraction)
                self.exploration_rate = epsilon
                self._last_obs = new_obs
                if not silent:
                    # The names SB3's own loops expose to callbacks (``self.locals``), without copying every local.
                    callback.update_locals(
                        {"self": self, "actions": actions, "new_obs": new_obs, "rewards": rewards, "dones": dones,
                         "infos": infos, "callback": callback, "total_timesteps": total_timesteps,
                         "log_interval": log_interval}
                    )  # fmt: skip
                    if not callback.on_step():
                        break
                if any_done:
                    self._update_info_buffer(infos, dones)
                    self._maybe_dump(log_interval)
        except BaseException:
            # Interrupted mid-step (Ctrl-C), the envs may be a step ahead of what was learned: start afresh next time.
            self._env_state, self._last_obs = None, None
            raise
        # Keep the running episodes so the next learn call continues them.
        state.obs[:], state.next_actions[:] = obs, pending
        state.returns[:], state.steps[:], state.td_sums[:] = returns, lengths, td_sums

    def _learn_compiled(self, callback: BaseCallback, total_timesteps: int, log_interval: int) -> None:
        """Chunks of ``chunk_episodes`` episodes in the numba kernel, with callbacks between chunks."""
        model = self.tabular_model
        assert model is not None and self._last_obs is not None
        dynamics = Dynamics.from_model(model)
        if self._env_state is None:
            self._env_state = EnvState(np.asarray(self._last_obs))
        # Running episodes of the python engine continue here (same states); the reverse needs a reset.
        state, self._env_state_engine = self._env_state, "compiled"
        schedule = self._exploration()
        tables = self.q_tables
        n_envs = len(state.obs)
        steps_per_episode = model.time_limit or EPISODE_STEP_CAP
        while self.num_timesteps < total_timesteps and (
            not self._episode_budget or self._episode_num < self._episode_budget
        ):
            episodes = self.chunk_episodes
            if self._episode_budget:
                episodes = min(episodes, self._episode_budget - self._episode_num)
            steps = min(total_timesteps - self.num_timesteps, episodes * steps_per_episode * n_envs)
            steps = -(-steps // n_envs) * n_envs
            alpha = self.lr_schedule(self._current_progress_remaining)
            per_step, per_episode = self._progress_rates()
            try:
                chunk = run_chunk(
                    self.target.index, self.target.uses_next_action, tables, dynamics, state, schedule,
                    self.exploration_rate, alpha, self.gamma, self._rng, steps, episodes,
                    (self._progress(), per_step, per_episode),
                )  # fmt: skip
            except ChunkInterrupted as interrupted:  # the chunk ran: count it before stopping
                self._account(interrupted.chunk, alpha, state)
                raise KeyboardInterrupt from None
            self._account(chunk, alpha, state)
            callback.update_locals(locals())
            if not callback.on_step():
                break
            self._maybe_dump(log_interval)

    def _account(self, chunk: ChunkResult, alpha: float, state: EnvState) -> None:
        """Book a compiled chunk: counters, epsilon, episode history and SB3's episode buffer."""
        self.num_timesteps += chunk.steps
        self._episode_num += chunk.episodes
        self.exploration_rate = chunk.epsilon
        self.episode_history.extend(
            chunk.returns, chunk.lengths, chunk.epsilons, np.full(chunk.episodes, alpha), chunk.td_errors
        )
        window = self._stats_window_size
        self.ep_info_buffer.extend(
            {"r": r, "l": n} for r, n in zip(chunk.returns[-window:].tolist(), chunk.lengths[-window:].tolist())
        )
        self._last_obs = state.obs.copy()
        self._current_progress_remaining = 1.0 - self._progress()

    # ----------------------------------------------------------------------------------------------- logging
    def _maybe_dump(self, log_interval: int) -> None:
        if log_interval and self._episode_num - self._last_dump >= log_interval:
            self._last_dump = self._episode_num
            self.dump_logs()

    def dump_logs(self) -> None:
        """Write the SB3 logger's records: episode statistics, exploration, learning rate, |TD error|, speed."""
        history = self.episode_history
        episodes = self.ep_info_buffer
        if episodes:  # plain sums: np.mean costs more than the arithmetic on 100 numbers
            self.logger.record("rollout/ep_rew_mean", sum(ep["r"] for ep in episodes) / len(episodes))
            self.logger.record("rollout/ep_len_mean", sum(ep["l"] for ep in episodes) / len(episodes))
        if len(history):
            recent = history.since(max(0, len(history) - self._stats_window_size))
            self.logger.record("train/td_error", float(np.mean(recent["td_errors"])))
            self.logger.record("train/learning_rate", float(recent["learning_rates"][-1]))
        self.logger.record("rollout/exploration_rate", float(self.exploration_rate))
        elapsed = max((time.time_ns() - self.start_time) / 1e9, 1e-9)
        self.logger.record("time/episodes", self._episode_num, exclude="tensorboard")
        self.logger.record("time/fps", int((self.num_timesteps - self._num_timesteps_at_start) / elapsed))
        self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
        self.logger.dump(step=self.num_timesteps)
