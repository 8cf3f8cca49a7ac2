"""Envs from user code: ``env.import``, ``module:Env-v0`` ids, an env without a model, and the opt-in of an env
whose ``step`` follows its own ``P`` table (checked here by sampling)."""

from __future__ import annotations

import json
import sys

import gymnasium as gym
import numpy as np
import pytest
from conftest import run_here
from test_cli_solve import run_rltab

import rltab  # noqa: F401
from rltab.config import EnvConfig
from rltab.engine.compiled import why_not_simulable
from rltab.envs.factory import import_env_modules, make_env
from rltab.errors import ConfigError, EnvContractError
from rltab.evaluation import sample_policy
from rltab.model import follows_p_table, from_env
from rltab.planning import evaluate_policy_exact, finite_horizon_optimum
from tests.envs import BROKEN_ID, PLAIN_GRID_ID, SLIPPERY_CHAIN_ID
from tests.envs.chain import SlipperyChain

CHAIN_CONFIG = f"""\
name: Slippery chain
env:
  id: {SLIPPERY_CHAIN_ID}
  import: [tests.envs]
algo: {{gamma: 0.95, exploration: {{initial: 1.0, final: 0.05, decay: 0.99}}}}
train: {{episodes: 400}}
"""


def step_matches_p_table(env: gym.Env, samples: int = 4000, sigmas: float = 5.0) -> bool:
    """Step every (state, action) ``samples`` times from that state; compare next-state, reward and termination
    frequencies with the P table, within ``sigmas`` binomial standard deviations."""
    base = env.unwrapped
    for s, row in base.P.items():
        for a, outcomes in row.items():
            counts: dict[tuple[int, float, bool], int] = {}
            for _ in range(samples):
                base.s = s
                nxt, reward, terminated, _, _ = base.step(a)
                key = (int(nxt), float(reward), bool(terminated))
                counts[key] = counts.get(key, 0) + 1
            expected: dict[tuple[int, float, bool], float] = {}
            for p, nxt, reward, terminated in outcomes:
                key = (int(nxt), float(reward), bool(terminated))
                expected[key] = expected.get(key, 0.0) + p
            if set(counts) - set(expected):
                return False
            for key, p in expected.items():
                sd = np.sqrt(samples * p * (1 - p)) + 1e-9
                if abs(counts.get(key, 0) - samples * p) > sigmas * sd + 0.5:
                    return False
    return True


class WrongSlip(SlipperyChain):
    """Claims to follow its table, but slips twice as often as the table says."""

    def step(self, action: int):
        if self.np_random.random() < self.slip:
            action = 1 - int(action)
        return super().step(action)


def test_the_opt_in_env_steps_as_its_p_table_says():
    env = SlipperyChain(slip=0.2)
    env.reset(seed=0)
    assert follows_p_table(env) and step_matches_p_table(env)
    wrong = WrongSlip(slip=0.2)
    wrong.reset(seed=0)
    assert not step_matches_p_table(wrong)  # the check catches an env whose claim is false


def test_sampled_success_that_chance_cannot_explain_warns_that_step_does_not_follow_p():
    """A false follows_p_table claim: training printed sampled and exact figures far apart without a word."""
    import warnings

    from rltab.evaluation import report

    right = np.ones(6, dtype=np.int64)  # always right: success about 0.998 within 40 steps at slip 0.3
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        honest = report(gym.wrappers.TimeLimit(SlipperyChain(slip=0.3), 40), from_env(SlipperyChain(slip=0.3)),
                        right, 1000, 40, 0)  # fmt: skip
    assert abs(honest.success_rate - honest.exact_success_rate) < 0.01
    liar = WrongSlip(slip=0.3)
    with pytest.warns(UserWarning, match=r"^WrongSlip: 9\d\d of 1000 sampled episodes succeeded, where its model"):
        report(gym.wrappers.TimeLimit(liar, 40), from_env(liar), right, 1000, 40, 0)


def test_the_opt_in_lets_the_compiled_engine_and_exact_evaluation_in():
    from rltab import QLearning

    env = gym.make(SLIPPERY_CHAIN_ID)
    assert why_not_simulable([env]) is None
    model = QLearning("TabularPolicy", env, engine="compiled", gamma=0.95, seed=0)
    model.learn(20_000)
    assert model.engine_used == "compiled"
    policy = model.greedy_policy()
    assert policy[:-1].tolist() == [1] * 5  # always right
    exact = evaluate_policy_exact(model.tabular_model, policy)
    assert exact.success == pytest.approx(finite_horizon_optimum(model.tabular_model).success)

    class Unclaimed(SlipperyChain):
        follows_p_table = False

    assert why_not_simulable([Unclaimed()]) == "Unclaimed is not known to follow its P table (see follows_p_table)"


