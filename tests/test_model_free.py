"""Training without a transition model, end to end: a user's plain grid (Tuple observations, no P table),
Blackjack's reference policy, the state cap, the recording's heat maps and rltab eval on such a run."""

from __future__ import annotations

import functools
import itertools
import json
import sys

import gymnasium as gym
import numpy as np
import pytest
from conftest import ROOT, run_here
from test_cli_solve import run_rltab
from test_recording import depth_values, entities, rows, tensor, verify

from rltab.algos import load_model
from rltab.envs import blackjack
from rltab.evaluation import report, sample_policy
from rltab.spaces import RadixIndex, make_index
from tests.envs import HIDDEN_CHAIN_ID, PLAIN_GRID_ID

GRID_RUN = ["--set", "train.episodes=300", "--set", "eval.every=150", "--set", "eval.final_episodes=300"]
UNAVAILABLE = f"not available: {PLAIN_GRID_ID} has no transition model"


@pytest.fixture(scope="module")
def grid_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("model_free") / "run"
    # A real process: the env comes from env.import (tests.envs, already imported in this one).
    result = run_rltab("train", "configs/plain_grid.yaml", *GRID_RUN, "--out", str(out))
    assert result.returncode == 0, result.stderr
    return result, out


def test_the_report_says_what_is_not_available(grid_run):
    result, out = grid_run
    lines = result.stdout.splitlines()
    assert lines[:2] == ["=== Q-Learning on a plain gymnasium grid ===", "States: 25, Actions: 4"]
    assert "  Episode   150: success = " in result.stdout and ", return = " in result.stdout
    assert [line for line in lines if UNAVAILABLE in line] == [
        f"  learned policy     {UNAVAILABLE}",
        f"  value iteration    {UNAVAILABLE}",
        f"  best possible      {UNAVAILABLE}",
    ]
    grid = lines[lines.index("Learned policy:") + 1 : lines.index("Learned policy:") + 7]
    assert grid[0].split() == ["0", "1", "2", "3", "4"] and grid[5].split()[0] == "4"
    assert grid[5].split()[-1] == "·"  # the goal: never acted in
    assert "python engine" in result.stdout


def test_the_summary_holds_nulls_and_the_reason(grid_run):
    _, out = grid_run
    summary = json.loads((out / "summary.json").read_text())
    for key in ("exact_success_rate", "baseline_success_rate", "optimal_success_rate", "exact_return"):
        assert summary[key] is None
    assert summary["exact_unavailable"] == f"{PLAIN_GRID_ID} has no transition model"
    assert summary["model"] == str(out / "model.zip") and summary["state_index"] == "radix"
    assert summary["success_rate"] > 0.9 and 4 <= summary["mean_length"] < 15  # 8 moves, fewer with the wind
    assert 8 <= summary["states_seen"] <= 24


def test_the_saved_model_keeps_its_index_and_its_run_evaluates(grid_run):
    _, out = grid_run
    model = load_model(out / "model.zip")
    assert isinstance(model.state_index, RadixIndex) and model.state_index.sizes == (5, 5)
    summary = json.loads((out / "summary.json").read_text())
    assert model.greedy_policy().tolist() == summary["policy"]
    refused = run_here("eval", str(out), "--episodes", "200")  # its env.import runs code: only when trusted
    assert refused.returncode == 2 and "env.import: names the module 'tests.envs'" in refused.stderr
    result = run_here("eval", str(out), "--episodes", "200", "--allow-import")
    assert result.returncode == 0, result.stderr
    assert "Sampled success rate (200 episodes): " in result.stdout
    assert f"Exact success and return: {UNAVAILABLE}" in result.stdout


def test_a_bare_model_file_of_a_users_env_names_the_module_that_registers_it(grid_run, monkeypatch):
    """A fresh process has no such id: the model's entry point says which module registers it, imported only
    with --allow-import (the run directory's config.yaml says so through env.import)."""
    _, out = grid_run
    monkeypatch.delitem(gym.registry, PLAIN_GRID_ID)  # as in a process that never imported tests.envs
    refused = run_here("eval", str(out / "model.zip"), "--episodes", "20")
    assert refused.returncode == 2 and refused.stderr == (
        f"rltab: error: {out / 'model.zip'}: env.import: names the module 'tests.envs.plain_grid' to import; rltab "
        "imports no module named by a run or model file unless you pass --allow-import (only for files you trust)\n"
    )
    result = run_rltab("eval", str(out / "model.zip"), "--episodes", "20", "--allow-import")
    assert result.returncode == 0, result.stderr
    assert "Sampled success rate (20 episodes): " in result.stdout


