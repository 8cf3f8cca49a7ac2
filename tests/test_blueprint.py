"""The recordings' blueprints and visual content, read back from the .rrd files: what the viewer opens on."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import rerun.blueprint as rrb
from rerun.chunk import RrdReader

from rltab import planning
from rltab.blueprint import CELL_CLASSES
from rltab.cli import main
from rltab.config import validate
from rltab.model import from_env
from rltab.recording import RunRecorder

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = ROOT / "configs"
CLASS_ID = {label: class_id for class_id, _, label, _ in CELL_CLASSES}


def last_values(path: Path, blueprint: bool = False) -> dict[str, dict[str, Any]]:
    """Entity path -> component -> its last logged value, of the recording or of its blueprint store."""
    reader = RrdReader(path)
    store = reader.store(store=reader.blueprints()[0]) if blueprint else reader.store()
    found: dict[str, dict[str, Any]] = {}
    for chunk in store.stream():
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            if ":" in name:
                values = [v for v in batch.column(name).to_pylist() if v is not None]
                if values:
                    found.setdefault(chunk.entity_path, {})[name] = values[-1]
    return found


def boundary_kinds(path: Path, component: str) -> list[tuple[str, str]]:
    """(start, end) kinds ('Infinite', 'CursorRelative', ...) of every time range stored in ``component``."""
    reader = RrdReader(path)
    kinds = []
    for chunk in reader.store(store=reader.blueprints()[0]).stream():
        batch = chunk.to_record_batch()
        if component not in batch.schema.names:
            continue
        ranges = batch.column(component).flatten()
        if "range" in [ranges.type.field(i).name for i in range(ranges.type.num_fields)]:
            ranges = ranges.field("range")
        start, end = ranges.field("start"), ranges.field("end")
        for s, e in zip(start.type_codes.to_pylist(), end.type_codes.to_pylist(), strict=True):
            kinds.append((start.type.field(s).name, end.type.field(e).name))
    return kinds


def views(path: Path) -> dict[str, dict[str, Any]]:
    """View name -> class, origin, contents and the view's own blueprint properties."""
    store = last_values(path, blueprint=True)
    found = {}
    for entity, values in store.items():
        if "ViewBlueprint:class_identifier" not in values:
            continue
        properties: dict[str, Any] = {}
        for child, child_values in store.items():
            if child.startswith(entity + "/"):
                properties.update(child_values)
        found[values["ViewBlueprint:display_name"][0]] = {
            "class": values["ViewBlueprint:class_identifier"][0],
            "origin": values["ViewBlueprint:space_origin"][0],
            "contents": properties.get("ViewContents:query", []),
            **properties,
        }
    return found


def text_labels(values: dict[str, dict[str, Any]], entity: str) -> list[str]:
    return values[entity]["Points2D:labels"]


def assert_time_panel(path: Path, timeline: str) -> None:
    panel = last_values(path, blueprint=True)["/time_panel"]
    assert panel["TimePanelBlueprint:timeline"] == [timeline]
    # Following on a finished recording: the cursor opens on the last time and nothing plays.
    assert panel["TimePanelBlueprint:play_state"] == [rrb.components.PlayState.Following.value]


def assert_whole_run_series(path: Path, found: dict[str, dict[str, Any]], timeline: str) -> None:
    series = [v for v in found.values() if v["class"] == "TimeSeries"]
    assert series and all(v["VisibleTimeRanges:ranges"][0]["timeline"] in (timeline, "step") for v in series)
    assert set(boundary_kinds(path, "VisibleTimeRanges:ranges")) == {("Infinite", "Infinite")}
    assert set(boundary_kinds(path, "TimeAxis:view_range")) == {("Infinite", "Infinite")}
    assert len(boundary_kinds(path, "TimeAxis:view_range")) == len(series)


def assert_views_populated(path: Path, found: dict[str, dict[str, Any]]) -> None:
    """Every entity a view names exists in the recording (no view is left empty by a wrong path)."""
    entities = {chunk.entity_path for chunk in RrdReader(path).store().stream()}
    for name, view in found.items():
        paths = [p for p in view["contents"] if not p.startswith("$")] or [view["origin"]]
        for entry in paths:
            prefix = entry.removesuffix("/**")
            assert any(e == prefix or e.startswith(prefix + "/") for e in entities), (name, entry)


