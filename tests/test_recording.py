"""Rerun recordings: written by RunRecorder / RerunCallback, read back with RrdReader and checked by the CLI."""

from __future__ import annotations

import contextlib
import json
import re
import shutil
import signal
import subprocess
import sys
import textwrap
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import rerun as rr
from rerun.chunk import RrdReader

from rltab import planning
from rltab.callbacks import RerunCallback, RerunOutputFormat
from rltab.cli import main
from rltab.config import validate
from rltab.model import from_env
from rltab.planning import exact_success_many
from rltab.recording import APPLICATION_ID, ARROW_DIRECTIONS, RunRecorder

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"


@pytest.fixture(autouse=True)
def strict_rerun():
    """Make the SDK raise instead of warning, so a malformed log call fails the test."""
    previous = rr.strict_mode()
    rr.set_strict_mode(True)
    yield
    rr.set_strict_mode(previous)


# ------------------------------------------------------------------------------------------------- helpers


def rerun_command() -> list[str]:
    """The bundled ``rerun`` CLI: next to the interpreter, on PATH, or ``python -m rerun``."""
    beside = Path(sys.executable).with_name("rerun")
    if beside.exists():
        return [str(beside)]
    found = shutil.which("rerun")
    return [found] if found else [sys.executable, "-m", "rerun"]


