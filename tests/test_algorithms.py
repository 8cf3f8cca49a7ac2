"""The SB3 contract of rltab's four algorithms, on both engines, with SB3's own callbacks and helpers."""

from __future__ import annotations

import json
import re
import tempfile
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import (
    BaseCallback,
    CallbackList,
    CheckpointCallback,
    EvalCallback,
    StopTrainingOnMaxEpisodes,
)
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import configure
from stable_baselines3.common.utils import LinearSchedule

import rltab
from rltab import SARSA, DoubleQLearning, ExpectedSARSA, QLearning, TabularPolicy
from rltab.errors import RltabError
from rltab.planning import evaluate_policy_exact, value_iteration

pytestmark = pytest.mark.filterwarnings("ignore:Evaluation environment is not wrapped")

ALGOS = [QLearning, SARSA, DoubleQLearning, ExpectedSARSA]
ENGINES = ["python", "compiled"]


def frozenlake(**kwargs) -> gym.Env:
    return gym.make("FrozenLake-v1", **kwargs)


@pytest.mark.parametrize("cls", ALGOS)
def test_is_an_sb3_algorithm_with_a_tabular_policy(cls):
    model = cls("TabularPolicy", frozenlake(), seed=0)
    assert isinstance(model, BaseAlgorithm)
    assert isinstance(model.policy, TabularPolicy)
    assert model.q_tables.shape == (cls.n_tables, 16, 4)
    assert model.q_tables.dtype == np.float64
    assert model.learn(200) is model
    assert model.num_timesteps >= 200


def test_exports_match_the_design():
    assert {"QLearning", "SARSA", "DoubleQLearning", "ExpectedSARSA", "TabularPolicy"} <= set(rltab.__all__)
    assert DoubleQLearning.n_tables == 2 and QLearning.n_tables == 1


@pytest.mark.parametrize("cls", ALGOS)
def test_predict_single_and_batch_greedy_ties_to_lowest_index(cls):
    model = cls("TabularPolicy", frozenlake(), seed=0)
    model.q_tables[:] = 0.0
    model.q_tables[:, 3, [1, 2]] = 1.0  # a tie between DOWN and RIGHT in state 3
    model.q_tables[:, 5, 3] = 2.0
    action, _ = model.predict(3, deterministic=True)
    assert action.shape == () and int(action) == 1
    actions, _ = model.predict(np.array([3, 5, 0]), deterministic=True)
    assert actions.shape == (3,) and actions.tolist() == [1, 3, 0]


NOT_STATES = [(16, "16"), (-1, "-1"), (3.7, "3.7"), ([2, 16], "16"), ("a", "'a'"), ([1.0, float("nan")], "nan")]


@pytest.mark.parametrize("deterministic", [True, False])
@pytest.mark.parametrize(("observation", "shown"), NOT_STATES)
@pytest.mark.filterwarnings("error")  # nan is refused before numpy's cast would warn
def test_predict_refuses_what_is_not_a_state(observation, shown, deterministic):
    """16 used to be an IndexError, -1 the last state's action and 3.7 state 3's."""
    model = QLearning("TabularPolicy", frozenlake(), seed=0)
    with pytest.raises(ValueError, match=rf"^observation {re.escape(shown)} is not a state of Discrete\(16\)$"):
        model.predict(observation, deterministic=deterministic)
    assert model.predict(3.0, deterministic=deterministic)[0].shape == ()  # a whole number is a state
    assert model.predict(np.array([True, False]), deterministic=deterministic)[0].shape == (2,)  # 1 and 0


def test_behaviour_policy_breaks_ties_at_random():
    model = QLearning("TabularPolicy", frozenlake(), seed=0)
    model.q_tables[:] = 0.0
    model.q_tables[0, 0, [1, 2]] = 1.0
    model.exploration_rate = 0.0
    picks = [int(model.predict(0, deterministic=False)[0]) for _ in range(400)]
    assert set(picks) == {1, 2}
    assert 120 < picks.count(1) < 280


@pytest.mark.parametrize("cls", ALGOS)
@pytest.mark.parametrize("engine", ENGINES)
def test_same_seed_gives_bitwise_identical_tables(cls, engine):
    def train(seed):
        model = cls("TabularPolicy", frozenlake(), seed=seed, engine=engine)
        model.learn(3000)
        return model.q_tables.copy()

    first, second, other = train(7), train(7), train(8)
    assert first.tobytes() == second.tobytes()
    assert not np.array_equal(first, other)


def test_auto_engine_picks_compiled_for_known_envs_and_python_for_step_callbacks():
    model = QLearning("TabularPolicy", frozenlake(), seed=0)
    model.learn(500)
    assert model.engine_used == "compiled"
    model.learn(500, callback=CheckpointCallback(10_000, "/tmp/unused-checkpoints"))
    assert model.engine_used == "python"


