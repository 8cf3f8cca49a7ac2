"""rltab/MDP-v0: MDPs given as arrays, their one-line errors, action masks in planning and the finite horizon."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from conftest import ROOT, run_here

import rltab  # noqa: F401  (registers rltab/MDP-v0)
from rltab.config import EnvConfig
from rltab.envs import TabularMDP
from rltab.envs.factory import make_model
from rltab.errors import ConfigError, RltabError
from rltab.evaluation import sample_policy
from rltab.model import from_env
from rltab.planning import (
    evaluate_policy_exact,
    finite_horizon,
    finite_horizon_optimum,
    policy_iteration,
    value_iteration,
)
from scripts.make_forest import forest


def random_mdp(seed: int, n_actions: int = 3, n_states: int = 5) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    P = rng.random((n_actions, n_states, n_states)) * (rng.random((n_actions, n_states, n_states)) < 0.6)
    P[:, :, 0] += 1e-3  # no empty row
    return P / P.sum(axis=2, keepdims=True), rng.normal(size=(n_actions, n_states, n_states))


# --- building the env ----------------------------------------------------------------------------------------


def test_inline_lists_and_npz_file_make_the_same_model(tmp_path):
    P, R = forest()
    np.savez(tmp_path / "forest.npz", P=P, R=R, start=np.array([0.5, 0.5, 0.0]), terminal=np.array([2]))
    from_file = from_env(gym.make("rltab/MDP-v0", file=str(tmp_path / "forest.npz")))
    inline = from_env(gym.make("rltab/MDP-v0", P=P.tolist(), R=R.tolist(), start=[0.5, 0.5, 0.0], terminal=[2]))
    flags = from_env(TabularMDP(P, R, terminal=[False, False, True]))
    assert flags.goal.tolist() == [False, False, True]
    assert from_env(TabularMDP(P, R, terminal=[0, 1])).goal.tolist() == [True, True, False]  # indices, not flags
    for model in (from_file, inline):
        assert np.array_equal(model.start, [0.5, 0.5, 0.0])
        assert model.goal.tolist() == [False, False, True]  # terminal states are the goals
        back_P, back_R = model.to_arrays()
        assert np.allclose(back_P[:, :2], P[:, :2]) and np.allclose(back_R[:2], R[:2])
        assert np.allclose(back_P[:, 2], np.eye(3)[2]) and np.allclose(back_R[2], 0)  # terminal: absorbing, 0
        assert model.terminated[model.next_states == 2].all() and not model.terminated[model.next_states != 2].any()


def test_declared_goals_decide_success_and_other_terminal_states_are_failures(tmp_path):
    """A chain 0 - 1 - 2 whose ends both end the episode: 2 pays 1 (the goal), 0 is a trap. Without ``goal`` every
    terminal state counts as success, so a policy walking into the trap would succeed."""
    P = np.array([np.eye(3)[[0, 0, 2]], np.eye(3)[[0, 2, 2]]])  # action 0 steps left, action 1 right (from 1)
    R = np.zeros((2, 3, 3))
    R[1, 1, 2] = 1.0
    np.savez(tmp_path / "chain.npz", P=P, R=R, start=1, terminal=[0, 2], goal=[2])
    declared = from_env(gym.make("rltab/MDP-v0", file=str(tmp_path / "chain.npz")))
    assert declared.goal.tolist() == [False, False, True]
    left, right = np.zeros(3, dtype=np.int64), np.ones(3, dtype=np.int64)
    assert evaluate_policy_exact(declared, left, 10).success == 0.0  # into the trap
    assert evaluate_policy_exact(declared, right, 10).success == 1.0
    every_end = from_env(TabularMDP(P, R, start=1, terminal=[0, 2]))
    assert every_end.goal.tolist() == [True, False, True]
    assert evaluate_policy_exact(every_end, left, 10).success == 1.0
    flags = from_env(TabularMDP(P, R, start=1, terminal=[0, 2], goal=[False, False, True]))
    assert flags.goal.tolist() == [False, False, True]
    starts_there = TabularMDP(P, R, start=1, terminal=[0, 2], goal=[1], time_limit=5)
    for step_by_step in (starts_there, gym.wrappers.TimeLimit(starts_there, 5)):  # the P table's draws and step's
        sampled = sample_policy(step_by_step, right, starts_there.goal_states, 20, rng_seed=0)
        assert sampled.success_rate == 0.0  # starting in a goal is no success, exactly as in the exact figures
    assert evaluate_policy_exact(from_env(starts_there), right, 5).success == 0.0
    odd = TabularMDP(P, R, start=1, terminal=[0, 2])
    odd.goal_states = np.ones(2, dtype=bool)  # any env may declare its goals; this one miscounts its states
    with pytest.raises(RltabError, match=r"goal_states has shape \(2,\); expected \(S,\) = \(3,\) booleans"):
        from_env(odd)


def test_to_arrays_round_trips_every_reward_shape():
    P, R3 = random_mdp(0)
    expected = np.einsum("asn,asn->sa", P, R3)
    for R, want in ((R3, expected), (R3[0, :, 0], np.repeat(R3[0, :, :1], 3, axis=1)), (expected, expected)):
        model = from_env(TabularMDP(P, R))
        back_P, back_R = model.to_arrays()
        assert np.allclose(back_P, P, atol=1e-15) and np.allclose(back_R, want)
        assert model.start.tolist() == [1.0, 0, 0, 0, 0] and model.time_limit is None


def test_step_and_time_limit():
    P, R = forest()
    env = TabularMDP(P, R, time_limit=4)
    assert from_env(env).time_limit == 4
    state, info = env.reset(seed=0)
    assert state == 0 and info == {"prob": 1.0}
    steps = [env.step(0) for _ in range(4)]
    assert [s[3] for s in steps] == [False, False, False, True]  # truncated after time_limit steps
    assert all(s[1] == R[s_prev, 0] for s, s_prev in zip(steps, [0] + [x[0] for x in steps[:-1]], strict=True))
    assert env.step(1)[0] == 0  # cutting resets the forest


BAD_ARRAYS = {
    "row-sum": (dict(P=[[[0.5, 0.4], [0, 1]]], R=[0, 1]), "P row P[0, 0] sums to 0.9, not 1"),
    "negative": (dict(P=[[[1, 0], [1.5, -0.5]]], R=[0, 1]), "P has a negative probability at P[0, 1, 1]: -0.5"),
    "nan-P": (dict(P=[[[1, 0], [np.nan, 1]]], R=[0, 1]), "P has a non-finite value at P[0, 1, 0]: nan"),
    "nan-R": (dict(P=[[[1, 0], [0, 1]]], R=[[0], [np.inf]]), "R has a non-finite value at R[1, 0]: inf"),
    "P-shape": (dict(P=[[1, 0], [0, 1]], R=[0, 1]), "P has shape (2, 2); expected (A, S, S) with A, S >= 1"),
    "P-ragged": (dict(P=[[[1, 0], [1]]], R=[0, 1]), "P must be a numeric array (nested lists of equal length)"),
    "R-shape": (
        dict(P=[[[1, 0], [0, 1]]], R=[0, 1, 2]),
        "R has shape (3,); expected (S,) = (2,), (S, A) = (2, 1) or (A, S, S) = (1, 2, 2)",
    ),
    "start-sum": (dict(P=[[[1, 0], [0, 1]]], R=[0, 1], start=[0.5, 0.6]), "start sums to 1.1, not 1"),
    "start-state": (dict(P=[[[1, 0], [0, 1]]], R=[0, 1], start=2), "start must be a state in 0..1"),
    "terminal": (dict(P=[[[1, 0], [0, 1]]], R=[0, 1], terminal=[5]), "terminal[0] is 5"),
    "terminal-flags": (
        dict(P=[[[1, 0], [0, 1]]], R=[0, 1], terminal=[True]),
        "terminal as booleans has shape (1,); expected (S,) = (2,)",
    ),
    "mask-shape": (dict(P=[[[1, 0], [0, 1]]], R=[0, 1], mask=[1, 1]), "mask has shape (2,); expected (S, A) = (2, 1)"),
    "mask-empty": (
        dict(P=[[[1, 0], [0, 1]], [[1, 0], [0, 1]]], R=[0, 1], mask=[[1, 0], [0, 0]]),
        "mask allows no action in state 1 (mask[1] is all 0)",
    ),
    "mask-values": (dict(P=[[[1, 0], [0, 1]]], R=[0, 1], mask=[[2], [1]]), "mask[0, 0] is 2"),
    "no-arrays": (dict(), "needs the arrays P (A, S, S) and R, or file: path/to/mdp.npz"),
    "time-limit": (dict(P=[[[1]]], R=[0], time_limit=0), "time_limit must be an integer >= 1, got 0"),
    "goal": (dict(P=[[[1, 0], [0, 1]]], R=[0, 1], terminal=[1], goal=[2]), "goal[0] is 2"),
    "goal-as-0/1": (  # S flags as integers read as indices would make state 0 a goal
        dict(P=[[[1, 0, 0], [0, 1, 0], [0, 0, 1]]], R=[0, 0, 1], terminal=[2], goal=[0, 0, 1]),
        "goal lists state 0 more than once; to give S flags, use true/false",
    ),
}


@pytest.mark.parametrize("name", BAD_ARRAYS)
def test_bad_arrays_are_one_line_naming_the_array_and_first_bad_index(name):
    kwargs, message = BAD_ARRAYS[name]
    with pytest.raises(ConfigError) as info:
        make_model(EnvConfig(id="rltab/MDP-v0", kwargs=kwargs), "mdp.yaml")
    text = str(info.value)
    assert text.startswith("mdp.yaml: env.kwargs: rltab/MDP-v0 rejected its arguments: ")
    assert message in text and "\n" not in text


def test_bad_files_are_one_line(tmp_path):
    np.savez(tmp_path / "extra.npz", P=np.ones((1, 1, 1)), R=np.zeros(1), Q=np.zeros(1))
    np.savez(tmp_path / "no_r.npz", P=np.ones((1, 1, 1)))
    (tmp_path / "junk.npz").write_text("not a zip")
    cases = {
        "missing.npz": "no such file",
        "extra.npz": "unknown arrays ['Q']; allowed: P, R, start, terminal, goal, mask",
        "no_r.npz": "needs arrays 'P' and 'R' (has ['P'])",
        "junk.npz": "not a readable .npz archive",
    }
    for file, message in cases.items():
        with pytest.raises(ConfigError) as info:
            make_model(EnvConfig(id="rltab/MDP-v0", kwargs={"file": str(tmp_path / file)}), "mdp.yaml")
        assert str(info.value).startswith(
            f"mdp.yaml: env.kwargs: rltab/MDP-v0 rejected its arguments: file '{tmp_path}"
        )
        assert message in str(info.value) and "\n" not in str(info.value)
    with pytest.raises(ConfigError) as info:  # a config run from elsewhere: say where the path was looked for
        make_model(EnvConfig(id="rltab/MDP-v0", kwargs={"file": "configs/nope.npz"}), "mdp.yaml")
    assert str(info.value).endswith(
        f"file 'configs/nope.npz': no such file (a relative path is read from the current directory, {Path.cwd()})"
    )
    with pytest.raises(ConfigError, match="give either file or the arrays P and R, not both"):
        make_model(EnvConfig(id="rltab/MDP-v0", kwargs={"file": "x.npz", "P": [[[1]]], "R": [0]}), "mdp.yaml")
    np.savez(tmp_path / "goal.npz", P=np.ones((1, 1, 1)), R=np.zeros(1), terminal=[0], goal=[0])
    with pytest.raises(ConfigError, match=r"give goal either in .*goal.npz or inline, not both"):  # not one ignored
        make_model(EnvConfig(id="rltab/MDP-v0", kwargs={"file": str(tmp_path / "goal.npz"), "goal": []}), "m.yaml")


# --- action masks ------------------------------------------------------------------------------------------


def maximisation_bias_mdp(mask: bool) -> TabularMDP:
    """Sutton & Barto's Example 6.7 with 10 actions in B: A (0) has 2 actions, B (1) has 10, 2 is terminal.

    In A, action 0 (right) ends with 0; action 1 (left) goes to B, where every action ends with mean -0.1
    (here deterministic). Unmasked, B's extra actions 2..9 in A and the padding in B would pay +1 and change
    the answer; the mask must make planning ignore them.
    """
    n_actions = 10
    P = np.zeros((n_actions, 3, 3))
    R = np.zeros((3, n_actions))
    P[:, 2, 2] = 1
    P[0, 0, 2] = 1  # right: terminal
    P[1:, 0, 1] = 1  # left (and the padding): to B
    R[0, 2:] = 1.0  # the padding in A would pay
    P[:, 1, 2] = 1
    R[1, :] = -0.1
    allowed = np.zeros((3, n_actions), dtype=int)
    allowed[0, :2] = 1
    allowed[1, :] = 1
    allowed[2, 0] = 1
    return TabularMDP(P, R, terminal=[2], mask=allowed if mask else None, time_limit=5)


def test_planning_respects_the_mask():
    masked, free = from_env(maximisation_bias_mdp(True)), from_env(maximisation_bias_mdp(False))
    assert masked.mask[0].tolist() == [True, True] + [False] * 8
    for solve in (lambda m: value_iteration(m, 1.0, 1e-12), lambda m: policy_iteration(m, 0.9)):
        with_mask, without = solve(masked), solve(free)
        assert with_mask.policy[0] == 0 and with_mask.values[0] == pytest.approx(0.0)
        assert without.policy[0] == 2 and without.values[0] > 0.5  # the padding wins when it is allowed
    assert finite_horizon_optimum(masked, 5).expected_return == pytest.approx(0.0)
    assert finite_horizon_optimum(free, 5).expected_return == pytest.approx(1.0 - 0.1)
    assert finite_horizon(masked, 1.0, 3).policy[:, 0].tolist() == [0, 0, 0]
    # a masked action is a no-op in the env: the state stays and nothing is paid
    env = maximisation_bias_mdp(True)
    env.reset(seed=0)
    assert env.step(5)[:3] == (0, 0.0, False)
    assert env.step(1)[4]["action_mask"].tolist() == [1] * 10


def test_taxi_mask_on_request_leaves_taxis_optimum_unchanged():
    env = gym.make("Taxi-v4")
    plain, masked = from_env(env), from_env(env, action_mask="info")
    assert plain.mask is None and masked.mask.shape == (500, 6)
    state, info = env.reset(seed=3)
    assert masked.mask[state].tolist() == info["action_mask"].astype(bool).tolist()
    a, b = value_iteration(plain, 0.9, 1e-10), value_iteration(masked, 0.9, 1e-10)
    assert np.allclose(a.values, b.values)  # a no-op is never better than a move in Taxi
    assert masked.mask[np.arange(500), b.policy].all()


# --- the finite horizon ------------------------------------------------------------------------------------


def backward_induction(P, R, gamma, horizon, mask=None, terminal=()):
    """Plain-Python backward induction: V[t][s] = max over allowed a of sum_s' P (R + gamma V[t+1][s'])."""
    n_actions, n_states, _ = P.shape
    V = [[0.0] * n_states for _ in range(horizon + 1)]
    policy = [[0] * n_states for _ in range(horizon)]
    for t in reversed(range(horizon)):
        for s in range(n_states):
            if s in terminal:
                continue
            best, best_a = -float("inf"), 0
            for a in range(n_actions):
                if mask is not None and not mask[s][a]:
                    continue
                q = sum(
                    P[a, s, n] * (R[a, s, n] + (0.0 if n in terminal else gamma * V[t + 1][n])) for n in range(n_states)
                )
                if q > best + 1e-12:
                    best, best_a = q, a
            V[t][s], policy[t][s] = best, best_a
    return np.array(V), np.array(policy)


CASES = list(itertools.product([0, 1], [0.9, 1.0], [0, 1], [0, 1]))  # a list: pytest refuses a one-pass iterator


@pytest.mark.parametrize(("seed", "gamma", "masked", "terminal"), CASES)
def test_finite_horizon_matches_backward_induction(seed, gamma, masked, terminal):
    P, R = random_mdp(seed)
    mask = (np.random.default_rng(seed + 10).random((5, 3)) < 0.6) | (np.arange(3) == seed % 3) if masked else None
    ends = [4] if terminal else []
    model = from_env(TabularMDP(P, R, mask=mask, terminal=ends))
    solution = finite_horizon(model, gamma, 6)
    values, policy = backward_induction(P, R, gamma, 6, mask, set(ends))
    assert np.allclose(solution.values, values, atol=1e-12)
    live = [s for s in range(5) if s not in ends]
    assert np.array_equal(solution.policy[:, live], policy[:, live])
    if gamma == 1.0:  # undiscounted, from the start state: the optimum the evaluation lines report
        assert solution.values[0][0] == pytest.approx(finite_horizon_optimum(model, 6).expected_return)


def test_forest_is_pymdptoolbox_example():
    """The values pymdptoolbox's documentation prints for PolicyIteration(P, R, 0.9) and FiniteHorizon(.., 3)."""
    model = from_env(TabularMDP(*forest()))
    solution = policy_iteration(model, 0.9)
    assert np.allclose(solution.values, [26.244, 29.484, 33.484]) and solution.policy.tolist() == [0, 0, 0]
    fh = finite_horizon(model, 0.9, 3)
    assert np.allclose(fh.values.T, [[2.6973, 0.81, 0, 0], [5.9373, 3.24, 1, 0], [9.9373, 7.24, 4, 0]])
    assert fh.policy.T.tolist() == [[0, 0, 0], [0, 0, 1], [0, 0, 0]]
    # undiscounted, always waiting: the forest is old enough to pay 4 in the third year with probability 0.9 ** 2
    assert evaluate_policy_exact(model, solution.policy, 3).expected_return == pytest.approx(0.81 * 4)


