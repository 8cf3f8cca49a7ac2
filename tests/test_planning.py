"""Exact planning checked against independent reference computations written here in plain Python."""

from __future__ import annotations

import math
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

import rltab  # noqa: F401  (registers rltab/GridWorld-v0)
from rltab import model as model_module
from rltab import planning
from rltab.evaluation import sample_policy, with_horizon
from rltab.model import from_env
from rltab.planning import (
    evaluate_policy_exact,
    evaluate_stationary,
    finite_horizon_optimum,
    policy_iteration,
    value_iteration,
)

TIGHT = 1e-12

# (id, make kwargs, gamma): each is solved by rltab and by the reference below.
CASES = {
    "frozenlake4-slippery": ("FrozenLake-v1", {"is_slippery": True}, 0.99),
    "frozenlake4-deterministic": ("FrozenLake-v1", {"is_slippery": False}, 0.99),
    "frozenlake8-slippery": ("FrozenLake8x8-v1", {"is_slippery": True}, 0.95),
    "frozenlake8-deterministic": ("FrozenLake8x8-v1", {"is_slippery": False}, 0.95),
    "frozenlake-custom-5x5": (
        "FrozenLake-v1",
        {"desc": ["SFFFF", "FHFFH", "FFFHF", "HFFFF", "FFHFG"], "is_slippery": True},
        0.95,
    ),
    "frozenlake-success-rate-penalty": (
        "FrozenLake-v1",
        {"is_slippery": True, "success_rate": 0.5, "reward_schedule": (1, -1, 0)},
        0.95,
    ),
    "cliffwalking": ("CliffWalking-v1", {}, 0.9),
    "taxi": ("Taxi-v4", {}, 0.9),
    "gridworld-chapter": ("rltab/GridWorld-v0", {}, 0.9),
    "gridworld-slippery": (
        "rltab/GridWorld-v0",
        {
            "layout": ["S..#.", ".#...", "..T.H", "#...G"],
            "rewards": {"G": 10, "T": -5, "H": -2},
            "slip": 0.2,
            "step_reward": -0.1,
            "terminal": "H",
        },
        0.95,
    ),
}


def reference_table(env: gym.Env) -> list[list[dict[tuple[int, bool], list[float]]]]:
    """table[s][a][(next_state, terminated)] = [probability, probability * reward], duplicates accumulated."""
    P = env.unwrapped.P
    table = []
    for s in range(env.observation_space.n):
        row = []
        for a in range(env.action_space.n):
            merged: dict[tuple[int, bool], list[float]] = {}
            for prob, nxt, reward, terminated in P[s][a]:
                entry = merged.setdefault((int(nxt), bool(terminated)), [0.0, 0.0])
                entry[0] += prob
                entry[1] += prob * reward
            row.append(merged)
        table.append(row)
    return table


def reference_q(table, values: list[float], gamma: float) -> list[list[float]]:
    """Q(s, a) = sum over outcomes of p * r + p * gamma * V(s'), with no bootstrap after termination."""
    q = []
    for row in table:
        q_row = []
        for outcomes in row:
            total = 0.0
            for (nxt, terminated), (prob, weighted_reward) in outcomes.items():
                total += weighted_reward
                if not terminated:
                    total += prob * gamma * values[nxt]
            q_row.append(total)
        q.append(q_row)
    return q


def reference_value_iteration(table, gamma: float, threshold: float) -> list[float]:
    values = [0.0] * len(table)
    while True:
        new_values = [max(q_row) for q_row in reference_q(table, values, gamma)]
        delta = max(abs(a - b) for a, b in zip(new_values, values))
        values = new_values
        if delta < threshold:
            return values


@pytest.fixture(scope="module", params=list(CASES), ids=list(CASES))
def case(request):
    env_id, kwargs, gamma = CASES[request.param]
    env = gym.make(env_id, **kwargs)
    table = reference_table(env)
    values = reference_value_iteration(table, gamma, TIGHT)
    q_star = np.array(reference_q(table, values, gamma))
    yield from_env(env), gamma, np.array(values), q_star
    env.close()


def test_value_iteration_matches_reference(case):
    model, gamma, values, _ = case
    solution = value_iteration(model, gamma, threshold=TIGHT)
    assert solution.converged
    assert solution.values.shape == (model.n_states,)
    np.testing.assert_allclose(solution.values, values, rtol=0, atol=1e-9)


