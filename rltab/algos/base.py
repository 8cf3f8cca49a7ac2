"""TabularAlgorithm: one shared learn loop for every tabular TD method, on SB3's ``BaseAlgorithm``.

A subclass only names its TD target (``rltab.algos.targets``) and how many tables it keeps. The loop runs on
one of two engines with the same semantics: ``"python"`` steps the real (vectorised) gymnasium envs through
SB3's standard loop, calling callbacks after every env step; ``"compiled"`` simulates the env from its
TabularModel in numba and calls callbacks once per chunk of ``chunk_episodes`` episodes. ``"auto"`` picks the
compiled engine when the env is fully described by its model and every callback is chunk-safe.
"""

from __future__ import annotations

import bisect
from collections.abc import Callable, Iterator
from typing import Any, ClassVar, Literal

import gymnasium as gym
import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ConvertCallback, ProgressBarCallback
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import ConstantSchedule
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from rltab.algos import targets
from rltab.algos.policy import TabularPolicy
from rltab.engine.vec_env import TabularVecEnv
from rltab.errors import RltabError
from rltab.model import TabularModel, check_tabular, from_env

Engine = Literal["auto", "python", "compiled"]
# Envs whose step() is exactly a sample from their P table, and wrappers that do not change the dynamics
# (TimeLimit's truncation is simulated from the model's time limit).
SIMULABLE_ENVS = {"FrozenLakeEnv", "CliffWalkingEnv", "TaxiEnv", "GridWorld"}
TRANSPARENT_WRAPPERS = {"TimeLimit", "OrderEnforcing", "PassiveEnvChecker", "Monitor"}
UNLIMITED = 2**62


class EpisodeHistory:
    """One entry per finished episode (return, length, epsilon, learning rate, mean |TD error|).

    The python engine appends episodes one at a time, the compiled engine a chunk of arrays at a time; readers get
    NumPy arrays. ``since(start)`` touches only the parts added after ``start``, so a callback that reads the new
    episodes after every chunk costs O(chunk), not O(history).
    """

    FIELDS = ("returns", "lengths", "epsilons", "learning_rates", "td_errors")

    def __init__(self) -> None:
        self._parts: list[np.ndarray] = []  # each (n, 5)
        self._starts: list[int] = []
        self._rows: list[tuple[float, float, float, float, float]] = []
        self._count = 0

    def __len__(self) -> int:
        return self._count

    def append(self, episode_return: float, length: int, epsilon: float, learning_rate: float, td: float) -> None:
        self._rows.append((episode_return, length, epsilon, learning_rate, td))
        self._count += 1

    def extend(self, returns, lengths, epsilons, learning_rates, td_errors) -> None:
        self._stack_rows()
        self._starts.append(self._count)
        self._parts.append(np.column_stack([returns, lengths, epsilons, learning_rates, td_errors]).astype(np.float64))
        self._count += len(returns)

    def _stack_rows(self) -> None:
        """Turn the episodes appended one by one into an array part (they are already counted)."""
        if self._rows:
            self._starts.append(self._count - len(self._rows))
            self._parts.append(np.array(self._rows, dtype=np.float64))
            self._rows = []

    def since(self, start: int) -> dict[str, np.ndarray]:
        """The episodes from index ``start`` on, one array per field."""
        self._stack_rows()
        first = max(0, bisect.bisect_right(self._starts, start) - 1)
        parts = self._parts[first:]
        if not parts:
            return {name: np.zeros(0) for name in self.FIELDS}
        block = parts[0] if len(parts) == 1 else np.concatenate(parts)
        block = block[start - self._starts[first] :]
        return {name: block[:, j] for j, name in enumerate(self.FIELDS)}

    def __getattr__(self, name: str) -> np.ndarray:
        if name in EpisodeHistory.FIELDS:
            return self.since(0)[name]
        raise AttributeError(name)


