"""``rltab solve`` end to end, through real processes (each bad input also in-process, ``run_here``): the chapter's
output, the run directory, bad input."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import yaml
from conftest import run_here

import rltab  # noqa: F401  (registers rltab/GridWorld-v0)
from rltab import display
from rltab.cli import main
from rltab.model import from_env
from rltab.planning import finite_horizon_optimum, value_iteration

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs"

CHAPTER_OUTPUT = """\
=== Custom 3×3 Grid World ===
Optimal policy:
 →  ↓  ↓
 →  ↓  ↓
 →  →  →

Value function: [65.61, 72.90, 76.50, 72.90, 81.00, 85.00, 81.00, 90.00, 100.00]
Iterations: 154
"""


def run_rltab(*args: str, cwd: Path | None = None, env_extra: dict[str, str] | None = None, python_flags=()):
    env = {**os.environ, "PYTHONIOENCODING": "utf-8", "NO_COLOR": "1", **(env_extra or {})}
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    return subprocess.run(
        [sys.executable, *python_flags, "-m", "rltab", *args],
        cwd=cwd or ROOT,
        env=env,
        capture_output=True,
        text=True,
        encoding="utf-8",
        timeout=180,
    )


def chapter_model():
    return from_env(gym.make("rltab/GridWorld-v0", layout=["S..", "..T", "..G"], rewards={"G": 10, "T": -5}))


# --- the chapter ---------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def grid3_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("grid3") / "run"
    result = run_rltab(
        "solve",
        "configs/grid3.yaml",
        "--no-rerun",
        "--out",
        str(out),
        "--set",
        "solve.max_iterations=5000",
        "--set",
        "train.episodes=7",
        "--set",
        "env.kwargs.step_reward=0",
    )
    return result, out


def test_grid3_prints_the_chapter_output(grid3_run):
    result, out = grid3_run
    assert result.returncode == 0, result.stderr
    assert result.stderr == ""
    assert result.stdout.startswith(CHAPTER_OUTPUT)
    lines = result.stdout.splitlines()
    assert lines[:8] == CHAPTER_OUTPUT.splitlines()
    assert lines[-1] == f"Run saved to {out}"


def test_grid3_summary(grid3_run):
    result, out = grid3_run
    assert sorted(p.name for p in out.iterdir()) == ["config.yaml", "summary.json"]  # --no-rerun: no recording
    summary = json.loads((out / "summary.json").read_text(encoding="utf-8"))
    expected = value_iteration(chapter_model(), 0.9, threshold=1e-6)
    assert summary["command"] == "solve"
    assert summary["env_id"] == "rltab/GridWorld-v0"
    assert summary["gamma"] == 0.9
    assert summary["iterations"] == 154
    assert summary["converged"] is True
    assert summary["values"] == pytest.approx(expected.values.tolist(), abs=1e-12)
    assert [round(v, 2) for v in summary["values"]] == [65.61, 72.9, 76.5, 72.9, 81.0, 85.0, 81.0, 90.0, 100.0]
    assert summary["policy"] == [1, 2, 2, 1, 2, 2, 1, 1, 1]
    assert isinstance(summary["solve_seconds"], float) and 0 < summary["solve_seconds"] < 60
    # Within the registered 100-step limit: 4 moves to G, then 96 actions from G at +10 each.
    assert summary["optimal_return"] == pytest.approx(960.0)
    assert summary["optimal_success_rate"] == 1.0
    assert summary["policy_return"] == pytest.approx(960.0)
    assert "recording" not in summary


def test_grid3_config_is_the_resolved_config(grid3_run):
    _, out = grid3_run
    saved = yaml.safe_load((out / "config.yaml").read_text(encoding="utf-8"))
    assert saved["name"] == "Custom 3×3 Grid World"
    assert saved["env"] == {
        "id": "rltab/GridWorld-v0",
        "kwargs": {"layout": ["S..", "..T", "..G"], "rewards": {"G": 10, "T": -5}, "step_reward": 0},
        "n_envs": 1,
        "max_episode_steps": None,
        "import": [],
        "max_memory_mb": 4096,
        "action_mask": "auto",
    }
    assert saved["solve"]["max_iterations"] == 5000
    assert saved["solve"]["gamma"] == 0.9 and saved["solve"]["threshold"] == 1e-6
    assert saved["train"]["episodes"] == 7
    assert saved["algo"]["learning_rate"] == 0.1  # defaults are written out too


def test_solve_writes_a_fresh_default_run_directory(tmp_path, monkeypatch, capsys):
    shutil.copy(CONFIGS / "grid3.yaml", tmp_path / "grid3.yaml")
    monkeypatch.chdir(tmp_path)
    assert main(["solve", "grid3.yaml", "--no-rerun"]) == 0
    assert main(["solve", "grid3.yaml", "--no-rerun"]) == 0
    runs = sorted((tmp_path / "runs").iterdir())
    assert len(runs) == 2 and all(re.fullmatch(r"grid3-\d{8}-\d{6}(-\d+)?", r.name) for r in runs)
    printed = [line for line in capsys.readouterr().out.splitlines() if line.startswith("Run saved to ")]
    assert sorted(printed) == sorted(f"Run saved to {Path('runs') / r.name}" for r in runs)
    for run in runs:
        assert json.loads((run / "summary.json").read_text(encoding="utf-8"))["iterations"] == 154


def test_gamma_sweep(tmp_path):
    result = run_rltab("solve", "configs/grid3_gamma_sweep.yaml", "--no-rerun", "--out", str(tmp_path / "run"))
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    header = lines.index(f"{'gamma':>6}  {'iterations':>10}  {'V(0)':>10}")
    rows = [line.split() for line in lines[header + 1 : header + 5]]
    model = chapter_model()
    summary = json.loads((tmp_path / "run" / "summary.json").read_text(encoding="utf-8"))
    assert [row["gamma"] for row in summary["sweep"]] == [0.5, 0.7, 0.9, 0.99]
    for (gamma_text, iterations_text, value_text), gamma, saved in zip(rows, [0.5, 0.7, 0.9, 0.99], summary["sweep"]):
        solution = value_iteration(model, gamma, threshold=1e-6)
        assert float(gamma_text) == gamma
        assert int(iterations_text) == solution.iterations == saved["iterations"]
        assert value_text == f"{solution.values[0]:.2f}"
        assert saved["value_start"] == pytest.approx(solution.values[0], abs=1e-12)
        assert saved["policy"] == solution.policy.tolist()
    assert [row[1] for row in rows] == ["25", "47", "154", "1605"]
    assert [row[2] for row in rows] == ["1.25", "8.00", "65.61", "960.60"]


def test_grid5_prints_arrows_beside_a_heat_map(tmp_path):
    result = run_rltab("solve", "configs/grid5.yaml", "--no-rerun", "--out", str(tmp_path / "run"))
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert lines[:2] == ["=== 5×5 Grid World ===", "Optimal policy:"]
    layout = ["S....", ".....", "..T..", ".....", "....G"]
    model = from_env(gym.make("rltab/GridWorld-v0", layout=layout, rewards={"G": 10, "T": -5}))
    solution = value_iteration(model, 0.9, threshold=1e-6)
    arrows = np.array(model.arrows(solution.policy)).reshape(5, 5)
    values = solution.values.reshape(5, 5)
    for r in range(5):
        arrow_part, value_part = lines[2 + r][:15], lines[2 + r][15:]
        assert arrow_part == "".join(f" {a} " for a in arrows[r])
        assert value_part.split() == [f"{v:.2f}" for v in values[r]]
    assert "\x1b[" not in result.stdout  # no colour on a pipe
    assert lines[2] == " →  →  →  →  ↓     43.05  47.83  53.14  59.05  65.61"
    assert lines[6] == " →  →  →  →  →     65.61  72.90  81.00  90.00 100.00"
    assert f"Value function: {display.value_list(solution.values)}" in lines
    assert f"Iterations: {solution.iterations}" in lines


def test_frozenlake_solve_reports_the_finite_horizon_optimum(tmp_path):
    result = run_rltab("solve", "configs/frozenlake_solve.yaml", "--no-rerun", "--out", str(tmp_path / "run"))
    assert result.returncode == 0, result.stderr
    assert "Success within 100 steps: this policy 0.7402, best possible 0.7442" in result.stdout.splitlines()
    summary = json.loads((tmp_path / "run" / "summary.json").read_text(encoding="utf-8"))
    model = from_env(gym.make("FrozenLake-v1", map_name="4x4", is_slippery=True))
    best = finite_horizon_optimum(model)
    assert summary["optimal_success_rate"] == pytest.approx(best.success, abs=1e-12)
    assert summary["optimal_return"] == pytest.approx(best.expected_return, abs=1e-12)
    assert round(summary["policy_success_rate"], 4) == 0.7402
    assert summary["policy"] == value_iteration(model, 0.99, threshold=1e-10).policy.tolist()


# --- start-up cost ---------------------------------------------------------------------------------------------


def imported_modules(stderr: str) -> set[str]:
    """Top-level packages named in ``-X importtime`` output."""
    names = set()
    for line in stderr.splitlines():
        if line.startswith("import time:") and "|" in line:
            names.add(line.rsplit("|", 1)[1].strip().split(".")[0])
    return names


def test_solve_and_help_do_not_import_torch_or_sb3(tmp_path):
    solved = run_rltab("solve", "configs/grid3.yaml", "--out", str(tmp_path / "run"), python_flags=("-X", "importtime"))
    assert solved.returncode == 0, solved.stderr[-2000:]
    modules = imported_modules(solved.stderr)
    assert {"rltab", "gymnasium", "numpy", "rerun"} <= modules  # the recording is written, with Rerun
    assert (tmp_path / "run" / "recording.rrd").stat().st_size > 0
    # nor what only training, a live viewer or the static plots need: SB3, numba, http.server, matplotlib
    assert not modules & {"torch", "stable_baselines3", "numba", "http", "matplotlib", "pydantic"}
    helped = run_rltab("--help", python_flags=("-X", "importtime"))
    assert helped.returncode == 0
    assert not imported_modules(helped.stderr) & {"torch", "stable_baselines3", "rerun", "gymnasium", "numpy"}
    assert "solve" in helped.stdout and "train" in helped.stdout and "eval" in helped.stdout


def test_version_is_the_installed_distributions():
    from importlib.metadata import version

    result = run_here("--version")
    assert (result.returncode, result.stdout) == (0, f"rltab {version('rltab')}\n")


# --- bad input -----------------------------------------------------------------------------------------------

GRID3 = (CONFIGS / "grid3.yaml").read_text(encoding="utf-8")
FROZENLAKE = (CONFIGS / "frozenlake.yaml").read_text(encoding="utf-8")
HEAVY = {"torch", "stable_baselines3", "numba", "rerun"}  # bad input is reported before any of these loads
CARTPOLE = "env:\n  id: CartPole-v1\n"

# name: (extra files in the working directory, arguments after "rltab", the exact line on stderr)
BAD_INPUT = {
    "unknown-key": (
        {"exp.yaml": GRID3 + "bogus: 1\n"},
        ["solve", "exp.yaml"],
        "rltab: error: exp.yaml: bogus: unknown key; allowed: "
        "name, env, algo, train, eval, solve, logging, sweep, out_dir, tune",
    ),
    "unknown-nested-key": (
        {"exp.yaml": GRID3.replace("threshold:", "treshold:")},
        ["solve", "exp.yaml"],
        "rltab: error: exp.yaml: solve.treshold: unknown key (did you mean threshold?); allowed: method, gamma, "
        "threshold, max_iterations, sweep, horizon",
    ),
    "wrong-type": (
        {"exp.yaml": GRID3.replace("gamma: 0.9", "gamma: high")},
        ["solve", "exp.yaml"],
        "rltab: error: exp.yaml: solve.gamma: got 'high'; allowed: a number in [0, 1]",
    ),
    "out-of-range": (
        {"exp.yaml": GRID3.replace("gamma: 0.9", "gamma: 1.2")},
        ["solve", "exp.yaml"],
        "rltab: error: exp.yaml: solve.gamma: got 1.2; allowed: a number in [0, 1]",
    ),
    "unknown-env-id": (
        {"exp.yaml": GRID3.replace("rltab/GridWorld-v0", "rltab/GridWorld-v1")},
        ["solve", "exp.yaml"],
        "rltab: error: exp.yaml: env.id: unknown environment 'rltab/GridWorld-v1'; did you mean rltab/GridWorld-v0?",
    ),
    "misspelt-env-id": (
        {"exp.yaml": CARTPOLE.replace("CartPole-v1", "FrozenLak-v1")},
        ["solve", "exp.yaml"],
        "rltab: error: exp.yaml: env.id: unknown environment 'FrozenLak-v1'; did you mean FrozenLake-v1, "
        "FrozenLake8x8-v1?",
    ),
    "no-model": (
        {"exp.yaml": CARTPOLE},
        ["solve", "exp.yaml"],
        "rltab: error: exp.yaml: env.id: CartPole-v1 has no transition model (no table unwrapped.P)",
    ),
    "kwarg-rejected": (
        {"exp.yaml": GRID3},
        ["solve", "exp.yaml", "--set", "env.kwargs.slip=2"],
        "rltab: error: exp.yaml: env.kwargs: rltab/GridWorld-v0 rejected its arguments: slip must be in [0, 1], got 2",
    ),
    "kwarg-unknown": (
        {"exp.yaml": CARTPOLE + "  kwargs: {is_slippery: true}\n"},
        ["solve", "exp.yaml"],
        "rltab: error: exp.yaml: env.kwargs.is_slippery: CartPole-v1 takes no such keyword; allowed: "
        "sutton_barto_reward, render_mode",
    ),
    "kwarg-flag-typo": (  # YAML reads the typo as text, which the env would take as true
        {"exp.yaml": "env:\n  id: FrozenLake-v1\n"},
        ["solve", "exp.yaml", "--set", "env.kwargs.is_slippery=flase"],
        "rltab: error: exp.yaml: env.kwargs.is_slippery: got 'flase'; allowed: true or false "
        "(--set env.kwargs.is_slippery=flase)",
    ),
    "kwarg-bad-map": (
        {"exp.yaml": "env:\n  id: FrozenLake-v1\n  kwargs: {map_name: 5x5}\n"},
        ["solve", "exp.yaml"],
        "rltab: error: exp.yaml: env.kwargs.map_name: FrozenLake-v1 knows no '5x5'",
    ),
    "missing-file": ({}, ["solve", "nope.yaml"], "rltab: error: nope.yaml: no such file"),
    "invalid-yaml": (
        {"exp.yaml": "env:\n  id: [rltab/GridWorld-v0\nsolve: {gamma: 0.9}\n"},
        ["solve", "exp.yaml"],
        "rltab: error: exp.yaml: not valid YAML at line 3, column 6: expected ',' or ']', but got ':'",
    ),
    "set-syntax": (
        {"exp.yaml": GRID3},
        ["solve", "exp.yaml", "--set", "solve.gamma"],
        "rltab: error: exp.yaml: --set 'solve.gamma': expected KEY=VALUE with a dotted key, e.g. "
        "algo.learning_rate=0.05",
    ),
    "set-unknown-key": (
        {"exp.yaml": GRID3},
        ["solve", "exp.yaml", "--set", "solve.gama=0.5"],
        "rltab: error: exp.yaml: solve.gama: unknown key 'gama' (did you mean gamma?); allowed: method, gamma, "
        "threshold, max_iterations, sweep, horizon (--set solve.gama=0.5)",
    ),
    "set-out-of-range": (
        {"exp.yaml": GRID3},
        ["solve", "exp.yaml", "--set", "algo.learning_rate=0"],
        "rltab: error: exp.yaml: algo.learning_rate: got 0; allowed: a number in (0, 1] (--set algo.learning_rate=0)",
    ),
    "policy-iteration-undiscounted": (
        {"exp.yaml": GRID3},
        ["solve", "exp.yaml", "--set", "solve.method=policy_iteration", "--set", "solve.gamma=1"],
        "rltab: error: exp.yaml: solve.gamma: got 1.0; policy iteration needs a discount < 1 (--set solve.gamma=1)",
    ),
    "unknown-flag": (
        {"exp.yaml": GRID3},
        ["solve", "exp.yaml", "--frobnicate"],
        "rltab: error: unrecognized arguments: --frobnicate (see 'rltab --help')",
    ),
    "missing-config-argument": (
        {},
        ["solve"],
        "rltab: error: the following arguments are required: CONFIG (see 'rltab solve --help')",
    ),
    "train-missing-file": ({}, ["train", "nope.yaml"], "rltab: error: nope.yaml: no such file"),
    "train-unknown-key": (
        {"exp.yaml": FROZENLAKE.replace("episodes:", "episdes:", 1)},
        ["train", "exp.yaml"],
        "rltab: error: exp.yaml: train.episdes: unknown key (did you mean episodes?); allowed: episodes, timesteps, "
        "seed",
    ),
    "train-solve-only-config": (
        {"exp.yaml": GRID3},
        ["train", "exp.yaml"],
        "rltab: error: exp.yaml: train: missing: rltab train needs train.episodes or train.timesteps",
    ),
    "train-unknown-env-id": (
        {"exp.yaml": FROZENLAKE.replace("FrozenLake-v1", "FrozenLake-v9")},
        ["train", "exp.yaml"],
        "rltab: error: exp.yaml: env.id: unknown environment 'FrozenLake-v9'; did you mean FrozenLake-v1, "
        "FrozenLake8x8-v1?",
    ),
    "unknown-command": (
        {},
        ["sovle", "exp.yaml"],
        re.compile(
            r"rltab: error: argument COMMAND: invalid choice: 'sovle' \(choose from .*\); did you mean solve\? "
            r"\(see 'rltab --help'\)"
        ),
    ),
}


# checked once gymnasium has loaded: the env is looked up, or (solve-only) the check is the train runner's
NEEDS_THE_ENV = {"unknown-env-id", "misspelt-env-id", "no-model", "kwarg-rejected", "kwarg-unknown", "kwarg-bad-map",
                 "kwarg-flag-typo", "train-solve-only-config", "train-unknown-env-id"}  # fmt: skip


def listing(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() if p.is_file() else b"<dir>" for p in sorted(root.rglob("*"))}


def _bad_run(base: Path, name: str, with_out: bool):
    files, args, _ = BAD_INPUT[name]
    cwd = base / f"{name}-{'out' if with_out else 'default'}"
    cwd.mkdir()
    for filename, text in files.items():
        (cwd / filename).write_text(text, encoding="utf-8")
    before = listing(cwd)
    if with_out:  # a real process, whose imports are checked
        result = run_rltab(*args, "--out", str(cwd / "must_not_appear"), cwd=cwd, python_flags=("-X", "importtime"))
        modules = imported_modules(result.stderr)
        result.stderr = "".join(line for line in result.stderr.splitlines(True) if not line.startswith("import time:"))
    else:  # the default location: the same input in this process (its imports are the --out run's)
        result, modules = run_here(*args, cwd=cwd), None
    return result, modules, before, listing(cwd)


@pytest.fixture(scope="module")
def bad_runs(tmp_path_factory):
    """Every bad input twice: with --out to a fresh path (real processes, concurrently), and with the default runs/
    location (in this process, one at a time: ``run_here`` changes the working directory)."""
    base = tmp_path_factory.mktemp("bad")
    with ThreadPoolExecutor(max_workers=min(8, 2 * (os.cpu_count() or 1))) as pool:
        processes = list(pool.map(lambda name: _bad_run(base, name, True), BAD_INPUT))
    runs = {(name, True): run for name, run in zip(BAD_INPUT, processes)}
    runs.update({(name, False): _bad_run(base, name, False) for name in BAD_INPUT})
    return runs


@pytest.mark.parametrize("with_out", [True, False], ids=["out", "default-location"])
@pytest.mark.parametrize("name", list(BAD_INPUT))
def test_bad_input(bad_runs, name, with_out):
    result, modules, before, after = bad_runs[(name, with_out)]
    expected = BAD_INPUT[name][2]
    assert result.returncode == 2, result.stderr
    if modules is not None:
        assert not modules & HEAVY
        if name not in NEEDS_THE_ENV:  # found in the config alone, before gymnasium and numpy load
            assert not modules & {"gymnasium", "numpy"}
    assert "Traceback" not in result.stderr
    if isinstance(expected, re.Pattern):  # argparse's wording differs between Python versions
        assert expected.fullmatch(result.stderr.rstrip("\n")) and result.stderr.count("\n") == 1
    else:
        assert result.stderr == expected + "\n"
    assert result.stdout == ""
    assert after == before  # no run directory, no runs/, nothing touched
    assert "must_not_appear" not in after and "runs" not in after


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["eval", "nope"], "rltab: error: nope: no such run directory or model file"),
        (["eval", "nope", "--episodes", "0"], "rltab: error: --episodes: got 0; allowed: an integer in [1, 1_000_000]"),
        (["eval", "configs"], "rltab: error: configs: this run has no model.zip (solve and sweep runs save no model)"),
        (["train", "configs/frozenlake.yaml", "--out", "configs"],
         "rltab: error: --out configs: already exists and is not empty; rltab never overwrites a run"),
    ],
)  # fmt: skip
def test_eval_and_train_refuse_bad_paths_before_heavy_imports(args, expected):
    result = run_rltab(*args, python_flags=("-X", "importtime"))
    assert result.returncode == 2
    assert not imported_modules(result.stderr) & HEAVY
    assert [line for line in result.stderr.splitlines() if not line.startswith("import time:")] == [expected]


def test_out_pointing_at_a_non_empty_directory_is_refused_and_left_alone(tmp_path):
    shutil.copy(CONFIGS / "grid3.yaml", tmp_path / "grid3.yaml")
    previous = tmp_path / "previous"
    previous.mkdir()
    (previous / "summary.json").write_text('{"keep": true}\n', encoding="utf-8")
    (previous / "notes").mkdir()
    before = listing(tmp_path)
    result = run_rltab("solve", "grid3.yaml", "--no-rerun", "--out", "previous", cwd=tmp_path)
    assert result.returncode == 2
    assert result.stderr == (
        "rltab: error: --out previous: already exists and is not empty; rltab never overwrites a run\n"
    )
    assert result.stdout == ""
    assert listing(tmp_path) == before
    # A path below a file cannot be created: one line too.
    (tmp_path / "afile").write_text("x", encoding="utf-8")
    blocked = run_rltab("solve", "grid3.yaml", "--no-rerun", "--out", "afile/run", cwd=tmp_path)
    assert blocked.returncode == 2
    assert blocked.stderr == "rltab: error: --out afile/run: cannot create the run directory: Not a directory\n"
    assert not (tmp_path / "runs").exists()


OVERFLOWING = """\
name: rewards at float64's edge
env:
  id: rltab/MDP-v0
  kwargs: {P: [[[0.5, 0.5], [0, 1]]], R: [1.0e+308, 0], terminal: [1]}
