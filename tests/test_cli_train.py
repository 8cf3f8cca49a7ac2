"""``rltab train`` and ``rltab eval`` end to end, through the command line's ``main`` (Ctrl-C: real processes)."""

from __future__ import annotations

import csv
import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import run_here

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def chapter_run(tmp_path_factory) -> tuple[subprocess.CompletedProcess, Path]:
    out = tmp_path_factory.mktemp("train") / "run"
    return run_here("train", "configs/frozenlake.yaml", "--out", str(out)), out


@pytest.mark.parametrize("command", ["train", "solve"])
def test_output_into_a_pipe_nobody_reads_still_saves_the_run_whole(tmp_path, command):
    """``rltab train ... | head -1``: once the pipe's reader has gone, output is dropped and the run is saved."""
    read_end, write_end = os.pipe()
    os.close(read_end)  # every write now fails with EPIPE, as after head exits
    out = tmp_path / "run"
    config = "configs/frozenlake.yaml" if command == "train" else "configs/grid3.yaml"
    with open(write_end, "w", encoding="utf-8") as pipe:
        result = run_here(command, config, "--set", "train.episodes=300", "--out", str(out), stdout=pipe)
    assert (result.returncode, result.stderr) == (0, "")
    assert json.loads((out / "summary.json").read_text())["status"] == "complete"
    assert not (out / "INCOMPLETE").exists() and (out / "recording.rrd").stat().st_size > 0
    assert (out / "model.zip").exists() == (command == "train")


def test_the_policy_comparison_counts_actions_the_baseline_rates_just_as_good(chapter_run):
    """On slippery FrozenLake, ← and → tie in state 6 (both risk one hole): a learned → there is not a mistake."""
    import gymnasium as gym

    from rltab.config import load_config
    from rltab.model import from_env
    from rltab.planning import value_iteration

    result, out = chapter_run
    summary = json.loads((out / "summary.json").read_text())
    config = load_config(ROOT / "configs" / "frozenlake.yaml")
    solution = value_iteration(from_env(gym.make("FrozenLake-v1")), config.baseline_gamma, config.solve.threshold)
    policy, baseline = np.array(summary["policy"]), np.array(summary["baseline_policy"])
    assert baseline.tolist() == solution.policy.tolist()
    gap = solution.values - solution.q_values[np.arange(16), policy]
    agree, as_good = int((policy == baseline).sum()), int(((policy != baseline) & (gap <= 1e-12)).sum())
    assert as_good >= 1 and policy[6] == 2 and baseline[6] == 0 and gap[6] <= 1e-12  # state 6: → learned, ← listed
    assert (
        f"  ({agree} of 16 states agree with the value-iteration policy; {as_good} more "
        f"{'takes' if as_good == 1 else 'take'} an action it rates just as good)"
    ) in result.stdout.splitlines()


def test_train_prints_the_chapter_output_shape(chapter_run):
    result, out = chapter_run
    assert result.returncode == 0, result.stderr
    lines = result.stdout.splitlines()
    assert lines[:5] == ["=== Q-Learning on FrozenLake ===", "States: 16, Actions: 4", "", "Training:", lines[4]]
    episodes = [line for line in lines if line.startswith("  Episode ")]
    assert [int(re.match(r"  Episode +(\d+): success = \d\.\d\d$", line).group(1)) for line in episodes] == list(
        range(1000, 10_001, 1000)
    )
    assert lines[4] == episodes[0] and lines[4].startswith("  Episode  1000: success = ")
    policy_at = lines.index("Learned policy:")
    assert all(re.fullmatch("  [←↓→↑]{4}", line) for line in lines[policy_at + 1 : policy_at + 5])
    assert re.search(r"^Final success rate \(1000 episodes\): \d\.\d\d$", result.stdout, re.M)
    assert lines[-1] == f"Run saved to {out}"