def test_compiled_engine_refuses_envs_it_cannot_simulate():
    env = gym.wrappers.TransformReward(frozenlake(), lambda r: 2 * r)
    with pytest.raises(RltabError, match="TransformReward"):
        QLearning("TabularPolicy", env, seed=0, engine="compiled")
    with pytest.raises(RltabError, match="fickle_passenger"):
        QLearning("TabularPolicy", gym.make("Taxi-v4", fickle_passenger=True), engine="compiled")
    auto = QLearning("TabularPolicy", gym.wrappers.TransformReward(frozenlake(), lambda r: 2 * r), seed=0)
    auto.learn(100)
    assert auto.engine_used == "python"


@pytest.mark.parametrize("space_env", ["Pendulum-v1", "MountainCarContinuous-v0"])
def test_envs_with_continuous_actions_are_refused(space_env):
    with pytest.raises(RltabError, match="action_space is Box"):
        QLearning("TabularPolicy", gym.make(space_env))


@pytest.mark.parametrize("cls", ALGOS)
def test_stop_training_on_max_episodes_and_callback_false(cls):
    model = cls("TabularPolicy", frozenlake(), seed=0)
    model.learn(10**7, callback=StopTrainingOnMaxEpisodes(max_episodes=25))
    assert model._episode_num == 25
    assert len(model.episode_history) == 25

    class StopAt(BaseCallback):
        def _on_step(self) -> bool:
            return self.num_timesteps < 123

    model.learn(10**7, callback=CallbackList([StopAt()]))
    assert model.num_timesteps == 123


@pytest.mark.parametrize("cls", ALGOS)
@pytest.mark.filterwarnings("error:Training and eval env are not of the same type")  # TabularVecEnv is a DummyVecEnv
def test_eval_and_checkpoint_callbacks(cls, tmp_path):
    model = cls("TabularPolicy", frozenlake(), seed=0)
    evaluation = EvalCallback(
        frozenlake(), n_eval_episodes=5, eval_freq=500, log_path=str(tmp_path / "eval"), verbose=0
    )
    checkpoints = CheckpointCallback(save_freq=1000, save_path=str(tmp_path / "ckpt"), name_prefix="m")
    model.learn(3000, callback=[evaluation, checkpoints])
    data = np.load(tmp_path / "eval" / "evaluations.npz")
    assert data["timesteps"].tolist() == [500, 1000, 1500, 2000, 2500, 3000]
    saved = sorted((tmp_path / "ckpt").glob("m_*_steps.zip"))
    assert [p.name for p in saved] == ["m_1000_steps.zip", "m_2000_steps.zip", "m_3000_steps.zip"]
    restored = cls.load(saved[-1])
    assert np.array_equal(restored.q_tables, model.q_tables)


@pytest.mark.parametrize("cls", ALGOS)
@pytest.mark.parametrize("engine", ENGINES)
def test_save_load_and_continue_training(cls, engine, tmp_path):
    model = cls("TabularPolicy", frozenlake(), seed=3, engine=engine, learning_rate=0.2, gamma=0.95)
    model.learn(2000)
    model.save(tmp_path / "model.zip")

    bare = cls.load(tmp_path / "model.zip")  # no env: predicting still works
    assert bare.env is None
    assert np.array_equal(bare.q_tables, model.q_tables)
    assert bare.gamma == 0.95 and bare.engine == engine
    states = np.arange(16)
    assert np.array_equal(bare.predict(states, deterministic=True)[0], model.predict(states, deterministic=True)[0])

    resumed = cls.load(tmp_path / "model.zip", env=frozenlake())
    resumed.learn(1000, reset_num_timesteps=False)
    assert resumed.num_timesteps >= 3000
    assert not np.array_equal(resumed.q_tables, model.q_tables)

    again = cls.load(tmp_path / "model.zip", env=frozenlake())
    again.learn(1000, reset_num_timesteps=False)
    assert np.array_equal(again.q_tables, resumed.q_tables), "continuing from a file is deterministic"


def test_learning_rate_accepts_sb3_schedules():
    model = QLearning("TabularPolicy", frozenlake(), seed=0, learning_rate=LinearSchedule(0.5, 0.01, 1.0))
    model.learn(20_000)
    rates = model.episode_history.learning_rates
    assert rates[0] == 0.5 and rates[-1] < 0.1  # the compiled engine evaluates the schedule once per chunk
    assert all(a >= b for a, b in zip(rates, rates[1:]))


