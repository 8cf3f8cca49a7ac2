"""Exact step and episode budgets with several envs, on both engines: no overshoot, learn calls that continue the
VecEnv step they stopped in, and callbacks that see the tables at exact episode counts."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.callbacks import BaseCallback, StopTrainingOnMaxEpisodes
from stable_baselines3.common.env_util import make_vec_env

from rltab import SARSA, DoubleQLearning, ExpectedSARSA, QLearning
from rltab.callbacks import PeriodicEvaluation
from rltab.engine.core import UNLIMITED
from rltab.evaluation import sample_policy, with_horizon

ENGINES = ["python", "compiled"]


def vec(n_envs: int, env_id: str = "FrozenLake-v1", **kwargs) -> object:
    return make_vec_env(env_id, n_envs=n_envs, env_kwargs=kwargs, seed=0)


def counted(model: QLearning) -> int:
    """The steps of the finished episodes plus those of the running ones: every transition learned."""
    return int(model.episode_history.lengths.sum() + model._env_state.steps.sum())


@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize("n_envs", [1, 2, 3, 8])
def test_budgets_are_exact_whatever_the_number_of_envs(engine, n_envs):
    by_episodes = QLearning("TabularPolicy", vec(n_envs), seed=0, engine=engine)
    by_episodes.learn(UNLIMITED, max_episodes=101)  # 101: divisible by none of the env counts
    assert by_episodes._episode_num == len(by_episodes.episode_history) == 101
    assert by_episodes.num_timesteps == counted(by_episodes)
    by_steps = QLearning("TabularPolicy", vec(n_envs), seed=0, engine=engine)
    by_steps.learn(1001)
    assert by_steps.num_timesteps == counted(by_steps) == 1001


@pytest.mark.parametrize("engine", ENGINES)
@pytest.mark.parametrize("n_envs", [3, 8])
def test_learn_calls_continue_the_vec_env_step_they_stopped_in(engine, n_envs):
    """Cutting a run into learn calls changes nothing, on a slippery env too: the rest of a step is learned next."""
    whole = SARSA("TabularPolicy", vec(n_envs), seed=4, engine=engine)
    whole.learn(UNLIMITED, max_episodes=300)
    parts = SARSA("TabularPolicy", vec(n_envs), seed=4, engine=engine)
    parts.learn(UNLIMITED, max_episodes=137)
    parts.learn(UNLIMITED, max_episodes=163, reset_num_timesteps=False)
    assert parts._episode_num == 300 and parts.num_timesteps == whole.num_timesteps == counted(parts)
    assert whole.q_tables.any() and np.array_equal(parts.q_tables, whole.q_tables)
    assert parts.episode_history.lengths.tolist() == whole.episode_history.lengths.tolist()
    steps = SARSA("TabularPolicy", vec(n_envs), seed=4, engine=engine)
    steps.learn(1500)
    steps.learn(1501, reset_num_timesteps=False)
    once = SARSA("TabularPolicy", vec(n_envs), seed=4, engine=engine)
    once.learn(3001)
    assert steps.num_timesteps == once.num_timesteps == 3001
    assert once.q_tables.any() and np.array_equal(steps.q_tables, once.q_tables)


@pytest.mark.parametrize("cls", [QLearning, SARSA, DoubleQLearning, ExpectedSARSA])
@pytest.mark.parametrize("n_envs", [2, 3, 8])
def test_both_engines_count_the_same_episodes(cls, n_envs):
    """Where the env draws nothing, the engines retire envs in the same order: the same episodes, bit for bit,
    however the budget is cut into learn calls and whichever engine goes on from the other's step."""
    runs = []
    for engines in (["python"], ["compiled"], ["python", "python"], ["compiled", "compiled"], ["python", "compiled"]):
        model = cls("TabularPolicy", vec(n_envs, is_slippery=False), seed=11, engine=engines[0],
                    exploration_decay=0.99, exploration_final_eps=0.1)  # fmt: skip
        budgets = [400] if len(engines) == 1 else [173, 227]
        for engine, budget in zip(engines, budgets):
            model.engine = engine
            model.learn(UNLIMITED, max_episodes=budget, reset_num_timesteps=budget == budgets[0])
        assert model._episode_num == 400 and model.num_timesteps == counted(model)
        runs.append((model.q_tables.copy(), model.episode_history.lengths.tolist(), model.num_timesteps))
    assert runs[0][0].any()
    for tables, lengths, steps in runs[1:]:
        assert np.array_equal(tables, runs[0][0]) and lengths == runs[0][1] and steps == runs[0][2]


class TablesSeen(BaseCallback):
    """The tables at the first callback call at each episode count."""

    chunk_safe = True

    def __init__(self) -> None:
        super().__init__()
        self.at: dict[int, np.ndarray] = {}

    def _on_step(self) -> bool:
        self.at.setdefault(self.model._episode_num, self.model.q_tables.copy())
        return True