def test_train_summary_matches_the_exact_figures(chapter_run):
    result, out = chapter_run
    summary = json.loads((out / "summary.json").read_text())
    for key in (
        "command", "algo", "env_id", "seed", "episodes", "timesteps", "wall_seconds", "steps_per_second",
        "success_rate", "exact_success_rate", "baseline_success_rate", "optimal_success_rate", "exact_return",
        "baseline_return", "optimal_return", "policy", "model", "recording",
    ):  # fmt: skip
        assert key in summary, key
    assert summary["command"] == "train" and summary["algo"] == "q_learning" and summary["episodes"] == 10_000
    assert summary["exact_success_rate"] >= 0.70
    assert summary["optimal_success_rate"] == pytest.approx(0.7442, abs=5e-5)
    assert summary["baseline_success_rate"] == pytest.approx(0.7402, abs=5e-5)
    assert summary["exact_success_rate"] <= summary["optimal_success_rate"] + 1e-12
    assert summary["steps_per_second"] > 0 and summary["timesteps"] > 10_000
    assert f"learned policy     {summary['exact_success_rate']:.4f}" in result.stdout
    eval_lines = re.findall(r"Episode +\d+: success = (\d\.\d\d)", result.stdout)
    assert [f"{e['success_rate']:.2f}" for e in summary["eval_curve"]] == eval_lines
    assert {"config.yaml", "summary.json", "model.zip", "progress.csv", "recording.rrd"} <= {
        p.name for p in out.iterdir()
    }


def test_model_zip_reloads_with_the_learned_policy(chapter_run):
    from rltab import QLearning

    _, out = chapter_run
    model = QLearning.load(out / "model.zip")
    summary = json.loads((out / "summary.json").read_text())
    assert model.greedy_policy().tolist() == summary["policy"]
    header = (out / "progress.csv").read_text().splitlines()[0].split(",")
    assert "rollout/ep_rew_mean" in header


def test_eval_reports_the_same_exact_success(chapter_run):
    _, out = chapter_run
    summary = json.loads((out / "summary.json").read_text())
    for target in (out, out / "model.zip"):
        result = run_here("eval", str(target), "--episodes", "200")
        assert result.returncode == 0, result.stderr
        assert f"Exact success within 100 steps: {summary['exact_success_rate']:.4f}" in result.stdout


@pytest.mark.parametrize("engine", ["python", "compiled"])
def test_several_envs_train_exactly_the_episodes_asked_for(tmp_path, engine):
    out = tmp_path / engine
    args = ("--set", "env.n_envs=8", "--set", f"algo.engine={engine}", "--set", "train.episodes=1001",
            "--set", "eval.every=250", "--set", "logging.every=50")  # fmt: skip
    result = run_here("train", "configs/frozenlake.yaml", "--no-rerun", "--out", str(out), *args)
    assert result.returncode == 0, result.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["episodes"] == 1001 and summary["engine"] == engine
    assert [row["episode"] for row in summary["eval_curve"]] == [250, 500, 750, 1000]
    logged = [row["time/episodes"] for row in csv.DictReader((out / "progress.csv").open())]
    assert logged == ["250", "500", "750", "1000"]  # the logger dumps at exactly the evaluation points


def test_same_seed_same_results_and_seed_flag(tmp_path):
    short = ("--no-rerun", "--set", "train.episodes=500", "--set", "eval.every=500")
    runs = [run_here("train", "configs/frozenlake.yaml", *short, "--out", str(tmp_path / n), *extra)
            for n, extra in (("a", ()), ("b", ()), ("c", ("--seed", "5")))]  # fmt: skip
    assert all(r.returncode == 0 for r in runs), [r.stderr for r in runs]
    summaries = [json.loads((tmp_path / n / "summary.json").read_text()) for n in "abc"]
    from rltab import QLearning

    tables = [QLearning.load(tmp_path / n / "model.zip").q_tables for n in "abc"]
    assert tables[0].tobytes() == tables[1].tobytes()
    assert not np.array_equal(tables[0], tables[2])
    assert summaries[0]["seed"] == 0 and summaries[2]["seed"] == 5
    assert summaries[0]["eval_curve"] == summaries[1]["eval_curve"]