solve: {gamma: 1.0}
train: {episodes: 10}
"""


@pytest.mark.parametrize("command", ["solve", "train"])
def test_values_past_float64s_range_are_one_line_and_no_run_dir(tmp_path, command):
    """They used to run max_iterations sweeps of NaN behind numpy's warnings, and print a value function of NaN."""
    (tmp_path / "edge.yaml").write_text(OVERFLOWING, encoding="utf-8")
    result = run_here(command, "edge.yaml", "--out", "run", cwd=tmp_path)  # with its recording: closed, removed
    assert result.returncode == 2 and result.stdout == ""
    assert result.stderr == (
        "rltab: error: value iteration diverged at sweep 4: the values passed float64's range (expected rewards up "
        "to 1e+308 in size, gamma 1); scale the rewards down\n"
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["edge.yaml"]


def test_out_may_be_an_existing_empty_directory(tmp_path, capsys):
    out = tmp_path / "empty"
    out.mkdir()
    assert main(["solve", str(CONFIGS / "grid3.yaml"), "--no-rerun", "--out", str(out)]) == 0
    assert capsys.readouterr().out.splitlines()[-1] == f"Run saved to {out}"
    assert sorted(p.name for p in out.iterdir()) == ["config.yaml", "summary.json"]


def test_walls_in_the_printed_map(tmp_path, capsys):
    layout = '["S.#..", "..#..", "..T..", ".....", "....G"]'
    argv = ["solve", str(CONFIGS / "grid5.yaml"), "--no-rerun", "--out", str(tmp_path / "run")]
    assert main([*argv, "--set", f"env.kwargs.layout={layout}"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[2] == " →  ↓  ■  →  ↓     43.05  47.83 ■■■■■■  59.05  65.61"
    assert lines[3] == " →  ↓  ■  →  ↓     47.83  53.14 ■■■■■■  65.61  72.90"
    summary = json.loads((tmp_path / "run" / "summary.json").read_text(encoding="utf-8"))
    assert summary["values"][2] == 0.0 and summary["values"][7] == 0.0  # walls are never reached


def test_max_iterations_reached_is_reported(tmp_path, capsys):
    argv = ["solve", str(CONFIGS / "grid3.yaml"), "--no-rerun", "--out", str(tmp_path / "run")]
    assert main([*argv, "--set", "solve.max_iterations=10"]) == 0
    assert "Iterations: 10 (max_iterations reached)" in capsys.readouterr().out.splitlines()
    summary = json.loads((tmp_path / "run" / "summary.json").read_text(encoding="utf-8"))
    assert summary["iterations"] == 10 and summary["converged"] is False
