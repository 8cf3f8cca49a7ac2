"""Action masks in training: the TD core, both engines, the maximisation-bias MDP, Taxi's mask, masks an env
reports in ``info["action_mask"]``, the config key, and states that allow no action."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from conftest import ROOT, run_here
from gymnasium import spaces

from rltab import DoubleQLearning, QLearning
from rltab.algos import load_model
from rltab.config import load_config
from rltab.engine import core
from rltab.envs import TabularMDP
from rltab.errors import ConfigError, RltabError
from rltab.model import from_env
from rltab.planning import finite_horizon_optimum, value_iteration

ROW = np.array([5.0, 1.0, 3.0, 3.0, -2.0])
OTHER = np.array([9.0, 8.0, 7.0, 6.0, 4.0])
ALLOWED = np.array([False, True, True, True, True])  # the best value (5.0) is masked out
NONE = np.zeros(5, dtype=bool)
BIAS_FILE = ROOT / "configs" / "maximisation_bias.npz"


@pytest.fixture(params=["compiled", "python"])
def functions(request):
    return core if request.param == "compiled" else core.PYTHON


# ----------------------------------------------------------------------------------------------- the core
def test_targets_are_over_the_allowed_actions(functions):
    assert functions.q_learning(ROW, OTHER, ALLOWED, 2, 0.2) == 3.0
    assert functions.expected_sarsa(ROW, OTHER, ALLOWED, 2, 0.2) == pytest.approx(0.8 * 3.0 + 0.2 * 5.0 / 4)
    assert functions.double_q(ROW, OTHER, ALLOWED, 2, 0.2) == 7.0  # argmax over allowed: 2 (the lowest tie)
    assert functions.sarsa(ROW, OTHER, ALLOWED, 3, 0.2) == 3.0
    assert functions.greedy_action(ROW, ALLOWED) == 2


def test_a_state_without_allowed_actions_is_worth_zero_and_never_acted_in(functions):
    for target in core.TARGETS:
        assert functions.bootstrap(target.index, ROW, OTHER, NONE, -1, 0.2) == 0.0
    assert functions.greedy_action(ROW, NONE) == -1
    rng = np.random.default_rng(0)
    assert {functions.behaviour(ROW, NONE, epsilon, rng) for epsilon in (0.0, 1.0)} == {-1}


def test_behaviour_explores_and_breaks_ties_among_allowed_actions_only(functions):
    rng = np.random.default_rng(1)
    explored = [functions.behaviour(ROW, ALLOWED, 1.0, rng) for _ in range(2000)]
    counts = np.bincount(explored, minlength=5)
    assert counts[0] == 0 and (np.abs(counts[1:] / 2000 - 0.25) < 0.04).all()  # uniform over the four allowed
    greedy = {functions.behaviour(ROW, ALLOWED, 0.0, rng) for _ in range(200)}
    assert greedy == {2, 3}  # tied at 3.0; the masked 5.0 never wins
    assert {functions.behaviour(ROW, np.array([0, 1, 0, 0, 1], dtype=bool), 0.0, rng) for _ in range(50)} == {1}


def test_no_mask_in_compiled_code_is_an_all_true_mask():
    """``EVERY_ACTION`` (the compiled engine's "no mask") gives what an all-True mask gives, draw for draw."""
    every = np.ones(5, dtype=bool)
    rows = [ROW, np.zeros(5), np.array([1.0, 1.0, 0.0, 1.0, -1.0])]
    for row in rows:
        for target in core.TARGETS:
            assert core.bootstrap(target.index, row, OTHER, core.EVERY_ACTION, 1, 0.3) == core.bootstrap(
                target.index, row, OTHER, every, 1, 0.3
            )
        one, two = np.random.default_rng(5), np.random.default_rng(5)
        drawn = [core.behaviour(row, core.EVERY_ACTION, 0.4, one) for _ in range(100)]
        assert drawn == [core.behaviour(row, every, 0.4, two) for _ in range(100)]
    assert core.EVERY_ACTION[3] is core.EVERY_ACTION and bool(core.EVERY_ACTION[3][1])


# ----------------------------------------------------------------------------------------------- Example 6.7
def test_the_maximisation_bias_mdp_is_the_books():
    env = TabularMDP(file=str(BIAS_FILE))
    model = from_env(env)
    assert model.mask.sum(axis=1).tolist() == [2, 10, 0, 0]  # A: right, left; B: 10 actions; terminals: none
    assert np.allclose(model.expected_reward[1], -0.1)
    rewards = model.rewards[model.offsets[10] : model.offsets[11]]  # B, action 0: -0.1 + 1 or -0.1 - 1
    assert sorted(rewards.tolist()) == pytest.approx([-1.1, 0.9])
    solution = value_iteration(model, 1.0, 1e-12)
    assert solution.policy[0] == 0 and solution.values.tolist() == pytest.approx([0.0, -0.1, 0.0, 0.0])
    assert finite_horizon_optimum(model, 3).expected_return == pytest.approx(0.0)


def left_fraction(cls, engine, seeds, episodes=300):
    """The fraction of the first ``episodes`` episodes that went left from A (an episode of 2 steps), averaged
    over ``seeds``: the book's Figure 6.5 setting (epsilon 0.1, alpha 0.1, gamma 1)."""
    fractions = []
    for seed in range(seeds):
        model = cls(
            "TabularPolicy", TabularMDP(file=str(BIAS_FILE)), learning_rate=0.1, gamma=1.0, engine=engine,
            exploration_initial_eps=0.1, exploration_final_eps=0.1, exploration_decay=1.0, seed=seed,
        )  # fmt: skip
        model.learn(core.UNLIMITED, max_episodes=episodes)
        lengths = model.episode_history.lengths
        assert len(lengths) == episodes and set(lengths.tolist()) <= {1, 2}
        assert not model.q_tables[:, ~model.allowed_actions()].any()  # A's 8 masked actions were never taken
        fractions.append(float(np.mean(lengths == 2)))
    return float(np.mean(fractions))


@pytest.mark.slow
@pytest.mark.parametrize("engine", ["python", "compiled"])
def test_double_q_learning_is_less_biased_than_q_learning(engine):
    q_learning, double_q = left_fraction(QLearning, engine, 60), left_fraction(DoubleQLearning, engine, 60)
    # Sutton & Barto's Figure 6.5: Q-learning goes left far more often early on; Double Q soon settles near the
    # 5% that epsilon-greedy exploration alone gives (the optimum is right). Over 100 seeds: 0.37 and 0.11.
    assert q_learning > double_q + 0.1, (q_learning, double_q)
    assert double_q < 0.15, double_q


# ----------------------------------------------------------------------------------------------- Taxi
@pytest.mark.parametrize("engine", ["python", "compiled"])
def test_taxi_trains_on_its_own_mask_on_request(engine):
    mask = from_env(gym.make("Taxi-v4"), action_mask="info").mask
    assert (~mask).any()
    masked = QLearning("TabularPolicy", gym.make("Taxi-v4"), engine=engine, action_mask="info", seed=2)
    masked.learn(core.UNLIMITED, max_episodes=60)
    assert masked.engine_used == engine and masked.tabular_model.mask is not None
    assert not masked.q_tables[:, ~mask].any() and masked.q_tables[:, mask].any()  # only allowed pairs learn
    assert mask[np.arange(500), masked.greedy_policy()].all()
    states = np.arange(500)
    assert mask[states, masked.predict(states, deterministic=True)[0]].all()
    assert mask[states, masked.predict(states, deterministic=False)[0]].all()
    plain = QLearning("TabularPolicy", gym.make("Taxi-v4"), engine=engine, seed=2)
    plain.learn(core.UNLIMITED, max_episodes=60)
    assert plain.tabular_model.mask is None and plain.q_tables[:, ~mask].any()  # unmasked: walls are bumped


def test_the_masked_kernel_loaded_ahead_is_the_one_training_runs():
    """``rltab train`` loads the kernel before its clock starts; a masked model's kernel is a variant of its own,
    which must be the one loaded, or its first run after installing counts a compile as training time."""
    from rltab.engine.compiled import kernel, load_kernel

    masked = QLearning("TabularPolicy", gym.make("Taxi-v4"), engine="compiled", action_mask="info", seed=0)
    learner = masked.target.learner(masked.gamma)
    kernel.cache_clear()  # a fresh dispatcher: no variant loaded yet in this process
    try:
        load_kernel(masked.target, masked=True)
        dispatcher = kernel(learner.target_id, learner.n_tables, learner.uses_next_action)
        loaded = list(dispatcher.signatures)
        masked.learn(core.UNLIMITED, max_episodes=20)
        assert masked.engine_used == "compiled" and len(loaded) == 1 and dispatcher.signatures == loaded
    finally:
        kernel.cache_clear()


def test_a_sweep_loads_the_kernel_variant_of_each_point_before_its_clock(tmp_path, monkeypatch):
    """``rltab sweep`` loads each point's kernel ahead, the masked variant for a masked env: training then
    compiles nothing (a compile after installing would count as training seconds)."""
    from rltab.engine import compiled
    from rltab.runner.sweep import run_sweep

    loads: list[tuple[str, bool]] = []
    signatures: dict[str, list] = {}  # each kernel's compiled variants once its loads are done

    def dispatcher(name: str):
        learner = core.BY_NAME[name].learner(0.0)
        return compiled.kernel(learner.target_id, learner.n_tables, learner.uses_next_action)

    def recorded(target: core.TDTarget, masked: bool = False) -> None:
        load_kernel(target, masked)
        loads.append((target.name, masked))
        signatures[target.name] = list(dispatcher(target.name).signatures)

    load_kernel = compiled.load_kernel
    monkeypatch.setattr(compiled, "load_kernel", recorded)
    config = tmp_path / "taxi.yaml"
    config.write_text("env: {id: Taxi-v4}\nalgo: {name: q_learning}\ntrain: {episodes: 20}\n")
    grid = ["env.action_mask=info,none", "algo.name=q_learning,sarsa"]
    compiled.kernel.cache_clear()
    try:
        run_sweep(str(config), [], 2, str(tmp_path / "sweep"), grid_options=grid, plots=False)
        assert sorted(loads) == [("q_learning", False), ("q_learning", True), ("sarsa", False), ("sarsa", True)]
        for name, loaded in signatures.items():
            assert len(loaded) == 2 and dispatcher(name).signatures == loaded  # training compiled nothing more
    finally:
        compiled.kernel.cache_clear()


def test_bad_mask_sources_are_refused(tmp_path):
    with pytest.raises(ValueError, match="action_mask must be one of 'auto', 'info', 'none'"):
        QLearning("TabularPolicy", gym.make("Taxi-v4"), action_mask="yes")
    config = tmp_path / "bad.yaml"
    config.write_text("env: {id: Taxi-v4, action_mask: always}\ntrain: {episodes: 5}\n")
    with pytest.raises(ConfigError, match=r"env\.action_mask: got 'always'; allowed: 'auto', 'info' or 'none'"):
        load_config(config)
    result = run_here("train", str(config), "--out", str(tmp_path / "never"))
    assert result.returncode == 2 and result.stderr.count("\n") == 1 and "env.action_mask" in result.stderr
    assert "Traceback" not in result.stderr and not (tmp_path / "never").exists()


def test_taxi_run_with_its_mask_through_the_cli(tmp_path):
    out = tmp_path / "taxi"
    args = ["--set", "env.action_mask=info", "--set", "train.episodes=300", "--set", "eval.every=300"]
    result = run_here("train", "configs/taxi.yaml", *args, "--set", "eval.final_episodes=50", "--no-rerun",
                       "--out", str(out))  # fmt: skip
    assert result.returncode == 0, result.stderr
    summary = json.loads((out / "summary.json").read_text())
    mask = from_env(gym.make("Taxi-v4"), action_mask="info").mask
    assert mask[np.arange(500), summary["policy"]].all()  # the learned greedy policy: allowed actions only
    assert mask[np.arange(500), summary["baseline_policy"]].all()  # value iteration's, over the same mask
    assert summary["engine"] == "compiled"
    evaluated = run_here("eval", str(out), "--episodes", "20")
    bare = run_here("eval", str(out / "model.zip"), "--episodes", "20")  # the mask source saved in the model
    assert evaluated.returncode == 0 == bare.returncode, evaluated.stderr + bare.stderr

    def exact(result):
        return [line for line in result.stdout.splitlines() if line.startswith("Exact expected return")]

    assert exact(evaluated) == exact(bare) and len(exact(bare)) == 1
    assert f"best possible {summary['optimal_return']:.4f}" in exact(bare)[0]


def test_the_recording_shows_values_over_the_allowed_actions(tmp_path):
    from test_recording import rows, tensor, verify

    from rltab.recording import RunRecorder

    model = from_env(gym.make("Taxi-v4"), action_mask="info")
    q = -np.random.default_rng(2).random((1, 500, 6))  # every allowed value below the masked pairs' 0
    q[0][~model.mask] = 0.0
    path = tmp_path / "taxi.rrd"
    with RunRecorder.for_train(path, model, None, value_iteration(model, 0.99, 1e-8)) as recorder:
        recorder.log_snapshot(50, q)
    verify(path)
    bars = tensor(rows(path, "/learned/values", "BarChart:values", "episode")[-1][1])
    np.testing.assert_array_equal(bars, np.where(model.mask, q[0], -np.inf).max(axis=1))
    assert (bars < 0).all()  # a masked 0 never shows as a state's value


# ----------------------------------------------------------------------------------------------- info masks
class Ladder(gym.Env):
    """Five rungs without a ``P`` table; action 0 climbs, 1 steps down, 2 jumps to the top, allowed only on the
    lowest rung (``info["action_mask"]``). A masked jump would pay -100: taking one shows in the table."""

    observation_space = spaces.Discrete(5)
    action_space = spaces.Discrete(3)

    def _info(self):
        return {"action_mask": np.array([1, 1, int(self.s == 0)], dtype=np.int8)}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.s = 0
        return self.s, self._info()

    def step(self, action):
        reward = -100.0 if action == 2 and self.s != 0 else -1.0
        self.s = 4 if action == 2 else min(4, self.s + 1) if action == 0 else max(0, self.s - 1)
        return self.s, reward, self.s == 4, False, self._info()


def test_masks_an_env_reports_train_the_python_engine_and_are_saved(tmp_path):
    env = gym.wrappers.TimeLimit(Ladder(), max_episode_steps=30)
    model = QLearning("TabularPolicy", env, action_mask="info", learning_rate=0.5, gamma=0.9, seed=0)
    model.learn(3000)
    assert model.engine_used == "python" and model.tabular_model is None
    reported = model.allowed_actions()
    assert reported[:4, 2].tolist() == [True, False, False, False] and reported[:, :2].all()
    assert not model.q_tables[0, 1:, 2].any() and model.q_tables[0, 0, 2] != 0  # jumps only from the bottom
    assert model.greedy_policy()[:4].tolist() == [2, 1, 0, 0]  # from rung 1, down and jump beats climbing
    assert (model.predict(np.arange(1, 4), deterministic=False)[0] != 2).all()
    model.save(tmp_path / "ladder.zip")
    loaded = load_model(tmp_path / "ladder.zip")
    assert np.array_equal(loaded.allowed_actions(), reported)
    assert loaded.predict(np.arange(4), deterministic=True)[0].tolist() == [2, 1, 0, 0]
    unmasked = QLearning("TabularPolicy", gym.wrappers.TimeLimit(Ladder(), 30), learning_rate=0.5, seed=0)
    unmasked.learn(3000)
    assert unmasked.allowed_actions() is None and unmasked.q_tables[0, 1:4, 2].min() < -10


def test_a_model_loaded_without_an_env_acts_on_its_saved_mask_and_never_makes_the_env(tmp_path, monkeypatch):
    """An SB3 model predicts from its file alone: the mask comes from the file, not from a rebuilt env (whose id
    another process may not have registered)."""
    model = QLearning("TabularPolicy", gym.make("Taxi-v4"), action_mask="info", seed=0)
    model.learn(2000)
    model.save(tmp_path / "taxi.zip")
    mask = from_env(gym.make("Taxi-v4"), action_mask="info").mask
    monkeypatch.setattr(gym, "make", lambda *args, **kwargs: pytest.fail("predict made the env"))
    for loaded in (QLearning.load(tmp_path / "taxi.zip"), load_model(tmp_path / "taxi.zip")):
        assert np.array_equal(loaded.allowed_actions(), mask)
        greedy = loaded.predict(np.arange(500), deterministic=True)[0]
        assert mask[np.arange(500), greedy].all() and np.array_equal(greedy, model.greedy_policy())
        sampled = loaded.predict(np.repeat(np.arange(500), 4), deterministic=False)[0]
        assert mask[np.repeat(np.arange(500), 4), sampled].all()


def test_a_model_of_an_env_id_this_process_never_registered_still_predicts(tmp_path):
    gym.register("rltab-test/Lake-v0", entry_point="gymnasium.envs.toy_text.frozen_lake:FrozenLakeEnv")
    try:
        model = QLearning("TabularPolicy", gym.make("rltab-test/Lake-v0"), seed=0).learn(3000)
        model.save(tmp_path / "lake.zip")
    finally:
        del gym.registry["rltab-test/Lake-v0"]
    loaded = QLearning.load(tmp_path / "lake.zip")
    assert loaded.allowed_actions() is None  # every action, as the live model's own mask says
    assert loaded.predict(np.arange(16), deterministic=True)[0].tolist() == model.greedy_policy().tolist()


# ----------------------------------------------------------------------------------------------- no action
def test_only_states_episodes_end_in_may_allow_no_action():
    P = np.array([[[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]]] * 2)
    R = np.array([0.0, 1.0, 0.0])  # acting in state 1 pays 1
    with pytest.raises(ValueError, match="mask allows no action in state 1 .* which is not terminal"):
        TabularMDP(P, R, mask=[[1, 1], [0, 0], [0, 0]], terminal=[2])
    env = TabularMDP(P, R, mask=[[1, 0], [0, 1], [0, 0]], terminal=[2])
    solution = value_iteration(from_env(env), 0.9, 1e-12)
    assert solution.values.tolist() == pytest.approx([0.9, 1.0, 0.0])

    class Stuck(gym.Env):  # a P table whose mask leaves a running episode with nothing to do
        observation_space, action_space = spaces.Discrete(2), spaces.Discrete(1)
        P = {0: {0: [(1.0, 1, 0.0, False)]}, 1: {0: [(1.0, 1, 0.0, False)]}}
        state_action_mask = np.array([[True], [False]])

        def reset(self, *, seed=None, options=None):
            return 0, {}

    with pytest.raises(RltabError, match="allows no action in state 1, where an episode can be running"):
        from_env(Stuck(), "stuck")


# ----------------------------------------------------------------------------------------------- eval bug
def test_eval_of_a_minigrid_run(tmp_path):
    pytest.importorskip("minigrid", reason="the envs extra (pip install -e '.[envs]') installs minigrid")
    out = tmp_path / "minigrid"
    args = ["--set", "env.id=MiniGrid-Empty-5x5-v0", "--set", "train.episodes=30", "--set", "eval.every=30",
            "--set", "eval.episodes=5", "--set", "eval.final_episodes=10"]  # fmt: skip
    trained = run_here("train", "configs/minigrid_empty.yaml", *args, "--no-rerun", "--out", str(out))
    assert trained.returncode == 0, trained.stderr
    summary = json.loads((out / "summary.json").read_text())
    result = run_here("eval", str(out), "--episodes", "10", "--allow-import")
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith(f"=== Q-Learning on MiniGrid Empty 6x6 ({out / 'model.zip'}) ===\n")  # as train
    assert "Exact success and return: not available: MiniGrid-Empty-5x5-v0 has no transition model" in result.stdout
    rate = float(result.stdout.split("Sampled success rate (10 episodes): ")[1].split()[0])
    assert 0.0 <= rate <= 1.0 and Path(summary["model"]).is_file()