def test_value_iteration_policy_is_optimal(case):
    model, gamma, values, q_star = case
    solution = value_iteration(model, gamma, threshold=TIGHT)
    chosen = q_star[np.arange(model.n_states), solution.policy]
    np.testing.assert_allclose(chosen, values, rtol=0, atol=1e-9)
    np.testing.assert_allclose(solution.q_values, q_star, rtol=0, atol=1e-9)
    # Ties go to the lowest action index among the (numerically) best actions.
    best = q_star.max(axis=1, keepdims=True)
    first_best = np.argmax(q_star >= best - 1e-9, axis=1)
    tied = (q_star >= best - 1e-9).sum(axis=1) > 1
    clear = ~tied
    assert np.array_equal(solution.policy[clear], first_best[clear])


def test_policy_iteration_matches_value_iteration(case):
    model, gamma, values, q_star = case
    solution = policy_iteration(model, gamma)
    assert solution.converged
    np.testing.assert_allclose(solution.values, values, rtol=0, atol=1e-8)
    chosen = q_star[np.arange(model.n_states), solution.policy]
    np.testing.assert_allclose(chosen, values, rtol=0, atol=1e-8)
    # Its policy's exact value (a linear solve) is the optimum too.
    np.testing.assert_allclose(evaluate_stationary(model, solution.policy, gamma), values, rtol=0, atol=1e-8)


# --- the chapter's 3x3 grid ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def chapter_model():
    return from_env(gym.make("rltab/GridWorld-v0"))


CHAPTER_VALUES = [65.61, 72.90, 76.50, 72.90, 81.00, 85.00, 81.00, 90.00, 100.00]


def test_chapter_value_iteration(chapter_model):
    sweeps = []
    solution = value_iteration(
        chapter_model, 0.9, threshold=1e-6, on_sweep=lambda i, v, d: sweeps.append((i, v.copy(), d))
    )
    assert solution.converged
    assert solution.iterations == 154
    assert [round(float(v), 2) for v in solution.values] == CHAPTER_VALUES
    assert solution.policy.tolist() == [1, 2, 2, 1, 2, 2, 1, 1, 1]
    assert chapter_model.arrows(solution.policy) == ["→", "↓", "↓", "→", "↓", "↓", "→", "→", "→"]
    # The callback sees every sweep; the last change is the first below the threshold.
    assert [i for i, _, _ in sweeps] == list(range(1, 155))
    assert sweeps[-1][2] < 1e-6 <= sweeps[-2][2]
    np.testing.assert_array_equal(sweeps[-1][1], solution.values)
    assert solution.deltas.shape == (154,)
    # The first sweep is max_a R(s, a): only acting from T (-5) and from G (+10) pays.
    assert sweeps[0][1].tolist() == [0.0, 0.0, 0.0, 0.0, 0.0, -5.0, 0.0, 0.0, 10.0]


def test_max_iterations_is_honoured(chapter_model):
    solution = value_iteration(chapter_model, 0.9, threshold=1e-6, max_iterations=10)
    assert not solution.converged
    assert solution.iterations == 10
    assert len(solution.deltas) == 10
    assert solution.deltas[-1] >= 1e-6
    capped = policy_iteration(chapter_model, 0.9, max_iterations=1)
    assert capped.iterations == 1
    assert not capped.converged


def test_chapter_policy_iteration(chapter_model):
    solution = policy_iteration(chapter_model, 0.9)
    assert solution.converged
    assert solution.policy.tolist() == [1, 2, 2, 1, 2, 2, 1, 1, 1]
    # Exact values: V(8) = 10 / (1 - 0.9) = 100, and each step away is worth 0.9 of the next.
    np.testing.assert_allclose(solution.values, CHAPTER_VALUES, atol=1e-9)


def test_policy_iteration_refuses_undiscounted(chapter_model):
    with pytest.raises(ValueError, match="gamma < 1"):
        policy_iteration(chapter_model, 1.0)


# --- finite horizon ------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def lake4():
    return from_env(gym.make("FrozenLake-v1"))


@pytest.fixture(scope="module")
def lake8():
    return from_env(gym.make("FrozenLake8x8-v1"))