def test_linear_exploration_fraction_like_dqn():
    model = QLearning(
        "TabularPolicy", frozenlake(), seed=0, exploration_fraction=0.5, exploration_final_eps=0.05, engine="python"
    )
    model.learn(10_000)
    eps = np.array(model.episode_history.epsilons)
    assert eps[0] > 0.95 and model.exploration_rate == pytest.approx(0.05)
    assert np.all(np.diff(eps) <= 1e-12)


def test_multiplicative_decay_per_episode_like_the_chapter():
    model = QLearning("TabularPolicy", frozenlake(), seed=0, exploration_decay=0.99, exploration_final_eps=0.2)
    model.learn(10**7, max_episodes=300)
    eps = model.episode_history.epsilons
    assert eps[0] == 1.0 and eps[1] == pytest.approx(0.99) and eps[10] == pytest.approx(0.99**10)
    assert min(eps) == pytest.approx(0.2)


@pytest.mark.parametrize("cls", ALGOS)
def test_evaluate_policy_agrees_with_the_exact_return(cls):
    model = cls("TabularPolicy", frozenlake(), seed=0)
    model.learn(10**8, max_episodes=3000)
    exact = evaluate_policy_exact(model.tabular_model, model.greedy_policy()).expected_return
    env = frozenlake()
    env.reset(seed=0)
    mean, _ = evaluate_policy(model, env, n_eval_episodes=200, deterministic=True)
    assert abs(mean - exact) < 4 * np.sqrt(exact * (1 - exact) / 200) + 1e-9


@pytest.mark.parametrize("engine", ENGINES)
def test_make_vec_env_with_eight_envs(engine):
    venv = make_vec_env("FrozenLake-v1", n_envs=8, seed=0)
    model = QLearning("TabularPolicy", venv, seed=0, engine=engine)
    model.learn(40_000)
    assert model.engine_used == engine
    assert model.num_timesteps >= 40_000 and model.num_timesteps % 8 == 0
    assert len(model.ep_info_buffer) > 0
    assert model._episode_num == len(model.episode_history) > 500


def test_sb3_logger_formats(tmp_path):
    model = QLearning("TabularPolicy", frozenlake(), seed=0)
    model.set_logger(configure(str(tmp_path), ["stdout", "csv", "json"]))
    model.learn(10**8, max_episodes=500, log_interval=100)
    header, *rows = (tmp_path / "progress.csv").read_text().splitlines()
    assert len(rows) == 5
    for key in ("rollout/ep_rew_mean", "rollout/exploration_rate", "train/td_error", "time/total_timesteps"):
        assert key in header.split(",")
    records = [json.loads(line) for line in (tmp_path / "progress.json").read_text().splitlines()]
    assert [r["time/episodes"] for r in records] == [100, 200, 300, 400, 500]


@pytest.mark.parametrize("verbose", [0, 1])
def test_the_default_logger_leaves_no_folder_in_the_temp_directory(verbose, tmp_path, monkeypatch, capsys):
    """SB3's default logger makes an empty ``SB3-<time>`` folder per ``learn`` call; rltab's writes nothing, and
    at ``verbose=1`` still prints SB3's table to the console."""
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    model = QLearning("TabularPolicy", frozenlake(), seed=0, verbose=verbose)
    for _ in range(2):
        model.learn(10**8, max_episodes=200, log_interval=100)
    assert list(tmp_path.iterdir()) == []
    printed = capsys.readouterr().out
    assert ("ep_rew_mean" in printed) == bool(verbose)
    model.set_logger(configure(str(tmp_path / "own"), ["csv"]))  # a logger the user sets is kept across calls
    model.learn(10**8, max_episodes=200, log_interval=100)
    assert len((tmp_path / "own" / "progress.csv").read_text().splitlines()) == 3
    monkeypatch.setenv("SB3_LOGDIR", str(tmp_path / "asked"))  # SB3's own way to ask for a folder: as in SB3
    QLearning("TabularPolicy", frozenlake(), seed=0, verbose=verbose).learn(100)
    assert (tmp_path / "asked").is_dir() and sorted(p.name for p in tmp_path.iterdir()) == ["asked", "own"]


def test_sb3_tensorboard_format_writes_the_scalars(tmp_path):
    """Where the optional ``rltab[tensorboard]`` extra is installed: SB3's tensorboard writer gets the scalars."""
    pytest.importorskip("tensorboard")
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    model = QLearning("TabularPolicy", frozenlake(), seed=0)
    model.set_logger(configure(str(tmp_path), ["tensorboard"]))
    model.learn(10**8, max_episodes=300, log_interval=100)
    model.logger.close()
    events = EventAccumulator(str(tmp_path))
    events.Reload()
    steps = [event.step for event in events.Scalars("rollout/exploration_rate")]
    assert len(steps) == 3 and steps == sorted(steps) and steps[-1] == model.num_timesteps


# ----------------------------------------------------------------------------------------- bootstrapping


