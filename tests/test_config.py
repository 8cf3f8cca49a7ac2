"""Config loading, defaults, ``--set`` overrides and the one-line validation errors."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from rltab.config import Config, apply_overrides, load_config, parse_yaml, validate
from rltab.errors import ConfigError, RltabError
from rltab.rundir import write_config

CONFIGS = Path(__file__).resolve().parent.parent / "configs"

MINIMAL = "env:\n  id: FrozenLake-v1\n"


def write(tmp_path: Path, text: str, name: str = "exp.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def error_of(path: Path, overrides: list[str] | None = None) -> str:
    with pytest.raises(ConfigError) as info:
        load_config(path, overrides)
    message = str(info.value)
    assert "\n" not in message
    assert isinstance(info.value, RltabError) and isinstance(info.value, ValueError)
    return message


def test_loads_the_chapter_config():
    config = load_config(CONFIGS / "grid3.yaml")
    assert config.name == "Custom 3×3 Grid World"
    assert config.env.id == "rltab/GridWorld-v0"
    assert config.env.kwargs == {"layout": ["S..", "..T", "..G"], "rewards": {"G": 10, "T": -5}}
    assert config.solve.method == "value_iteration"
    assert config.solve.gamma == 0.9
    assert config.solve.threshold == 1e-6 and isinstance(config.solve.threshold, float)
    assert config.baseline_gamma == 0.9


def test_defaults(tmp_path):
    config = load_config(write(tmp_path, MINIMAL, "my_experiment.yaml"))
    assert config.name == "my_experiment"  # the file's stem
    assert config.env.kwargs == {} and config.env.n_envs == 1 and config.env.max_episode_steps is None
    algo = config.algo
    assert (algo.name, algo.learning_rate, algo.gamma, algo.engine) == ("q_learning", 0.1, 0.99, "auto")
    assert (algo.exploration.initial, algo.exploration.final, algo.exploration.decay) == (1.0, 0.01, 0.999)
    assert algo.exploration.fraction is None
    assert config.train is None
    assert (config.eval.every, config.eval.episodes, config.eval.final_episodes) == (1000, 100, 1000)
    assert (config.solve.gamma, config.solve.threshold, config.solve.max_iterations) == (None, 1e-6, 100_000)
    assert config.baseline_gamma == 0.99  # no solve.gamma: the algorithm's
    assert config.logging.rerun is True and config.logging.formats == ["csv"]
    assert config.out_dir == "runs"


def test_all_solve_configs_load():
    gammas = {"grid3": 0.9, "grid3_gamma_sweep": 0.9, "grid5": 0.9, "frozenlake_solve": 0.99}
    for stem, gamma in gammas.items():
        assert load_config(CONFIGS / f"{stem}.yaml").baseline_gamma == gamma
    assert load_config(CONFIGS / "grid3_gamma_sweep.yaml").solve.sweep == [0.5, 0.7, 0.9, 0.99]
    assert load_config(CONFIGS / "frozenlake8x8_solve.yaml").solve.threshold == 1e-10


def test_exponent_numbers_are_numbers(tmp_path):
    text = MINIMAL + (
        "  kwargs: {success_rate: 5e-1, label: '1e-3'}\n"
        "train: {episodes: 1e4, timesteps: 2E5}\n"
        "solve: {threshold: 1e-6, gamma: 9.9e-1}\n"
        "algo: {learning_rate: 5.0e-2}\n"
        "name: '1.0'\n"
    )
    config = load_config(write(tmp_path, text))
    assert config.solve.threshold == 1e-6 and config.solve.gamma == 0.99
    assert config.algo.learning_rate == 0.05
    assert config.train.episodes == 10_000 and isinstance(config.train.episodes, int)
    assert config.train.timesteps == 200_000
    assert config.env.kwargs == {"success_rate": 0.5, "label": "1e-3"}  # quoted text stays text
    assert config.name == "1.0"
    assert parse_yaml("[1e-6, -2e+3, 1.5e3, 1_000, .5, '1e-6', 1e, e5, 0x10]") == [
        1e-6,
        -2000.0,
        1500.0,
        1000,
        0.5,
        "1e-6",
        "1e",
        "e5",
        16,
    ]


def test_set_overrides(tmp_path):
    path = write(tmp_path, MINIMAL + "  kwargs: {is_slippery: true}\nalgo: {learning_rate: 0.1}\n")
    config = load_config(
        path,
        [
            "algo.learning_rate=0.05",
            "env.kwargs.is_slippery=false",  # YAML scalar
            "train.episodes=200",  # a section the file does not have
            "algo.exploration.decay=0.9995",  # nested deeper
            "env.kwargs.reward_schedule=[1, -1, 0]",  # free-form, a list
            "env.kwargs.map_name=8x8",
            "solve.threshold=1e-8",
            "solve.gamma=null",
            "name = renamed ",
            "algo.learning_rate=0.2",  # the last one wins
        ],
    )
    assert config.algo.learning_rate == 0.2
    assert config.env.kwargs == {"is_slippery": False, "reward_schedule": [1, -1, 0], "map_name": "8x8"}
    assert config.train.episodes == 200
    assert config.algo.exploration.decay == 0.9995
    assert config.solve.threshold == 1e-8 and config.solve.gamma is None
    assert config.name == "renamed"


def test_set_does_not_touch_its_input():
    data = {"env": {"id": "FrozenLake-v1", "kwargs": {"map_name": "4x4"}}}
    changed = apply_overrides(data, ["env.kwargs.map_name=8x8", "env.kwargs.extra.deep=1"], "exp.yaml")
    assert data == {"env": {"id": "FrozenLake-v1", "kwargs": {"map_name": "4x4"}}}
    assert changed["env"]["kwargs"] == {"map_name": "8x8", "extra": {"deep": 1}}


@pytest.mark.parametrize(
    ("override", "expected"),
    [
        (
            "algo.bogus=1",
            "algo.bogus: unknown key 'bogus'; allowed: name, learning_rate, gamma, exploration, engine, max_states "
            "(--set algo.bogus=1)",
        ),
        (
            "bogus=1",
            "bogus: unknown key 'bogus'; allowed: name, env, algo, train, eval, solve, logging, sweep, out_dir, tune "
            "(--set bogus=1)",
        ),
        (
            "env.bogus.x=3",
            "env.bogus: unknown key 'bogus'; allowed: id, kwargs, n_envs, max_episode_steps, import, max_memory_mb, "
            "action_mask "
            "(--set env.bogus.x=3)",
        ),
        ("solve.gamma.x=3", "solve.gamma: takes a single value, not sub-keys (--set solve.gamma.x=3)"),
        (
            "algo.learning_rate",
            "--set 'algo.learning_rate': expected KEY=VALUE with a dotted key, e.g. algo.learning_rate=0.05",
        ),
        ("=0.5", "--set '=0.5': expected KEY=VALUE with a dotted key, e.g. algo.learning_rate=0.05"),
        (
            "algo..gamma=0.5",
            "--set 'algo..gamma=0.5': expected KEY=VALUE with a dotted key, e.g. algo.learning_rate=0.05",
        ),
        ("algo.gamma=[0.5", "algo.gamma: cannot parse the value '[0.5' of --set algo.gamma as YAML"),
        ("algo.gamma=1.5", "algo.gamma: got 1.5; allowed: a number in [0, 1]"),
    ],
)
def test_set_errors(tmp_path, override, expected):
    path = write(tmp_path, MINIMAL)
    assert error_of(path, [override]) == f"{path}: {expected}"


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        (
            "bogus: 1\n",
            "bogus: unknown key; allowed: name, env, algo, train, eval, solve, logging, sweep, out_dir, tune",
        ),
        (
            "algo: {lr: 0.1}\n",
            "algo.lr: unknown key; allowed: name, learning_rate, gamma, exploration, engine, max_states",
        ),
        (
            "algo: {exploration: {start: 1}}\n",
            "algo.exploration.start: unknown key; allowed: initial, final, decay, fraction",
        ),
        (
            "  bogus: 1\n",
            "env.bogus: unknown key; allowed: id, kwargs, n_envs, max_episode_steps, import, max_memory_mb, "
            "action_mask",
        ),
        ("algo: {learning_rate: 0}\n", "algo.learning_rate: got 0; allowed: a number in (0, 1]"),
        ("algo: {learning_rate: 1.5}\n", "algo.learning_rate: got 1.5; allowed: a number in (0, 1]"),
        ("algo: {learning_rate: fast}\n", "algo.learning_rate: got 'fast'; allowed: a number in (0, 1]"),
        ("algo: {gamma: 1.2}\n", "algo.gamma: got 1.2; allowed: a number in [0, 1]"),
        ("solve: {gamma: -0.1}\n", "solve.gamma: got -0.1; allowed: a number in [0, 1]"),
        ("solve: {threshold: 0}\n", "solve.threshold: got 0; allowed: a number > 0"),
        ("train: {episodes: -5}\n", "train.episodes: got -5; allowed: an integer in [1, 1_000_000_000]"),
        ("train: {episodes: 2.5}\n", "train.episodes: got 2.5; allowed: an integer in [1, 1_000_000_000]"),
        ("train: {episodes: many}\n", "train.episodes: got 'many'; allowed: an integer in [1, 1_000_000_000]"),
        # YAML 1.1 boolean:
        ("train: {episodes: yes}\n", "train.episodes: got True; allowed: an integer in [1, 1_000_000_000]"),
        ("algo: {gamma: true}\n", "algo.gamma: got True; allowed: a number in [0, 1]"),
        ("train: {seed: 1}\n", "train: give 'episodes' or 'timesteps'"),
        ("env: {id: FrozenLake-v1, n_envs: 0}\n", "env.n_envs: got 0; allowed: an integer in [1, 256]"),
        ("algo: {name: dqn}\n", "algo.name: got 'dqn'; allowed: 'q_learning', 'sarsa', 'double_q' or 'expected_sarsa'"),
        ("algo: {engine: gpu}\n", "algo.engine: got 'gpu'; allowed: 'auto', 'python' or 'compiled'"),
        (
            "algo: 3\n",
            "algo: got 3; allowed: a mapping with keys name, learning_rate, gamma, exploration, engine, max_states",
        ),
        ("logging: {rerun: maybe}\n", "logging.rerun: got 'maybe'; allowed: true or false"),
        ("algo: {max_states: 0}\n", "algo.max_states: got 0; allowed: an integer in [1, 10_000_000]"),
        ("solve: {horizon: 0}\n", "solve.horizon: got 0; allowed: an integer in [1, 100_000]"),
        ("  import: my_envs\n", "env.import: got 'my_envs'; allowed: a list"),
        (
            "  import: [my.envs, 'bad name']\n",
            "env.import: got ['my.envs', 'bad name']; 'bad name' is not a module name; "
            "allowed: a list of them, e.g. [my_package.envs]",
        ),
        (
            "logging: {formats: [csv, xml]}\n",
            "logging.formats.1: got 'xml'; allowed: 'stdout', 'csv', 'tensorboard', 'log' or 'json'",
        ),
        (
            "solve: {sweep: [0.5, 2]}\n",
            "solve.sweep: got [0.5, 2]; allowed: a non-empty list of discount factors in [0, 1]",
        ),
        ("solve: {method: dynamic}\n", "solve.method: got 'dynamic'; allowed: 'value_iteration' or 'policy_iteration'"),
        ("name: {a: 1}\n", "name: allowed: a string"),  # a mapping is not repeated back
        ("solve: {sweep: [0.9, true]}\n", "solve.sweep.1: got True; allowed: a number"),
        (
            "tune: {space: {gamma: {lo: 1}}}\n",  # a search space's keys are free: the unknown key is named apart
            "tune.space.gamma: unknown key 'lo' (did you mean low?); allowed: low, high, log, choices",
        ),
        (
            "tune: {space: {algo.gamma: {choices: [0.9, null]}}}\n",
            "tune.space.algo.gamma.choices.1: got None; allowed: true or false, a number or a string",
        ),
        (
            "algo: {exploration: {decay: 0.99, fraction: 0.5}}\n",
            "algo.exploration: give exactly one of 'decay' (per-episode factor) or 'fraction' (linear)",
        ),
        (
            "solve: {method: policy_iteration, gamma: 1}\n",
            "solve.gamma: got 1.0; policy iteration needs a discount < 1",
        ),
        (
            "algo: {gamma: 1.0}\nsolve: {method: policy_iteration}\n",
            "algo.gamma: got 1.0; policy iteration needs a discount < 1",
        ),
    ],
)
def test_validation_errors_name_file_key_and_what_is_allowed(tmp_path, text, expected):
    if not text.startswith("env:"):
        text = MINIMAL + text  # "  key: ..." lands inside env
    path = write(tmp_path, text)
    assert error_of(path) == f"{path}: {expected}"


def test_file_level_errors(tmp_path):
    missing = tmp_path / "nope.yaml"
    assert error_of(missing) == f"{missing}: no such file"
    bad = write(tmp_path, "env:\n  id: [FrozenLake-v1\n", "bad.yaml")
    assert error_of(bad) == f"{bad}: not valid YAML at line 3, column 1: expected ',' or ']', but got '<stream end>'"
    tab = write(tmp_path, "env:\n\tid: FrozenLake-v1\n", "tab.yaml")
    assert error_of(tab) == (
        f"{tab}: not valid YAML at line 2, column 1: found character '\\t' that cannot start any token (YAML indents "
        "with spaces, not tabs)"
    )
    listing = write(tmp_path, "- env\n- algo\n", "list.yaml")
    assert error_of(listing) == f"{listing}: the config must be a mapping with sections env, algo, train, eval, solve"
    empty = write(tmp_path, "", "empty.yaml")
    assert error_of(empty) == f"{empty}: env: required key is missing"
    no_id = write(tmp_path, "env: {kwargs: {}}\n", "no_id.yaml")
    assert error_of(no_id) == f"{no_id}: env.id: required key is missing"
    blank_id = write(tmp_path, "env: {id: ''}\n", "blank_id.yaml")
    assert error_of(blank_id) == f"{blank_id}: env.id: got ''; allowed: a non-empty string"
    assert error_of(tmp_path) == f"{tmp_path}: a directory; a config must be a YAML file"


def test_config_error_parts(tmp_path):
    path = write(tmp_path, MINIMAL + "algo: {gamma: 2}\n")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert (info.value.source, info.value.key) == (str(path), "algo.gamma")
    assert info.value.message == "got 2; allowed: a number in [0, 1]"


def test_validate_a_mapping():
    config = validate({"env": {"id": "Taxi-v4"}, "train": {"timesteps": 10}}, "inline")
    assert isinstance(config, Config)
    assert config.train.timesteps == 10 and config.train.episodes is None
    with pytest.raises(ConfigError, match="^inline: the config must be a mapping"):
        validate(["env"], "inline")


def test_resolved_config_round_trips(tmp_path):
    config = load_config(CONFIGS / "grid3.yaml", ["train.episodes=50", "algo.exploration.fraction=0.5"])
    assert config.algo.exploration.decay is None  # a linear schedule replaces the default decay
    write_config(tmp_path, config.to_dict())
    text = (tmp_path / "config.yaml").read_text(encoding="utf-8")
    assert yaml.safe_load(text)["solve"]["threshold"] == 1e-6
    again = load_config(tmp_path / "config.yaml")
    assert again.to_dict() == config.to_dict()


def test_baseline_is_an_alias_of_solve(tmp_path):
    from rltab.config import load_config

    path = tmp_path / "b.yaml"
    path.write_text("env: {id: FrozenLake-v1}\nbaseline: {gamma: 0.9}\n")
    assert load_config(path).solve.gamma == 0.9
    assert load_config(path, ["baseline.threshold=1e-9"]).solve.threshold == 1e-9
    both = tmp_path / "both.yaml"
    both.write_text("env: {id: FrozenLake-v1}\nbaseline: {gamma: 0.9}\nsolve: {gamma: 0.8}\n")
    with pytest.raises(ConfigError, match="baseline"):
        load_config(both)


def test_yaml_merge_keys_work_and_duplicate_keys_are_refused(tmp_path):
    from rltab.config import load_config

    merged = tmp_path / "m.yaml"
    merged.write_text("env: &e {id: FrozenLake-v1}\neval: {every: 10}\nsolve: {gamma: 0.9}\n")
    assert load_config(merged).env.id == "FrozenLake-v1"
    anchors = tmp_path / "a.yaml"
    anchors.write_text("env:\n  <<: {id: Taxi-v4}\n  n_envs: 2\n")
    config = load_config(anchors)
    assert config.env.id == "Taxi-v4" and config.env.n_envs == 2
    twice = tmp_path / "d.yaml"
    twice.write_text("env: {id: FrozenLake-v1}\nenv: {id: Taxi-v4}\n")
    with pytest.raises(ConfigError, match="given twice"):
        load_config(twice)


def test_exploration_final_above_initial_is_refused():
    message = error_of(Path("configs/frozenlake.yaml"), ["algo.exploration.initial=0.1", "algo.exploration.final=0.5"])
    assert "algo.exploration" in message and "must not exceed 'initial'" in message


@pytest.mark.parametrize(
    ("override", "expected"),
    [
        ("algo.gamma=1.5", "algo.gamma: got 1.5; allowed: a number in [0, 1] (--set algo.gamma=1.5)"),
        (  # a mapping set whole is named for a key inside it
            "algo.exploration={initial: 2}",
            "algo.exploration.initial: got 2; allowed: a number in [0, 1] (--set algo.exploration={initial: 2})",
        ),
        (  # a section's own check after a value set inside it: the section is named, not the override
            "algo.exploration.initial=0.005",
            "algo.exploration: 'final' (0.01) must not exceed 'initial' (0.005): epsilon only falls",
        ),
        (  # found once the env is made, not by the schema: named all the same
            "env.kwargs.is_slippery=flase",
            "env.kwargs.is_slippery: got 'flase'; allowed: true or false (--set env.kwargs.is_slippery=flase)",
        ),
    ],
)
def test_the_command_line_names_the_override_a_refused_value_came_from(tmp_path, override, expected):
    from conftest import run_here

    path = write(tmp_path, MINIMAL)
    result = run_here("solve", str(path), "--set", override, "--out", str(tmp_path / "never"))
    assert result.stderr == f"rltab: error: {path}: {expected}\n" and not (tmp_path / "never").exists()