# ------------------------------------------------------------------------------------------------- train


def test_train_recording_blueprint_and_content(tmp_path: Path) -> None:
    env = gym.make("FrozenLake-v1")
    model = from_env(env, "FrozenLake-v1")
    baseline = planning.value_iteration(model, 0.99, 1e-10)
    config = validate({"name": "glance", "env": {"id": "FrozenLake-v1"}, "train": {"episodes": 300}}, "test")
    path = tmp_path / "train.rrd"
    rng = np.random.default_rng(3)
    snapshots = {episode: rng.random((16, 4)) for episode in (100, 200, 300)}
    with RunRecorder.for_train(path, model, config, baseline) as recorder:
        for episode, table in snapshots.items():
            recorder.log_snapshot(episode, table)
        recorder.log_curves([100, 200, 300], {"eval_success": [0.1, 0.4, 0.5], "epsilon": [0.9, 0.8, 0.7]})
        recorder.log_summary({"final_success_rate": 0.5})

    assert_time_panel(path, "episode")
    found = views(path)
    assert_whole_run_series(path, found, "episode")

    learned = found["Learned: max Q, greedy policy"]
    assert learned["class"] == "2D" and learned["origin"] == "/"
    assert {"/learned/values", "/learned/scale", "/learned/value_labels", "/learned/policy"} <= set(learned["contents"])
    assert {"/map/terminal", "/map/markers"} <= set(learned["contents"])
    assert found["Optimal: V*, policy"]["contents"][0] == "/optimal/values"
    q_view = found["Q table (learned)"]
    assert q_view["class"] == "Tensor" and q_view["origin"] == "/learned/q_table"
    assert q_view["TensorSliceSelection:width"][0]["dimension"] == 1  # actions across
    assert q_view["TensorSliceSelection:height"][0]["dimension"] == 0  # states down
    assert q_view["TensorViewFit:scaling"] == [rrb.components.ViewFit.Fill.value]
    assert found["Q* (optimal)"]["origin"] == "/optimal/q_values"
    success = found["Success rate"]
    assert success["contents"] == ["/curves/eval_success", "/curves/exact_success", "/curves/baseline_success"]
    assert success["ScalarAxis:range"] == [[0.0, 1.0]]
    assert found["SB3 logger (step timeline)"]["VisibleTimeRanges:ranges"][0]["timeline"] == "step"
    assert found["Map"]["contents"] == ["/map/cells", "/map/markers", "/map/legend/**"]

    values = last_values(path)
    # Values written on the cells at the last snapshot (holes and the goal carry a disc instead).
    cells = np.asarray(model.cells).ravel()
    acting = np.flatnonzero(~np.isin(cells, ["H", "G"]))
    expected = [f"{v:.2f}" for v in snapshots[300].max(axis=1)[acting]]
    assert text_labels(values, "/learned/value_labels") == expected
    assert text_labels(values, "/optimal/value_labels") == [f"{v:.2f}" for v in baseline.values[acting]]
    # The colour scale carries the value range (the exact baseline's, shared by both heat maps).
    low, high = baseline.values.min(), baseline.values.max()
    assert text_labels(values, "/optimal/scale_ticks") == [f"{high:.3g}", f"{low:.3g}"]
    assert values["/learned/scale"]["DepthImage:depth_range"][0] == pytest.approx([low, high])
    # Terminal cells: the goal is marked as a goal, not drawn like a hole.
    terminal = np.flatnonzero(np.isin(cells, ["H", "G"]))
    ids = values["/map/terminal"]["Points2D:class_ids"]
    assert ids == [CLASS_ID["goal"] if cells[s] == "G" else CLASS_ID["hole"] for s in terminal]
    assert ids.count(CLASS_ID["goal"]) == 1
    # The legend: the annotation context names and colours every class, the swatches name those present.
    context = values["/map"]["AnnotationContext:context"][0]
    assert {c["class_id"]: c["class_description"]["info"]["label"] for c in context} == {
        class_id: label for class_id, _, label, _ in CELL_CLASSES
    }
    assert text_labels(values, "/map/legend/names") == ["free", "start", "hole", "goal"]
    assert values["/map/legend"]["Points2D:class_ids"] == [0, 1, 2, 4]
    # The Q-table names its actions.
    assert values["/learned/q_table"]["Tensor:data"][0]["names"] == ["state", "action ← ↓ → ↑"]
    # The config document shows the discount the baseline used.
    text = values["/config"]["TextDocument:text"][0]
    assert "solve:\n  method: value_iteration\n  gamma: 0.99" in text