def test_plot_draws_the_sampled_success_of_a_run_without_a_model(grid_run, tmp_path):
    """Its successes are sampled (no exact ones): plot took the env for one without goals and drew returns."""
    _, out = grid_run
    result = run_here("plot", str(out), "--metric", "success", "--out", str(tmp_path / "p.png"))
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "p.png").stat().st_size > 0


def test_the_recording_has_the_table_and_a_heat_map_over_the_parts(grid_run):
    _, out = grid_run
    path = out / "recording.rrd"
    verify(path)
    assert {"/learned/q_table", "/learned/values", "/learned/max_q", "/curves/episode_return"} <= entities(path)
    assert not any(e.startswith("/optimal/") for e in entities(path))
    final = load_model(out / "model.zip").q_table
    last_map = rows(path, "/learned/max_q", "DepthImage:buffer", "episode")[-1][1]
    assert np.allclose(depth_values(last_map).reshape(5, 5), final.max(axis=1).reshape(5, 5))
    last_table = rows(path, "/learned/q_table", "Tensor:data", "episode")[-1][1]
    assert np.allclose(tensor(last_table), final)


def test_compiled_engine_is_refused_in_one_line(tmp_path):
    result = run_here("train", "configs/plain_grid.yaml", "--set", "algo.engine=compiled", "--out", str(tmp_path / "r"))
    assert result.returncode == 2 and not (tmp_path / "r").exists()
    assert result.stderr == (
        "rltab: error: configs/plain_grid.yaml: algo.engine: engine 'compiled' cannot be used: "
        f"{PLAIN_GRID_ID} has no transition model to simulate; use python or auto (--set algo.engine=compiled)\n"
    )


def test_the_state_cap_saves_the_run_and_exits_2(tmp_path):
    config = tmp_path / "cartpole.yaml"
    config.write_text("env: {id: CartPole-v1}\nalgo: {max_states: 50}\ntrain: {episodes: 100}\n")
    result = run_here("train", str(config), "--no-rerun", "--out", str(tmp_path / "run"))
    assert result.returncode == 2
    warning, error = result.stderr.splitlines()  # CartPole's observations are floats: said once, up front
    assert warning == (
        f"rltab: warning: {config}: CartPole-v1 observes real numbers (a float Box): each distinct observation is "
        "its own state, so little of what is learned carries over; discretise them first (an ObservationWrapper)"
    )
    assert error.startswith(f"rltab: error: {config}: algo.max_states: more than algo.max_states = 50 distinct")
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["stopped"].startswith("more than algo.max_states = 50") and summary["states_seen"] <= 50
    assert summary["status"] == "stopped"
    assert load_model(tmp_path / "run" / "model.zip").state_index.size == 50


CARDS = {card: (4 if card == 10 else 1) / 13 for card in range(1, 11)}  # an infinite deck, as Blackjack-v1 draws


def total(raw: int, ace: bool) -> int:
    return raw + 10 if ace and raw + 10 <= 21 else raw


@functools.cache
def final_totals(raw: int, ace: bool, stick_at: int) -> tuple[tuple[int, float], ...]:
    """The final total (22 for a bust) of a hand that hits below ``stick_at``: 17 for the dealer, 20 for the
    player's 'stick on 20 or 21'."""
    if raw > 21:
        return ((22, 1.0),)
    if total(raw, ace) >= stick_at:
        return ((total(raw, ace), 1.0),)
    result: dict[int, float] = {}
    for card, p in CARDS.items():
        for final, q in final_totals(raw + card, ace or card == 1, stick_at):
            result[final] = result.get(final, 0.0) + p * q
    return tuple(result.items())


def stick_on_20_value() -> float:
    """The exact expected return of 'stick on 20 or 21' under Sutton & Barto's rules (sab: a natural pays 1)."""
    value = 0.0
    for (a, pa), (b, pb), (c, pc), (d, pd) in itertools.product(CARDS.items(), repeat=4):
        p = pa * pb * pc * pd
        natural, dealer_natural = {a, b} == {1, 10}, {c, d} == {1, 10}
        for mine, q in final_totals(a + b, 1 in (a, b), 20):
            if mine > 21:
                value -= p * q
                continue
            for theirs, r in final_totals(c + d, 1 in (c, d), 17):
                reward = 1.0 if theirs > 21 else float(np.sign(mine - theirs))
                if natural and not dealer_natural:
                    reward = 1.0
                value += p * q * r * reward
    return value


def test_stick_on_20_is_the_books_reference_policy():
    env = gym.make("Blackjack-v1", sab=True)
    index = make_index(env.observation_space, 1000)
    policy = blackjack.stick_on_20(index)
    assert policy[index.index((20, 5, 0))] == blackjack.STICK and policy[index.index((19, 5, 1))] == blackjack.HIT
    result = report(env, None, policy, 20_000, 100, 0, index)
    exact = stick_on_20_value()
    assert -0.40 < exact < -0.30
    assert abs(result.mean_return - exact) < 4 * 0.95 / np.sqrt(20_000)  # 4 standard errors
    grids = blackjack.policy_grids(index, policy)
    assert grids[0].split() == ["Usable", "ace", "No", "usable", "ace"]
    assert grids[2].split() == ["21", *["S"] * 10, "21", *["S"] * 10]
    assert grids[4].split() == ["19", *["H"] * 10, "19", *["H"] * 10]


