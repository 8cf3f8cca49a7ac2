"""The SB3 contract for envs whose observations are not integer states and that have no transition model:
Blackjack (a Tuple, indexed exactly) and CartPole (floats, indexed as seen)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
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
from test_algorithms import ALGOS

from rltab import QLearning
from rltab.errors import RltabError
from rltab.evaluation import sample_policy
from rltab.spaces import GrowingIndex, RadixIndex

pytestmark = pytest.mark.filterwarnings(
    "ignore:Evaluation environment is not wrapped",
    "ignore:the observations .* are continuous",  # cartpole's, told
)

ENVS = {
    "blackjack": (lambda: gym.make("Blackjack-v1", sab=True), RadixIndex),
    "cartpole": (lambda: gym.make("CartPole-v1"), GrowingIndex),
}


@pytest.fixture(params=list(ENVS))
def kind(request):
    return request.param


def make(kind: str) -> gym.Env:
    return ENVS[kind][0]()


@pytest.mark.parametrize("cls", ALGOS)
def test_learns_with_the_index_and_predicts_single_and_batch(cls, kind):
    model = cls("TabularPolicy", make(kind), seed=0, engine="auto")
    assert isinstance(model.state_index, ENVS[kind][1])
    model.learn(1500)
    assert model.engine_used == "python"
    index = model.state_index
    env = make(kind)
    obs, _ = env.reset(seed=1)
    single, _ = model.predict(obs, deterministic=True)
    greedy = model.greedy_policy()
    assert single.shape == () and int(single) == greedy[index.find(obs)]
    batch_env = make_vec_env(lambda: make(kind), n_envs=3, seed=2)
    batch = batch_env.reset()
    actions, _ = model.predict(batch, deterministic=True)
    rows = index.lookup(batch, 3)
    assert actions.tolist() == [greedy[r] if r >= 0 else 0 for r in rows]


def test_an_observation_never_seen_acts_on_an_all_zero_row():
    model = QLearning("TabularPolicy", gym.make("CartPole-v1"), seed=0)
    model.learn(200)
    unseen = np.array([9.0, 9.0, 0.5, 0.5], dtype=np.float32)
    assert model.state_index.find(unseen) == -1
    assert int(model.predict(unseen, deterministic=True)[0]) == 0
    assert model.state_index.find(unseen) == -1  # predicting does not grow the index


def test_same_seed_gives_bitwise_identical_tables(kind):
    tables = []
    for _ in range(2):
        model = QLearning("TabularPolicy", make(kind), seed=7)
        model.learn(2000)
        tables.append(model.q_tables.copy())
    assert np.array_equal(*tables)


def test_stop_on_max_episodes_and_callback_false(kind):
    model = QLearning("TabularPolicy", make(kind), seed=0)
    model.learn(10**7, callback=StopTrainingOnMaxEpisodes(max_episodes=25))
    assert model._episode_num == 25

    class StopAt(BaseCallback):
        def _on_step(self) -> bool:
            return self.num_timesteps < 123

    model.learn(10**7, callback=CallbackList([StopAt()]))
    assert model.num_timesteps == 123


@pytest.mark.filterwarnings("error:Training and eval env are not of the same type")  # indexed ones too
def test_eval_checkpoint_save_load_and_continue(kind, tmp_path):
    model = QLearning("TabularPolicy", make(kind), seed=3, learning_rate=0.2)
    evaluation = EvalCallback(make(kind), n_eval_episodes=5, eval_freq=500, log_path=str(tmp_path / "eval"))
    checkpoints = CheckpointCallback(save_freq=1000, save_path=str(tmp_path / "ckpt"), name_prefix="m")
    model.learn(2000, callback=[evaluation, checkpoints])
    assert np.load(tmp_path / "eval" / "evaluations.npz")["timesteps"].tolist() == [500, 1000, 1500, 2000]
    assert (tmp_path / "ckpt" / "m_2000_steps.zip").is_file()
    model.save(tmp_path / "model.zip")

    bare = QLearning.load(tmp_path / "model.zip")  # no env: the saved index still maps observations
    assert type(bare.state_index) is type(model.state_index) and bare.state_index.n_states == model.q_tables.shape[1]
    obs, _ = make(kind).reset(seed=5)
    assert bare.predict(obs, deterministic=True)[0] == model.predict(obs, deterministic=True)[0]
    assert np.array_equal(bare.q_tables, model.q_tables)

    resumed = QLearning.load(tmp_path / "model.zip", env=make(kind))
    assert resumed.env.index is resumed.state_index
    before = getattr(resumed.state_index, "size", None)
    resumed.learn(500, reset_num_timesteps=False)
    assert resumed.num_timesteps >= 2500 and not np.array_equal(resumed.q_tables, model.q_tables)
    if before is not None:  # the growing index goes on from the saved rows
        assert resumed.state_index.size > before


def test_evaluate_policy_agrees_with_rltabs_sampling():
    model = QLearning("TabularPolicy", gym.make("Blackjack-v1", sab=True), seed=0, learning_rate=0.05, gamma=1.0)
    model.learn(30_000)
    mean, _ = evaluate_policy(model, gym.make("Blackjack-v1", sab=True), n_eval_episodes=4000)
    env = gym.make("Blackjack-v1", sab=True)
    ours = sample_policy(env, model.greedy_policy(), None, 4000, 1, model.state_index)
    assert abs(mean - ours.mean_return) < 4 * 0.95 * np.sqrt(2 / 4000)  # two samples of the same policy


def test_make_vec_env_and_logger(tmp_path):
    env = make_vec_env(lambda: gym.make("Blackjack-v1", sab=True), n_envs=4, seed=0)
    model = QLearning("TabularPolicy", env, seed=0)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(3000, log_interval=50)
    assert model.env.num_envs == 4 and model.num_timesteps >= 3000
    assert "rollout/ep_rew_mean" in (tmp_path / "progress.csv").read_text().splitlines()[0]


def test_compiled_is_refused_at_construction():
    with pytest.raises(RltabError, match=r"^engine='compiled' cannot be used: Blackjack-v1 has no transition model"):
        QLearning("TabularPolicy", gym.make("Blackjack-v1"), engine="compiled")
