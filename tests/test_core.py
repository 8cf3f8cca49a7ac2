"""The TD core itself, and both engines checked against a plain reference loop, transition by transition."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env

from rltab import SARSA, DoubleQLearning, ExpectedSARSA, QLearning
from rltab.engine import core
from rltab.model import from_env

ALGOS = [QLearning, SARSA, DoubleQLearning, ExpectedSARSA]
TIE = 1e-12  # planning.TIE_TOLERANCE, written out: the reference must not share the code it checks


@pytest.fixture(params=["compiled", "python"])
def functions(request):
    """The core's functions as numba runs them, and as the python engine runs them."""
    return core if request.param == "compiled" else core.PYTHON


# ----------------------------------------------------------------------------------------------- targets
ROW, OTHER, EPSILON = np.array([1.0, 0.0, 0.0, 0.0]), np.array([3.0, 5.0, 0.0, 0.0]), 0.2
ALL = np.ones(4, dtype=bool)  # no mask: every action allowed


@pytest.mark.parametrize(
    ("name", "expected"),
    [("q_learning", 1.0), ("sarsa", 0.0), ("expected_sarsa", 0.85), ("double_q", 3.0)],
)
def test_each_target_on_a_row_where_they_differ(functions, name, expected):
    # Next action 2 (value 0): SARSA takes it; Q-learning the max (1); Expected SARSA 0.8 * 1 + 0.2 * 1/4;
    # Double Q the other table's value (3) of this table's argmax (0), not the other's max (5).
    assert getattr(functions, name)(ROW, OTHER, ALL, 2, EPSILON) == pytest.approx(expected, abs=1e-15)


def test_bootstrap_dispatches_in_the_order_of_targets(functions):
    for target in core.TARGETS:
        assert functions.bootstrap(target.index, ROW, OTHER, ALL, 2, EPSILON) == target.function.py_func(
            ROW, OTHER, ALL, 2, EPSILON
        )


def test_one_tie_definition_for_every_greedy_choice(functions):
    big = 1e6
    almost = np.array([big, big * (1 + 1e-14), 0.0])  # equal up to rounding: tied, the lowest index wins
    every = ALL[:3]
    assert functions.greedy_action(almost, every) == 0
    assert functions.double_q(almost, np.array([7.0, 8.0, 9.0]), every, 0, 0.0) == 7.0
    assert functions.greedy_action(np.array([1e-14, 1e-13]), ALL[:2]) == 1  # relative, not absolute
    assert functions.greedy_action(np.array([0.0, -0.0, 0.0]), every) == 0
    rng = np.random.default_rng(0)
    picks = {functions.behaviour(almost, every, 0.0, rng) for _ in range(200)}
    assert picks == {0, 1}


def test_behaviour_draws_once_for_a_tie_and_not_at_all_without_one(functions):
    row = np.array([0.0, 2.0, 1.0, 2.0])
    rng, copy = np.random.default_rng(5), np.random.default_rng(5)
    action = functions.behaviour(row, ALL, 0.1, rng)
    u = copy.random()
    assert u >= 0.1 and action == (1 if copy.random() < 0.5 else 3)
    assert rng.random() == copy.random()  # the same number of draws
    single = np.array([0.0, 2.0, 1.0, 1.0])
    rng, copy = np.random.default_rng(6), np.random.default_rng(6)
    if copy.random() >= 0.1:
        assert functions.behaviour(single, ALL, 0.1, rng) == 1
        assert rng.random() == copy.random()


@pytest.mark.parametrize("terminated", [True, False])
def test_td_update_bootstraps_unless_terminated(functions, terminated):
    learner = core.Q_LEARNING.learner(0.5)
    tables, mask = np.array([[[1.0, 0.0], [4.0, 2.0]]]), np.ones((2, 2), dtype=bool)
    rng = np.random.default_rng(0)
    k, td = functions.td_update(learner, tables, mask, 0, 1, 1.0, 1, terminated, -1, 0.0, 0.5, rng)
    target = 1.0 if terminated else 1.0 + 0.5 * 4.0
    assert k == 0 and td == target and tables[0, 0, 1] == 0.5 * target