def continuing_single_state() -> gym.Env:
    """One cell that pays 1 for every action, never terminates, cut at 5 steps: Q* = 1 / (1 - gamma)."""
    return gym.make("rltab/GridWorld-v0", layout=["G"], rewards={"G": 1.0}, max_episode_steps=5)


def terminal_next_state() -> gym.Env:
    """S then a terminal G paying 1 on entry: Q(S, RIGHT) = 1 exactly, whatever is stored for G."""
    return gym.make("rltab/GridWorld-v0", layout=["SG"], rewards={"G": 1.0}, terminal="G", max_episode_steps=5)


@pytest.mark.parametrize("cls", ALGOS)
@pytest.mark.parametrize("engine", ENGINES)
def test_truncation_bootstraps_from_the_last_state(cls, engine):
    model = cls("TabularPolicy", continuing_single_state(), seed=0, gamma=0.5, learning_rate=0.2, engine=engine)
    model.learn(5000)
    # Without bootstrapping on truncation the values would settle well below 2.
    np.testing.assert_allclose(model.q_tables, 2.0, atol=1e-6)


@pytest.mark.parametrize("cls", ALGOS)
@pytest.mark.parametrize("engine", ENGINES)
def test_termination_does_not_bootstrap(cls, engine):
    model = cls(
        "TabularPolicy", terminal_next_state(), seed=0, gamma=0.9, learning_rate=0.5, engine=engine,
        policy_kwargs={"initial_value": 5.0},
    )  # fmt: skip
    model.learn(3000)
    # The goal's own entries are never updated (it is never left), so they still hold 5; bootstrapping from
    # them would give 1 + 0.9 * 5 = 5.5.
    assert model.q_tables[0, 0, 1] == pytest.approx(1.0, abs=1e-6)
    assert np.all(model.q_tables[:, 1] == 5.0)


# ----------------------------------------------------------------------------------------- learning quality


def test_q_learning_on_the_chapter_grid_recovers_value_iteration():
    env = gym.make("rltab/GridWorld-v0")
    model = QLearning("TabularPolicy", env, seed=0, gamma=0.9, exploration_final_eps=0.1)
    model.learn(10**8, max_episodes=3000)
    exact = value_iteration(model.tabular_model, 0.9, 1e-10)
    learned = model.greedy_policy()
    chosen = exact.q_values[np.arange(9), learned]
    np.testing.assert_allclose(chosen, exact.values, atol=1e-6)  # optimal in every state (ties allowed)
    np.testing.assert_allclose(model.q_table.max(axis=1), exact.values, rtol=0.05)


@pytest.mark.slow
@pytest.mark.parametrize("cls", ALGOS)
def test_learning_quality_over_seeds_against_the_exact_optimum(cls):
    """The chapter's schedule on slippery 4x4 FrozenLake, 20 seeds: judged by the exact success probability.

    Double Q-learning updates each table half as often and is the least reliable on this schedule (100-seed
    sweep: median 0.73, but a tenth of the seeds below 0.3), hence its lower bar for the share of good seeds.
    """
    optimum = 0.7442
    results = []
    for seed in range(20):
        model = cls("TabularPolicy", frozenlake(), seed=seed, engine="compiled")
        model.learn(10**8, max_episodes=10_000)
        results.append(evaluate_policy_exact(model.tabular_model, model.greedy_policy()).success)
    results = np.array(results)
    assert results.max() <= optimum + 1e-9
    assert np.median(results) >= 0.70
    assert (results >= 0.70).mean() >= (0.5 if cls is DoubleQLearning else 0.75)


@pytest.mark.slow
@pytest.mark.parametrize("cls", [QLearning, SARSA])
def test_both_engines_learn_the_same_distribution(cls):
    """Same schedule, 10 seeds of the python engine and 40 of the cheap compiled one (power follows the harmonic
    mean of the sizes: 16, as with 16 and 16): the learned values and the policies' exact success are alike."""
    from scipy.stats import mannwhitneyu

    def outcome(engine, seed):
        model = cls("TabularPolicy", frozenlake(), seed=seed, engine=engine, exploration_decay=0.994)
        model.learn(10**8, max_episodes=1000)
        success = evaluate_policy_exact(model.tabular_model, model.greedy_policy()).success
        return model.q_table.max(axis=1).mean(), success

    python = np.array([outcome("python", seed) for seed in range(10)])
    compiled = np.array([outcome("compiled", seed) for seed in range(100, 140)])
    assert mannwhitneyu(python[:, 0], compiled[:, 0]).pvalue > 0.01
    assert mannwhitneyu(python[:, 1], compiled[:, 1]).pvalue > 0.01
    spread = np.sqrt(python[:, 0].var() / len(python) + compiled[:, 0].var() / len(compiled))
    assert abs(python[:, 0].mean() - compiled[:, 0].mean()) < 4 * spread