def test_sweep_runs_on_the_opt_in_env(tmp_path):
    (tmp_path / "chain.yaml").write_text(CHAIN_CONFIG)
    result = run_rltab(  # a real process, which imports the config's env.import itself
        "sweep", str(tmp_path / "chain.yaml"), "--seeds", "4", "--workers", "1", "--out", str(tmp_path / "s")
    )
    assert result.returncode == 0, result.stderr
    summary = json.loads((tmp_path / "s" / "summary.json").read_text())
    (point,) = summary["points"]
    assert summary["env_id"] == SLIPPERY_CHAIN_ID and point["engine"] == "compiled" and len(point["seeds"]) == 4
    assert point["metrics"]["exact_success"]["mean"] == pytest.approx(point["optimal_success_rate"])
    assert point["metrics"]["optimal_policy"]["mean"] == 1.0  # every seed optimal in every state it reaches


@pytest.mark.parametrize("kwargs", ["", "  kwargs: {size: 3}\n"])  # the kwargs are not to blame
def test_solve_on_an_env_without_a_model_is_one_line(tmp_path, kwargs):
    (tmp_path / "grid.yaml").write_text(f"env:\n  id: {PLAIN_GRID_ID}\n  import: [tests.envs]\n{kwargs}")
    result = run_here("solve", str(tmp_path / "grid.yaml"), "--out", str(tmp_path / "run"))
    assert result.returncode == 2
    assert result.stderr == (
        f"rltab: error: {tmp_path / 'grid.yaml'}: env.id: {PLAIN_GRID_ID} has no transition model "
        "(no table unwrapped.P)\n"
    )
    assert not (tmp_path / "run").exists()


def test_import_errors_are_one_line_on_the_key(tmp_path):
    (tmp_path / "bad.yaml").write_text("env:\n  id: FrozenLake-v1\n  import: [no_such_package.envs]\n")
    result = run_here("solve", str(tmp_path / "bad.yaml"), "--out", str(tmp_path / "run"))
    assert result.returncode == 2 and not (tmp_path / "run").exists()
    assert result.stderr == (
        f"rltab: error: {tmp_path / 'bad.yaml'}: env.import: cannot import 'no_such_package.envs': "
        "No module named 'no_such_package'\n"
    )
    with pytest.raises(ConfigError, match=r"^x.yaml: env.import: got \['1x'\]; '1x' is not a module name"):
        from rltab.config import validate

        validate({"env": {"id": "FrozenLake-v1", "import": ["1x"]}}, "x.yaml")


def test_a_missing_env_package_names_the_extra_that_installs_it(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "minigrid", None)  # what Python sees when minigrid is not installed
    result = run_here("train", "configs/minigrid_empty.yaml", "--out", str(tmp_path / "run"))
    assert result.returncode == 2 and not (tmp_path / "run").exists()
    assert result.stderr.count("\n") == 1, result.stderr
    assert "env.import: cannot import 'minigrid'" in result.stderr
    assert "install it with pip install" in result.stderr and "[envs]" in result.stderr
    monkeypatch.delitem(sys.modules, "minigrid")
    pytest.importorskip("minigrid")  # installed: a missing part of it is no reason to install it again
    (tmp_path / "part.yaml").write_text("env:\n  id: FrozenLake-v1\n  import: [minigrid.no_such_part]\n")
    result = run_here("solve", str(tmp_path / "part.yaml"), "--out", str(tmp_path / "run"))
    assert result.returncode == 2 and "No module named 'minigrid.no_such_part'" in result.stderr
    assert "install" not in result.stderr


