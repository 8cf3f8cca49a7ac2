"""The command's start-up runs with the cyclic garbage collector paused, and every way out turns it back on."""

from __future__ import annotations

import gc
from pathlib import Path

import pytest

from rltab import cli, startup

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _collector_restored():
    yield
    gc.unfreeze()
    gc.enable()


def test_loaded_freezes_start_up_and_collects_again() -> None:
    frozen = gc.get_freeze_count()
    with startup.collector_paused():
        assert not gc.isenabled()
        kept = [[] for _ in range(1000)]  # what start-up builds
        startup.loaded()
        assert gc.isenabled() and gc.get_freeze_count() >= frozen + len(kept)
        startup.loaded()  # once only
    assert gc.isenabled()


def test_a_command_that_fails_before_loading_turns_the_collector_back_on() -> None:
    with pytest.raises(RuntimeError), startup.collector_paused():
        raise RuntimeError("bad config")
    assert gc.isenabled()
    assert cli.main(["train", str(ROOT / "configs" / "frozenlake.yaml"), "--set", "algo.gamma=2"]) == 2
    assert gc.isenabled()


def test_outside_a_command_nothing_changes() -> None:
    frozen = gc.get_freeze_count()
    startup.loaded()  # e.g. run_train called in-process
    assert gc.isenabled() and gc.get_freeze_count() == frozen
    gc.disable()  # a caller that turned the collector off keeps it off
    with startup.collector_paused():
        startup.loaded()
    assert not gc.isenabled() and gc.get_freeze_count() == frozen


def test_solve_runs_with_the_collector_on(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from rltab import planning

    seen = []
    value_iteration = planning.value_iteration
    monkeypatch.setattr(
        planning, "value_iteration", lambda *a, **k: seen.append(gc.isenabled()) or value_iteration(*a, **k)
    )
    out = tmp_path / "run"
    assert cli.main(["solve", str(ROOT / "configs" / "grid3.yaml"), "--no-rerun", "--out", str(out)]) == 0
    assert seen == [True] and (out / "summary.json").exists() and gc.isenabled()