# ----------------------------------------------------------------------------------------- resuming and edge cases


def test_resume_with_a_different_number_of_envs(tmp_path):
    model = SARSA("TabularPolicy", frozenlake(), seed=0, engine="python")
    model.learn(500)
    model.save(tmp_path / "m.zip")
    resumed = SARSA.load(tmp_path / "m.zip", env=make_vec_env("FrozenLake-v1", n_envs=4, seed=1))
    resumed.learn(400, reset_num_timesteps=False)
    assert resumed.num_timesteps >= 900


@pytest.mark.parametrize("engine", ENGINES)
def test_episodes_continue_across_learn_calls(engine):
    """A continuing grid cut at 100 steps: every recorded episode is 100 steps long, however learn is split."""
    model = QLearning("TabularPolicy", gym.make("rltab/GridWorld-v0"), seed=0, engine=engine)
    model.learn(150)
    model.learn(150, reset_num_timesteps=False)
    model.learn(250, reset_num_timesteps=False)
    assert model.episode_history.lengths.tolist() == [100.0] * 5


@pytest.mark.parametrize("engine", ENGINES)
def test_linear_schedules_continue_like_sb3_when_training_continues(engine):
    """As in SB3, progress is num_timesteps / total_timesteps, the total including the earlier calls' steps."""
    model = QLearning(
        "TabularPolicy", frozenlake(), seed=0, engine=engine, exploration_fraction=1.0, exploration_final_eps=0.0
    )
    model.learn(2000)
    assert model.exploration_rate == pytest.approx(0.0, abs=0.01)
    first = len(model.episode_history)
    model.learn(2000, reset_num_timesteps=False)  # now 2000 of 4000 steps are done: epsilon resumes at 0.5
    resumed = model.episode_history.epsilons[first]
    assert 0.45 < resumed < 0.55
    assert model.exploration_rate == pytest.approx(0.0, abs=0.01)


def test_a_fresh_learn_starts_its_learning_rate_schedule_at_the_start():
    seen = []

    def schedule(progress_remaining: float) -> float:
        seen.append(progress_remaining)
        return 0.1

    model = QLearning("TabularPolicy", frozenlake(), seed=0, learning_rate=schedule, engine="compiled")
    model.learn(3000)
    seen.clear()
    model.learn(3000)
    assert seen[0] == 1.0


@pytest.mark.parametrize("engine", ENGINES)
def test_rewards_reach_the_update_in_double_precision(engine):
    env = gym.make("rltab/GridWorld-v0", layout=["G"], rewards={"G": 0.1}, max_episode_steps=10)
    model = QLearning("TabularPolicy", env, seed=0, engine=engine)
    model.learn(30)
    assert model.episode_history.returns.tolist() == [sum([0.1] * 10)] * 3


def test_ctrl_c_in_a_callback_still_ends_training_cleanly():
    class Interrupt(BaseCallback):
        ended = False

        def _on_step(self) -> bool:
            if self.num_timesteps >= 50:
                raise KeyboardInterrupt
            return True

        def _on_training_end(self) -> None:
            Interrupt.ended = True

    model = QLearning("TabularPolicy", frozenlake(), seed=0)
    with pytest.raises(KeyboardInterrupt):
        model.learn(10_000, callback=Interrupt())
    assert Interrupt.ended and model.num_timesteps == 50


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"exploration_decay": 0.0}, "exploration_decay"),
        ({"exploration_decay": 1.5}, "exploration_decay"),
        ({"exploration_fraction": 0.0}, "exploration_fraction"),
        ({"chunk_episodes": 0}, "chunk_episodes"),
        ({"max_states": 0}, "max_states must be an integer >= 1, got 0"),
        ({"engine": "gpu"}, "engine"),
        ({"gamma": 2.0}, r"gamma must be a number in \[0, 1\], got 2.0"),
        ({"gamma": -0.5}, "gamma"),
        ({"learning_rate": 0.0}, r"learning_rate must be a number in \(0, 1\], got 0.0"),
        ({"learning_rate": float("nan")}, "learning_rate"),
        ({"exploration_initial_eps": 0.1, "exploration_final_eps": 0.5}, "epsilon only falls"),
        ({"exploration_final_eps": True}, "exploration_final_eps"),
        ({"exploration_initial_eps": 0.0}, r"exploration_final_eps \(0.01\) must not exceed .* give both the same"),
        ({"max_states": 2.5}, "max_states must be an integer >= 1, got 2.5"),
        ({"seed": -1}, r"seed must be None or an integer in \[0, 2\*\*32\), got -1"),
    ],
)
def test_bad_constructor_arguments_are_refused(kwargs, message):
    with pytest.raises(ValueError, match=message):
        QLearning("TabularPolicy", frozenlake(), **kwargs)


