"""numba's cache of the compiled kernel follows every file the kernel compiles in, not only its own."""

from __future__ import annotations

import io
import shutil
import subprocess
import sys
from pathlib import Path

import rltab
from rltab.engine.compiled import load_kernel

SCRIPT = """
import gymnasium as gym, numpy as np
from rltab import QLearning
from rltab.engine.compiled import kernel
tables = []
for engine in ("compiled", "python"):
    model = QLearning("TabularPolicy", gym.make("FrozenLake-v1", is_slippery=False), seed=0, engine=engine)
    model.learn(3000)
    tables.append(model.q_tables)
hits = sum(kernel(QLearning.target.index, 1, False).stats.cache_hits.values())
print(float(tables[0].sum()), np.array_equal(*tables), hits)
"""


def test_editing_the_core_takes_effect_in_the_compiled_engine_on_the_next_run(tmp_path):
    load_kernel()  # the package's cache holds the Q-learning kernel: the copy starts with it, as an installed one
    package = tmp_path / "rltab"
    # With numba's cache in __pycache__; not the files other workers may be writing there at the moment.
    shutil.copytree(Path(rltab.__file__).parent, package, ignore=shutil.ignore_patterns("*.pyc*", "*.tmp*"))

    def run() -> tuple[float, bool, int]:
        env = {"PYTHONPATH": str(tmp_path), "PATH": "/usr/bin:/bin"}
        out = subprocess.run(
            [sys.executable, "-c", SCRIPT], cwd=tmp_path, env=env, capture_output=True, text=True, check=True
        )
        total, agree, hits = out.stdout.split()
        return float(total), agree == "True", int(hits)

    before, agree, hits = run()
    assert agree and hits == 1, "the copy did not load the cached kernel, so the test below would prove nothing"
    core = package / "engine" / "core.py"
    source = core.read_text()
    q_learning_end = "    return best if count else 0.0\n\n\n@njit"  # the end of the Q-learning target: halve it
    assert source.count(q_learning_end) == 1
    edited = source.replace(q_learning_end, "    return 0.5 * best if count else 0.0\n\n\n@njit")
    assert edited != source
    core.write_text(edited)
    after, agree, hits = run()
    assert agree and hits == 0, "the compiled engine ran a stale kernel from the cache"
    assert after != before


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_a_cache_miss_on_a_terminal_says_once_that_the_kernel_compiles(monkeypatch):
    """The first run after installing pauses while numba compiles: a terminal is told why, once per process. A
    signature never compiled is a miss that costs nothing to look up."""
    from numba import types

    from rltab.engine import compiled

    monkeypatch.setattr(compiled, "_compile_announced", False)
    monkeypatch.setattr(sys, "stderr", _Terminal())
    cache, unseen = compiled._segment_cumsum._cache, (types.float32[:], types.int16[:])
    for _ in range(2):
        assert cache.load_overload(unseen, compiled._segment_cumsum.targetctx) is None
    assert sys.stderr.getvalue() == "rltab: compiling the engine's kernel (once after installing, about 10 s)\n"
    monkeypatch.setattr(compiled, "_compile_announced", False)
    monkeypatch.setattr(sys, "stderr", io.StringIO())  # a pipe, a log file: nothing
    assert cache.load_overload(unseen, compiled._segment_cumsum.targetctx) is None
    assert sys.stderr.getvalue() == ""