def test_finite_horizon_optimum(lake4, lake8):
    assert lake4.time_limit == 100 and lake8.time_limit == 200
    best4 = finite_horizon_optimum(lake4)
    best8 = finite_horizon_optimum(lake8, 200)
    assert round(best4.success, 4) == 0.7442
    assert round(best8.success, 4) == 0.9132
    # Reward 1 on reaching G only: the best return and the best success coincide.
    assert best4.expected_return == pytest.approx(best4.success, abs=1e-12)
    # A longer horizon can only help; a zero-step horizon achieves nothing.
    assert finite_horizon_optimum(lake4, 200).success > best4.success
    assert finite_horizon_optimum(lake4, 0).success == 0.0


def test_value_iteration_policy_success(lake4, lake8):
    policy4 = value_iteration(lake4, 0.99, threshold=1e-10).policy
    policy8 = value_iteration(lake8, 0.99, threshold=1e-10).policy
    assert round(evaluate_policy_exact(lake4, policy4).success, 4) == 0.7402
    assert round(evaluate_policy_exact(lake8, policy8).success, 4) == 0.8630
    policy95 = value_iteration(lake4, 0.95, threshold=1e-10).policy
    assert round(evaluate_policy_exact(lake4, policy95).success, 4) == 0.7298
    assert evaluate_policy_exact(lake4, policy4).success < finite_horizon_optimum(lake4).success


def test_finite_horizon_needs_a_horizon():
    cliff = from_env(gym.make("CliffWalking-v1"))
    assert cliff.time_limit is None
    with pytest.raises(ValueError, match="no time limit"):
        evaluate_policy_exact(cliff, np.zeros(cliff.n_states, dtype=int))
    with pytest.raises(ValueError, match="no time limit"):
        finite_horizon_optimum(cliff)
    # The optimal path along the cliff edge: 13 steps of -1.
    best = finite_horizon_optimum(cliff, 100)
    assert best.success == 1.0
    assert best.expected_return == -13.0


def forward_evaluation(env: gym.Env, policy, horizon: int, goal: set[int]) -> tuple[float, float]:
    """Propagate the start distribution for ``horizon`` steps through P (plain loops).

    Success: the mass that enters a goal is counted once and removed. Return: mass is removed only on termination.
    """
    unwrapped = env.unwrapped
    P = unwrapped.P
    start = {s: float(p) for s, p in enumerate(unwrapped.initial_state_distrib) if p > 0}
    alive = dict(start)  # not yet at a goal, not terminated
    success = 0.0
    for _ in range(horizon):
        moved: dict[int, float] = {}
        for s, mass in alive.items():
            for prob, nxt, _reward, terminated in P[s][int(policy[s])]:
                if nxt in goal:
                    success += mass * prob
                elif not terminated:
                    moved[nxt] = moved.get(nxt, 0.0) + mass * prob
        alive = moved
    running = dict(start)
    expected_return = 0.0
    for _ in range(horizon):
        moved = {}
        for s, mass in running.items():
            for prob, nxt, reward, terminated in P[s][int(policy[s])]:
                expected_return += mass * prob * reward
                if not terminated:
                    moved[nxt] = moved.get(nxt, 0.0) + mass * prob
        running = moved
    return success, expected_return


@pytest.mark.parametrize(
    ("env_id", "kwargs", "horizon"),
    [
        ("FrozenLake-v1", {"is_slippery": True}, 100),
        ("FrozenLake-v1", {"is_slippery": True, "reward_schedule": (1, -1, 0)}, 30),
        ("FrozenLake8x8-v1", {"is_slippery": True}, 200),
        ("rltab/GridWorld-v0", {}, 100),  # continuing: the goal is visited, not terminal
        ("rltab/GridWorld-v0", {"layout": ["S.#", "..T", "H.G"], "slip": 0.3, "terminal": "HG"}, 25),
    ],
)
def test_evaluate_policy_exact_matches_forward_computation(env_id, kwargs, horizon):
    env = gym.make(env_id, **kwargs)
    model = from_env(env)
    goal = set(np.flatnonzero(model.goal).tolist())
    assert goal
    rng = np.random.default_rng(7)
    policies = [
        value_iteration(model, 0.9, threshold=1e-8).policy,
        np.zeros(model.n_states, dtype=int),
        rng.integers(0, model.n_actions, model.n_states),
    ]
    for policy in policies:
        exact = evaluate_policy_exact(model, policy, horizon)
        success, expected_return = forward_evaluation(env, policy, horizon, goal)
        assert exact.success == pytest.approx(success, abs=1e-12)
        assert exact.expected_return == pytest.approx(expected_return, abs=1e-9)
        assert 0.0 <= exact.success <= 1.0


