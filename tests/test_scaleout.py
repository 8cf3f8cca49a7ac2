"""Scaling out on real servers: two ``rltab tune`` processes sharing one study on a throwaway PostgreSQL server,
and ``--ray`` on a local Ray instance giving the local results. Skipped, with the reason, only where the
server cannot be started."""

from __future__ import annotations

import csv
import glob
import json
import os
import pwd
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
from collections import Counter
from pathlib import Path
from typing import Any

import optuna
import pytest
from test_tune import TUNE

from rltab.cli import main
from rltab.scaleout import LocalExecutor, chunked_map

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture
def postgres_url():
    """A PostgreSQL server in a temporary directory on a free local port (as the ``postgres`` user under root)."""
    pytest.importorskip("psycopg", reason="PostgreSQL's driver is not installed (pip install 'rltab[postgres]')")
    initdb = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb")) or [shutil.which("initdb") or ""]
    if not initdb[-1]:
        pytest.skip("PostgreSQL server binaries not found (apt-get install postgresql)")
    bindir = Path(initdb[-1]).parent
    home = Path(tempfile.mkdtemp(prefix="rltab-pg-"))
    run_as: list[str] = []
    if os.geteuid() == 0:  # the server refuses to run as root
        user = pwd.getpwnam("postgres" if "postgres" in {p.pw_name for p in pwd.getpwall()} else "nobody")
        os.chown(home, user.pw_uid, user.pw_gid)
        run_as = ["runuser", "-u", user.pw_name, "--"]
    port, data = free_port(), home / "data"

    def pg(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([*run_as, *args], capture_output=True, text=True, timeout=120, check=False)

    steps = [
        (str(bindir / "initdb"), "-D", str(data), "-U", "postgres", "--auth=trust", "-E", "UTF8"),
        (str(bindir / "pg_ctl"), "-D", str(data), "-l", str(home / "log"), "-w", "-t", "60", "start", "-o",
         f"-p {port} -k {home} -c listen_addresses=127.0.0.1"),
        (str(bindir / "createdb"), "-h", "127.0.0.1", "-p", str(port), "-U", "postgres", "rltab"),
    ]  # fmt: skip
    for step in steps:
        result = pg(*step)
        if result.returncode != 0:
            pg(str(bindir / "pg_ctl"), "-D", str(data), "-m", "immediate", "stop")
            shutil.rmtree(home, ignore_errors=True)
            reason = f"cannot start a PostgreSQL server: {Path(step[0]).name}: {result.stderr.strip()[:200]}"
            print(reason)
            pytest.skip(reason)
    yield f"postgresql://postgres@127.0.0.1:{port}/rltab"
    pg(str(bindir / "pg_ctl"), "-D", str(data), "-m", "fast", "-w", "stop")
    shutil.rmtree(home, ignore_errors=True)


@pytest.mark.slow
def test_two_processes_share_one_study_on_postgresql(tmp_path, postgres_url):
    config = tmp_path / "tune.yaml"
    config.write_text(TUNE, encoding="utf-8")

    def command(i: int) -> list[str]:
        run = str(tmp_path / f"run{i}")
        args = ["--storage", postgres_url, "--study-name", "shared", "--trials", "5", "--seeds", "2", "--out", run]
        return [sys.executable, "-m", "rltab", "tune", str(config), *args]

    processes = [subprocess.Popen(command(i), cwd=ROOT, stderr=subprocess.PIPE, text=True) for i in range(2)]
    for process in processes:
        _, stderr = process.communicate(timeout=300)
        assert process.returncode == 0, stderr
    study = optuna.load_study(study_name="shared", storage=postgres_url.replace("://", "+psycopg://", 1))
    trials = study.trials
    assert sorted(t.number for t in trials) == list(range(10))  # none lost, none counted twice
    assert {t.state for t in trials} <= {optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED}
    workers = Counter(t.user_attrs["worker"] for t in trials)
    assert sorted(workers.values()) == [5, 5] and len(workers) == 2
    for i in range(2):
        assert json.loads((tmp_path / f"run{i}" / "summary.json").read_text())["trials_this_run"] == 5
    # the two processes really worked on the study at the same time: their spans of trials overlap (a span is
    # five trials long, so this holds however slow the machine, unless one process ran all of them alone)
    spans = [
        (min(t.datetime_start for t in mine), max(t.datetime_complete for t in mine))
        for mine in ([t for t in trials if t.user_attrs["worker"] == w] for w in workers)
    ]
    (a_start, a_end), (b_start, b_end) = spans
    assert a_start < b_end and b_start < a_end
    # the study's best is in the last run's best.yaml
    best = study.best_trial
    last = max((tmp_path / f"run{i}" for i in range(2)), key=lambda p: (p / "summary.json").stat().st_mtime)
    assert json.loads((last / "summary.json").read_text())["best_value"] == best.value


@pytest.fixture(scope="module")
def local_ray():
    try:
        import ray
    except ImportError:
        pytest.skip("Ray is not installed (pip install 'rltab[ray]')")
    try:
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    except Exception as exc:
        reason = f"cannot start a local Ray instance: {exc}"
        print(reason)
        pytest.skip(reason)
    yield ray
    ray.shutdown()


def drop_timings(value: Any) -> Any:
    """``value`` without the keys that are timings (``seconds``, ``train_seconds``, ``steps_per_second``...)."""
    if isinstance(value, dict):
        return {k: drop_timings(v) for k, v in value.items() if "second" not in k}
    if isinstance(value, list):
        return [drop_timings(v) for v in value]
    return value


def sweep_outputs(run: Path) -> tuple[Any, list[dict[str, str]]]:
    """What a sweep found, without its timings: summary.json and the rows of results.csv."""
    with open(run / "results.csv", newline="") as file:
        rows = drop_timings(list(csv.DictReader(file)))
    return drop_timings(json.loads((run / "summary.json").read_text())), rows


SWEEP = ["sweep", "configs/frozenlake.yaml", "--seeds", "5", "--set", "train.episodes=800", "--no-plots"]
GRID = ["--grid", "algo.learning_rate=0.1,0.5"]


@pytest.mark.slow
@pytest.mark.parametrize("grid", [[], GRID], ids=["seeds", "grid"])
def test_sweep_on_ray_gives_the_local_results(tmp_path, local_ray, grid):
    assert main([*SWEEP, *grid, "--out", str(tmp_path / "local")]) == 0
    assert main([*SWEEP, *grid, "--out", str(tmp_path / "ray"), "--ray"]) == 0
    local, on_ray = sweep_outputs(tmp_path / "local"), sweep_outputs(tmp_path / "ray")
    assert on_ray == local
    assert len(local[1]) == 5 * (2 if grid else 1)
    assert len({row["exact_success"] for row in local[1]}) > len(local[1]) // 2  # seeds differ: a mix-up shows


@pytest.mark.slow
def test_tune_on_ray_gives_the_local_results(tmp_path, local_ray):
    config = tmp_path / "tune.yaml"
    config.write_text(TUNE, encoding="utf-8")
    args = ["tune", str(config), "--trials", "6", "--seeds", "2", "--set", "tune.pruner=none"]
    assert main([*args, "--jobs", "2", "--out", str(tmp_path / "local")]) == 0
    assert main([*args, "--ray", "--out", str(tmp_path / "ray")]) == 0
    tables = []
    for run in ("local", "ray"):
        with open(tmp_path / run / "trials.csv", newline="") as file:
            tables.append([(r["number"], r["value"], r["algo.learning_rate"]) for r in csv.DictReader(file)])
    assert tables[0] == tables[1] and len(tables[0]) == 6


def test_seeds_split_over_slots_give_the_sweep_of_one_job_per_point(tmp_path):
    """What ``--ray`` relies on: the points' seeds trained in separate chunks and joined give the same sweep."""
    from rltab.runner.sweep import _joined, _seed_chunks, run_sweep

    executor = LocalExecutor(slots=3, threads=1)
    try:
        args = ("configs/frozenlake.yaml", ["train.episodes=500"], 4)
        chunked = run_sweep(*args, out=str(tmp_path / "chunked"), grid_options=GRID[1:], plots=False,
                            map_fn=chunked_map(executor, _seed_chunks, _joined))  # fmt: skip
    finally:
        executor.close()
    whole = run_sweep(*args, out=str(tmp_path / "whole"), grid_options=GRID[1:], plots=False)
    assert sweep_outputs(chunked) == sweep_outputs(whole)


def rltab_without(blocked: list[str], args: list[str]) -> subprocess.CompletedProcess:
    """``rltab ARGS`` in a fresh interpreter where the modules ``blocked`` cannot be imported."""
    code = (
        f"import sys\nfor name in {blocked!r}: sys.modules[name] = None\n"
        f"from rltab.cli import main\nsys.exit(main({args!r}))"
    )
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize(
    "blocked, args, message",
    [
        (["ray"], ["sweep", "configs/frozenlake.yaml", "--seeds", "2", "--ray"], f"pip install -e '{ROOT}[ray]'"),
        (
            ["psycopg", "psycopg2"],
            ["--storage", "postgresql://u@127.0.0.1:9/x"],
            f"pip install -e '{ROOT}[postgres]'",
        ),
    ],
)
def test_a_missing_extra_is_one_line_naming_it(tmp_path, blocked, args, message):
    if args[0].startswith("--"):
        config = tmp_path / "tune.yaml"
        config.write_text(TUNE, encoding="utf-8")
        args = ["tune", str(config), *args]
    out = tmp_path / "run"
    result = rltab_without(blocked, [*args, "--out", str(out)])
    assert result.returncode == 2, result.stderr
    assert result.stderr.count("\n") == 1 and message in result.stderr, result.stderr
    assert not out.exists()


def test_an_unreachable_ray_head_is_one_line_and_no_run_dir(tmp_path):
    pytest.importorskip("ray")
    out = tmp_path / "run"
    address = f"127.0.0.1:{free_port()}"
    result = rltab_without(
        [], ["sweep", "configs/frozenlake.yaml", "--seeds", "2", "--ray", address, "--out", str(out)]
    )
    assert result.returncode == 2 and result.stderr.count("\n") == 1, result.stderr
    assert f"--ray {address}: cannot reach a Ray head" in result.stderr
    assert not out.exists()


@pytest.mark.slow
def test_an_interrupted_ray_sweep_keeps_the_points_that_finished(tmp_path):
    """Ctrl-C after the first point's line: the points whose every Ray task had finished are saved, the others
    are cancelled (not reported as failed), and the local Ray instance ends with the command."""
    pytest.importorskip("ray")
    from test_hardening import interrupt

    out = tmp_path / "sweep"
    labels = [f"algo.learning_rate=0.{i}" for i in range(1, 10)]
    grid = "algo.learning_rate=" + ",".join(label.partition("=")[2] for label in labels)
    sweep = ["sweep", "configs/frozenlake.yaml", "--seeds", "2", "--grid", grid, "--set", "train.episodes=30000"]
    status, printed = interrupt([*sweep, "--ray", "--out", str(out)], "  1/9 algo.learning_rate=", signal.SIGINT)
    assert status == 130 and "Traceback" not in printed and "failed" not in printed, printed
    summary = json.loads((out / "summary.json").read_text())
    kept = [point["label"] for point in summary["points"]]
    assert summary["status"] == "interrupted" and 1 <= len(kept) < 9
    assert sorted(kept + summary["points_not_run"]) == labels
    assert f"Interrupted: saving the {len(kept)} of 9 points that finished." in printed
    with (out / "results.csv").open(newline="") as file:
        rows = list(csv.DictReader(file))
    assert sorted(f"algo.learning_rate={row['algo.learning_rate']}" for row in rows) == sorted(kept * 2)  # 2 seeds