# --- through the command line ------------------------------------------------------------------------------


def test_rltab_solve_on_the_forest_config(tmp_path):
    result = run_here("solve", "configs/forest.yaml", "--no-rerun", "--out", str(tmp_path / "run"))
    assert result.returncode == 0, result.stderr
    assert result.stdout.splitlines()[:6] == [
        "=== Forest management ===",
        "Optimal policy:",
        "wait wait wait",
        "",
        "Value function: [26.24, 29.48, 33.48]",
        "Iterations: 1",
    ]
    assert "  t =   2  V = [0.00, 1.00, 4.00]  actions: wait cut wait" in result.stdout
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert np.allclose(summary["values"], [26.244, 29.484, 33.484], atol=1e-12)
    assert np.allclose(summary["finite_horizon"]["values"][0], [2.6973, 5.9373, 9.9373])
    assert summary["finite_horizon"]["policy"][2] == [0, 1, 0]
    P, R = forest()
    with np.load(ROOT / "configs" / "forest.npz") as shipped:  # the shipped file is what the script writes
        assert np.array_equal(shipped["P"], P) and np.array_equal(shipped["R"], R)


def test_rltab_solve_on_bad_inline_arrays_is_one_line(tmp_path):
    config = tmp_path / "mdp.yaml"
    config.write_text("env:\n  id: rltab/MDP-v0\n  kwargs:\n    P: [[[0.5, 0.6], [0, 1]]]\n    R: [0, 1]\n")
    result = run_here("solve", str(config), "--out", str(tmp_path / "run"))
    assert result.returncode == 2 and result.stdout == "" and not (tmp_path / "run").exists()
    assert result.stderr == (
        f"rltab: error: {config}: env.kwargs: rltab/MDP-v0 rejected its arguments: P row P[0, 0] sums to 1.1, not 1\n"
    )