def test_an_algorithm_needs_an_env_unless_it_is_loaded(tmp_path):
    with pytest.raises(ValueError, match=r"^QLearning needs an env: .* \(a saved model: QLearning.load\)$"):
        QLearning("TabularPolicy", None)
    with pytest.raises(TypeError, match=r"^QLearning's first argument is the policy, then the env: QLearning\("):
        QLearning(frozenlake())  # SB3's order: the policy first
    QLearning("TabularPolicy", frozenlake()).save(tmp_path / "m.zip")
    assert QLearning.load(tmp_path / "m.zip").q_tables.shape == (1, 16, 4)  # without an env


def test_numpy_numbers_are_arguments_like_python_ones():
    numpy_args = QLearning("TabularPolicy", frozenlake(), seed=np.int64(3), gamma=np.float64(0.9), max_states=1e5)
    python_args = QLearning("TabularPolicy", frozenlake(), seed=3, gamma=0.9)
    for model in (numpy_args, python_args):
        model.learn(2000)
    assert numpy_args.seed == 3 and type(numpy_args.seed) is int and numpy_args.max_states == 100_000
    assert numpy_args.q_tables.tolist() == python_args.q_tables.tolist()


def test_max_episodes_must_be_positive():
    with pytest.raises(ValueError, match="max_episodes"):
        QLearning("TabularPolicy", frozenlake()).learn(100, max_episodes=0)


def test_envs_built_without_a_spec_or_with_array_kwargs_still_use_the_compiled_engine():
    from gymnasium.envs.toy_text.frozen_lake import FrozenLakeEnv

    bare = gym.wrappers.TimeLimit(FrozenLakeEnv(), 100)
    QLearning("TabularPolicy", bare, engine="compiled", seed=0).learn(500)
    desc = np.array([list("SFFF"), list("FHFH"), list("FFFH"), list("HFFG")])
    model = QLearning("TabularPolicy", gym.make("FrozenLake-v1", desc=desc), seed=0)
    model.learn(500)
    assert model.engine_used == "compiled"


def test_ctrl_c_as_a_compiled_chunk_returns_still_counts_that_chunk(monkeypatch):
    """Ctrl-C is delivered when compiled code returns: the chunk it ends has trained and must be booked."""
    from rltab.engine import compiled

    real = compiled.kernel
    calls = []

    def interrupted_after_third(*learner):
        def run(*args):
            real(*learner)(*args)
            calls.append(1)
            if len(calls) == 3:
                raise KeyboardInterrupt

        return run

    monkeypatch.setattr(compiled, "kernel", interrupted_after_third)
    model = QLearning("TabularPolicy", frozenlake(), seed=0, engine="compiled", chunk_episodes=50)
    with pytest.raises(KeyboardInterrupt):
        model.learn(10**8, max_episodes=1000)
    monkeypatch.setattr(compiled, "kernel", real)
    reference = QLearning("TabularPolicy", frozenlake(), seed=0, engine="compiled", chunk_episodes=50)
    reference.learn(10**8, max_episodes=150)
    assert model._episode_num == 150 == len(model.episode_history)
    assert model.num_timesteps == reference.num_timesteps
    assert model.exploration_rate == reference.exploration_rate
    assert np.array_equal(model.q_tables, reference.q_tables)


def test_the_episode_records_of_a_monitor_inside_the_env_are_kept_as_sb3_keeps_them():
    """SB3 reads ``info["episode"]`` from the Monitor, before any wrapper outside it changes the rewards."""
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    def scaled() -> gym.Env:
        return gym.wrappers.TransformReward(Monitor(frozenlake()), lambda r: 10 * r)

    ours = QLearning("TabularPolicy", scaled(), engine="python", seed=0).learn(3000)
    theirs = QLearning("TabularPolicy", DummyVecEnv([scaled]), engine="python", seed=0).learn(3000)
    for model in (ours, theirs):
        assert {ep["r"] for ep in model.ep_info_buffer} == {0.0, 1.0}  # the Monitor's returns, not 10×
    assert np.array_equal(ours.q_tables, theirs.q_tables)  # the learner still sees the scaled rewards
    assert ours.q_tables.max() > 1.0


class _SaysSuccess(gym.Wrapper):
    """Reports ``info["is_success"]`` at episode ends, as goal-conditioned envs do."""

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if terminated or truncated:
            info = {**info, "is_success": reward > 0}
        return obs, reward, terminated, truncated, info


def test_an_env_that_reports_is_success_counts_each_episode_once():
    model = QLearning("TabularPolicy", _SaysSuccess(frozenlake()), stats_window_size=10**6, seed=0).learn(3000)
    assert model.engine_used == "python" and len(model.ep_success_buffer) == model._episode_num
    assert sum(model.ep_success_buffer) == sum(ep["r"] for ep in model.ep_info_buffer)


