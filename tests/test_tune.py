"""``rltab tune``: the search space, rungs that are exact points of the learning curve, pruning, storage, resume,
failed trials, Ctrl-C and the run directory's outputs, on small budgets of 4x4 FrozenLake."""

from __future__ import annotations

import csv
import json
import signal
import subprocess
import sys
from importlib.util import find_spec
from pathlib import Path

import numpy as np
import optuna
import pytest
import yaml
from test_recording import rows, verify

from rltab.cli import main
from rltab.config import load_config
from rltab.engine.many import train_many
from rltab.tuning import at_episodes, rung_budgets, with_params

ROOT = Path(__file__).resolve().parents[1]

TUNE = """\
name: tune test
env: {id: FrozenLake-v1, kwargs: {map_name: 4x4, is_slippery: true}}
algo: {name: q_learning, learning_rate: 0.1, exploration: {decay: 0.99}}
train: {episodes: 900, seed: 0}
tune:
  space:
    algo.learning_rate: {low: 0.01, high: 0.9, log: true}
    algo.exploration.decay: {low: 0.9, high: 0.999}
  rungs: 3
  seed: 3
"""


def write(tmp_path: Path, text: str = TUNE, name: str = "tune.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def tune(*args: str) -> int:
    return main(["tune", *args])


def trials_csv(run: Path) -> list[dict[str, str]]:
    with open(run / "trials.csv", newline="", encoding="utf-8") as file:
        return list(csv.DictReader(file))


def test_rung_budgets_grow_by_the_factor_up_to_the_full_budget():
    assert rung_budgets(900, 3, 3) == [100, 300, 900]
    assert rung_budgets(100_000, 4, 3) == [3703, 11111, 33333, 100_000]
    assert rung_budgets(5, 4, 3) == [1, 5]  # tiny budgets: no repeated rungs
    assert rung_budgets(900, 1, 3) == [900]


@pytest.mark.parametrize("schedule", [{"decay": 0.99}, {"fraction": 0.5, "decay": None}])
def test_a_rung_is_the_full_run_at_that_episode(tmp_path, schedule):
    """What pruning is fed: a short run's greedy policy is the long run's at that point, exactly."""
    config = load_config(write(tmp_path))
    config = with_params(config.to_dict(), {f"algo.exploration.{k}": v for k, v in schedule.items()}, "test")
    seeds = [0, 1, 2, 3]
    full = train_many(config, seeds, checkpoint_every=100)
    for index, episodes in enumerate(full.checkpoints[:3]):
        short = train_many(at_episodes(config, int(episodes)), seeds)
        np.testing.assert_array_equal(short.exact_success, full.checkpoint_success[:, index])
    assert at_episodes(config, 300).train.episodes == 300 and config.train.episodes == 900


def test_a_study_writes_its_outputs_and_best_yaml_reproduces_the_best_value(tmp_path, capsys):
    run = tmp_path / "run"
    assert tune(str(write(tmp_path)), "--trials", "8", "--seeds", "4", "--out", str(run)) == 0
    out = capsys.readouterr().out
    assert {p.name for p in run.iterdir()} >= {
        "best.yaml", "trials.csv", "summary.json", "config.yaml", "study.db", "recording.rrd",
        "optimization_history.png", "param_importances.png",
    }  # fmt: skip
    for png in ("optimization_history.png", "param_importances.png"):
        assert (run / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    table = trials_csv(run)
    assert [int(r["number"]) for r in table] == list(range(8))
    assert {r["state"] for r in table} <= {"COMPLETE", "PRUNED"}
    complete = [r for r in table if r["state"] == "COMPLETE"]
    summary = json.loads((run / "summary.json").read_text())
    best = max(complete, key=lambda r: float(r["value"]))
    assert summary["best_trial"] == int(best["number"])
    assert summary["best_value"] == pytest.approx(float(best["value"]), abs=0)
    assert summary["trials"]["complete"] + summary["trials"]["pruned"] == 8
    assert summary["seeds"] == [0, 1, 2, 3] and summary["trials_this_run"] == 8

    # best.yaml is a plain config (no tune section) whose training gives the best value again, exactly
    data = yaml.safe_load((run / "best.yaml").read_text())
    assert "tune" not in data
    best_config = load_config(run / "best.yaml")
    assert best_config.algo.learning_rate == summary["best_params"]["algo.learning_rate"]
    assert best_config.algo.exploration.decay == summary["best_params"]["algo.exploration.decay"]
    again = train_many(best_config, summary["seeds"]).exact_success.mean()
    assert again == summary["best_value"]
    as_given = train_many(load_config(write(tmp_path)), summary["seeds"]).exact_success.mean()
    assert summary["default_value"] == as_given
    assert f"Best: trial {best['number']}" in out
    assert ("The config as given did better" in out) == (as_given > summary["best_value"])

    # the recording holds the objective of every trial on the trial timeline, and the best so far
    verify(run / "recording.rrd")
    objective = rows(run / "recording.rrd", "/tune/objective", "Scalars:scalars", "trial")
    assert [t for t, _ in objective] == list(range(8))
    assert [v[0] for _, v in objective] == pytest.approx([float(r["value"]) for r in table])
    best_curve = [v[0] for _, v in rows(run / "recording.rrd", "/tune/best", "Scalars:scalars", "trial")]
    assert best_curve[-1] == pytest.approx(summary["best_value"])


def test_pruned_trials_stop_at_a_rung_with_its_exact_value(tmp_path):
    run = tmp_path / "run"
    assert tune(str(write(tmp_path)), "--trials", "10", "--seeds", "3", "--out", str(run)) == 0
    pruned = [r for r in trials_csv(run) if r["state"] == "PRUNED"]
    assert pruned, "successive halving pruned nothing in 10 trials"
    config = load_config(write(tmp_path))
    for row in pruned[:2]:
        episodes = int(row["last_episode"])
        assert episodes in (100, 300)
        params = {"algo.learning_rate": float(row["algo.learning_rate"])}
        params["algo.exploration.decay"] = float(row["algo.exploration.decay"])
        trial_config = at_episodes(with_params(config.to_dict(), params, "test"), episodes)
        assert train_many(trial_config, [0, 1, 2]).exact_success.mean() == float(row["value"])


def test_a_tuned_budget_runs_trials_whole_with_integer_values(tmp_path, capsys):
    text = TUNE.replace(
        "    algo.exploration.decay: {low: 0.9, high: 0.999}\n", "    train.episodes: {low: 100, high: 400}\n"
    )
    run = tmp_path / "run"
    assert tune(str(write(tmp_path, text)), "--trials", "3", "--seeds", "2", "--out", str(run)) == 0
    assert "No pruning" in capsys.readouterr().out
    config = load_config(write(tmp_path, text))
    for row in trials_csv(run):
        assert row["state"] == "COMPLETE" and row["last_episode"] == ""  # one job, nothing reported
        params = {"algo.learning_rate": float(row["algo.learning_rate"]), "train.episodes": int(row["train.episodes"])}
        assert 100 <= params["train.episodes"] <= 400
        value = train_many(with_params(config.to_dict(), params, "test"), [0, 1]).exact_success.mean()
        assert value == float(row["value"])


def test_same_storage_and_study_name_resume_the_study(tmp_path, capsys):
    storage = f"sqlite:///{tmp_path / 'shared.db'}"
    config = str(write(tmp_path))
    common = ["--storage", storage, "--seeds", "2", "--set", "tune.pruner=none"]
    assert tune(config, "--trials", "3", "--out", str(tmp_path / "a"), *common) == 0
    assert tune(config, "--trials", "2", "--out", str(tmp_path / "b"), "--no-rerun", *common) == 0
    assert "resumed: 3 trials so far" in capsys.readouterr().out
    assert (tmp_path / "a" / "recording.rrd").is_file() and not (tmp_path / "b" / "recording.rrd").exists()
    assert (tmp_path / "b" / "optimization_history.png").is_file()  # --no-rerun keeps the plots
    table = trials_csv(tmp_path / "b")
    assert [int(r["number"]) for r in table] == list(range(5))
    assert trials_csv(tmp_path / "a") == table[:3]  # the first run's trials, unchanged
    study = optuna.load_study(study_name="tune", storage=storage)
    assert len(study.trials) == 5


def test_a_trial_the_env_refuses_fails_and_the_study_goes_on(tmp_path, capsys):
    text = TUNE.replace(
        "    algo.exploration.decay: {low: 0.9, high: 0.999}\n", "    env.kwargs.map_name: {choices: [4x4, 5x5]}\n"
    )
    run = tmp_path / "run"
    assert tune(str(write(tmp_path, text)), "--trials", "6", "--seeds", "2", "--out", str(run)) == 0
    table = trials_csv(run)
    failed = [r for r in table if r["state"] == "FAIL"]
    assert failed and all(r["env.kwargs.map_name"] == "5x5" for r in failed)
    assert all("5x5" in r["fail_reason"] for r in failed)
    assert any(r["state"] == "COMPLETE" for r in table) and len(table) == 6
    assert " failed: " in capsys.readouterr().out


BAD_SPACES = {
    "empty space": ("tune:\n  space: {}\n", "tune.space: allowed: a mapping"),
    "no tune section": ("", "tune: missing"),
    "low above high": ("tune:\n  space:\n    algo.gamma: {low: 0.9, high: 0.5}\n", "low < high"),
    "range and choices": ("tune:\n  space:\n    algo.gamma: {low: 0.1, high: 0.5, choices: [1]}\n", "or {choices"),
    "unknown key": ("tune:\n  space:\n    algo.gama: {low: 0.5, high: 0.9}\n", "unknown key 'gama'"),
    "unknown spec key": ("tune:\n  space:\n    algo.gamma: {low: 0.5, hi: 0.9}\n", "unknown key 'hi'"),
    "a section": ("tune:\n  space:\n    algo.exploration: {low: 0.5, high: 0.9}\n", "is a section"),
    "out of the schema": ("tune:\n  space:\n    algo.learning_rate: {low: 0.5, high: 2}\n", "2 is not allowed"),
    "bad choice": ("tune:\n  space:\n    algo.name: {choices: [sarsa, dqn]}\n", "'dqn' is not allowed"),
    "the seeds": ("tune:\n  space:\n    train.seed: {low: 0, high: 9}\n", "every trial trains on the same seeds"),
    "float for an int": ("tune:\n  space:\n    train.episodes: {low: 10, high: 20.5}\n", "takes an integer"),
}


@pytest.mark.parametrize("case", BAD_SPACES)
def test_a_bad_search_space_is_one_line_and_no_run_dir(tmp_path, capsys, case):
    section, message = BAD_SPACES[case]
    text = TUNE.split("tune:\n")[0] + section
    out = tmp_path / "run"
    assert tune(str(write(tmp_path, text)), "--trials", "1", "--out", str(out)) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err and "tune.yaml" in err, err
    assert not out.exists()


@pytest.mark.parametrize(
    "url, message",
    [
        # without the postgres extra (psycopg), the one line names the missing driver and the extra instead
        ("postgresql://nobody@127.0.0.1:9/none", "cannot open" if find_spec("psycopg") else "[postgres]"),
        ("sqlite:////no/such/dir/study.db", "cannot open"),
        ("nonsense", "cannot open"),
    ],
)
def test_an_unreachable_storage_is_one_line_and_no_run_dir(tmp_path, capsys, url, message):
    out = tmp_path / "run"
    assert tune(str(write(tmp_path)), "--storage", url, "--out", str(out)) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err and "--storage" in err, err
    assert not out.exists()


def test_a_study_name_with_another_search_space_is_refused(tmp_path, capsys):
    storage = f"sqlite:///{tmp_path / 'shared.db'}"
    args = ["--storage", storage, "--study-name", "s", "--trials", "1", "--seeds", "1"]
    assert tune(str(write(tmp_path)), *args, "--out", str(tmp_path / "a")) == 0
    other = TUNE.replace("high: 0.999}", "high: 0.99}")
    out = tmp_path / "b"
    assert tune(str(write(tmp_path, other, "other.yaml")), *args, "--out", str(out)) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "another search space" in err
    assert not out.exists()
    assert len(optuna.load_study(study_name="s", storage=storage).trials) == 1


def test_ctrl_c_finishes_the_running_trial_keeps_the_study_and_exits_130(tmp_path):
    run = tmp_path / "run"
    config = write(tmp_path)
    process = subprocess.Popen(
        [sys.executable, "-m", "rltab", "tune", str(config), "--trials", "1000", "--seeds", "2", "--out", str(run),
         "--set", "train.episodes=20000"],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    assert process.stdout is not None
    for line in process.stdout:
        if line.startswith("  trial "):
            break
    process.send_signal(signal.SIGINT)
    stdout, stderr = process.communicate(timeout=120)
    assert process.returncode == 130, stderr
    assert "Best so far: trial " in stdout
    summary = json.loads((run / "summary.json").read_text())
    assert summary["interrupted"] is True and summary["default_value"] is None and summary["status"] == "interrupted"
    assert (run / "best.yaml").is_file() and not (run / "INCOMPLETE").exists()
    study = optuna.load_study(study_name="tune", storage=f"sqlite:///{run / 'study.db'}")
    states = {t.state for t in study.trials}
    assert states <= {optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED}  # none left running
    assert len(study.trials) == summary["trials_this_run"] >= 1


def test_a_search_that_finds_nothing_better_says_so(tmp_path, capsys):
    """A space of learning rates far below the config's own: the config as given wins, and the command says so."""
    space = "tune: {space: {algo.learning_rate: {low: 0.0001, high: 0.0002}}, pruner: none, seed: 0}\n"
    config = write(tmp_path, TUNE[: TUNE.index("tune:")] + space)
    assert tune(str(config), "--trials", "2", "--seeds", "2", "--out", str(tmp_path / "run")) == 0
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["default_value"] > summary["best_value"]
    assert "The config as given did better: keep it" in capsys.readouterr().out


LONG_SECOND_TRIAL = """\
env: {id: FrozenLake-v1, kwargs: {map_name: 4x4, is_slippery: true}}
algo: {name: q_learning, exploration: {decay: 0.99}}
train: {episodes: 900, seed: 0}
tune: {space: {train.episodes: {choices: [2000, 100000000]}}, pruner: none, seed: 10}
"""  # this seed's first trial trains 2,000 episodes, its second 10^8


@pytest.mark.parametrize("times", [1, 2], ids=["second", "second and third"])
def test_a_second_ctrl_c_stops_the_running_trial_and_the_command_ends_in_seconds(tmp_path, times):
    """A third Ctrl-C on the heels of the second changes nothing: no trial is left RUNNING, no thread runs on."""
    from test_hardening import interrupt

    run = tmp_path / "run"
    config = write(tmp_path, LONG_SECOND_TRIAL)
    args = ["tune", str(config), "--trials", "5", "--seeds", "2", "--jobs", "2", "--out", str(run)]  # 0, 1 at once
    status, printed = interrupt(
        args, "  trial   0 complete", signal.SIGINT, then="Interrupted: waiting for the ", then_times=times
    )
    assert status == 130 and "Traceback" not in printed, printed
    assert "  trial   1 failed: interrupted  (train.episodes=100000000)" in printed
    study = optuna.load_study(study_name="tune", storage=f"sqlite:///{run / 'study.db'}")
    assert [(t.state.name, t.params) for t in study.trials[:2]] == [
        ("COMPLETE", {"train.episodes": 2000}),
        ("FAIL", {"train.episodes": 100_000_000}),
    ]
    assert {t.state.name for t in study.trials} <= {"COMPLETE", "FAIL"}  # a trial 2 asked as 0 ended: either
    summary = json.loads((run / "summary.json").read_text())
    assert summary["status"] == "interrupted" and not (run / "INCOMPLETE").exists()


def test_ctrl_c_before_the_first_trial_keeps_the_study(tmp_path):
    """A Ctrl-C between the study's creation and the trials' own handling of Ctrl-C: the run is saved whole."""
    from test_hardening import interrupt

    run = tmp_path / "run"
    status, printed = interrupt(["tune", str(write(tmp_path)), "--out", str(run)], "rltab-test: at trials",
                                signal.SIGINT, hook="trials")  # fmt: skip
    assert status == 130 and "Traceback" not in printed and "No trial completed yet." in printed, printed
    summary = json.loads((run / "summary.json").read_text())
    assert (summary["status"], summary["trials_this_run"]) == ("interrupted", 0) and not (run / "INCOMPLETE").exists()
    assert sorted(path.name for path in run.iterdir()) == [
        "config.yaml", "recording.rrd", "study.db", "summary.json", "trials.csv"
    ]  # fmt: skip


NO_GOAL = """\
env: {id: rltab/GridWorld-v0, kwargs: {layout: ["S..", "...", "..T"], rewards: {T: 5}}}
algo: {name: q_learning, exploration: {decay: 0.99}}
train: {episodes: 300}
tune:
  space:
    algo.learning_rate: {low: 0.05, high: 0.9}
"""


def test_without_goal_cells_the_objective_is_the_exact_return(tmp_path, capsys):
    config = write(tmp_path, NO_GOAL)
    run = tmp_path / "run"
    assert tune(str(config), "--trials", "2", "--seeds", "2", "--set", "tune.pruner=none", "--out", str(run)) == 0
    assert "mean exact return over 2 seeds" in capsys.readouterr().out
    row = trials_csv(run)[0]
    trial_config = with_params(
        load_config(config).to_dict(), {"algo.learning_rate": float(row["algo.learning_rate"])}, "t"
    )
    assert train_many(trial_config, [0, 1]).exact_return.mean() == float(row["value"])
    out = tmp_path / "refused"
    assert tune(str(config), "--set", "tune.metric=success", "--out", str(out)) == 2
    assert "tune.metric: rltab/GridWorld-v0 has no goal states; allowed: return" in capsys.readouterr().err
    assert not out.exists()