def test_the_example_config_is_in_configs():
    assert (ROOT / "configs" / "plain_grid.yaml").is_file() and (ROOT / "configs" / "blackjack.yaml").is_file()


def test_without_goals_success_is_a_reward_for_arriving():
    """CartPole's pole falls with the +1 every step gets: no success. FrozenLake's goal pays more than any step."""
    cartpole = gym.make("CartPole-v1")
    index = make_index(cartpole.observation_space, 10_000)
    success, mean_return, length = sample_policy(cartpole, np.zeros(10_000, dtype=int), None, 5, 0, index)
    assert success == 0.0 and mean_return == length > 0  # every step, the last one too, rewarded +1
    lake = gym.make("FrozenLake-v1", is_slippery=False)
    path = np.zeros(16, dtype=int)
    path[[0, 4, 9]], path[[8, 13, 14]] = 1, 2  # down, down, right, down, right, right
    assert sample_policy(lake, path, None, 5, 0) == (1.0, 1.0, 6.0)


def test_a_discrete_env_without_a_model_trains_and_evaluates(tmp_path):
    """Its states are the rows themselves (no index): eval refused the run, and the summary said nothing of
    the rows."""
    config = tmp_path / "chain.yaml"
    config.write_text(
        f"env: {{id: {HIDDEN_CHAIN_ID}, import: [tests.envs]}}\ntrain: {{episodes: 300}}\n"
        "eval: {every: 300, final_episodes: 50}\n",
        encoding="utf-8",
    )
    out = tmp_path / "run"
    trained = run_here("train", str(config), "--out", str(out), "--no-rerun", cwd=ROOT)
    assert trained.returncode == 0, trained.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["exact_unavailable"] == f"{HIDDEN_CHAIN_ID} has no transition model"
    assert summary["state_index"] == "discrete" and 2 <= summary["states_seen"] <= 5  # the goal is never acted in
    evaluated = run_here("eval", str(out), "--episodes", "20", "--allow-import", cwd=ROOT)
    assert evaluated.returncode == 0, evaluated.stderr
    assert "Sampled mean return (20 episodes): " in evaluated.stdout and "not available" in evaluated.stdout


def test_a_policy_over_discrete_states_from_a_start_prints_as_one_line():
    from gymnasium import spaces

    from rltab.runner.train import _policy_lines
    from rltab.spaces import DiscreteIndex

    class Stub:  # the learner's table, as _policy_lines reads it
        q_tables = np.zeros((1, 3, 2))

    env = gym.make("FrozenLake-v1")  # any env: the labels come from its action count alone
    lines = _policy_lines(None, Stub(), np.array([1, 0, 1]), DiscreteIndex(spaces.Discrete(3, start=10)), env)
    assert lines == ["  1 0 1"]  # it said "(3 states seen, not a map ...)"


def test_a_model_of_an_env_no_module_registers_evaluates_from_its_entry_point(tmp_path, monkeypatch, request):
    """Registered by the training script itself (or a sibling module): importing the entry point's module does
    not register the id, so eval registers it from the entry point, once the user trusts the file."""
    from rltab import QLearning

    (tmp_path / "unregistered_lake.py").write_text(
        "from gymnasium.envs.toy_text.frozen_lake import FrozenLakeEnv\n\n\nclass Lake(FrozenLakeEnv):\n    pass\n"
    )
    monkeypatch.syspath_prepend(tmp_path)
    request.addfinalizer(lambda: sys.modules.pop("unregistered_lake", None))
    gym.register("rltab-test/UnregisteredLake-v0", entry_point="unregistered_lake:Lake", max_episode_steps=100)
    try:
        QLearning("TabularPolicy", gym.make("rltab-test/UnregisteredLake-v0"), seed=0).save(tmp_path / "m.zip")
    finally:
        del gym.registry["rltab-test/UnregisteredLake-v0"]
    refused = run_here("eval", str(tmp_path / "m.zip"), "--episodes", "5")
    assert refused.returncode == 2 and "names the module 'unregistered_lake'" in refused.stderr
    request.addfinalizer(lambda: gym.registry.pop("rltab-test/UnregisteredLake-v0", None))
    result = run_here("eval", str(tmp_path / "m.zip"), "--episodes", "5", "--allow-import")
    assert result.returncode == 0, result.stderr
    assert "Exact success within 100 steps: " in result.stdout