def test_a_file_of_another_algorithm_is_refused_by_name(tmp_path):
    """SARSA.load on a Q-learning file used to train SARSA's target under Q-learning's name; Double Q's two
    tables against one failed inside torch."""
    import io

    from stable_baselines3 import DQN

    QLearning("TabularPolicy", frozenlake(), seed=0).save(tmp_path / "q.zip")
    for cls in (SARSA, DoubleQLearning):
        expected = f"holds a QLearning model, not a {cls.__name__} one: load it with QLearning.load, or rltab"
        with pytest.raises(ValueError, match=rf"^{tmp_path / 'q.zip'} {expected}"):
            cls.load(tmp_path / "q.zip")
    stream = io.BytesIO((tmp_path / "q.zip").read_bytes())
    with pytest.raises(ValueError, match=r"^the file holds a QLearning model, not a SARSA one"):
        SARSA.load(stream)
    assert QLearning.load(stream).q_tables.shape == (1, 16, 4)  # the stream, read from where it was

    class _TestsOwnQ(QLearning):  # a user's subclass loads the files of the algorithm it extends, and its own
        pass

    assert type(_TestsOwnQ.load(tmp_path / "q.zip")) is _TestsOwnQ
    _TestsOwnQ("TabularPolicy", frozenlake()).save(tmp_path / "own.zip")
    assert type(QLearning.load(tmp_path / "own.zip")) is QLearning  # known here, with Q-learning's target

    def rewritten(name: str, data: object) -> Path:
        with zipfile.ZipFile(tmp_path / "q.zip") as source, zipfile.ZipFile(tmp_path / name, "w") as target:
            for info in source.infolist():
                target.writestr(info, json.dumps(data) if info.filename == "data" else source.read(info.filename))
        return tmp_path / name

    with pytest.raises(ValueError, match=r"unknown.zip holds a NotLoadedHereQ model, not a QLearning one: load it "
                       r"with NotLoadedHereQ.load$"):  # fmt: skip
        QLearning.load(rewritten("unknown.zip", {"algorithm": "NotLoadedHereQ"}))
    with pytest.raises(ValueError, match=r"list.zip is not a model saved by rltab \(its data names no algorithm\)"):
        QLearning.load(rewritten("list.zip", [1, 2]))
    DQN("MlpPolicy", "CartPole-v1").save(tmp_path / "dqn.zip")
    with pytest.raises(ValueError, match=r"dqn.zip is not a model saved by rltab \(its data names no algorithm\)$"):
        QLearning.load(tmp_path / "dqn.zip")


@pytest.mark.parametrize(
    ("given", "message"),
    [
        ({"gamma": 5.0}, r"gamma must be a number in \[0, 1\], got 5.0"),
        ({"custom_objects": {"gamma": 5.0}}, r"gamma must be a number in \[0, 1\], got 5.0"),
        ({"engine": "bogus"}, "engine must be one of 'auto', 'python', 'compiled', got 'bogus'"),
        ({"learning_rate": float("nan")}, "learning_rate must be a number, got nan"),
        ({"action_mask": "some"}, "action_mask must be one of"),
        ({"chunk_episodes": 0}, "chunk_episodes must be an integer >= 1, got 0"),
    ],
)
def test_what_load_is_given_is_checked_as_the_constructor_checks_it(tmp_path, given, message):
    """SB3's load sets these on the model without the constructor: gamma 5 trained to Q of 1e36."""
    QLearning("TabularPolicy", frozenlake(), seed=0).save(tmp_path / "m.zip")
    with pytest.raises(ValueError, match=f"^{message}"):
        QLearning.load(tmp_path / "m.zip", env=frozenlake(), **given)
    assert type(QLearning.load(tmp_path / "m.zip", chunk_episodes=1e3).chunk_episodes) is int  # 1e3: 1000


@pytest.mark.parametrize(
    ("given", "message"),
    [
        ({"exploration_decay": None}, "exploration_decay must be a number, got None"),
        ({"exploration_initial_eps": 0.001}, r"exploration_final_eps \(0.01\) must not exceed exploration_init"),
        (
            {"custom_objects": {"exploration_final_eps": 0.5}, "exploration_initial_eps": 0.2},
            r"exploration_final_eps \(0.5\) must not",
        ),
    ],
)
def test_what_load_is_given_is_judged_with_the_files_other_values(tmp_path, given, message):
    QLearning("TabularPolicy", frozenlake(), seed=0).save(tmp_path / "m.zip")  # epsilon 1.0 to 0.01, decay 0.999
    with pytest.raises(ValueError, match=f"^{message}"):
        QLearning.load(tmp_path / "m.zip", **given)
    assert QLearning.load(tmp_path / "m.zip", exploration_fraction=0.5, exploration_decay=None).exploration_fraction