def test_double_q_updates_the_coin_s_table_from_the_other(functions):
    learner, mask, rng = core.DOUBLE_Q.learner(1.0), np.ones((2, 2), dtype=bool), np.random.default_rng
    for seed in range(8):
        tables = np.array([[[0.0, 0.0], [1.0, 0.0]], [[0.0, 0.0], [0.0, 3.0]]])
        coin = np.random.default_rng(seed).random() >= 0.5
        k, _ = functions.td_update(learner, tables, mask, 0, 0, 0.0, 1, False, -1, 0.0, 1.0, rng(seed))
        assert k == int(coin)
        # Table 0 picks action 0 in state 1 and table 1 values it at 0; table 1 picks 1, table 0 values it at 0.
        assert tables[k, 0, 0] == 0.0 and tables[1 - k, 0, 0] == 0.0
        tables[:, 1] = [[1.0, 0.0], [2.0, 3.0]]
        k, _ = functions.td_update(learner, tables, mask, 0, 0, 0.0, 1, False, -1, 0.0, 1.0, rng(seed))
        assert tables[k, 0, 0] == (2.0 if k == 0 else 0.0)


def test_sarsa_draws_its_next_action_before_the_update_and_the_others_do_not(functions):
    tables = np.zeros((1, 2, 3))
    for target in core.TARGETS:
        mask, rng = np.ones((2, 3), dtype=bool), np.random.default_rng(0)
        action = functions.next_action(target.learner(0.9), tables, mask, 1, 1.0, rng, np.zeros(3))
        assert (action >= 0) == target.uses_next_action


def test_schedules(functions):
    decay = core.Exploration.of(1.0, 0.3, 0.5, None)
    assert [functions.epsilon_after_episode(decay, e) for e in (1.0, 0.5, 0.3)] == [0.5, 0.3, 0.3]
    assert functions.epsilon_at(decay, 0.7, 0.9) == 0.7
    linear = core.Exploration.of(1.0, 0.2, None, 0.5)
    assert functions.epsilon_after_episode(linear, 0.9) == 0.9
    assert [functions.epsilon_at(linear, 1.0, p) for p in (0.0, 0.25, 0.5, 0.9)] == pytest.approx([1.0, 0.6, 0.2, 0.2])
    assert functions.progress(core.Clock(100, 7, 400.0, False), 100, 3) == 0.5
    assert functions.progress(core.Clock(100, 7, 20.0, True), 100, 3) == 0.5


# ----------------------------------------------------------------------------------------------- reference loop
def reference(name, world, steps, seed, alpha=0.5, gamma=0.9, eps=(1.0, 0.05, 0.97), mask=None):
    """Tabular TD control in plain NumPy, independent of rltab's code but for the seeding of its streams: the
    tables after every transition. With ``mask`` (S, A), every choice and target is over the allowed actions; a
    state with none is worth 0 and never acted in."""
    rng = core.generators(seed)[0]
    initial, final, decay = eps
    q = np.zeros((2 if name == "double_q" else 1, world.n_states, world.n_actions))
    allowed = np.ones((world.n_states, world.n_actions), dtype=bool) if mask is None else np.asarray(mask)

    def greedy_ties(row, s):
        ok = np.flatnonzero(allowed[s])
        best = row[ok].max()
        return ok[row[ok] >= best - TIE * abs(best)]

    def act(s, epsilon):
        ok = np.flatnonzero(allowed[s])
        explore = rng.random() < epsilon
        if not len(ok):
            return -1
        if explore:
            return ok[min(int(rng.random() * len(ok)), len(ok) - 1)]
        ties = greedy_ties(q[:, s].sum(axis=0), s)
        return ties[0] if len(ties) == 1 else ties[min(int(rng.random() * len(ties)), len(ties) - 1)]

    def value(q_next, q_other, a2, epsilon, s2):
        ok = np.flatnonzero(allowed[s2])
        if not len(ok):
            return 0.0
        if name == "q_learning":
            return q_next[ok].max()
        if name == "sarsa":
            return q_next[a2]
        if name == "expected_sarsa":
            return (1 - epsilon) * q_next[ok].max() + epsilon * q_next[ok].sum() / len(ok)
        return q_other[greedy_ties(q_next, s2)[0]]

    epsilon, s, a, snapshots = initial, world.reset(), -1, []
    for _ in range(steps):
        a = act(s, epsilon) if a < 0 else a
        s2, r, terminated, truncated = world.step(s, a)
        a2 = act(s2, epsilon) if name == "sarsa" else -1
        k = int(rng.random() >= 0.5) if name == "double_q" else 0
        other = q[1 - k if len(q) == 2 else 0, s2]
        target = r if terminated else r + gamma * value(q[k, s2], other, a2, epsilon, s2)
        q[k, s, a] += alpha * (target - q[k, s, a])
        snapshots.append(q.copy())
        if terminated or truncated:
            epsilon = max(final, epsilon * decay)
            s, a = world.reset(), -1
        else:
            s, a = s2, a2
    return snapshots