@pytest.mark.slow
def test_evaluate_policy_exact_matches_monte_carlo():
    """Sample the real gymnasium env (its own TimeLimit) and compare with the exact numbers."""
    horizon, episodes = 20, 20_000
    env = gym.make("FrozenLake-v1", is_slippery=True, reward_schedule=(1, -1, 0), max_episode_steps=horizon)
    model = from_env(env)
    assert model.time_limit == horizon
    policy = value_iteration(model, 0.99, threshold=1e-10).policy
    exact = evaluate_policy_exact(model, policy)
    successes = np.zeros(episodes)
    returns = np.zeros(episodes)
    env.reset(seed=2024)
    for episode in range(episodes):
        state, _ = env.reset()
        total = 0.0
        while True:
            state, reward, terminated, truncated, _ = env.step(int(policy[state]))
            total += reward
            if terminated or truncated:
                break
        successes[episode] = float(model.goal[state])
        returns[episode] = total
    for sample, value in ((successes, exact.success), (returns, exact.expected_return)):
        standard_error = sample.std(ddof=1) / math.sqrt(episodes)
        assert abs(sample.mean() - value) < 4 * standard_error
    # With a hole penalty the return is P(goal) - P(hole): strictly below the success probability.
    assert exact.expected_return < exact.success


@pytest.mark.parametrize(
    ("env_id", "kwargs"),
    [
        ("FrozenLake-v1", {"is_slippery": True}),
        ("FrozenLake8x8-v1", {"is_slippery": False}),
        ("CliffWalking-v1", {"is_slippery": True}),
        ("Taxi-v4", {"is_rainy": True}),
    ],
)
def test_sampled_evaluation_is_the_same_as_stepping_the_env(env_id, kwargs):
    """sample_policy draws toy-text steps from P itself: same figures and same random stream as env.step."""
    model = from_env(gym.make(env_id, **kwargs))
    policies = [value_iteration(model, 0.95, threshold=1e-8).policy]
    policies.append(np.random.default_rng(0).integers(model.n_actions, size=model.n_states))
    for seed, policy in enumerate(policies):
        replayed = with_horizon(gym.make(env_id, **kwargs), 100)
        # A wrapper that is not pure bookkeeping makes sample_policy step the env itself.
        stepped = gym.wrappers.RecordEpisodeStatistics(with_horizon(gym.make(env_id, **kwargs), 100))
        for episodes, rng_seed in ((60, seed), (20, None)):  # seeded, then continuing the env's stream
            fast = sample_policy(replayed, policy, model.goal, episodes, rng_seed)
            slow = sample_policy(stepped, policy, model.goal, episodes, rng_seed)
            assert fast == slow
        assert replayed.unwrapped.np_random.random() == stepped.unwrapped.np_random.random()
    assert (
        sample_policy(replayed, policies[0], model.goal, 50, 1)[1]
        != sample_policy(replayed, policies[1], model.goal, 50, 1)[1]
    )


# --- dense and sparse models agree ---------------------------------------------------------------------------


def test_sparse_model_gives_the_same_answers(monkeypatch):
    env = gym.make("FrozenLake8x8-v1", is_slippery=True)
    from scipy import sparse as sp

    dense = from_env(env)
    assert isinstance(dense.continuing, np.ndarray) and isinstance(dense.transitions, np.ndarray)
    monkeypatch.setattr(model_module, "DENSE_LIMIT", 0)  # the matrices are built lazily, on first use
    sparse = from_env(env)
    assert sp.issparse(sparse.continuing) and sp.issparse(sparse.transitions)
    for gamma in (0.9, 0.99):
        a, b = value_iteration(dense, gamma, TIGHT), value_iteration(sparse, gamma, TIGHT)
        np.testing.assert_allclose(a.values, b.values, atol=1e-12)
        assert a.iterations == b.iterations
        np.testing.assert_array_equal(a.policy, b.policy)
        pa, pb = policy_iteration(dense, gamma), policy_iteration(sparse, gamma)
        np.testing.assert_allclose(pa.values, pb.values, atol=1e-9)
        ea, eb = evaluate_policy_exact(dense, a.policy), evaluate_policy_exact(sparse, a.policy)
        assert ea.success == pytest.approx(eb.success, abs=1e-12)
    assert finite_horizon_optimum(sparse).success == pytest.approx(finite_horizon_optimum(dense).success, abs=1e-12)


