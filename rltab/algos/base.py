"""TabularAlgorithm: the one learn loop of every tabular TD method, on SB3's ``BaseAlgorithm``.

A subclass only names its TD target (``rltab.engine.core``). This class keeps SB3's plumbing (set-up, seeding,
save/load, predict, callbacks, logger) and hands training to an engine (``rltab.algos.engines``), both running the
same TD core: ``"python"`` steps the real (vectorised) gymnasium envs through SB3's standard loop, calling
callbacks after every env step; ``"compiled"`` simulates the env from its TabularModel in numba and calls
callbacks once per chunk of ``chunk_episodes`` episodes. ``"auto"`` picks the compiled engine when the env is
fully described by its model and every callback is chunk-safe.
"""

from __future__ import annotations

import inspect
import os
import sys
import time
import warnings
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ConvertCallback
from stable_baselines3.common.logger import HumanOutputFormat, Logger
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import ConstantSchedule
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from rltab import planning
from rltab.algos import saved
from rltab.algos.arguments import (
    ENGINE_NAMES,
    Engine,
    check_given,
    check_hyperparameters,
    check_loaded,
    choice,
    count,
    is_finite_number,
)
from rltab.algos.engines import CompiledEngine, PythonEngine
from rltab.algos.history import EpisodeHistory
from rltab.algos.policy import TabularPolicy
from rltab.algos.progress import TabularProgressBar, is_chunk_safe
from rltab.engine import core
from rltab.engine.compiled import why_not_simulable
from rltab.engine.vec_env import TabularVecEnv
from rltab.errors import RltabError
from rltab.model import MASK_SOURCES, TabularModel, check_tabular, from_env, no_model_reason
from rltab.spaces import (
    StateIndex,
    batch_size,
    index_from_state,
    is_continuous,
    is_single,
    make_index,
    needs_index,
    space_from_data,
)