class ModelWorld:
    """Transitions sampled from the model with a stream of their own, as the compiled engine simulates the env."""

    def __init__(self, env, seed):
        self.model, self.rng = from_env(env), core.generators(seed)[1]
        self.n_states, self.n_actions, self.t, self.first = self.model.n_states, self.model.n_actions, 0, True

    def reset(self):
        self.t = 0
        if self.first:  # the first episode starts where the real env's own reset put it (FrozenLake: one start)
            self.first = False
            return int(np.flatnonzero(self.model.start)[0])
        cdf = np.cumsum(self.model.start)
        return min(int(np.searchsorted(cdf, self.rng.random(), side="right")), self.n_states - 1)

    def step(self, s, a):
        m, sa = self.model, s * self.model.n_actions + a
        lo, hi = m.offsets[sa], m.offsets[sa + 1]
        k = lo + min(int(np.sum(np.cumsum(m.probs[lo:hi]) <= self.rng.random())), hi - lo - 1)
        self.t += 1
        terminated = bool(m.terminated[k])
        return int(m.next_states[k]), float(m.rewards[k]), terminated, not terminated and self.t >= m.time_limit


class EnvWorld:
    """The real gymnasium env with its own generator, as the python engine steps it."""

    def __init__(self, env, seed):
        self.env, self.seed = env, seed
        self.n_states, self.n_actions = int(env.observation_space.n), int(env.action_space.n)

    def reset(self):
        state, _ = self.env.reset(seed=self.seed)
        self.seed = None
        return int(state)

    def step(self, s, a):
        s2, r, terminated, truncated, _ = self.env.step(a)
        return int(s2), float(r), terminated, truncated


class Snapshots(BaseCallback):
    def __init__(self):
        super().__init__()
        self.tables = []

    def _on_step(self):
        self.tables.append(self.model.q_tables.copy())
        return True


def slippery():
    """Slippery FrozenLake where every step pays (holes -1, ice -0.05): every update changes a table entry."""
    return gym.make("FrozenLake-v1", max_episode_steps=12, reward_schedule=(1.0, -1.0, -0.05))


def masked_mdp():
    """A random MDP whose states allow different actions (masked ones are no-ops in rltab/MDP-v0, which would
    change nothing if taken: the tables show whether they are); state 5 is terminal and allows none."""
    rng = np.random.default_rng(7)
    P = rng.random((4, 6, 6)) * (rng.random((4, 6, 6)) < 0.6) + 0.05 * (np.arange(6) == 5)
    P /= P.sum(axis=2, keepdims=True)
    mask = rng.random((6, 4)) < 0.5
    mask[np.arange(6), rng.integers(0, 4, 6)] = True
    mask[5] = False
    env = gym.make("rltab/MDP-v0", P=P, R=rng.normal(size=(4, 6, 6)), terminal=[5], mask=mask, time_limit=12)
    return env, mask


def make(cls, engine, seed=3, env=None):
    return cls(
        "TabularPolicy", env or slippery(), seed=seed, engine=engine, learning_rate=0.5, gamma=0.9,
        exploration_initial_eps=1.0, exploration_final_eps=0.05, exploration_decay=0.97,
    )  # fmt: skip


