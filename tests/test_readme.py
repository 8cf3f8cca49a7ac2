"""The README's Python API block runs as printed, and says what its comments say."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def python_api_block() -> str:
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    section = readme[readme.index("\n## Python API\n") :]
    match = re.search(r"```python\n(.*?)```", section, re.DOTALL)
    assert match, "the Python API section has no python block"
    return match.group(1)


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore::tqdm.TqdmExperimentalWarning")  # SB3 silences it; pytest's filters do not
def test_the_python_api_block_runs_as_printed(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # it saves q.zip and run.rrd where it runs, and reads configs/
    (tmp_path / "configs").symlink_to(ROOT / "configs")
    names: dict = {}
    exec(compile(python_api_block(), "README.md (Python API)", "exec"), names)
    assert names["action"] == 0  # FrozenLake's optimal first move is LEFT
    assert 0 <= names["exact"].success <= 1
    assert names["fh"].values.shape == (4, 3) and names["fh"].policy.shape == (3, 3)
    assert names["P"].shape == (2, 3, 3) and names["R"].shape == (3, 2)  # back from the model
    assert names["result"].exact_success.shape == (100,) and np.all(names["result"].exact_success <= 1)
    assert (tmp_path / "q.zip").is_file() and (tmp_path / "run.rrd").stat().st_size > 0