MAX_STATES = 100_000  # default cap of the growing state index (observations that are not finite)
ENGINES = {engine.name: engine for engine in (PythonEngine(), CompiledEngine())}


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
    :param chunk_episodes: episodes between the compiled engine's callback calls; with n_envs > 1 the python engine
        also calls chunk-safe callbacks where the episode count reaches a multiple of it partway through a step
    :param max_states: rows of the table for observations indexed as they are seen (``rltab.spaces``)
    :param action_mask: which actions each state allows (``rltab.model.MASK_SOURCES``): ``"auto"``, the env's
        own mask (``rltab/MDP-v0``'s); ``"info"``, also that of envs reporting ``info["action_mask"]`` (read per
        state from ``unwrapped.action_mask`` where there is a ``P`` table, else from each step's info, which
        only the python engine sees); ``"none"``, every action. Acting, the TD targets and ``predict`` use it.

    Observations that are not ``Discrete(n)`` states (tuples, dicts, images, ...) are turned into table rows by a
    ``StateIndex`` (``state_index``), saved with the model; an observation never seen acts as on an all-zero row.
    """

    policy_aliases: ClassVar[dict[str, type[TabularPolicy]]] = {"TabularPolicy": TabularPolicy}
    policy: TabularPolicy
    target: ClassVar[core.TDTarget] = core.Q_LEARNING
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
        action_mask: str = "auto",
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: str = "cpu",
        _init_setup_model: bool = True,
    ) -> None:
        name = type(self).__name__
        if isinstance(policy, gym.Env | VecEnv):
            usage = f'{name}("TabularPolicy", env)'
            raise TypeError(f"{name}'s first argument is the policy, then the env: {usage}")
        if env is None and _init_setup_model:  # SB3's load makes the model without one, then sets its spaces
            raise ValueError(f"{name} needs an env: a gymnasium env, its id or a VecEnv (a saved model: {name}.load)")
        chunk_episodes, max_states = count("chunk_episodes", chunk_episodes), count("max_states", max_states)
        if isinstance(env, str):
            env = gym.make(env)
        observed = env.observation_space if env is not None else None
        env = self._indexed(env, max_states)
        if env is not None:
            check_tabular(env, name)
        if observed is not None and is_continuous(observed):
            warnings.warn(
                f"the observations ({observed.__class__.__name__} holding real numbers) are continuous: each "
                f"distinct one is a state of its own (up to max_states={max_states:,}), so little of what is "
                "learned carries over; discretise them first (an ObservationWrapper that rounds or bins them)",
                stacklevel=2,
            )
        choice("engine", engine, ENGINE_NAMES)
        if exploration_fraction is not None:
            exploration_decay = None
        check_hyperparameters(
            learning_rate=learning_rate, gamma=gamma, exploration_initial_eps=exploration_initial_eps,
            exploration_final_eps=exploration_final_eps, exploration_decay=exploration_decay,
            exploration_fraction=exploration_fraction, seed=seed,
        )  # fmt: skip
        seed = None if seed is None else int(seed)  # numpy's integers are seeds SB3's random.seed refuses
        choice("action_mask", action_mask, MASK_SOURCES)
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
        self.action_mask = action_mask
        self.reported_masks: list[list[int]] | None = None  # the masks of ``info["action_mask"]`` as saved
        self._reported_mask: np.ndarray | None = None
        self.mask_rows: list[list[int]] | None = None  # the mask acting used, as saved: predict needs no env
        self._saved_mask: np.ndarray | None = None
        self.state_index: StateIndex | None = getattr(self.env, "index", None) if self.env is not None else None
        self.index_state: dict[str, Any] | None = None  # the index as saved (``save``)
        self.engine_used: str | None = None
        self.algorithm = type(self).__name__  # saved with the model, so rltab.algos.load_model finds the class
        self.env_spec = self._spec_of(self.env)
        self.episode_history = EpisodeHistory()
        self._rng: np.random.Generator | None = None  # training: behaviour policy, Double Q's coin
        self._env_rng: np.random.Generator | None = None  # the compiled engine's simulated env
        self._predict_rng: np.random.Generator | None = None  # predict(deterministic=False): never the training one
        self._tabular_model: TabularModel | None = None
        self._env_state: core.EnvState | None = None  # the running episodes, carried across learn calls
        self._env_state_engine: str | None = None
        self._open_step: Any = None  # the python engine's VecEnv step when a call stopped partway through it
        self._episode_budget = 0  # episodes to reach in this learn call (0: no episode budget)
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
        space = env.observation_space
        if not needs_index(space):
            return env
        if isinstance(env, VecEnv) and not isinstance(env, DummyVecEnv):
            raise ValueError(
                f"observations of a {space.__class__.__name__} space are turned into table rows only in a plain env "
                f"or a DummyVecEnv, not in a {type(env).__name__}: pass the env, or make_vec_env(..., "
                "vec_env_cls=DummyVecEnv) (for episode records, a Monitor inside each env instead of a VecMonitor)"
            )
        envs = env.envs if isinstance(env, DummyVecEnv) else [env]
        return TabularVecEnv(envs, index or make_index(space, max_states))

    @classmethod
    def load(cls, path: Any, env: GymEnv | None = None, **kwargs: Any) -> TabularAlgorithm:  # type: ignore[override]
        """SB3's ``load``, after reading the file's plain data: a file of another algorithm (one with another TD
        target) is refused by name, what is given is checked before SB3 sets it without the constructor, and an
        env with observations to index is indexed by the saved ``state_index``."""
        data = saved.read_data(path)
        kwargs = check_given(kwargs)
        custom = kwargs["custom_objects"] = check_given(kwargs.get("custom_objects") or {})
        if data is not None:
            cls._check_file(data, path)
            check_loaded(data, {**custom, **kwargs}, HYPERPARAMETERS)
        if env is not None and data is not None:
            index_state = data.get("index_state")
            _same_kind(index_state is not None, env, _file_space(data))
            if index_state is not None and needs_index(env.observation_space):  # (an indexed VecEnv is as it is)
                index = index_from_state(env.observation_space, index_state)
                env = cls._indexed(env, data.get("max_states", MAX_STATES), index)
        model = super().load(path, env=env, **kwargs)
        if model.state_index is None and getattr(model, "index_state", None) is not None:
            model.state_index = index_from_state(None, model.index_state)  # no env: on the space saved with it
        return model

    @classmethod
    def _check_file(cls, data: Any, path: Any) -> None:
        """A file's algorithm is this class, or one known here with the same TD target (a user's subclass);
        else ``ValueError``."""
        name = data.get("algorithm") if isinstance(data, dict) else None
        if not isinstance(name, str):
            raise ValueError(f"{saved.shown(path)} is not a model saved by rltab (its data names no algorithm)")
        other = {c.__name__: c for c in _subclasses(TabularAlgorithm)}.get(name)
        if name != cls.__name__ and (other is None or other.target is not cls.target):
            ours = other is not None and other.__module__.startswith("rltab.")
            picks = ", or rltab.algos.load_model, which picks the class" if ours else ""
            raise ValueError(
                f"{saved.shown(path)} holds a {name} model, not a {cls.__name__} one: load it with {name}.load{picks}"
            )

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
        kwargs = {key: saved.plain(value) for key, value in spec.kwargs.items()}  # JSON: no pickle to refuse
        entry_point = spec.entry_point if isinstance(spec.entry_point, str) else None  # its module registers the id
        return {
            "id": spec.id, "kwargs": kwargs, "max_episode_steps": spec.max_episode_steps, "entry_point": entry_point
        }  # fmt: skip

    def _setup_model(self) -> None:
        self._setup_lr_schedule()
        BaseAlgorithm.set_random_seed(self, self.seed)
        if self._rng is None:
            self._seed_generators(self.seed)
        self.exploration_schedule = core.Exploration.of(
            self.exploration_initial_eps, self.exploration_final_eps, self.exploration_decay, self.exploration_fraction
        )
        self.policy = self.policy_class(
            self.observation_space, self.action_space, self.lr_schedule, n_tables=self.n_tables, **self.policy_kwargs
        ).to(self.device)
        if getattr(self, "state_index", None) is not None and isinstance(self.env, TabularVecEnv):
            self.env.index = self.state_index  # after load: the env grows the index the table was saved with
        if self.action_mask == "info":
            self._reported_mask = saved.mask_from_rows(self.reported_masks or [], self.q_tables.shape[1:])
        if self.mask_rows:  # [] (every action allowed) stays None, as the model's own mask would
            self._saved_mask = saved.mask_from_rows(self.mask_rows, self.q_tables.shape[1:])

    def set_random_seed(self, seed: int | None = None) -> None:
        """Seed SB3's generators, the env and rltab's own generator (behaviour policy and simulation)."""
        super().set_random_seed(seed)
        if seed is not None:
            self._seed_generators(seed)

    def _seed_generators(self, seed: int | None) -> None:
        """Independent streams for training, the simulated env and ``predict`` (``core.generators``): evaluating
        between learn calls changes nothing, and the python engine's agent draws what the compiled one does."""
        self._rng, self._env_rng, self._predict_rng = core.generators(seed)

    def _excluded_save_params(self) -> list[str]:
        # The running episodes belong to the env they ran in, which is not saved.
        # The state index is saved as plain JSON (``index_state``), never pickled.
        transient = [
            "_tabular_model", "_env_state", "_env_state_engine", "_open_step", "episode_history", "_reported_mask",
            "_saved_mask",
        ]  # fmt: skip
        return [*super()._excluded_save_params(), *transient, "state_index"]

    def save(self, path: Any, exclude: Any = None, include: Any = None) -> None:
        """SB3's ``save``, with the state index as plain data that ``load`` rebuilds."""
        self.index_state = self.state_index.state() if self.state_index is not None else None
        if self._reported_mask is not None:
            self.reported_masks = saved.mask_rows(self._reported_mask)
        if self.action_mask != "none":  # a model loaded without an env acts on it, with no env to rebuild
            allowed = self.allowed_actions()
            self.mask_rows = [] if allowed is None else saved.mask_rows(allowed)
        super().save(path, exclude, include)

    def set_env(self, env: GymEnv, force_reset: bool = True) -> None:
        index = self.state_index
        _same_kind(index is not None, env, index.space if index else self.observation_space)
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
        """The greedy action per state over its allowed actions, ties to the lowest index."""
        return planning.greedy(self.q_tables.sum(axis=0), self.allowed_actions())

    def allowed_actions(self) -> np.ndarray | None:
        """The actions each state allows, shape (S, A), as ``action_mask`` says: the model's mask; for an env
        without a model, the masks it reported in ``info["action_mask"]`` so far; loaded without an env, the mask
        saved with the file. None: every action."""
        if self.action_mask == "none":
            return None
        if self.env is None and self.mask_rows is not None:  # loaded without an env: never rebuild it to act
            return self._saved_mask
        model = self.tabular_model
        if model is not None:
            return model.mask
        return self._reported_mask

    @property
    def tabular_model(self) -> TabularModel | None:
        """The exact model of the training env, or of the env the model was saved with when loaded without one.

        None when the env exposes no ``P`` table (or none is known).
        """
        if self._tabular_model is None and self.env is not None:
            first = self.env.envs[0] if hasattr(self.env, "envs") else None
            if first is not None and isinstance(getattr(first.unwrapped, "P", None), dict):
                self._tabular_model = from_env(first, action_mask=self.action_mask)
        elif self._tabular_model is None and self.env_spec is not None:
            spec = self.env_spec
            env = gym.make(spec["id"], max_episode_steps=spec["max_episode_steps"], **spec["kwargs"])
            if isinstance(getattr(env.unwrapped, "P", None), dict):
                self._tabular_model = from_env(env, action_mask=self.action_mask)
            env.close()
        return self._tabular_model

    # ----------------------------------------------------------------------------------------------- acting
    def predict(
        self,
        observation: np.ndarray | int,
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """Greedy (``deterministic=True``, ties to the lowest index) or the epsilon-greedy behaviour policy, drawn
        from a generator of its own (training's stream is left as it was).

        With a ``state_index``, ``observation`` is the env's own (one, or a VecEnv's batch); one never seen acts
        as on an all-zero row: action 0 when greedy, a uniformly random action otherwise.
        """
        if self.state_index is not None:
            return self._predict_indexed(observation, deterministic), state
        states = self._states(observation)
        if deterministic:
            self.policy.action_mask = self.allowed_actions()
            return self.policy.predict(states, state, episode_start, deterministic=True)
        actions = self._behaviour_actions(states.reshape(-1))
        return (actions.reshape(states.shape) if states.ndim else actions[0:1].reshape(())), state

    def _states(self, observation: Any) -> np.ndarray:
        """Observations of a ``Discrete(n)`` space as int64 states; a value that is not one (out of range, not a
        whole number) is a ``ValueError``, not an index error or another state's action."""
        values = np.asarray(observation)
        n_states = self.q_tables.shape[1]
        if values.dtype.kind not in "biuf" or values.size == 0:  # booleans are states 0 and 1, as for gymnasium
            raise ValueError(f"observation {observation!r} is not a state of Discrete({n_states})")
        finite = np.isfinite(values) if values.dtype.kind == "f" else np.ones(values.shape, dtype=bool)
        states = np.where(finite, values, -1).astype(np.int64)  # nan and inf: never cast (numpy would warn)
        bad = ~finite | (states != values) | (states < 0) | (states >= n_states)
        if bad.any():
            raise ValueError(f"observation {values[bad].flat[0].item()!r} is not a state of Discrete({n_states})")
        return states

    def _behaviour_actions(self, states: np.ndarray) -> np.ndarray:
        """The behaviour policy's actions in these rows (-1: a state never seen, an all-zero row)."""
        tables, epsilon, rng, mask = self.q_tables, self.exploration_rate, self._predict_rng, self.allowed_actions()
        n_actions = tables.shape[2]
        row, actions, every = [0.0] * n_actions, [], [True] * n_actions
        for s in states.tolist():
            if s >= 0:
                core.PYTHON.acting_row(tables, s, row)
            else:
                row = [0.0] * n_actions
            allowed = mask[s] if mask is not None and s >= 0 else every
            actions.append(core.PYTHON.behaviour(row, allowed, epsilon, rng))
        return np.array(actions)

    def _predict_indexed(self, observation: Any, deterministic: bool) -> np.ndarray:
        index = self.state_index
        assert index is not None
        single = is_single(index.space, observation)
        if single:
            rows = np.array([index.find(observation)])
        else:
            rows = index.lookup(observation, batch_size(index.space, observation))
        if deterministic:
            mask, known = self.allowed_actions(), np.maximum(rows, 0)
            actions = planning.greedy(self.q_tables.sum(axis=0)[known], mask[known] if mask is not None else None)
            actions[rows < 0] = 0
        else:
            actions = self._behaviour_actions(rows)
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
        if not isinstance(self.env, DummyVecEnv):  # a TabularVecEnv is one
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

    def _clock(self) -> core.Clock:
        """Training's progress as SB3 counts it (``num_timesteps / total_timesteps``), or by episodes when the
        episode budget is the only one (``total_timesteps`` at least ``UNLIMITED``)."""
        by_episodes = bool(self._episode_budget) and self._total_timesteps >= core.UNLIMITED
        total = self._episode_budget if by_episodes else max(1, self._total_timesteps)
        return core.Clock(self.num_timesteps, self._episode_num, float(total), by_episodes)

    def goal_states(self) -> list[bool] | None:
        """Per state, whether entering it is a success; None where the env has no goals (or no model)."""
        model = self.tabular_model
        return model.goal.tolist() if model is not None and model.has_goals else None

    @property
    def _episode_limit(self) -> int:
        return self._episode_budget or core.UNLIMITED

    def constant_learning_rate(self) -> float | None:
        """The value of an SB3 constant schedule (so a loop need not call it every step), else None."""
        inner = getattr(self.lr_schedule, "value_schedule", self.lr_schedule)
        return float(inner.val) if isinstance(inner, ConstantSchedule) else None

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, BaseCallback]:
        """SB3's set-up, with the logger SB3 would configure when none was set and tensorboard is off (the console
        at ``verbose >= 1``, else nothing) but without its folder (``logger.get_dir()`` is None): SB3 makes an
        empty ``SB3-<time>`` folder in the temp directory at every such ``learn`` call, and a study of many seeds
        would leave thousands there. With ``SB3_LOGDIR`` set, SB3's own logger writes there, as in SB3."""
        custom = self._custom_logger
        if not custom and self.tensorboard_log is None and not os.environ.get("SB3_LOGDIR"):  # SB3_LOGDIR: asked for
            outputs = [HumanOutputFormat(sys.stdout)] if self.verbose >= 1 else []
            self._logger, self._custom_logger = Logger(folder=None, output_formats=outputs), True
        try:
            return super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)
        finally:
            self._custom_logger = custom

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
        if max_episodes is not None:
            max_episodes = count("max_episodes", max_episodes)
        env_resets = reset_num_timesteps or self._last_obs is None
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name or type(self).__name__, progress_bar
        )
        if env_resets:  # _setup_learn reset the envs: no episode is running
            self._env_state, self._env_state_engine = None, None
        if reset_num_timesteps:
            self.exploration_rate = self.exploration_initial_eps
            self.episode_history = EpisodeHistory()
        self._check_schedule()
        self._episode_budget = self._episode_num + max_episodes if max_episodes is not None else 0
        self._current_progress_remaining = 1.0 - core.PYTHON.progress(self._clock(), 0, 0)
        self.engine_used = self._select_engine(callback)
        self._last_dump = self._episode_num
        callback.on_training_start(locals(), globals())
        try:
            callback.on_rollout_start()
            ENGINES[self.engine_used].run(self, callback, total_timesteps, log_interval)
            callback.on_rollout_end()
        finally:  # also on Ctrl-C: callbacks flush and close what they hold
            callback.on_training_end()
        return self

    def _check_schedule(self) -> None:
        """A learning-rate schedule's values at both ends of training are rates the TD update can use."""
        if not callable(self.learning_rate):
            return
        for remaining in (1.0, 0.0):
            rate = self.lr_schedule(remaining)
            if not is_finite_number(rate) or not 0.0 < rate <= 1.0:
                raise ValueError(
                    f"the learning_rate schedule gives {rate!r} at progress_remaining {remaining:g}; it must give "
                    "numbers in (0, 1]"
                )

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
        if self.ep_success_buffer:  # as SB3 does: the env's is_success, else whether a goal state was entered
            self.logger.record("rollout/success_rate", sum(self.ep_success_buffer) / len(self.ep_success_buffer))
        elapsed = max((time.time_ns() - self.start_time) / 1e9, 1e-9)
        self.logger.record("time/episodes", self._episode_num, exclude="tensorboard")
        self.logger.record("time/fps", int((self.num_timesteps - self._num_timesteps_at_start) / elapsed))
        self.logger.record("time/time_elapsed", int(elapsed), exclude="tensorboard")
        self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
        self.logger.dump(step=self.num_timesteps)