@pytest.mark.parametrize("cls", ALGOS)
def test_python_engine_follows_the_reference_transition_by_transition(cls):
    expected = reference(cls.target.name, EnvWorld(slippery(), seed=3), 400, seed=3)
    assert expected[0].any() and len({snapshot.tobytes() for snapshot in expected}) > 300  # every step changes
    model = make(cls, "python")
    snapshots = Snapshots()
    model.learn(400, callback=snapshots)
    for step, (got, want) in enumerate(zip(snapshots.tables, expected, strict=True)):
        assert np.array_equal(got, want), f"diverged at transition {step + 1}"


@pytest.mark.parametrize("cls", ALGOS)
def test_compiled_engine_follows_the_reference_transition_by_transition(cls):
    expected = reference(cls.target.name, ModelWorld(slippery(), seed=3), 2000, seed=3)
    assert expected[0].any() and len({snapshot.tobytes() for snapshot in expected}) > 1500
    model = make(cls, "compiled")
    model.learn(1)
    for step in range(1, 120):  # one transition per learn call: also checks that calls continue seamlessly
        assert np.array_equal(model.q_tables, expected[step - 1]), f"diverged at transition {step}"
        model.learn(1, reset_num_timesteps=False)
    whole = make(cls, "compiled")
    whole.learn(2000)
    assert np.array_equal(whole.q_tables, expected[-1])


@pytest.mark.parametrize("cls", ALGOS)
@pytest.mark.parametrize("engine", ["python", "compiled"])
def test_both_engines_follow_the_reference_on_a_masked_mdp(cls, engine):
    env, mask = masked_mdp()
    world = EnvWorld(masked_mdp()[0], seed=3) if engine == "python" else ModelWorld(masked_mdp()[0], seed=3)
    expected = reference(cls.target.name, world, 600, seed=3, mask=mask)
    assert len({snapshot.tobytes() for snapshot in expected}) > 400  # nearly every step changes a table
    assert not np.concatenate(expected)[:, ~mask].any() and expected[-1].any(axis=0)[mask].all()  # allowed pairs learn
    model = make(cls, engine, env=env)
    snapshots = Snapshots()
    if engine == "python":
        model.learn(600, callback=snapshots)
    else:  # one transition per learn call, as above
        for _ in range(600):
            model.learn(1, reset_num_timesteps=False, callback=snapshots)
    for step, (got, want) in enumerate(zip(snapshots.tables, expected, strict=True)):
        assert np.array_equal(got, want), f"diverged at transition {step + 1}"
    assert mask[np.arange(5), model.greedy_policy()[:5]].all()


@pytest.mark.parametrize("cls", ALGOS)
@pytest.mark.parametrize("n_envs", [1, 3])
def test_both_engines_learn_bitwise_the_same_tables_on_a_deterministic_env(cls, n_envs):
    """Where the env draws nothing (deterministic moves, one start state), the two engines consume the same
    random stream and so must agree exactly, however the compiled engine chunks the run."""
    tables = []
    for engine in ("python", "compiled"):
        env = make_vec_env("FrozenLake-v1", n_envs=n_envs, env_kwargs={"is_slippery": False}, seed=0)
        model = cls("TabularPolicy", env, seed=11, engine=engine, exploration_decay=0.99, exploration_final_eps=0.1)
        model.learn(6000)
        assert model.num_timesteps == 6000
        tables.append(model.q_tables.copy())
    assert tables[0].any() and np.array_equal(tables[0], tables[1])


# ----------------------------------------------------------------------------------------------- schedules
@pytest.mark.parametrize("engine", ["python", "compiled"])
def test_multiplicative_decay_stops_at_its_floor(engine):
    model = QLearning(
        "TabularPolicy", slippery(), seed=0, engine=engine, exploration_decay=0.5, exploration_final_eps=0.3
    )
    model.learn(core.UNLIMITED, max_episodes=6)
    assert model.episode_history.epsilons.tolist() == [1.0, 0.5, 0.3, 0.3, 0.3, 0.3]
    assert model.exploration_rate == 0.3