class TabularProgressBar(ProgressBarCallback):
    """SB3's rich progress bar, advanced by the real counters so it is right at any callback granularity."""

    chunk_safe = True

    def _counter(self) -> int:
        return self.model._episode_num if self.model._episode_budget else self.model.num_timesteps

    def _on_training_start(self) -> None:
        from tqdm.rich import tqdm

        budget = self.model._episode_budget
        total = (
            budget - self.model._episode_num if budget else self.locals["total_timesteps"] - self.model.num_timesteps
        )
        self.pbar = tqdm(total=total, unit=" episodes" if budget else " steps")
        self._seen = self._counter()

    def _on_step(self) -> bool:
        now = self._counter()
        if now > self._seen:
            self.pbar.update(now - self._seen)
            self._seen = now
        return True


def _constant_value(schedule: Schedule) -> float | None:
    """The value of an SB3 constant schedule (so the loop need not call it every step), else None."""
    inner = getattr(schedule, "value_schedule", schedule)
    return float(inner.val) if isinstance(inner, ConstantSchedule) else None


def _flatten(callback: BaseCallback) -> Iterator[BaseCallback]:
    if isinstance(callback, CallbackList):
        for child in callback.callbacks:
            yield from _flatten(child)
    else:
        yield callback


def is_chunk_safe(callback: BaseCallback) -> bool:
    """Whether every callback is content with being called once per chunk of episodes."""
    for cb in _flatten(callback):
        if isinstance(cb, ConvertCallback) and cb.callback is None:
            continue
        if not getattr(cb, "chunk_safe", False):
            return False
    return True


def _wrapper_names(env: gym.Env) -> Iterator[str]:
    layer: Any = env
    while isinstance(layer, gym.Wrapper):
        yield type(layer).__name__
        layer = layer.env