# The hyper-parameters ``check_hyperparameters`` judges, with the default a file without one loads with.
HYPERPARAMETERS = {
    name: inspect.signature(TabularAlgorithm).parameters[name].default
    for name in inspect.signature(check_hyperparameters).parameters
    if name != "ranges"
}


def _subclasses(cls: type) -> list[type]:
    return [cls, *(c for sub in cls.__subclasses__() for c in _subclasses(sub))]


def _file_space(data: dict[str, Any]) -> str:
    """The observation space a file's table rows stand for, as an error names it."""
    index_state = data.get("index_state")
    if isinstance(index_state, dict):
        try:
            return str(space_from_data(index_state.get("space")))
        except (RltabError, TypeError, ValueError, KeyError):
            return "the space its state index was saved with"
    space = data.get("observation_space")
    n = space.get("n") if isinstance(space, dict) else None
    return f"Discrete({n})" if n is not None else "Discrete states"


def _same_kind(indexed: bool, env: GymEnv, trained_on: Any) -> None:
    """A model whose rows are a ``Discrete`` env's states takes envs of such states; one whose rows index other
    observations takes envs of those, or a ``TabularVecEnv`` that indexes them (not SB3's "Discrete(16) !=
    Discrete(100000)")."""
    index = env.index if isinstance(env, TabularVecEnv) else None
    space = index.space if index is not None else env.observation_space
    if indexed == (index is not None or needs_index(space)):
        return
    raise ValueError(
        f"the model was trained on observations of {trained_on}, and the env observes {space}: give it an env of "
        "the kind it was trained on"
    )