def test_module_ids_and_the_working_directory(tmp_path, monkeypatch):
    env = make_env(EnvConfig(id=f"tests.envs:{PLAIN_GRID_ID}"), "x.yaml", check=False)
    assert env.reset(seed=0)[0] == (0, 0)
    (tmp_path / "my_envs_here.py").write_text(
        "from gymnasium.envs.registration import register\n"
        "register(id='MyHere-v0', entry_point='tests.envs.chain:SlipperyChain')\n"
    )
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", str(tmp_path))])
    import_env_modules(["my_envs_here"], "x.yaml", "env.import", trusted=True)  # found in the working directory
    assert from_env(gym.make("MyHere-v0")).n_states == 6


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"n": "6"}, "env.kwargs.n: got '6'; allowed: a number"),
        ({"slip": False}, "env.kwargs.slip: got False; allowed: a number"),
        ({"length": 6}, "env.kwargs.length: rltab_examples/SlipperyChain-v0 takes no such keyword; allowed: n, slip"),
    ],
)
def test_kwargs_are_checked_against_the_constructor_of_a_user_env(kwargs, message):
    with pytest.raises(ConfigError) as caught:
        make_env(EnvConfig(id=SLIPPERY_CHAIN_ID, kwargs=kwargs), "exp.yaml")
    assert str(caught.value) == f"exp.yaml: {message}"


def test_a_keyword_for_an_env_that_takes_none_says_so(monkeypatch):
    class Fixed(gym.Env):
        observation_space, action_space = gym.spaces.Discrete(2), gym.spaces.Discrete(2)

        def __init__(self) -> None:
            pass

    monkeypatch.setitem(
        gym.registry, "rltab-test/Fixed-v0", gym.envs.registration.EnvSpec("rltab-test/Fixed-v0", Fixed)
    )
    with pytest.raises(ConfigError) as caught:
        make_env(EnvConfig(id="rltab-test/Fixed-v0", kwargs={"size": 3}), "exp.yaml")
    assert str(caught.value) == (
        "exp.yaml: env.kwargs.size: rltab-test/Fixed-v0 takes no such keyword; it takes no keyword arguments"
    )  # not "allowed: " and nothing


def test_a_whole_number_for_an_integer_keyword_arrives_as_an_integer():
    env = make_env(EnvConfig(id=SLIPPERY_CHAIN_ID, kwargs={"n": 4.0, "slip": 0}), "exp.yaml")
    assert type(env.unwrapped.n) is int and env.unwrapped.n == 4 and env.unwrapped.slip == 0.0


def test_a_fraction_for_an_integer_default_is_left_to_the_env():
    """MountainCar's ``goal_velocity`` defaults to 0, an int, and takes 0.05: a default's type is only a hint."""
    env = make_env(EnvConfig(id="MountainCar-v0", kwargs={"goal_velocity": 0.05}), "exp.yaml", check=False)
    assert env.unwrapped.goal_velocity == 0.05


def test_a_render_mode_is_dropped_before_the_keywords_are_checked():
    with pytest.warns(UserWarning, match="render_mode 'human' is ignored"):
        env = make_env(EnvConfig(id=SLIPPERY_CHAIN_ID, kwargs={"render_mode": "human"}), "exp.yaml")
    assert env.unwrapped.n == 6  # SlipperyChain takes no render_mode: it was dropped, not passed


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"observation": 7}, "returned observation 7, outside its observation space Discrete(3)"),
        ({"observation": -1}, "returned observation -1, outside"),  # it used to train the last state's row
        ({"observation": 1, "reward": float("nan")}, "returned a reward of nan; rewards must be finite numbers"),
    ],
)
def test_an_env_that_breaks_its_spaces_stops_training_with_a_named_error(kwargs, message):
    model = rltab.QLearning("TabularPolicy", gym.make(BROKEN_ID, **kwargs), seed=0, engine="python")
    with pytest.raises(EnvContractError, match=f"^{BROKEN_ID} {message}".replace("(", r"\(").replace(")", r"\)")):
        model.learn(1000)
    env = gym.make(BROKEN_ID, after=3, **kwargs)  # the greedy evaluation samples the env: the same error
    with pytest.raises(EnvContractError, match=BROKEN_ID):
        sample_policy(env, np.zeros(3, dtype=int), None, episodes=5, rng_seed=0)