@pytest.mark.parametrize("engine", ["python", "compiled"])
def test_linear_schedule_reaches_its_floor_at_its_fraction(engine):
    model = QLearning(
        "TabularPolicy", slippery(), seed=0, engine=engine, exploration_fraction=0.25, exploration_final_eps=0.1,
        chunk_episodes=1,
    )  # fmt: skip
    model.learn(4000)
    ends = np.cumsum(model.episode_history.lengths)  # the step at which each episode ended
    eps = model.episode_history.epsilons
    # Epsilon during an episode is the value after the step before its end (SB3 updates it after every step).
    before = ends - 1
    expected = np.where(before >= 1000, 0.1, 1.0 + (0.1 - 1.0) * before / 1000)
    np.testing.assert_allclose(eps[1:], expected[1:], rtol=0, atol=1e-12)


@pytest.mark.parametrize("engine", ["python", "compiled"])
def test_schedules_follow_timesteps_when_an_episode_budget_is_also_given(engine):
    model = QLearning(
        "TabularPolicy", slippery(), seed=0, engine=engine, exploration_fraction=0.5, exploration_final_eps=0.0
    )
    model.learn(10_000, max_episodes=200)  # 200 episodes end long before 10,000 steps: epsilon is still high
    assert model._episode_num == 200
    assert model.exploration_rate == pytest.approx(1.0 - model.num_timesteps / 5000, abs=1e-9)
    assert model._current_progress_remaining == pytest.approx(1.0 - model.num_timesteps / 10_000)
    only_episodes = QLearning(
        "TabularPolicy", slippery(), seed=0, engine=engine, exploration_fraction=0.5, exploration_final_eps=0.0
    )
    only_episodes.learn(core.UNLIMITED, max_episodes=200)
    assert only_episodes.exploration_rate == 0.0


def test_predict_leaves_the_training_stream_alone():
    def resumed(evaluate):
        model = QLearning("TabularPolicy", slippery(), seed=4, engine="python")
        model.learn(500)
        if evaluate:
            model.predict(np.arange(16), deterministic=False)
        model.learn(500, reset_num_timesteps=False)
        return model.q_tables.copy()

    assert np.array_equal(resumed(False), resumed(True))


def test_planning_greedy_uses_the_same_ties():
    from rltab.planning import greedy

    rows = np.array(
        [[1e6, 1e6 * (1 + 1e-14), 0.0], [1e-14, 1e-13, 0.0], [0.0, -0.0, 0.0], [-5.0, -5.0 * (1 - 1e-14), -6]]
    )
    assert greedy(rows).tolist() == [core.greedy_action(row, ALL[:3]) for row in rows] == [0, 1, 0, 0]


@pytest.mark.parametrize("engine", ["python", "compiled"])
def test_rollout_hooks_and_the_logger_keys_sb3_writes(engine, tmp_path):
    from stable_baselines3.common.logger import configure

    class Hooks(BaseCallback):
        chunk_safe = True
        calls: list[str] = []

        def _on_rollout_start(self):
            self.calls.append("start")

        def _on_rollout_end(self):
            self.calls.append("end")

        def _on_step(self):
            return True

    model = QLearning("TabularPolicy", slippery(), seed=0, engine=engine)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    hooks = Hooks()
    model.learn(core.UNLIMITED, max_episodes=200, log_interval=100, callback=hooks)
    assert model.engine_used == engine and hooks.calls == ["start", "end"]
    header = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    assert {"time/time_elapsed", "time/fps", "time/total_timesteps", "rollout/ep_rew_mean"} <= set(header)


@pytest.mark.parametrize("engine", ["python", "compiled"])
def test_success_rate_is_logged_where_goals_exist(engine, tmp_path):
    from stable_baselines3.common.logger import configure

    model = QLearning("TabularPolicy", gym.make("FrozenLake-v1"), seed=0, engine=engine)  # only the goal pays
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(core.UNLIMITED, max_episodes=3000, log_interval=3000)
    successes = model.episode_history.returns[-100:] == 1.0
    assert list(model.ep_success_buffer) == successes.tolist() and successes.any()
    header, row = (tmp_path / "progress.csv").read_text().splitlines()
    assert float(row.split(",")[header.split(",").index("rollout/success_rate")]) == successes.mean()