def test_training_where_episodes_never_end_is_refused(tmp_path):
    """The forest MDP has no terminal state and no time limit: a training episode would run for ever."""
    out = tmp_path / "run"
    result = run_here("train", "configs/forest.yaml", "--set", "train.episodes=5", "--out", str(out), "--no-rerun")
    assert result.returncode == 2 and not out.exists()
    (line,) = result.stderr.splitlines()
    assert "env.max_episode_steps" in line and "would never end" in line
    limited = run_here(
        "train", "configs/forest.yaml", "--set", "train.episodes=5", "--set", "env.max_episode_steps=20",
        "--set", "eval.every=5", "--out", str(out), "--no-rerun", "--quiet",
    )  # fmt: skip
    assert limited.returncode == 0, limited.stderr
    assert json.loads((out / "summary.json").read_text())["episodes"] == 5


# --- episodes that could never end ------------------------------------------------------------------------
TRAP_P = [
    [[0, 1, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
    [[0, 0, 1, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]],
]


@pytest.mark.parametrize(
    ("kwargs", "stuck"),
    [
        ({}, [1]),  # action 0 from the start leads into state 1, which only loops
        ({"start": [0, 0, 1, 0]}, []),  # starting in 2, the trap is never reached
        ({"mask": [[0, 1], [1, 1], [1, 1], [1, 1]]}, []),  # the start may not take the action into it
        ({"time_limit": 50}, None),  # a time limit ends every episode: nothing to refuse
    ],
)
def test_a_state_the_start_reaches_and_no_policy_leaves_is_refused_without_a_time_limit(tmp_path, kwargs, stuck):
    """Training there ran for ever (10 billion steps in ten minutes): epsilon-greedy walks in sooner or later."""
    from rltab.envs.factory import check_episodes_end, stuck_states

    env = TabularMDP(np.array(TRAP_P, dtype=float), np.zeros(4), terminal=[2, 3], **kwargs)
    model = from_env(env)
    if stuck is None:
        check_episodes_end(model, "trap.yaml")
        return
    assert np.flatnonzero(stuck_states(model)).tolist() == stuck
    if stuck:
        with pytest.raises(ConfigError) as info:
            check_episodes_end(model, "trap.yaml")
        assert str(info.value) == (
            "trap.yaml: env.max_episode_steps: TabularMDP has no time limit, and no actions lead to the end of an "
            "episode from state 1, which the start can reach (1 such state(s)), so a training episode that gets "
            "there would never end; give env.max_episode_steps"
        )
    else:
        check_episodes_end(model, "trap.yaml")


def test_rltab_train_refuses_a_trap_with_one_line_and_no_run_dir(tmp_path):
    config = tmp_path / "trap.yaml"
    config.write_text(
        f"env: {{id: rltab/MDP-v0, kwargs: {{P: {TRAP_P}, R: [0, 0, 0, 0], terminal: [2, 3]}}}}\n"
        "train: {episodes: 200}\n",
        encoding="utf-8",
    )
    result = run_here("train", str(config), "--out", str(tmp_path / "run"))
    assert (
        result.returncode == 2 and result.stderr.count("\n") == 1 and "from state 1, which the start" in result.stderr
    )
    assert not (tmp_path / "run").exists()


def test_a_loop_whose_probabilities_fall_short_of_1_by_rounding_is_still_a_trap():
    """Rows are accepted within 1e-9 of 1; the missing 1e-10 is not a way out of the loop."""
    from rltab.envs.factory import stuck_states

    third = 0.3333333333
    P = np.array([[[0, third, third, third, 0], [0, third, third, third, 0], [0, third, third, third, 0],
                   [0, third, third, third, 0], [0, 0, 0, 0, 1]], [[0] * 4 + [1]] + [[0, third, third, third, 0]] * 3
                  + [[0, 0, 0, 0, 1]]])  # fmt: skip
    model = from_env(TabularMDP(P, np.zeros(5), terminal=[4]))
    assert np.flatnonzero(stuck_states(model)).tolist() == [1, 2, 3]
