"""Property-based fuzzing of the shipped configs through ``rltab solve`` and ``rltab train`` (in-process).

Every mutated config must end in one of two ways: exit 0 with a complete run whose summary.json is strict
JSON, or exit 2 with one ``rltab: error:`` line and no run directory. Never a traceback.

The example budget is fixed and derandomised for CI; ``RLTAB_FUZZ_EXAMPLES=N`` runs more, and
``RLTAB_FUZZ_REPORT=FILE`` appends one JSON line per case (``scripts/fuzz_battery.py`` reads them).
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rltab.cli import main

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = sorted((ROOT / "configs").glob("*.yaml"))
EXAMPLES = int(os.environ.get("RLTAB_FUZZ_EXAMPLES", "40"))
REPORT = os.environ.get("RLTAB_FUZZ_REPORT")
# Small budgets first, so that a mutation that leaves a config valid still runs in a moment.
SMALL = {"train": {"episodes": 30}, "eval": {"every": 10, "episodes": 5, "final_episodes": 5}}
SCHEMA_KEYS = [
    "name", "out_dir", "env", "env.id", "env.kwargs", "env.n_envs", "env.max_episode_steps", "env.max_memory_mb",
    "env.kwargs.is_slippery", "env.kwargs.map_name", "env.kwargs.layout", "env.kwargs.rewards", "algo", "algo.name",
    "algo.learning_rate", "algo.gamma", "algo.engine", "algo.exploration", "algo.exploration.initial",
    "algo.exploration.final", "algo.exploration.decay", "algo.exploration.fraction", "train", "train.episodes",
    "train.timesteps", "train.seed", "eval", "eval.every", "eval.episodes", "eval.final_episodes", "eval.horizon",
    "solve", "solve.method", "solve.gamma", "solve.threshold", "solve.max_iterations", "solve.sweep", "baseline",
    "logging", "logging.every", "logging.formats", "logging.rerun", "logging.progress_bar", "bogus", "algo.bogus",
]  # fmt: skip
HOSTILE = [
    0, -1, 1, 2, 2**31, 2**32, 2**63, 10**30, 0.5, -0.5, 1e-300, 1e308, -1e308, float("nan"), float("inf"),
    "", "x", "FrozenLake-v1", "os:system", "python", "compiled", True, False, None, [], {}, [1, 2], {"a": 1},
    [0.5, 2.0], ["csv", "nope"], ["S.G"], {"G": 1e308},
]  # fmt: skip
TEXT_EDITS = [
    "none", "duplicate-key", "second-document", "python-tag", "alias", "merge-key", "truncate", "tab", "nul",
    "directive", "deep", "bomb", "huge-int",
]  # fmt: skip


def _set(data: dict[str, Any], key: str, value: Any) -> None:
    node = data
    parts = key.split(".")
    for part in parts[:-1]:
        if not isinstance(node.get(part), dict):
            node[part] = {}
        node = node[part]
    node[parts[-1]] = value


def _delete(data: dict[str, Any], key: str) -> None:
    node: Any = data
    parts = key.split(".")
    for part in parts[:-1]:
        node = node.get(part) if isinstance(node, dict) else None
    if isinstance(node, dict):
        node.pop(parts[-1], None)


def _edit_text(text: str, edit: str, position: float) -> str:
    """One YAML-level change that a dict cannot express."""
    first = text.split("\n", 1)[0]
    return {
        "none": text,
        "duplicate-key": text + first + "\n",
        "second-document": text + "---\nname: again\n",
        "python-tag": text + "name: !!python/object/apply:os.system ['echo fuzz']\n",
        "alias": "x-anchor: &base {every: 1, episodes: 1}\n" + text + "eval: *base\n",
        "merge-key": "x: &base {initial: 0.5}\n" + text + "algo: {exploration: {<<: *base, final: 0.1}}\n",
        "truncate": text[: int(len(text) * position)],
        "tab": text.replace("  ", "\t", 1),
        "nul": text[: int(len(text) * position)] + "\0" + text[int(len(text) * position) :],
        "directive": "%YAML 1.1\n---\n" + text,
        "deep": text + "name: " + "[" * 200 + "]" * 200 + "\n",
        "bomb": text + "x: &a [1,1,1,1,1,1,1,1]\ny: &b [*a,*a,*a,*a,*a,*a,*a,*a]\nz: [*b,*b,*b,*b,*b,*b,*b,*b]\n",
        "huge-int": text + "name: " + "7" * 5000 + "\n",
    }[edit]


mutation = st.one_of(
    st.tuples(st.just("set"), st.sampled_from(SCHEMA_KEYS), st.sampled_from(HOSTILE)),
    st.tuples(st.just("delete"), st.sampled_from(SCHEMA_KEYS), st.none()),
)


def _run(argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        status = main(argv)
    return status, out.getvalue(), err.getvalue()


def _strict(name: str) -> None:
    raise AssertionError(f"{name} in summary.json")


@settings(
    max_examples=EXAMPLES,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
@given(
    config=st.sampled_from(CONFIGS),
    command=st.sampled_from(["solve", "train"]),
    mutations=st.lists(mutation, min_size=1, max_size=3),
    edit=st.sampled_from(TEXT_EDITS),
    position=st.floats(0.0, 1.0),
)
def test_a_mutated_config_is_a_run_or_one_line(config, command, mutations, edit, position):
    data = yaml.safe_load(config.read_text(encoding="utf-8"))
    if command == "train":
        for section, values in SMALL.items():
            data.setdefault(section, {}).update(values)
            data["train"].pop("timesteps", None)
    for kind, key, value in mutations:
        if kind == "set":
            _set(data, key, value)
        else:
            _delete(data, key)
    text = _edit_text(yaml.safe_dump(data, sort_keys=False, allow_unicode=True), edit, position)
    with tempfile.TemporaryDirectory(prefix="rltab-fuzz-") as work:
        _check_case(Path(work), config, command, text, {"edit": edit, "mutations": repr(mutations)})


def _check_case(work: Path, config: Path, command: str, text: str, case: dict[str, str]) -> None:
    path, out = work / config.name, work / "run"
    path.write_text(text, encoding="utf-8")
    args = [command, str(path), "--out", str(out)] + (["--quiet"] if command == "train" else [])
    started = time.perf_counter()
    status, stdout, stderr = _run(args)
    if REPORT:
        record = {"config": config.name, "command": command, **case, "status": status}
        with open(REPORT, "a", encoding="utf-8") as report:
            report.write(json.dumps({**record, "seconds": time.perf_counter() - started}) + "\n")
    assert "Traceback" not in stderr
    if status == 0:
        summary = json.loads((out / "summary.json").read_text(encoding="utf-8"), parse_constant=_strict)
        assert summary["status"] == "complete" and not (out / "INCOMPLETE").exists()
        assert stdout.rstrip().endswith(f"Run saved to {out}")
    else:
        assert status == 2, stderr
        errors = [line for line in stderr.splitlines() if line.startswith("rltab: error: ")]
        assert len(errors) == 1 and str(path) in errors[0], stderr
        assert not out.exists()


@pytest.mark.parametrize("edit", TEXT_EDITS)
def test_every_text_edit_is_exercised(tmp_path, edit):
    """Each YAML-level edit once on the chapter's config, whatever hypothesis happens to draw."""
    text = _edit_text((ROOT / "configs" / "frozenlake_solve.yaml").read_text(encoding="utf-8"), edit, 0.5)
    path = tmp_path / "edited.yaml"
    path.write_text(text, encoding="utf-8")
    status, _, stderr = _run(["solve", str(path), "--out", str(tmp_path / "run"), "--no-rerun"])
    assert status in (0, 2) and "Traceback" not in stderr
    assert status == 0 or len(stderr.splitlines()) == 1