@pytest.mark.parametrize("schedule", [lambda remaining: float("nan"), lambda remaining: 5.0 * remaining + 0.1])
def test_a_learning_rate_schedule_outside_0_1_is_refused_before_training(schedule):
    model = QLearning("TabularPolicy", frozenlake(), learning_rate=schedule, seed=0)
    with pytest.raises(ValueError, match=r"^the learning_rate schedule gives .* at progress_remaining 1; it must"):
        model.learn(1000)
    assert not model.q_tables.any()


def test_an_initial_value_that_is_not_finite_is_refused():
    with pytest.raises(ValueError, match="^initial_value must be a finite number, got nan$"):
        QLearning("TabularPolicy", frozenlake(), policy_kwargs={"initial_value": float("nan")})


def test_stepping_envs_never_reset_is_gymnasiums_reset_needed_not_an_error_inside_the_env(tmp_path):
    """load(force_reset=False) keeps the saved observation; the new envs were never reset (DQN's OrderEnforcing
    says so; rltab's lean steps skip that wrapper and met FrozenLake's missing state instead)."""
    QLearning("TabularPolicy", frozenlake(), engine="python", seed=0).learn(500).save(tmp_path / "m.zip")
    model = QLearning.load(tmp_path / "m.zip", env=frozenlake(), force_reset=False, engine="python")
    with pytest.raises(gym.error.ResetNeeded, match=r"before they are reset: call reset\(\) first"):
        model.learn(1000, reset_num_timesteps=False)
    resumed = QLearning.load(tmp_path / "m.zip", env=frozenlake(), engine="python")
    assert resumed.learn(1000, reset_num_timesteps=False).num_timesteps >= 1500


def test_max_episodes_is_a_count_and_a_model_file_may_be_named_without_zip(tmp_path):
    from rltab.algos import load_model

    model = QLearning("TabularPolicy", frozenlake(), seed=0)
    for bad in (1.5, "5", 0):
        with pytest.raises(ValueError, match=f"^max_episodes must be an integer >= 1, got {bad!r}$"):
            model.learn(10**6, max_episodes=bad)
    assert model.learn(10**6, max_episodes=1e2)._episode_num == 100  # a whole float, as 1e5 elsewhere
    model.save(tmp_path / "model")  # SB3 writes model.zip
    assert np.array_equal(load_model(tmp_path / "model").q_tables, model.q_tables)


def test_an_env_of_another_kind_of_observation_is_refused_both_ways_by_set_env_and_load(tmp_path):
    """Not SB3's "Discrete(16) != Discrete(704)", and never a Blackjack index put on FrozenLake's states."""
    lake, blackjack = QLearning("TabularPolicy", frozenlake(), seed=0), QLearning("TabularPolicy", "Blackjack-v1")
    lake.save(tmp_path / "lake.zip")
    blackjack.save(tmp_path / "blackjack.zip")
    trained_on_states = r"^the model was trained on observations of Discrete\(16\), and the env observes Tuple"
    trained_on_tuples = r"^the model was trained on observations of Tuple\(.*\), and the env observes Discrete\(16\)"
    with pytest.raises(ValueError, match=trained_on_states):
        lake.set_env(gym.make("Blackjack-v1"))
    with pytest.raises(ValueError, match=trained_on_states):
        QLearning.load(tmp_path / "lake.zip", env=gym.make("Blackjack-v1"))
    with pytest.raises(ValueError, match=trained_on_tuples):
        blackjack.set_env(frozenlake())
    with pytest.raises(ValueError, match=trained_on_tuples):
        QLearning.load(tmp_path / "blackjack.zip", env=frozenlake())
    lake.set_env(frozenlake(map_name="4x4"))  # the same kind: fine
    assert QLearning.load(tmp_path / "blackjack.zip", env=gym.make("Blackjack-v1")).state_index is not None


def test_an_env_rltab_indexed_already_is_taken_back_by_load_and_set_env(tmp_path):
    """SB3's model.get_env() of an indexed model: its observation space is Discrete(rows), its index is the
    model's, and that is the kind of env the model was trained on."""
    model = QLearning("TabularPolicy", "Blackjack-v1", seed=0).learn(2000)
    model.save(tmp_path / "bj.zip")
    loaded = QLearning.load(tmp_path / "bj.zip", env=model.get_env())
    assert np.array_equal(loaded.q_tables, model.q_tables) and loaded.state_index.n_states == model.q_tables.shape[1]
    model.set_env(model.get_env())
    model.learn(500, reset_num_timesteps=False)