@pytest.mark.parametrize("engine", ENGINES)
def test_callbacks_see_the_tables_at_every_multiple_of_chunk_episodes(engine):
    """Taxi with 8 envs: every step changes the table, and the envs' episodes end together (at the time limit)."""
    model = QLearning("TabularPolicy", vec(8, "Taxi-v4"), seed=0, engine=engine, chunk_episodes=10)
    model.learn(UNLIMITED, max_episodes=7)  # a resumed run: the multiples still count from episode 0
    seen = TablesSeen()
    model.learn(UNLIMITED, max_episodes=43, callback=seen, reset_num_timesteps=False)
    for episodes in range(10, 60, 10):
        reference = QLearning("TabularPolicy", vec(8, "Taxi-v4"), seed=0, engine=engine)
        reference.learn(UNLIMITED, max_episodes=episodes)
        assert np.array_equal(seen.at[episodes], reference.q_tables), episodes


@pytest.mark.parametrize("engine", ENGINES)
def test_periodic_evaluation_judges_the_policy_of_exactly_its_episodes(engine, capsys):
    """``rltab train``'s evaluation every ``eval.every`` episodes, with 3 envs: the policy it samples is the one
    a run of exactly that many episodes learns (Taxi: every step changes the table)."""
    env = with_horizon(gym.make("Taxi-v4"), 200)
    model = QLearning("TabularPolicy", vec(3, "Taxi-v4"), seed=0, engine=engine, chunk_episodes=14)
    goal = model.tabular_model.goal
    evaluation = PeriodicEvaluation(gym.make("Taxi-v4"), model.tabular_model, 14, 20, 200, 5, None)
    model.learn(UNLIMITED, max_episodes=42, callback=evaluation)
    expected, seed = [], 5
    for episodes in (14, 28, 42):
        reference = QLearning("TabularPolicy", vec(3, "Taxi-v4"), seed=0, engine=engine)
        reference.learn(UNLIMITED, max_episodes=episodes)
        assert reference._episode_num == episodes
        success, mean_return, _ = sample_policy(env, reference.greedy_policy(), goal, 20, seed)
        expected.append((episodes, success, mean_return))
        seed = None  # the evaluation seeds its env once, then continues the stream
    assert evaluation.curve == expected
    assert len({point[2] for point in expected}) > 1  # the policies differ: the test can tell them apart


class Calls(BaseCallback):
    """An SB3 callback (not chunk-safe): counts its calls and the episode ends its ``dones`` report."""

    def __init__(self) -> None:
        super().__init__()
        self.ends = 0

    def _on_step(self) -> bool:
        self.ends += int(np.sum(self.locals["dones"]))
        return True


def test_sb3_callbacks_get_one_call_per_step_and_every_episode_end_once():
    """With a callback that is not chunk-safe, the python engine calls it once per VecEnv step (a step split
    between learn calls: once in each, each showing its own part), never where a chunk would end."""
    model = QLearning("TabularPolicy", vec(3), seed=0, engine="python", chunk_episodes=1)
    first, second = Calls(), Calls()
    model.learn(UNLIMITED, max_episodes=37, callback=first)
    steps = model.num_timesteps
    assert steps % 3  # this seed's 37th episode ends partway through a step
    model.learn(UNLIMITED, max_episodes=40, callback=second, reset_num_timesteps=False)
    assert (first.ends, second.ends) == (37, 40)
    assert first.n_calls == -(-steps // 3)  # ceil: the last step may be learned in part
    assert first.n_calls + second.n_calls == -(-model.num_timesteps // 3) + (steps % 3 != 0)
    stop = StopTrainingOnMaxEpisodes(max_episodes=25)
    model.learn(UNLIMITED, callback=stop, reset_num_timesteps=False)
    assert stop.n_episodes == model._episode_num - 77 >= 25  # SB3's callback stops after the step reaching 25


class EpisodeCounts(BaseCallback):
    """A chunk-safe callback: the episode count at each call."""

    chunk_safe = True

    def __init__(self) -> None:
        super().__init__()
        self.counts: list[int] = []

    def _on_step(self) -> bool:
        self.counts.append(self.model._episode_num)
        return True


def test_chunk_safe_callbacks_are_called_where_episodes_end_not_after_every_step():
    """They read the episode counters (rltab's recording, evaluation and progress bar): a call per step only
    cost time, about 8% of a python-engine run with a callback that does nothing."""
    model = QLearning("TabularPolicy", vec(1), seed=0, engine="python")
    counts = EpisodeCounts()
    model.learn(UNLIMITED, max_episodes=50, callback=counts)
    assert counts.counts == list(range(1, 51)) and model.num_timesteps > 50


@pytest.mark.filterwarnings("ignore:rich is experimental")  # tqdm.rich says so, as SB3's own bar does
@pytest.mark.parametrize("engine", ENGINES)
def test_the_progress_bar_ends_at_the_step_budget(engine):
    """The last steps of a budget that ends mid-episode reach the bar at the end of training (a chunk-safe
    callback is otherwise called where episodes end)."""
    from rltab.algos.progress import TabularProgressBar

    bar = TabularProgressBar()
    model = QLearning("TabularPolicy", vec(3), seed=0, engine=engine)
    model.learn(1001, callback=bar)
    assert model.num_timesteps == 1001 and bar.pbar.n == 1001