@pytest.mark.parametrize(
    "env_id, kwargs", [("FrozenLake-v1", {"reward_schedule": (1, -1, 0)}), ("rltab/GridWorld-v0", {})]
)
def test_a_small_models_batch_in_dense_slices_matches_the_sparse_batch(monkeypatch, env_id, kwargs):
    """Small models evaluate a batch by stacked dense matrices, in slices: the same values as the sparse
    block-diagonal batch and as one policy at a time, whatever the slice size."""
    model = from_env(gym.make(env_id, **kwargs))
    assert model.n_states <= planning.DENSE_BATCH_STATES
    policies = np.random.default_rng(1).integers(0, model.n_actions, size=(40, model.n_states))
    monkeypatch.setattr(planning, "BATCH_ENTRIES", 7 * model.n_states**2)  # slices of 7 policies, the last of 5
    dense = planning.evaluate_many_exact(model, policies, 60)
    sparse = planning._evaluate_batch(model, policies, 60, dense=False)
    np.testing.assert_allclose(dense, sparse, rtol=0, atol=1e-12)
    for policy, (success, expected_return) in zip(policies[:8], dense):
        single = planning.evaluate_policy_exact(model, policy, 60)
        assert (success, expected_return) == pytest.approx((single.success, single.expected_return), abs=1e-12)


def test_a_small_models_batch_needs_no_scipy_sparse():
    """A short ``rltab train`` judges its snapshots with ``evaluate_many_exact``; on a small model that must not
    import scipy.sparse (about 0.2 s of start-up)."""
    code = (
        "import sys, gymnasium as gym, numpy as np\n"
        "from rltab import planning\n"
        "from rltab.model import from_env\n"
        "model = from_env(gym.make('FrozenLake-v1'))\n"
        "best = planning.value_iteration(model, 0.99, 1e-8).policy\n"
        "values = planning.exact_success_many(model, np.stack([best, np.zeros(16, dtype=int)]), 100)\n"
        "assert values.shape == (2,) and round(values[0], 4) == 0.7402 and values[1] == 0, values\n"
        "print(sorted(name for name in sys.modules if name.startswith('scipy.sparse')))\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.strip() == "[]"


def test_batched_exact_evaluation_and_reachability_agree_with_the_single_versions():
    env = gym.make("FrozenLake-v1", reward_schedule=(1, -1, 0))
    model = from_env(env)
    rng = np.random.default_rng(0)
    policies = rng.integers(0, 4, size=(6, 16))
    batched = planning.evaluate_many_exact(model, policies, 100)
    for policy, (success, expected_return) in zip(policies, batched):
        single = planning.evaluate_policy_exact(model, policy, 100)
        assert success == pytest.approx(single.success, abs=1e-12)
        assert expected_return == pytest.approx(single.expected_return, abs=1e-12)
    # Always LEFT from the start only ever bounces in cell 0 (slips go up, i.e. nowhere, or down to cell 4).
    left = np.zeros(16, dtype=int)
    reached = planning.reachable(model, left)
    assert reached[0] and reached[4] and not reached[15]
    assert not reached[5]  # a hole is entered by a last transition, never acted in


@pytest.mark.parametrize(
    ("solve", "gamma", "where"),
    [
        (value_iteration, 1.0, "value iteration diverged at sweep 4"),
        (policy_iteration, 0.9, "policy iteration diverged at iteration 1"),
    ],
)
def test_values_past_float64s_range_are_refused_not_nan(solve, gamma, where):
    from rltab.envs import TabularMDP
    from rltab.errors import RltabError

    # state 0 pays 1e308 and stays with probability 1/2: V(0) = 2e308 at gamma 1, 1.8e308 at gamma 0.9
    model = from_env(TabularMDP(np.array([[[0.5, 0.5], [0.0, 1.0]]]), np.array([1e308, 0.0]), terminal=[1]))
    with pytest.raises(RltabError, match=rf"^{where}: the values passed float64's range .* gamma {gamma:g}\)"):
        solve(model, gamma)
    assert np.isfinite(value_iteration(model, 0.5).values).all()  # 1.33e308: near the edge, and fine