class TabularAlgorithm(BaseAlgorithm):
    """Epsilon-greedy tabular TD control with SB3's interface (learn, predict, save/load, callbacks, logger).

    :param policy: ``"TabularPolicy"`` or the class
    :param env: a gymnasium env with Discrete spaces and a ``P`` table, its id, or a VecEnv of them
    :param learning_rate: step size alpha, a float or an SB3 schedule of the progress remaining
    :param gamma: discount factor
    :param exploration_initial_eps: epsilon at the start
    :param exploration_final_eps: the floor of epsilon
    :param exploration_decay: multiply epsilon by this after every episode (the chapter's schedule)
    :param exploration_fraction: instead, decay linearly over this fraction of training (SB3 DQN's schedule)
    :param engine: ``"auto"``, ``"python"`` or ``"compiled"``
    :param chunk_episodes: compiled engine: episodes between callback calls
    """

    policy_aliases: ClassVar[dict[str, type[TabularPolicy]]] = {"TabularPolicy": TabularPolicy}
    policy: TabularPolicy
    target_id: ClassVar[int] = 0
    n_tables: ClassVar[int] = 1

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
        if env is not None:
            check_tabular(env, type(self).__name__)
        if engine not in ("auto", "python", "compiled"):
            raise ValueError(f"engine must be 'auto', 'python' or 'compiled', got {engine!r}")
        if exploration_fraction is not None:
            exploration_decay = None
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
        self.engine_used: str | None = None
        self.algorithm = type(self).__name__  # saved with the model, so rltab.algos.load_model finds the class
        self.env_spec = self._spec_of(self.env)
        self.episode_history = EpisodeHistory()
        self._rng: np.random.Generator | None = None
        self._tabular_model: TabularModel | None = None
        self._engine_state: Any = None
        self._pending_actions: list[int] | None = None
        self._episode_budget = 0
        if _init_setup_model:
            self._setup_model()

    # ----------------------------------------------------------------------------------------------- set-up
    @staticmethod
    def _wrap_env(env: GymEnv, verbose: int = 0, monitor_wrapper: bool = True) -> VecEnv:
        """A plain env goes into rltab's lean ``TabularVecEnv`` (which keeps episode statistics itself)."""
        return env if isinstance(env, VecEnv) else TabularVecEnv([env])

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

    def set_random_seed(self, seed: int | None = None) -> None:
        """Seed SB3's generators, the env and rltab's own generator (behaviour policy and simulation)."""
        super().set_random_seed(seed)
        if seed is not None:
            self._rng = np.random.default_rng(seed)

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_tabular_model", "_engine_state", "episode_history"]

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        check_tabular(env, type(self).__name__)
        super().set_env(env, force_reset)
        self._tabular_model, self._engine_state, self._pending_actions = None, None, None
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
        return np.argmax(self.q_tables.sum(axis=0), axis=1)

    @property
    def tabular_model(self) -> TabularModel | None:
        """The exact model of the training env (None when it exposes no ``P`` table)."""
        if self._tabular_model is None and self.env is not None:
            first = self.env.envs[0] if hasattr(self.env, "envs") else None
            if first is not None and isinstance(getattr(first.unwrapped, "P", None), dict):
                self._tabular_model = from_env(first)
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
        """Greedy (``deterministic=True``, ties to the lowest index) or the epsilon-greedy behaviour policy."""
        if deterministic:
            return self.policy.predict(observation, state, episode_start, deterministic=True)
        behaviour = self._behaviour_policy()
        states = np.asarray(observation, dtype=np.int64)
        actions = np.array([behaviour(int(s), self.exploration_rate) for s in states.reshape(-1)])
        return (actions.reshape(states.shape) if states.ndim else actions[0:1].reshape(())), state

    # ----------------------------------------------------------------------------------------------- learning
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
            return "the env has no P table"
        envs = getattr(self.env, "envs", None)
        if envs is None or not isinstance(self.env, TabularVecEnv | DummyVecEnv):
            return f"{type(self.env).__name__} is not a TabularVecEnv or DummyVecEnv"
        for env in envs:
            if type(env.unwrapped).__name__ not in SIMULABLE_ENVS:
                return f"{type(env.unwrapped).__name__} is not known to follow its P table"
            unknown = set(_wrapper_names(env)) - TRANSPARENT_WRAPPERS
            if unknown:
                return f"wrappers {sorted(unknown)} may change the dynamics"
        return None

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
        """Fraction of training done: by episodes when an episode budget is set, else by timesteps."""
        if self._episode_budget:
            done = (self._episode_num - self._episode_start) / max(1, self._episode_budget - self._episode_start)
        else:
            done = (self.num_timesteps - self._num_timesteps_at_start) / max(
                1, self._total_timesteps - self._num_timesteps_at_start
            )
        return min(1.0, done)

    def _progress_rates(self) -> tuple[float, float]:
        """How much one step and one episode advance ``_progress``."""
        if self._episode_budget:
            return 0.0, 1.0 / max(1, self._episode_budget - self._episode_start)
        return 1.0 / max(1, self._total_timesteps - self._num_timesteps_at_start), 0.0

    def _linear_epsilon(self, progress: float) -> float:
        fraction = self.exploration_fraction or 1.0
        if progress >= fraction:
            return self.exploration_final_eps
        return self.exploration_initial_eps + (self.exploration_final_eps - self.exploration_initial_eps) * (
            progress / fraction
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
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name or type(self).__name__, progress_bar
        )
        if reset_num_timesteps:
            self.exploration_rate = self.exploration_initial_eps
            self.episode_history = EpisodeHistory()
            self._engine_state, self._pending_actions = None, None
        self._episode_start = self._episode_num
        self._episode_budget = self._episode_num + max_episodes if max_episodes else 0
        self.engine_used = self._select_engine(callback)
        self._last_dump = self._episode_num
        callback.on_training_start(locals(), globals())
        if self.engine_used == "compiled":
            self._learn_compiled(callback, total_timesteps, log_interval)
        else:
            self._learn_python(callback, total_timesteps, log_interval)
        callback.on_training_end()
        return self

    def _budget_left(self, total_timesteps: int) -> bool:
        if self._episode_budget and self._episode_num >= self._episode_budget:
            return False
        return self.num_timesteps < total_timesteps

    def _learn_python(self, callback: BaseCallback, total_timesteps: int, log_interval: int) -> None:
        """SB3's standard loop over a VecEnv: one ``env.step`` of all envs, then one callback call."""
        env = self.env
        assert env is not None and self._last_obs is not None
        if self._engine_state is not None:  # the compiled engine ran last: the real envs must start afresh
            self._last_obs, self._engine_state = env.reset(), None
        n_envs = env.num_envs
        tables = self.q_tables
        views = list(tables)  # one (S, A) view per table, made once
        two_tables = self.n_tables == 2
        target = targets.TARGETS[self.target_id].py_func
        random, gamma, behaviour = self._rng.random, self.gamma, self._behaviour_policy()
        decay, final_eps, linear = self.exploration_decay, self.exploration_final_eps, self.exploration_decay is None
        history = self.episode_history
        obs = [int(s) for s in self._last_obs]
        pending = self._pending_actions or [-1] * n_envs
        returns, lengths, td_sums = [0.0] * n_envs, [0] * n_envs, [0.0] * n_envs
        epsilon = self.exploration_rate
        progress_step, progress_episode = self._progress_rates()
        progress = self._progress()
        constant_rate = _constant_value(self.lr_schedule)
        alpha = constant_rate
        # With no callback at all there is nobody to call after each step (SB3 would call an empty one).
        silent = isinstance(callback, ConvertCallback) and callback.callback is None
        episode_budget = self._episode_budget or UNLIMITED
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
                a2 = behaviour(s2, epsilon)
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
                epsilon = self._linear_epsilon(progress)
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
        self._pending_actions = pending

    def _learn_compiled(self, callback: BaseCallback, total_timesteps: int, log_interval: int) -> None:
        """Chunks of ``chunk_episodes`` episodes in the numba kernel, with callbacks between chunks."""
        from rltab.engine.compiled import Dynamics, EnvState, Schedule, run_chunk

        model = self.tabular_model
        assert model is not None and self._last_obs is not None
        dynamics = Dynamics.from_model(model)
        if self._engine_state is None:
            self._engine_state = EnvState(np.asarray(self._last_obs))
        state = self._engine_state
        schedule = Schedule(
            self.exploration_initial_eps, self.exploration_final_eps, self.exploration_decay or 0.0,
            self.exploration_fraction or 1.0,
        )  # fmt: skip
        tables = self.q_tables
        n_envs = len(state.obs)
        while self._budget_left(total_timesteps):
            episodes = self.chunk_episodes
            if self._episode_budget:
                episodes = min(episodes, self._episode_budget - self._episode_num)
            steps = total_timesteps - self.num_timesteps
            steps = -(-steps // n_envs) * n_envs
            alpha = self.lr_schedule(self._current_progress_remaining)
            per_step, per_episode = self._progress_rates()
            chunk = run_chunk(
                self.target_id, tables, dynamics, state, schedule, self.exploration_rate, alpha, self.gamma,
                self._rng, steps, episodes, (self._progress(), per_step, per_episode),
            )  # fmt: skip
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
            callback.update_locals(locals())
            if not callback.on_step():
                break
            self._maybe_dump(log_interval)

    def _maybe_dump(self, log_interval: int) -> None:
        if log_interval and self._episode_num - self._last_dump >= log_interval:
            self._last_dump = self._episode_num
            self.dump_logs()

    def dump_logs(self) -> None:
        """Write the SB3 logger's records: episode statistics, exploration, learning rate, |TD error|, speed."""
        import time

        history = self.episode_history
        if self.ep_info_buffer:
            self.logger.record("rollout/ep_rew_mean", float(np.mean([ep["r"] for ep in self.ep_info_buffer])))
            self.logger.record("rollout/ep_len_mean", float(np.mean([ep["l"] for ep in self.ep_info_buffer])))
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
