"""``train_many`` directly: many seeds in the compiled engine, each the run ``rltab train --seed N`` makes."""

from __future__ import annotations

import numpy as np
import pytest

from rltab.config import load_config
from rltab.engine.core import UNLIMITED
from rltab.engine.many import train_many
from rltab.runner.train import build_algorithm, training_env


def config(*overrides: str):
    return load_config("configs/frozenlake.yaml", ["train.episodes=300", "algo.engine=compiled", *overrides])


@pytest.mark.parametrize(("n_envs", "algo"), [(1, "q_learning"), (3, "sarsa"), (3, "double_q")])
def test_each_seed_equals_the_single_run_of_that_seed(n_envs, algo):
    cfg = config(f"env.n_envs={n_envs}", f"algo.name={algo}")
    result = train_many(cfg, [4, 5], workers=2)
    for index, seed in enumerate([4, 5]):
        single = build_algorithm(cfg, training_env(cfg, "test"), seed)
        single.learn(UNLIMITED, max_episodes=300)
        assert single._episode_num == 300  # exact, also with n_envs > 1
        assert np.array_equal(result.q_tables[index], single.q_tables)
        assert result.timesteps[index] == single.num_timesteps
        np.testing.assert_array_equal(result.episode_returns[index], single.episode_history.returns)


def test_independent_of_the_number_of_workers_and_of_checkpoints():
    cfg = config("env.n_envs=2")
    one = train_many(cfg, range(4), workers=1)
    two = train_many(cfg, range(4), workers=2, checkpoint_every=70)
    assert np.array_equal(one.q_tables, two.q_tables)
    assert two.checkpoints.tolist() == [70, 140, 210, 280]
    assert not np.array_equal(one.q_tables[0], one.q_tables[1])


def test_seeds_never_share_an_env_stream():
    from rltab.engine.core import env_seeds

    seeds = [s for seed in range(50) for s in env_seeds(seed, 4)]
    assert len(set(seeds)) == len(seeds)