def test_q_learning_on_the_grid_recovers_the_optimal_policy(tmp_path):
    """Practice problem (f): the learned greedy policy is value iteration's (gamma 0.9), state for state."""
    result = run_here("train", "configs/grid3_qlearning.yaml", "--no-rerun", "--out", str(tmp_path / "f"))
    assert result.returncode == 0, result.stderr
    summary = json.loads((tmp_path / "f" / "summary.json").read_text())
    assert summary["policy"] == summary["baseline_policy"] == [1, 2, 2, 1, 2, 2, 1, 1, 1]
    assert "(9 of 9 states agree with the value-iteration policy)" in result.stdout


def test_train_refuses_a_solve_only_config_without_writing_anything(tmp_path):
    result = run_here("train", "configs/grid3.yaml", "--out", str(tmp_path / "never"))
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1 and "train" in result.stderr and "Traceback" not in result.stderr
    assert not (tmp_path / "never").exists()


def test_eval_refuses_a_corrupt_model(tmp_path):
    bad = tmp_path / "model.zip"
    bad.write_bytes(b"not a zip")
    result = run_here("eval", str(bad))
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1 and str(bad) in result.stderr and "Traceback" not in result.stderr


@pytest.mark.parametrize("engine", ["python", "compiled"])
def test_ctrl_c_saves_the_model_and_a_valid_recording(tmp_path, engine):
    out = tmp_path / "run"
    process = subprocess.Popen(
        [sys.executable, "-m", "rltab", "train", "configs/frozenlake.yaml", "--out", str(out),
         "--set", "train.episodes=100000000", "--set", f"algo.engine={engine}", "--set", "eval.every=2000"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    assert process.stdout is not None
    printed = []
    for line in process.stdout:  # the first evaluation is printed from inside learn: training is under way
        printed.append(line)
        if line.startswith("  Episode "):
            break
    process.send_signal(signal.SIGINT)
    stdout, stderr = process.communicate(timeout=600)
    stdout = "".join(printed) + stdout
    assert process.returncode == 130, stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["interrupted"] is True and summary["timesteps"] > 0
    from rltab import QLearning

    model = QLearning.load(out / "model.zip")
    assert model.greedy_policy().tolist() == summary["policy"]
    assert model.num_timesteps == summary["timesteps"]
    rerun = Path(sys.executable).with_name("rerun")
    verify = subprocess.run([str(rerun), "rrd", "verify", str(out / "recording.rrd")], capture_output=True, text=True)
    assert verify.returncode == 0, verify.stderr
    assert stdout.rstrip().endswith(f"Run saved to {out}")


def test_a_run_never_overwrites_another(tmp_path):
    config = tmp_path / "grid.yaml"
    config.write_text((ROOT / "configs" / "grid3_qlearning.yaml").read_text())
    first = run_here("train", str(config), "--no-rerun", "--set", "train.episodes=50", cwd=tmp_path)
    second = run_here("train", str(config), "--no-rerun", "--set", "train.episodes=50", cwd=tmp_path)
    assert first.returncode == second.returncode == 0
    every = yaml.safe_load(config.read_text())["eval"]["every"]
    assert f"Training: (no evaluation on the way: eval.every = {every} episodes)" in first.stdout.splitlines()
    dirs = sorted(p.name for p in (tmp_path / "runs").iterdir())
    assert len(dirs) == 2 and all(d.startswith("grid-") for d in dirs)
    os.sync()


@pytest.mark.parametrize(
    ("args", "key"),
    [
        (("train", "configs/taxi.yaml", "--set", "env.kwargs.fickle_passenger=true", "--set", "algo.engine=compiled"),
         "algo.engine"),
        (("sweep", "configs/frozenlake.yaml", "--workers", "0"), "--workers"),
        (("sweep", "configs/frozenlake.yaml", "--seeds", "0"), "--seeds"),
        (("sweep", "configs/taxi.yaml", "--set", "env.kwargs.fickle_passenger=true", "--set", "algo.engine=compiled"),
         "algo.engine"),
        (("sweep", "configs/frozenlake.yaml", "--set", "train.timesteps=5000"), "train.timesteps"),
        (("sweep", "configs/frozenlake.yaml", "--seed", "3", "--seeds", "2", "--workers", "-1"), "--workers"),
    ],
)  # fmt: skip
def test_refusals_leave_no_run_directory(tmp_path, args, key):
    out = tmp_path / "never"
    result = run_here(*args, "--out", str(out))
    assert result.returncode == 2, result.stderr
    assert result.stderr.count("\n") == 1 and key in result.stderr and "Traceback" not in result.stderr
    assert not out.exists()


def test_sweep_reports_the_spread_and_matches_single_runs(tmp_path):
    result = run_here("sweep", "configs/frozenlake.yaml", "--seeds", "4", "--set", "train.episodes=1000",
                        "--out", str(tmp_path / "s"))  # fmt: skip
    assert result.returncode == 0, result.stderr
    summary = json.loads((tmp_path / "s" / "summary.json").read_text())
    (point,) = summary["points"]
    assert point["seeds"] == [0, 1, 2, 3]
    assert point["optimal_success_rate"] == pytest.approx(0.7442, abs=5e-5)
    assert len(point["curve_episodes"]) == 20
    rows = (tmp_path / "s" / "results.csv").read_text().splitlines()
    header, third = rows[0].split(","), rows[3].split(",")
    assert len(rows) == 5 and third[header.index("seed")] == "2"
    single = run_here("train", "configs/frozenlake.yaml", "--no-rerun", "--seed", "2", "--set",
                        "train.episodes=1000", "--set", "eval.every=1000", "--out", str(tmp_path / "t"))  # fmt: skip
    assert single.returncode == 0, single.stderr
    trained = json.loads((tmp_path / "t" / "summary.json").read_text())
    # The same policy, evaluated alone here and in a batch there: equal up to summation order.
    assert trained["exact_success_rate"] == pytest.approx(float(third[header.index("exact_success")]), abs=1e-12)


def test_a_baseline_that_did_not_converge_is_reported_as_such(tmp_path):
    out = tmp_path / "run"
    result = run_here(
        "train", "configs/grid3_qlearning.yaml", "--no-rerun", "--quiet", "--out", str(out),
        "--set", "solve.max_iterations=3", "--set", "train.episodes=20",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "NOT converged in 3 iterations" in result.stdout
    assert json.loads((out / "summary.json").read_text())["converged"] is False


def test_tensorboard_format_without_tensorboard_names_the_extra(tmp_path, monkeypatch, capsys):
    """``logging.formats: [tensorboard]`` without the optional package: one line naming the extra, no run dir."""
    from rltab.cli import main

    monkeypatch.setitem(sys.modules, "tensorboard", None)  # what Python sees when tensorboard is not installed
    monkeypatch.chdir(ROOT)
    out = tmp_path / "never"
    status = main(["train", "configs/frozenlake.yaml", "--set", "logging.formats=[csv,tensorboard]", "--out", str(out)])
    assert status == 2
    assert capsys.readouterr().err == (
        "rltab: error: configs/frozenlake.yaml: logging.formats: tensorboard is not installed; "
        f"install it with pip install -e '{ROOT}[tensorboard]' (--set logging.formats=[csv,tensorboard])\n"
    )
    assert not out.exists()


def test_an_installed_package_names_the_extra_by_name(tmp_path):
    import importlib.util
    import shutil

    copy = tmp_path / "site-packages" / "rltab" / "errors.py"  # no pyproject.toml beside the package: installed
    copy.parent.mkdir(parents=True)
    shutil.copy(ROOT / "rltab" / "errors.py", copy)
    spec = importlib.util.spec_from_file_location("installed_errors", copy)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert module.install_hint("tensorboard") == "pip install 'rltab[tensorboard]'"
