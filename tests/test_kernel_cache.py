"""numba's cache of the compiled kernel follows every file the kernel compiles in, not only its own."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import rltab

SCRIPT = """
import gymnasium as gym, numpy as np
from rltab import QLearning
tables = []
for engine in ("compiled", "python"):
    model = QLearning("TabularPolicy", gym.make("FrozenLake-v1", is_slippery=False), seed=0, engine=engine)
    model.learn(3000)
    tables.append(model.q_tables)
print(float(tables[0].sum()), np.array_equal(*tables))
"""


def test_editing_the_core_takes_effect_in_the_compiled_engine_on_the_next_run(tmp_path):
    package = tmp_path / "rltab"
    shutil.copytree(Path(rltab.__file__).parent, package, ignore=shutil.ignore_patterns("__pycache__"))

    def run() -> tuple[float, bool]:
        env = {"PYTHONPATH": str(tmp_path), "PATH": "/usr/bin:/bin", "NUMBA_CACHE_DIR": str(tmp_path / "cache")}
        out = subprocess.run(
            [sys.executable, "-c", SCRIPT], cwd=tmp_path, env=env, capture_output=True, text=True, check=True
        )
        total, agree = out.stdout.split()
        return float(total), agree == "True"

    before, agree = run()
    assert agree and any((tmp_path / "cache").rglob("*.nbi"))
    core = package / "engine" / "core.py"
    source = core.read_text()
    q_learning_end = "    return best if count else 0.0\n\n\n@njit"  # the end of the Q-learning target: halve it
    assert source.count(q_learning_end) == 1
    edited = source.replace(q_learning_end, "    return 0.5 * best if count else 0.0\n\n\n@njit")
    assert edited != source
    core.write_text(edited)
    after, agree = run()
    assert agree, "the compiled engine ran a stale kernel from the cache"
    assert after != before