def test_train_run_fills_every_view(tmp_path: Path) -> None:
    out = tmp_path / "run"
    args = ["train", str(CONFIGS / "frozenlake.yaml"), "--out", str(out), "--quiet", "--set", "train.episodes=2000"]
    assert main(args) == 0
    path = out / "recording.rrd"
    assert_time_panel(path, "episode")
    found = views(path)
    assert_views_populated(path, found)
    assert_whole_run_series(path, found, "episode")


# ------------------------------------------------------------------------------------------------- solve


def test_solve_recording_blueprint_and_content(tmp_path: Path) -> None:
    out = tmp_path / "grid3"
    assert main(["solve", str(CONFIGS / "grid3.yaml"), "--out", str(out), "--set", "solve.gamma=0.8"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    path = out / "recording.rrd"

    assert_time_panel(path, "iteration")
    found = views(path)
    assert_whole_run_series(path, found, "iteration")
    assert_views_populated(path, found)
    changes = found["log10 of the largest change per sweep"]
    assert changes["contents"] == ["/solve/log10_max_change"]
    assert found["V per iteration, final policy"]["contents"][:3] == ["/solve/values", "/solve/policy", "/solve/scale"]
    assert found["Q(s, a)"]["class"] == "Tensor" and found["Q(s, a)"]["origin"] == "/solve/q_values"

    reader = RrdReader(path).store()
    series: dict[str, list[float]] = {}
    for chunk in reader.stream():
        batch = chunk.to_record_batch()
        if chunk.entity_path in ("/solve/max_change", "/solve/log10_max_change") and "Scalars:scalars" in (
            batch.schema.names
        ):
            series.setdefault(chunk.entity_path, []).extend(v[0] for v in batch.column("Scalars:scalars").to_pylist())
    np.testing.assert_allclose(series["/solve/log10_max_change"], np.log10(series["/solve/max_change"]))
    assert len(series["/solve/max_change"]) == summary["iterations"]

    values = last_values(path)
    assert text_labels(values, "/solve/value_labels") == [f"{v:.2f}" for v in summary["values"]]
    assert values["/solve/q_values"]["Tensor:data"][0]["names"] == ["state", "action ↑ → ↓ ←"]
    assert values["/solve/value_labels"]["Points2D:show_labels"] == [True]
    text = values["/config"]["TextDocument:text"][0]
    assert "gamma: 0.8" in text and summary["gamma"] == 0.8
    assert "algo:" not in text and "train:" not in text and "env:\n  id: rltab/GridWorld-v0" in text


def test_policy_iteration_recording_plots_policy_changes(tmp_path: Path) -> None:
    out = tmp_path / "pi"
    args = ["solve", str(CONFIGS / "grid3.yaml"), "--out", str(out), "--set", "solve.method=policy_iteration"]
    assert main(args) == 0
    found = views(out / "recording.rrd")
    assert found["Policy changes per iteration"]["contents"] == ["/solve/max_change"]
    assert "/solve/log10_max_change" not in {c.entity_path for c in RrdReader(out / "recording.rrd").store().stream()}


def test_an_env_without_a_map_shows_its_config_once(tmp_path: Path) -> None:
    env = gym.make("Taxi-v4")
    model = from_env(env, "Taxi-v4")
    config = validate({"name": "taxi", "env": {"id": "Taxi-v4"}, "train": {"episodes": 100}}, "test")
    path = tmp_path / "train.rrd"
    with RunRecorder.for_train(path, model, config, planning.value_iteration(model, 0.99, 1e-8)) as recorder:
        recorder.log_snapshot(100, np.zeros((500, 6)))
    names = [
        values["ViewBlueprint:display_name"][0]
        for values in last_values(path, blueprint=True).values()
        if "ViewBlueprint:display_name" in values
    ]
    assert names.count("Config") == 1 and names.count("Summary") == 1 and "Map" not in names