def verify(path: Path) -> None:
    result = subprocess.run([*rerun_command(), "rrd", "verify", str(path)], capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr


def rows(path: Path, entity: str, component: str, timeline: str | None = None) -> list[tuple[Any, Any]]:
    """(time, value) of every row of ``component`` on ``entity``, sorted by time (None for static rows)."""
    found: list[tuple[Any, Any]] = []
    for chunk in RrdReader(path).store().stream():
        if chunk.entity_path != entity:
            continue
        batch = chunk.to_record_batch()
        if component not in batch.schema.names:
            continue
        values = batch.column(component).to_pylist()
        if timeline is None:
            times = [None] * len(values)
        elif timeline in batch.schema.names:
            times = batch.column(timeline).to_pylist()
        else:
            continue
        found.extend(zip(times, values, strict=True))
    return sorted(found, key=lambda row: -1 if row[0] is None else row[0])


def entities(path: Path) -> set[str]:
    return {chunk.entity_path for chunk in RrdReader(path).store().stream()}


def tensor(value: list[dict[str, Any]]) -> np.ndarray:
    """A ``TensorData`` cell read back as an array."""
    data = value[0]
    return np.asarray(data["buffer"], dtype=np.float64).reshape(data["shape"])


def depth_values(value: list[Any]) -> np.ndarray:
    """A ``DepthImage:buffer`` cell (float64 bytes) read back as a flat array."""
    return np.frombuffer(bytes(value[0]), dtype=np.float64)


def scalars(path: Path, entity: str, timeline: str = "episode") -> tuple[np.ndarray, np.ndarray]:
    found = rows(path, entity, "Scalars:scalars", timeline)
    return np.array([t for t, _ in found]), np.array([v[0] for _, v in found])


def blueprint_views(path: Path) -> dict[str, str]:
    """View display name -> class identifier, read from the blueprint store of the file."""
    reader = RrdReader(path)
    stores = reader.blueprints()
    assert stores, "the file holds no blueprint store"
    assert stores[0].application_id == APPLICATION_ID
    views: dict[str, str] = {}
    found_viewport = False
    for chunk in reader.store(store=stores[0]).stream():
        found_viewport |= chunk.entity_path == "/viewport"
        batch = chunk.to_record_batch()
        if "ViewBlueprint:class_identifier" in batch.schema.names:
            kind = batch.column("ViewBlueprint:class_identifier").to_pylist()[-1][0]
            name = ""
            if "ViewBlueprint:display_name" in batch.schema.names:
                name = batch.column("ViewBlueprint:display_name").to_pylist()[-1][0]
            views[name] = kind
    assert found_viewport, "the blueprint has no viewport"
    return views


def frozen_lake(**kwargs: Any):
    env = gym.make("FrozenLake-v1", **kwargs)
    model = from_env(env, "FrozenLake-v1")
    return env, model, planning.value_iteration(model, 0.99, 1e-10)


def frozen_lake_config():
    return validate({"name": "test run", "env": {"id": "FrozenLake-v1"}, "train": {"episodes": 100}}, "test")


def expected_vectors(model, policy: np.ndarray) -> np.ndarray:
    """Arrow directions of a policy over the non-absorbing cells of FrozenLake (holes and goal have none)."""
    cells = np.asarray(model.cells).ravel()
    keep = np.flatnonzero(~np.isin(cells, ["H", "G"]))
    return np.array([ARROW_DIRECTIONS[model.action_arrows[a]] for a in policy[keep]])


# ------------------------------------------------------------------------------------------------- solve


def test_solve_recording_grid3(tmp_path: Path) -> None:
    out = tmp_path / "grid3"
    assert main(["solve", str(CONFIGS / "grid3.yaml"), "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    path = out / "recording.rrd"
    verify(path)

    recording = RrdReader(path).recordings()[0]
    assert recording.application_id == APPLICATION_ID and not APPLICATION_ID.startswith("rerun_example_")

    iterations = summary["iterations"]
    frames = rows(path, "/solve/values", "DepthImage:buffer", "iteration")
    assert frames[-1][0] == iterations
    np.testing.assert_allclose(depth_values(frames[-1][1]), summary["values"], rtol=0, atol=1e-9)
    assert [t for t, _ in frames] == list(range(1, iterations + 1))  # every sweep of a small solve
    fmt = rows(path, "/solve/values", "DepthImage:format")[0][1][0]
    assert (fmt["height"], fmt["width"]) == (3, 3)

    times, deltas = scalars(path, "/solve/max_change", "iteration")
    assert len(times) == iterations and list(times) == list(range(1, iterations + 1))
    assert deltas[-1] < 1e-6 < deltas[0]

    arrows = rows(path, "/solve/policy", "Arrows2D:vectors", "iteration")
    assert len(arrows) == 1 and arrows[0][0] == iterations and len(arrows[0][1]) == 9
    q_values = tensor(rows(path, "/solve/q_values", "Tensor:data", "iteration")[-1][1])
    assert q_values.shape == (9, 4)
    np.testing.assert_array_equal(np.argmax(q_values, axis=1), summary["policy"])
    summary_text = rows(path, "/summary", "TextDocument:text")[0][1][0]
    assert f"| iterations | {iterations} |" in summary_text
    assert {"/config", "/map", "/map/cells", "/map/markers"} <= entities(path)

    views = blueprint_views(path)
    assert views["log10 of the largest change per sweep"] == "TimeSeries"
    assert views["V per iteration, final policy"] == "2D"
    assert views["Config"] == "TextDocument" and views["Q(s, a)"] == "Tensor"


def test_solve_recording_frozenlake_skips_absorbing_cells(tmp_path: Path) -> None:
    out = tmp_path / "fl"
    assert main(["solve", str(CONFIGS / "frozenlake_solve.yaml"), "--out", str(out)]) == 0
    path = out / "recording.rrd"
    verify(path)
    summary = json.loads((out / "summary.json").read_text())
    _, model, _ = frozen_lake()
    vectors = np.asarray(rows(path, "/solve/policy", "Arrows2D:vectors", "iteration")[-1][1])
    np.testing.assert_allclose(vectors / 0.7, expected_vectors(model, np.array(summary["policy"])), atol=1e-6)
    frames = rows(path, "/solve/values", "DepthImage:buffer", "iteration")
    np.testing.assert_allclose(depth_values(frames[-1][1]), summary["values"], rtol=0, atol=1e-9)


def test_solve_recording_thins_heat_maps_of_long_solves(tmp_path: Path) -> None:
    _, model, _ = frozen_lake()
    path = tmp_path / "long.rrd"
    rng = np.random.default_rng(0)
    with RunRecorder.for_solve(path, model, None) as recorder:
        for sweep in range(1, 1001):
            recorder.log_sweep(sweep, rng.random(16), 1.0 / sweep)
        final = rng.random(16)
        solution = planning.Solution(final, np.zeros((16, 4)), np.zeros(16, dtype=int), 1000, False, np.ones(1000))
        recorder.log_solution(solution, {"iterations": 1000})
    verify(path)
    times = [t for t, _ in rows(path, "/solve/values", "DepthImage:buffer", "iteration")]
    assert times[:200] == list(range(1, 201)) and times[-1] == 1000 and len(times) == 200 + 80
    np.testing.assert_array_equal(
        depth_values(rows(path, "/solve/values", "DepthImage:buffer", "iteration")[-1][1]), final
    )
    assert len(scalars(path, "/solve/max_change", "iteration")[0]) == 1000


# ------------------------------------------------------------------------------------------------- train recorder


def test_train_recorder_frozenlake_contents(tmp_path: Path) -> None:
    _, model, baseline = frozen_lake()
    path = tmp_path / "train.rrd"
    rng = np.random.default_rng(1)
    snapshots = {episode: rng.random((2, 16, 4)) for episode in (100, 200, 300)}
    with RunRecorder.for_train(path, model, frozen_lake_config(), baseline, n_tables=2) as recorder:
        for episode, q_tables in snapshots.items():
            recorder.log_snapshot(episode, q_tables)
        recorder.log_curves(np.arange(1, 4), {"episode_return": [0.0, 1.0, 0.0], "epsilon": [1.0, 0.9, 0.8]})
        recorder.log_curves(np.arange(4, 6), {"episode_return": [1.0, 1.0], "epsilon": [0.7, 0.6]})
        recorder.log_curves([100, 200, 300], {"eval_success": [0.1, float("nan"), 0.5]})
        recorder.log_summary({"final_success_rate": 0.5, "values": list(range(40))})
    verify(path)

    last = snapshots[300]
    for index, suffix in enumerate("ab"):
        found = rows(path, f"/learned/q_table/{suffix}", "Tensor:data", "episode")
        assert [t for t, _ in found] == [100, 200, 300]
        np.testing.assert_array_equal(tensor(found[-1][1]), last[index])
        assert tensor(found[-1][1]).shape == (16, 4)
    mean = last.mean(axis=0)
    values = rows(path, "/learned/values", "DepthImage:buffer", "episode")
    np.testing.assert_array_equal(depth_values(values[-1][1]), mean.max(axis=1))
    vectors = np.asarray(rows(path, "/learned/policy", "Arrows2D:vectors", "episode")[-1][1])
    np.testing.assert_allclose(vectors / 0.7, expected_vectors(model, np.argmax(mean, axis=1)), atol=1e-6)

    times, returns = scalars(path, "/curves/episode_return")
    assert list(times) == [1, 2, 3, 4, 5] and list(returns) == [0.0, 1.0, 0.0, 1.0, 1.0]
    times, epsilon = scalars(path, "/curves/epsilon")
    assert list(times) == [1, 2, 3, 4, 5] and np.allclose(epsilon, [1.0, 0.9, 0.8, 0.7, 0.6])
    times, success = scalars(path, "/curves/eval_success")
    assert list(times) == [100, 300] and list(success) == [0.1, 0.5]  # NaN is skipped
    _, baseline_success = scalars(path, "/curves/baseline_success")
    expected = planning.evaluate_policy_exact(model, baseline.policy).success
    assert np.allclose(baseline_success, expected)
    for name in ("episode_return", "epsilon", "eval_success"):
        assert rows(path, f"/curves/{name}", "SeriesLines:names")

    optimal = rows(path, "/optimal/values", "DepthImage:buffer")
    np.testing.assert_allclose(depth_values(optimal[0][1]), baseline.values, atol=1e-12)
    np.testing.assert_allclose(tensor(rows(path, "/optimal/q_values", "Tensor:data")[0][1]), baseline.q_values)
    assert "final_success_rate" in rows(path, "/summary", "TextDocument:text")[0][1][0]
    assert "FrozenLake-v1" in rows(path, "/config", "TextDocument:text")[0][1][0]

    views = blueprint_views(path)
    assert views["Learned: max Q, greedy policy"] == "2D" and views["Optimal: V*, policy"] == "2D"
    assert views["Q table a"] == "Tensor" and views["Q table b"] == "Tensor"
    assert views["Success rate"] == "TimeSeries"


def test_train_recorder_without_baseline_colours_each_snapshot_by_its_own_range(tmp_path: Path) -> None:
    """Without V* to fix the scale, each snapshot's heat map spans its own max-Q values; a table that is still
    constant (a fresh one is all zeros) gets a range of width 1 around its value."""
    _, model, _ = frozen_lake()
    path = tmp_path / "ranges.rrd"
    rng = np.random.default_rng(3)
    snapshots = {100: np.zeros((1, 16, 4)), 200: rng.normal(size=(1, 16, 4)), 300: rng.normal(size=(1, 16, 4))}
    with RunRecorder.for_train(path, model, frozen_lake_config()) as recorder:
        recorder.log_snapshots(list(snapshots), np.stack(list(snapshots.values())))
    verify(path)
    found = rows(path, "/learned/values", "DepthImage:depth_range", "episode")
    assert [t for t, _ in found] == [100, 200, 300]
    expected = [(-0.5, 0.5)] + [(q[0].max(axis=1).min(), q[0].max(axis=1).max()) for q in list(snapshots.values())[1:]]
    for (_, recorded), (low, high) in zip(found, expected, strict=True):
        assert recorded[0] == pytest.approx([low, high], abs=1e-12)


def test_train_recorder_single_table_and_flush(tmp_path: Path) -> None:
    _, model, baseline = frozen_lake()
    path = tmp_path / "single.rrd"
    q = np.arange(64, dtype=float).reshape(1, 16, 4)
    with RunRecorder.for_train(path, model, {"name": "plain dict config"}, baseline, n_tables=1) as recorder:
        recorder.log_snapshot(7, q)
        recorder.flush()
        q = q + 1.0  # the recorder keeps a copy: later changes to the caller's array are not recorded
        recorder.log_snapshot(8, q[0])  # (S, A) is accepted for one table
        with pytest.raises(ValueError, match="shape"):
            recorder.log_snapshot(9, np.zeros((2, 16, 4)))
    verify(path)
    found = rows(path, "/learned/q_table", "Tensor:data", "episode")
    assert [t for t, _ in found] == [7, 8]
    np.testing.assert_array_equal(tensor(found[0][1]), np.arange(64.0).reshape(16, 4))
    np.testing.assert_array_equal(tensor(found[1][1]), q[0])


def test_train_recorder_non_grid_env_uses_bar_charts(tmp_path: Path) -> None:
    env = gym.make("Taxi-v4")
    model = from_env(env, "Taxi-v4")
    baseline = planning.value_iteration(model, 0.99, 1e-8)
    path = tmp_path / "taxi.rrd"
    q = np.random.default_rng(2).random((1, 500, 6))
    with RunRecorder.for_train(path, model, None, baseline) as recorder:
        recorder.log_snapshot(50, q)
    verify(path)
    bars = rows(path, "/learned/values", "BarChart:values", "episode")
    np.testing.assert_array_equal(tensor(bars[-1][1]), q[0].max(axis=1))
    np.testing.assert_allclose(tensor(rows(path, "/optimal/values", "BarChart:values")[0][1]), baseline.values)
    assert "/learned/policy" not in entities(path)
    assert blueprint_views(path)["Learned: max Q"] == "BarChart"


def test_train_recorder_sdk_fallback_paths_record_the_same(tmp_path: Path) -> None:
    """The per-row SDK calls used when the batched Arrow columns cannot be built give the same contents."""
    _, model, baseline = frozen_lake()
    q = np.random.default_rng(4).random((3, 1, 16, 4))
    for fast in (True, False):
        path = tmp_path / f"fast_{fast}.rrd"
        with RunRecorder.for_train(path, model, None, baseline) as recorder:
            recorder._fast_tensors = recorder._fast_scalars = fast
            for episode, tables in zip((10, 20, 30), q, strict=True):
                recorder.log_snapshot(episode, tables)
            recorder.log_curves([10, 20, 30], {"exact_success": [0.1, 0.2, 0.3]})
        verify(path)
        found = rows(path, "/learned/q_table", "Tensor:data", "episode")
        assert [t for t, _ in found] == [10, 20, 30]
        np.testing.assert_array_equal(tensor(found[-1][1]), q[-1, 0])
        assert list(scalars(path, "/curves/exact_success")[1]) == [0.1, 0.2, 0.3]


def test_spawn_without_display_records_the_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    _, model, _ = frozen_lake()
    for name in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setattr(sys, "platform", "linux")
    path = tmp_path / "spawn.rrd"
    with pytest.warns(UserWarning, match="no display"), RunRecorder.for_train(path, model, None, spawn=True) as rec:
        rec.log_snapshot(1, np.zeros((1, 16, 4)))
    verify(path)


def test_recording_valid_after_exception(tmp_path: Path) -> None:
    _, model, baseline = frozen_lake()
    path = tmp_path / "error.rrd"
    with pytest.raises(RuntimeError, match="boom"), RunRecorder.for_train(path, model, None, baseline) as recorder:
        recorder.log_snapshot(100, np.ones((1, 16, 4)))
        recorder.log_curves([1, 2], {"episode_return": [0.0, 1.0]})
        raise RuntimeError("boom")
    assert recorder.closed
    verify(path)
    assert [t for t, _ in rows(path, "/learned/q_table", "Tensor:data", "episode")] == [100]
    assert len(scalars(path, "/curves/episode_return")[0]) == 2


@contextlib.contextmanager
def ctrl_c_inside(monkeypatch: pytest.MonkeyPatch, target: Any, name: str) -> Iterator[None]:
    """Python's own Ctrl-C handler, a SIGINT raised whenever ``target.name`` is called, and the
    ``KeyboardInterrupt`` the block must raise."""
    original = getattr(target, name)

    def interrupted(*args: Any, **kwargs: Any) -> Any:
        signal.raise_signal(signal.SIGINT)
        return original(*args, **kwargs)

    monkeypatch.setattr(target, name, interrupted)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):
            yield
    finally:
        signal.signal(signal.SIGINT, previous)


def test_a_ctrl_c_during_a_flush_is_raised_once_the_batch_is_sent(tmp_path: Path, monkeypatch) -> None:
    """The SDK runs on the caller's thread, so a Ctrl-C can arrive inside a flush: it waits until every entity of
    the batch is sent, and the recording still holds all of it."""
    _, model, baseline = frozen_lake()
    path = tmp_path / "flush.rrd"
    recorder = RunRecorder.for_train(path, model, None, baseline)
    recorder.log_snapshots([10, 20], np.zeros((2, 1, 16, 4)))
    recorder.log_curves([1, 2], {"episode_return": [0.0, 1.0], "epsilon": [0.9, 0.8]})
    with ctrl_c_inside(monkeypatch, recorder, "_send_series"):
        recorder.flush()
    recorder.close()
    verify(path)
    assert [t for t, _ in rows(path, "/learned/q_table", "Tensor:data", "episode")] == [10, 20]
    assert list(scalars(path, "/curves/episode_return")[1]) == [0.0, 1.0]
    assert list(scalars(path, "/curves/epsilon")[1]) == [0.9, 0.8]


def test_a_ctrl_c_while_a_solve_recording_closes_keeps_its_sweeps(tmp_path: Path, monkeypatch) -> None:
    """Closing sends the buffered sweeps; a Ctrl-C that arrives meanwhile is raised once they are in the file."""
    _, model, _ = frozen_lake()
    path = tmp_path / "solve.rrd"
    recorder = RunRecorder.for_solve(path, model, None)
    for iteration in (1, 2, 3):
        recorder.log_sweep(iteration, np.full(16, float(iteration)), 1.0 / iteration)
    with ctrl_c_inside(monkeypatch, recorder, "_send_heat_maps"):
        recorder.close()
    verify(path)
    assert [t for t, _ in rows(path, "/solve/values", "DepthImage:buffer", "iteration")] == [1, 2, 3]
    assert list(scalars(path, "/solve/max_change", "iteration")[0]) == [1, 2, 3]


def test_recording_valid_after_keyboard_interrupt(tmp_path: Path) -> None:
    _, model, _ = frozen_lake()
    path = tmp_path / "interrupt.rrd"
    with pytest.raises(KeyboardInterrupt), RunRecorder.for_solve(path, model, None) as recorder:
        recorder.log_sweep(1, np.zeros(16), 1.0)
        recorder.log_sweep(2, np.ones(16), 0.5)
        raise KeyboardInterrupt
    verify(path)
    assert len(scalars(path, "/solve/max_change", "iteration")[0]) == 2
    recorder.close()  # closing twice is harmless


def test_recording_valid_when_never_closed(tmp_path: Path) -> None:
    """A process that dies of an uncaught exception without closing still leaves a valid file."""
    path = tmp_path / "unclosed.rrd"
    script = textwrap.dedent(
        f"""
        import gymnasium as gym, numpy as np
        from rltab.model import from_env
        from rltab.recording import RunRecorder
        model = from_env(gym.make("FrozenLake-v1"), "FrozenLake-v1")
        recorder = RunRecorder.for_train({str(path)!r}, model, None)
        recorder.log_snapshot(5, np.ones((1, 16, 4)))
        raise SystemExit("stopped without close")
        """
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=tmp_path)
    assert result.returncode == 1, result.stderr
    verify(path)
    assert [t for t, _ in rows(path, "/learned/q_table", "Tensor:data", "episode")] == [5]


def test_rerun_output_format_forwards_logger_scalars(tmp_path: Path) -> None:
    from stable_baselines3.common.logger import Logger

    _, model, _ = frozen_lake()
    path = tmp_path / "logger.rrd"
    with RunRecorder.for_train(path, model, None) as recorder:
        logger = Logger(folder=None, output_formats=[RerunOutputFormat(recorder)])
        for step, loss in ((100, 0.5), (200, 0.25)):
            logger.record("train/loss", loss)
            logger.record("time/fps", np.int64(1000))
            logger.record("train/name", "text is skipped")
            logger.record("hidden", 1.0, exclude="rerun")
            logger.dump(step=step)
        logger.close()
        assert not recorder.closed
    verify(path)
    times, values = scalars(path, "/logs/train/loss", "step")
    assert list(times) == [100, 200] and list(values) == [0.5, 0.25]
    assert list(scalars(path, "/logs/time/fps", "step")[1]) == [1000.0, 1000.0]
    assert not {"/logs/hidden", "/logs/train/name"} & entities(path)


@pytest.mark.parametrize("env_id,kwargs", [("FrozenLake-v1", {}), ("FrozenLake8x8-v1", {}), ("Taxi-v4", {})])
def test_exact_success_many_matches_planning(env_id: str, kwargs: dict[str, Any]) -> None:
    model = from_env(gym.make(env_id, **kwargs), env_id)
    policies = np.random.default_rng(3).integers(0, model.n_actions, size=(6, model.n_states))
    policies = np.concatenate([policies, policies[:2]])  # repeats are evaluated once
    cache: dict[bytes, float] = {}
    fast = exact_success_many(model, policies, model.time_limit, cache)
    expected = [planning.evaluate_policy_exact(model, p, model.time_limit).success for p in policies]
    np.testing.assert_allclose(fast, expected, rtol=0, atol=1e-12)
    assert len(cache) == 6


# ------------------------------------------------------------------------------------------------- train path (SB3)


def _learn_with_callback(tmp_path: Path, algorithm: str = "QLearning", **kwargs: Any):
    import rltab

    env, _, baseline = frozen_lake()
    model = getattr(rltab, algorithm)("TabularPolicy", env, seed=0, **kwargs)
    path = tmp_path / f"{algorithm}.rrd"
    callback = RerunCallback(path, every=100, baseline=baseline)
    model.learn(total_timesteps=20_000, callback=callback)
    return model, callback, path, baseline


def _check_train_recording(model, callback, path: Path) -> None:
    verify(path)
    assert callback.recorder is not None and callback.recorder.closed
    history = model.episode_history
    count = len(history.returns)
    assert count > 200
    # Curves: means over blocks of curve_every (every // 10 = 10) episodes, at each block's last episode.
    size = callback.curve_every
    assert size == 10
    ends = [*range(size, count + 1, size)] + ([count] if count % size else [])
    times, returns = scalars(path, "/curves/episode_return")
    assert list(times) == ends
    for name, values in (("episode_return", history.returns), ("episode_length", history.lengths),
                         ("epsilon", history.epsilons), ("td_error", history.td_errors)):  # fmt: skip
        blocks = [values[end - size : end] if end % size == 0 else values[end - end % size : end] for end in ends]
        np.testing.assert_allclose(scalars(path, f"/curves/{name}")[1], [block.mean() for block in blocks])

    paths = ["/learned/q_table"] if model.q_tables.shape[0] == 1 else ["/learned/q_table/a", "/learned/q_table/b"]
    for index, entity in enumerate(paths):
        found = rows(path, entity, "Tensor:data", "episode")
        snapshot_times = [t for t, _ in found]
        assert snapshot_times[-1] == count
        assert all(t % 100 == 0 for t in snapshot_times[:-1]) and len(snapshot_times) >= count // 100
        np.testing.assert_array_equal(tensor(found[-1][1]), model.q_tables[index])

    exact_times, exact = scalars(path, "/curves/exact_success")
    assert list(exact_times) == snapshot_times
    greedy = np.argmax(model.q_tables.mean(axis=0), axis=1)
    tabular = model.tabular_model
    assert exact[-1] == pytest.approx(planning.evaluate_policy_exact(tabular, greedy, tabular.time_limit).success)
    distance_times, distance = scalars(path, "/curves/distance_to_optimal")
    assert list(distance_times) == snapshot_times and np.all(distance >= 0)
    acted = planning.reachable(tabular, greedy)  # the distance is over the states the greedy policy acts in
    gap = np.abs(model.q_tables.mean(axis=0).max(axis=1) - callback.baseline.values)[acted]
    assert distance[-1] == pytest.approx(gap.max())


def test_train_recording_compiled_engine(tmp_path: Path) -> None:
    model, callback, path, _ = _learn_with_callback(tmp_path, engine="auto")
    assert RerunCallback.chunk_safe and model.engine_used == "compiled"
    _check_train_recording(model, callback, path)


def test_train_recording_python_engine(tmp_path: Path) -> None:
    model, callback, path, _ = _learn_with_callback(tmp_path, engine="python")
    assert model.engine_used == "python"
    _check_train_recording(model, callback, path)


def test_train_recording_double_q_tables(tmp_path: Path) -> None:
    model, callback, path, _ = _learn_with_callback(tmp_path, algorithm="DoubleQLearning")
    assert model.q_tables.shape[0] == 2
    _check_train_recording(model, callback, path)


def test_train_recording_every_episode_with_curve_every_one(tmp_path: Path) -> None:
    import rltab

    env, _, baseline = frozen_lake()
    model = rltab.QLearning("TabularPolicy", env, seed=0)
    path = tmp_path / "all.rrd"
    model.learn(total_timesteps=3_000, callback=RerunCallback(path, every=50, baseline=baseline, curve_every=1))
    history = model.episode_history
    times, returns = scalars(path, "/curves/episode_return")
    assert list(times) == list(range(1, len(history) + 1))
    np.testing.assert_array_equal(returns, history.returns)
    np.testing.assert_array_equal(scalars(path, "/curves/episode_length")[1], history.lengths)


def test_train_recording_second_learn_gets_its_own_file(tmp_path: Path) -> None:
    model, callback, path, _ = _learn_with_callback(tmp_path)
    model.learn(total_timesteps=2_000, callback=callback)
    second = path.with_name(f"{path.stem}-2{path.suffix}")
    verify(path)
    verify(second)


def test_train_recording_with_open_recorder(tmp_path: Path) -> None:
    import rltab

    env, tabular, baseline = frozen_lake()
    path = tmp_path / "shared.rrd"
    with RunRecorder.for_train(path, tabular, frozen_lake_config(), baseline) as recorder:
        model = rltab.QLearning("TabularPolicy", env, seed=1)
        callback = RerunCallback(recorder, every=50, baseline=baseline)
        model.learn(total_timesteps=5_000, callback=callback)
        assert not recorder.closed  # a recorder passed in is left open for its owner
        recorder.log_summary({"done": True})
    verify(path)
    found = rows(path, "/learned/q_table", "Tensor:data", "episode")
    np.testing.assert_array_equal(tensor(found[-1][1]), model.q_tables[0])


def test_train_recording_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cli"
    argv = ["train", str(CONFIGS / "frozenlake.yaml"), "--out", str(out), "--quiet", "--set", "train.episodes=2000",
            "--set", "eval.every=500"]  # fmt: skip
    assert main(argv) == 0
    printed = capsys.readouterr().out
    path = out / "recording.rrd"
    # The last Q-table in the recording is the one saved in model.zip.
    from rltab import QLearning

    saved = QLearning.load(out / "model.zip").q_tables
    np.testing.assert_array_equal(tensor(rows(path, "/learned/q_table", "Tensor:data", "episode")[-1][1]), saved[0])
    # One success point per greedy evaluation, at its episode, with the value printed on the terminal.
    episodes, values = scalars(path, "/curves/eval_success")
    assert list(episodes) == [500, 1000, 1500, 2000]
    assert [f"{v:.2f}" for v in values] == re.findall(r"Episode +\d+: success = (\d\.\d\d)", printed)
    verify(path)
    names = entities(path)
    assert {"/learned/q_table", "/learned/values", "/learned/policy", "/optimal/values", "/config", "/summary"} <= names
    assert {"/curves/eval_success", "/curves/exact_success", "/curves/episode_return"} <= names
    assert list(scalars(path, "/curves/episode_return")[0]) == list(range(10, 2001, 10))  # blocks of every // 10


def test_distance_to_optimal_is_over_the_states_the_policy_acts_in_and_reaches_zero(tmp_path):
    """Deterministic FrozenLake, alpha = 1: the values along the greedy path become V* exactly, while states off it
    (rarely or never visited) keep values far from V*."""
    from rltab import QLearning

    env = gym.make("FrozenLake-v1", is_slippery=False)
    model = QLearning("TabularPolicy", env, seed=0, gamma=0.9, learning_rate=1.0, exploration_decay=0.9,
                      exploration_final_eps=0.0)  # fmt: skip
    baseline = planning.value_iteration(model.tabular_model, 0.9, 1e-12)
    path = tmp_path / "run.rrd"
    model.learn(10**8, max_episodes=400, callback=RerunCallback(str(path), every=100, baseline=baseline))
    _, distance = scalars(path, "/curves/distance_to_optimal")
    assert distance[-1] < 1e-9
    assert np.max(np.abs(model.q_table.max(axis=1) - baseline.values)) > 0.1  # over all states it would not be 0