@pytest.mark.parametrize(
    ("space", "observation", "message"),
    [
        ("shifted", 7, "observation 7 is outside the observation space Discrete(3, start=1)"),
        ("shifted", 0, "observation 0 is outside the observation space Discrete(3, start=1)"),
        ("tuple", (7, 0), "observation (7, 0) is outside the observation space Tuple(Discrete(3), Discrete(1))"),
    ],
)
def test_an_indexed_env_that_breaks_its_spaces_stops_training_with_a_named_error(space, observation, message):
    """Observations the state index places (a ``Discrete`` that does not start at 0, a ``Tuple``): the same stop,
    naming the env and the observation as the env returned it."""
    env = gym.make(BROKEN_ID, space=space, observation=observation)
    model = rltab.QLearning("TabularPolicy", env, seed=0, engine="python")
    with pytest.raises(EnvContractError) as info:
        model.learn(1000)
    assert str(info.value) == f"{BROKEN_ID}: {message}"
    env = gym.make(BROKEN_ID, after=3, space=space, observation=observation)
    with pytest.raises(EnvContractError, match=f"^{BROKEN_ID}: observation"):
        sample_policy(env, np.zeros(3, dtype=int), None, episodes=5, rng_seed=0, index=model.state_index)


def test_rltab_train_saves_the_run_so_far_when_the_env_breaks_its_spaces(tmp_path):
    config = tmp_path / "broken.yaml"
    env = f"env:\n  id: {BROKEN_ID}\n  import: [tests.envs]\n  kwargs: {{after: 60}}\n"
    config.write_text(env + "train: {episodes: 500}\n")
    result = run_here("train", str(config), "--out", str(tmp_path / "run"), "--no-rerun")
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert result.stderr == (
        f"rltab: error: {config}: env.id: {BROKEN_ID} returned observation 7, outside its observation space "
        f"Discrete(3) (the run so far is saved in {tmp_path / 'run'})\n"
    )
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["status"] == "stopped" and summary["stopped"].startswith(f"{BROKEN_ID} returned observation 7")
    assert summary["timesteps"] == 59  # the steps before the broken one, learned and saved
    assert summary["final_evaluation"].startswith("not run: ")  # the evaluation's env broke too, at its step 60
    saved = sorted(path.name for path in (tmp_path / "run").iterdir())
    assert saved == ["config.yaml", "model.zip", "progress.csv", "summary.json"]


@pytest.mark.parametrize(
    ("kwargs", "timesteps", "final_evaluation"),
    [
        ({"after": 60}, 59, "not run: training failed"),  # the train env raises at its step 60
        ({"after": 1500}, 1000, "not run: RuntimeError: the counter broke at step 1500"),  # the final evaluation's
    ],
    ids=["training", "final evaluation"],
)
def test_rltab_train_saves_the_run_so_far_when_the_env_raises(tmp_path, capsys, kwargs, timesteps, final_evaluation):
    """A bug in the env's own code: what was learned is saved as a run with status ``failed`` and the error, then
    the exception goes on with its traceback (exit status 1), as it would from SB3's ``learn``."""
    from rltab.runner.train import run_train

    config = tmp_path / "raises.yaml"
    env = f"env:\n  id: {BROKEN_ID}\n  import: [tests.envs]\n  kwargs: {{raises: true, after: {kwargs['after']}}}\n"
    config.write_text(env + "train: {episodes: 500}\neval: {every: 1000, final_episodes: 1000}\n")
    run = tmp_path / "run"
    with pytest.raises(RuntimeError, match=f"^the counter broke at step {kwargs['after']}$"):
        run_train(str(config), [], str(run))
    error = f"RuntimeError: the counter broke at step {kwargs['after']}"
    assert capsys.readouterr().err.endswith(f"rltab: {error}: the run so far is saved in {run}; the traceback:\n")
    summary = json.loads((run / "summary.json").read_text())
    assert (summary["status"], summary["error"], summary["timesteps"]) == ("failed", error, timesteps)
    assert summary["final_evaluation"] == final_evaluation
    saved = sorted(path.name for path in run.iterdir())
    assert saved == ["config.yaml", "model.zip", "progress.csv", "recording.rrd", "summary.json"]
    model = rltab.QLearning.load(run / "model.zip")
    assert model.num_timesteps == timesteps and model.q_table[0].any()  # what was learned, kept


def test_a_rare_success_the_model_makes_unlikely_but_possible_is_chance_not_a_warning():
    """One success in 1000 episodes at an exact rate of 5e-6 happens once in 200 runs: six normal standard
    deviations, but not beyond chance. The binomial tail decides."""
    import warnings

    from rltab.evaluation import _check_agreement

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _check_agreement(0.001, 5e-6, 1000, "rare")
        _check_agreement(0.999, 1 - 5e-6, 1000, "almost sure")
    with pytest.warns(UserWarning, match="^never: 3 of 1000 sampled episodes succeeded"):
        _check_agreement(0.003, 0.0, 1000, "never")
