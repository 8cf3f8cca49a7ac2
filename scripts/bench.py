"""Benchmarks of rltab against plain baselines measured in the same run; prints a markdown table.

Run from the repository root:

    python scripts/bench.py               # the full run (about 3 minutes on 2 cores)
    python scripts/bench.py --quick       # a short smoke run
    python scripts/bench.py --repeats 9   # more repeats per figure
    python scripts/bench.py --only study  # one section (repeatable): engines, many, rerun, planning, startup, study,
                                          # train-startup

Every figure is the median over ``--repeats`` runs; baselines and the rltab measurements they are compared
with are interleaved repeat by repeat, so drift of a shared machine hits both alike. Ratios are computed from
the medians of this run only. Progress goes to stderr, the report (markdown) to stdout.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import io
import json
import os
import platform
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
FROZENLAKE = "FrozenLake-v1"
UNLIMITED = 2**62


# ----------------------------------------------------------------------------------------------- reporting
@dataclass
class Row:
    key: str
    what: str
    figure: str
    ratio: str = ""
    cpu_ratio: str = ""
    against: str = ""


def times(ratio: float | None) -> str:
    if ratio is None:
        return ""
    return f"{ratio:,.2f}×" if ratio < 100 else f"{ratio:,.0f}×"


@dataclass
class Goal:
    text: str
    measured: str
    passed: bool | None  # None: not measured in this run


class Report:
    def __init__(self) -> None:
        self.rows: list[Row] = []
        self.goals: list[Goal] = []
        self.notes: list[str] = []
        self.extra: list[str] = []

    def row(
        self,
        key: str,
        what: str,
        figure: str,
        ratio: float | None = None,
        against: str = "",
        cpu_ratio: float | None = None,
    ) -> None:
        self.rows.append(Row(key, what, figure, times(ratio), times(cpu_ratio), against))

    def goal(self, text: str, measured: str, passed: bool | None) -> None:
        self.goals.append(Goal(text, measured, passed))


def log(message: str) -> None:
    print(f"[bench] {message}", file=sys.stderr, flush=True)


def median(values: list[float]) -> float:
    return float(statistics.median(values))


def rate(value: float) -> str:
    """Steps per second, short."""
    if value >= 1e6:
        return f"{value / 1e6:,.2f} M steps/s"
    return f"{value / 1e3:,.1f} k steps/s"


def seconds(value: float) -> str:
    return f"{value * 1e3:,.0f} ms" if abs(value) < 1 else f"{value:,.2f} s"


def difference(value: float) -> str:
    """A signed ``seconds``: what a figure adds to (+) or saves on (−) its baseline."""
    return ("+" if value >= 0 else "−") + seconds(abs(value))


def timed(fn: Callable[[], object]) -> tuple[float, object]:
    """(wall seconds, result) of ``fn()``."""
    gc.collect()
    start = time.perf_counter()
    result = fn()
    return time.perf_counter() - start, result


def timed_cpu(fn: Callable[[], object]) -> tuple[float, float, object]:
    """(wall seconds, CPU seconds of this process, all threads, result) of ``fn()``."""
    gc.collect()
    cpu, start = time.process_time(), time.perf_counter()
    result = fn()
    return time.perf_counter() - start, time.process_time() - cpu, result


def interleaved(repeats: int, tasks: dict[str, Callable[[], object]]) -> dict[str, list]:
    """Run every task once per repeat, rotating their order each repeat; the results of each task in a list."""
    names = list(tasks)
    results: dict[str, list] = {name: [] for name in names}
    for repeat in range(repeats):
        shift = repeat % len(names)
        for name in names[shift:] + names[:shift]:
            results[name].append(tasks[name]())
    return results


def version(package: str) -> str:
    try:
        return metadata.version(package)
    except metadata.PackageNotFoundError:
        return "not installed"


def load_average() -> str:
    return f"{os.getloadavg()[0]:.2f}" if hasattr(os, "getloadavg") else "n/a"


def machine_line() -> str:
    cpu = platform.processor() or "unknown CPU"
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    cores = os.cpu_count() or 1
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else cores
    parts = [
        cpu,
        f"{cores} cores" + (f" ({usable} usable)" if usable != cores else ""),
        f"Python {platform.python_version()}",
        f"NumPy {version('numpy')}",
        f"numba {version('numba')}",
        f"SciPy {version('scipy')}",
        f"gymnasium {version('gymnasium')}",
        f"SB3 {version('stable_baselines3')}",
        f"torch {version('torch')}",
        f"rerun-sdk {version('rerun-sdk')}",
        f"rltab {version('rltab')}",
    ]
    return " · ".join(parts)


# ----------------------------------------------------------------------------------------------- 1. baseline
def plain_q_learning(
    episodes: int,
    seed: int = 0,
    env_id: str = FROZENLAKE,
    env_kwargs: dict | None = None,
    q: object = None,
    alpha: float = 0.1,
    gamma: float = 0.99,
    floor: float = 0.01,
) -> tuple[int, float, float]:
    """The usual tutorial loop: Python over ``env.step``, Q rows indexed by the observation (a NumPy table, or
    the ``q`` given, e.g. a dict for tuple observations), ε decaying by 0.999 an episode down to ``floor``.
    Returns (steps, wall s, CPU s)."""
    import gymnasium as gym

    env = gym.make(env_id, **(env_kwargs or {}))
    n_actions = env.action_space.n
    q = np.zeros((env.observation_space.n, n_actions)) if q is None else q
    rng = np.random.default_rng(seed)
    epsilon, total = 1.0, 0
    gc.collect()
    start, cpu = time.perf_counter(), time.process_time()
    state, _ = env.reset(seed=seed)
    for _ in range(episodes):
        finished = False
        while not finished:
            explore = rng.random() < epsilon
            action = int(rng.integers(n_actions)) if explore else int(np.argmax(q[state]))
            next_state, reward, terminated, truncated, _ = env.step(action)
            best_next = 0.0 if terminated else np.max(q[next_state])
            row = q[state]
            row[action] += alpha * (reward + gamma * best_next - row[action])
            state = next_state
            total += 1
            finished = terminated or truncated
        epsilon = max(floor, epsilon * 0.999)
        state, _ = env.reset()
    elapsed, cpu = time.perf_counter() - start, time.process_time() - cpu
    env.close()
    return total, elapsed, cpu


# ----------------------------------------------------------------------------------------------- 2-4. engines
def learn_rate(make_env: Callable[[], object], episodes: int, **kwargs: object) -> tuple[float, float]:
    """(steps per wall second, steps per CPU second) of one ``QLearning.learn`` on a fresh model (only learn)."""
    import rltab

    model = rltab.QLearning("TabularPolicy", make_env(), seed=0, **kwargs)
    elapsed, cpu, _ = timed_cpu(lambda: model.learn(UNLIMITED, max_episodes=episodes))
    model.env.close()
    return model.num_timesteps / elapsed, model.num_timesteps / cpu


def plain_rate(episodes: int, loop: Callable[[int], tuple[int, float, float]] | None = None) -> tuple[float, float]:
    """(steps per wall second, steps per CPU second) of a plain loop (default: the FrozenLake one)."""
    steps, elapsed, cpu = (loop or plain_q_learning)(episodes)
    return steps / elapsed, steps / cpu


def single_env() -> object:
    import gymnasium as gym

    return gym.make(FROZENLAKE)


def taxi_env() -> object:
    import gymnasium as gym

    return gym.make("Taxi-v4")


def rltab_vec_env(n: int) -> Callable[[], object]:
    def make() -> object:
        import gymnasium as gym

        from rltab.engine.vec_env import TabularVecEnv

        return TabularVecEnv([lambda: gym.make(FROZENLAKE) for _ in range(n)])

    return make


def sb3_vec_env(n: int) -> Callable[[], object]:
    def make() -> object:
        from stable_baselines3.common.env_util import make_vec_env

        return make_vec_env(FROZENLAKE, n_envs=n, seed=0)

    return make


FIRST_CALL = """
import sys, time
import gymnasium, rltab
t0 = time.perf_counter(); import rltab.engine.compiled; imported = time.perf_counter() - t0  # numba, no torch
model = rltab.QLearning("TabularPolicy", gymnasium.make("FrozenLake-v1"), seed=0, engine="compiled")
model.tabular_model
t1 = time.perf_counter()
model.learn(2**62, max_episodes=10); t2 = time.perf_counter()
model.learn(2**62, max_episodes=10); t3 = time.perf_counter()
print(imported, t2 - t1, t3 - t2)
"""


def first_call(cache_dir: str | None) -> tuple[float, float, float]:
    """In a fresh process: (import of the engine, first learn call, second learn call) in seconds."""
    env = dict(os.environ)
    if cache_dir is not None:
        env["NUMBA_CACHE_DIR"] = cache_dir
    done = subprocess.run(
        [sys.executable, "-c", FIRST_CALL], capture_output=True, text=True, env=env, cwd=ROOT, check=True
    )
    imported, first, second = (float(x) for x in done.stdout.split())
    return imported, first, second


def bench_engines(report: Report, repeats: int, quick: bool) -> None:
    episodes = 300 if quick else 3000
    compiled_episodes = 2000 if quick else 20_000
    log(f"rows 1-4: {episodes} episodes per python-loop run, {compiled_episodes} compiled, {repeats} repeats")
    import gymnasium as gym

    import rltab

    warm = rltab.QLearning("TabularPolicy", gym.make(FROZENLAKE), seed=0, engine="compiled")
    warm.learn(UNLIMITED, max_episodes=10)  # numba loads (or compiles) once per process
    runs = interleaved(
        repeats,
        {
            "plain": lambda: plain_rate(episodes),
            "one": lambda: learn_rate(single_env, episodes, engine="python"),
            "eight": lambda: learn_rate(rltab_vec_env(8), episodes, engine="python"),
            "sb3": lambda: learn_rate(sb3_vec_env(8), episodes, engine="python"),
            "compiled": lambda: learn_rate(single_env, compiled_episodes, engine="compiled", chunk_episodes=10_000),
            "chunks": lambda: learn_rate(single_env, compiled_episodes, engine="compiled", chunk_episodes=10),
        },
    )
    names = ("plain", "one", "eight", "sb3", "compiled", "chunks")
    base, r1, r8, rs, rc, r10 = (median([r[0] for r in runs[name]]) for name in names)
    cpu = dict(zip(names, (median([r[1] for r in runs[name]]) for name in names)))
    report.row("1", f"plain gymnasium Q-learning loop, FrozenLake 4×4, {episodes} episodes (baseline)", rate(base))
    rows = (
        ("2", "one", f"rltab python engine, 1 env, {episodes} episodes", r1, "plain", "row 1"),
        ("3", "eight", f"rltab python engine, 8 envs (TabularVecEnv), {episodes} episodes", r8, "plain", "row 1"),
        ("3b", "sb3", "rltab python engine, 8 envs (SB3 make_vec_env: DummyVecEnv+Monitor)", rs, "plain", "row 1"),
        ("3c", "eight", "rltab python engine, 8 envs (TabularVecEnv) vs 1 env", r8, "one", "row 2"),
        ("4", "compiled", f"rltab compiled engine, 1 seed, {compiled_episodes:,} episodes, chunks of 10,000", rc,
         "plain", "row 1"),
        ("4e", "chunks", "the same in chunks of 10 episodes (a kernel call each: the cost of a call)", r10,
         "compiled", "row 4"),
    )  # fmt: skip
    against_figure = {"plain": base, "one": r1, "compiled": rc}
    for key, name, what, figure, against, label in rows:
        report.row(key, what, rate(figure), figure / against_figure[against], label, cpu_ratio=cpu[name] / cpu[against])
    taxi_episodes = 500 if quick else 5000
    log(f"rows 4c-4d: compiled engine on Taxi-v4 without and with its action mask, {taxi_episodes} episodes")
    masks = interleaved(
        repeats,
        {mask: lambda mask=mask: learn_rate(taxi_env, taxi_episodes, engine="compiled", chunk_episodes=10_000,
                                            action_mask=mask) for mask in ("auto", "info")},
    )  # fmt: skip
    plain_taxi, masked_taxi = (median([r[0] for r in masks[mask]]) for mask in ("auto", "info"))
    cpu_taxi = [median([r[1] for r in masks[mask]]) for mask in ("auto", "info")]
    report.row("4c", f"rltab compiled engine, Taxi-v4, {taxi_episodes:,} episodes, no mask", rate(plain_taxi))
    report.row(
        "4d", "the same with Taxi's action mask (env.action_mask: info): steps are dearer, episodes shorter",
        rate(masked_taxi), masked_taxi / plain_taxi, "row 4c", cpu_ratio=cpu_taxi[1] / cpu_taxi[0],
    )  # fmt: skip
    report.goal("python engine, 1 env ≥ 0.7× plain loop", f"{r1 / base:.2f}×", r1 / base >= 0.7)
    report.goal("python engine, 8 envs faster than 1 env", f"{r8 / r1:.2f}×", r8 > r1)
    report.goal("compiled engine ≥ 200× plain loop", f"{rc / base:,.0f}×", rc / base >= 200)

    log("row 4a: first call of the compiled engine in a fresh process")
    warm_runs = [first_call(None) for _ in range(1 if quick else 3)]
    imported = median([r[0] for r in warm_runs])
    load = median([r[1] - r[2] for r in warm_runs])
    report.row(
        "4a", "compiled engine, first learn call in a fresh process, numba cache warm (extra over a 2nd call)",
        seconds(load), against=f"import of rltab.engine.compiled: {seconds(imported)}",
    )  # fmt: skip
    if not quick:
        with tempfile.TemporaryDirectory(prefix="rltab-numba-") as cache:
            imported, first, second = first_call(cache)
        report.row(
            "4b", "compiled engine, first learn call with an empty numba cache: compile",
            seconds(imported + first - second), against="import + first call − second call",
        )  # fmt: skip


# ----------------------------------------------------------------------------------------------- 11. no model
BLACKJACK_KWARGS = {"sab": True}


def plain_blackjack(episodes: int, seed: int = 0) -> tuple[int, float, float]:
    """Gymnasium's Blackjack tutorial loop: a dict of Q rows keyed by the tuple observation. (steps, wall, CPU)."""
    from collections import defaultdict

    rows: defaultdict = defaultdict(lambda: np.zeros(2))
    return plain_q_learning(episodes, seed, "Blackjack-v1", BLACKJACK_KWARGS, rows, alpha=0.01, gamma=1.0, floor=0.05)


def blackjack_env() -> object:
    """Blackjack in rltab's VecEnv with the exact (mixed-radix) index of its tuple observations."""
    import gymnasium as gym

    from rltab.engine.vec_env import TabularVecEnv
    from rltab.spaces import make_index

    env = gym.make("Blackjack-v1", **BLACKJACK_KWARGS)
    return TabularVecEnv([env], make_index(env.observation_space, 100_000))


def bench_model_free(report: Report, repeats: int, quick: bool) -> None:
    episodes = 3000 if quick else 30_000
    log(f"row 11: Blackjack (no model, tuple observations), {episodes} episodes, {repeats} repeats")
    runs = interleaved(
        repeats,
        {
            "plain": lambda: plain_rate(episodes, plain_blackjack),
            "rltab": lambda: learn_rate(
                blackjack_env, episodes, engine="python", gamma=1.0, learning_rate=0.01, exploration_final_eps=0.05
            ),
        },
    )
    base, figure = (median([r[0] for r in runs[name]]) for name in ("plain", "rltab"))
    cpu_base, cpu_figure = (median([r[1] for r in runs[name]]) for name in ("plain", "rltab"))
    report.row("12", f"plain gymnasium Q-learning loop, Blackjack (dict Q-table), {episodes:,} episodes", rate(base))
    report.row(
        "12a", "rltab python engine, Blackjack, tuple observations by mixed-radix index", rate(figure),
        figure / base, "row 12", cpu_ratio=cpu_figure / cpu_base,
    )  # fmt: skip


# ----------------------------------------------------------------------------------------------- 5. many seeds
def bench_many(report: Report, repeats: int, quick: bool) -> None:
    from rltab.config import load_config
    from rltab.engine.many import train_many

    n_seeds, episodes = (10, 2000) if quick else (100, 10_000)
    overrides = [f"train.episodes={episodes}"]
    config = load_config(str(ROOT / "configs" / "frozenlake.yaml"), overrides)
    log(f"row 5: train_many, {n_seeds} seeds × {episodes:,} episodes, workers 1 and 2, {repeats} repeats")
    seeds = list(range(n_seeds))
    train_many(config, seeds[:2], workers=1)  # warm-up (numba load)

    def many(workers: int) -> tuple[float, float, float, float]:
        gc.collect()
        cpu, start = time.process_time(), time.perf_counter()
        result = train_many(config, seeds, workers=workers)
        elapsed, cpu = time.perf_counter() - start, time.process_time() - cpu
        return result.steps_per_second, result.seconds, elapsed, cpu / elapsed

    runs = interleaved(repeats, {1: lambda: many(1), 2: lambda: many(2)})
    figures = {w: tuple(median([r[i] for r in runs[w]]) for i in range(4)) for w in runs}
    for workers in (1, 2):
        sps, train_s, call_s, cpu_share = figures[workers]
        ratio = sps / figures[1][0] if workers == 2 else None
        report.row(
            f"5.{workers}", f"train_many, {n_seeds} seeds × {episodes:,} episodes, workers={workers}",
            f"{rate(sps)}; {seconds(train_s)} training, {seconds(call_s)} whole call; CPU time {cpu_share:.2f}× wall",
            ratio, "workers=1 (scaling)" if workers == 2 else "",
        )  # fmt: skip
    if figures[2][0] < 1.5 * figures[1][0]:
        report.notes.append(
            f"train_many with 2 workers ran at {figures[2][0] / figures[1][0]:.2f}× 1 worker; the process got "
            f"{figures[2][3]:.2f} CPU-seconds per second with 2 workers ({figures[1][3]:.2f} with 1): below 2 means "
            "the other core was busy with other work (see the load averages), not that the threads serialise"
        )


# ----------------------------------------------------------------------------------------------- 6. rerun
def bench_rerun(report: Report, repeats: int, quick: bool) -> None:
    import gymnasium as gym

    import rltab
    from rltab.callbacks import RerunCallback
    from rltab.runner.train import run_train

    config = str(ROOT / "configs" / "frozenlake.yaml")
    overrides = ["train.episodes=2000"] if quick else []
    log(f"row 6: rltab train in-process with and without Rerun, {repeats} repeats")
    with tempfile.TemporaryDirectory(prefix="rltab-bench-") as tmp:
        counter = iter(range(10**9))

        def train(rerun: bool) -> float:
            out = Path(tmp) / f"run-{next(counter)}"
            with contextlib.redirect_stdout(io.StringIO()):
                elapsed, cpu, _ = timed_cpu(lambda: run_train(config, overrides, out=str(out), rerun=rerun, quiet=True))
            shutil.rmtree(out, ignore_errors=True)
            return elapsed, cpu

        train(False)  # warm-up: imports, numba load
        train(True)  # and the one-off import of rerun (with pyarrow, and pandas through pyarrow)
        runs = interleaved(repeats, {"without": lambda: train(False), "with": lambda: train(True)})
        t0, t1 = median([r[0] for r in runs["without"]]), median([r[0] for r in runs["with"]])
        c0, c1 = median([r[1] for r in runs["without"]]), median([r[1] for r in runs["with"]])
        label = "rltab train configs/frozenlake.yaml" + (" (2,000 episodes)" if quick else "")
        report.row("6a", f"{label}, --no-rerun (in-process run_train)", seconds(t0))
        report.row("6b", f"{label}, with the Rerun recording", seconds(t1), t1 / t0, "row 6a", c1 / c0)
        report.goal("rltab train: with Rerun ≤ 1.2× without", f"{t1 / t0:.2f}×", t1 / t0 <= 1.2)

        def empty_recording() -> tuple[float, float, object]:
            """``RerunCallback(every=100)`` on a compiled learn call that trains no episode: the recording's file
            opened (blueprint, map, config) and closed, with the one final snapshot."""
            model = rltab.QLearning("TabularPolicy", gym.make(FROZENLAKE), seed=0, engine="compiled")
            callback = RerunCallback(Path(tmp) / f"rec-{next(counter)}.rrd", every=100)
            return timed_cpu(lambda: model.learn(0, callback=callback))

        compiled = {"engine": "compiled", "chunk_episodes": 100}
        cases = (  # engine, episodes, learn's keywords, rows (bare, recorded)
            ("python", 300 if quick else 3000, {"engine": "python"}, "6c", "6d"),
            ("compiled", 2000 if quick else 20_000, compiled, "6e", "6f"),
            ("compiled", 20_000 if quick else 200_000, compiled, "6h", "6i"),  # the file's fixed cost spread thin
        )
        compiled_goal: tuple[str, bool] = ("", False)  # row 6f's goal, reported with the long run's ratio (row 6i)
        for engine, episodes, kwargs, key, key_rerun in cases:
            log(f"row 6: RerunCallback(every=100) on learn, {engine} engine, {episodes:,} episodes")

            def learn(recorded: bool, episodes: int = episodes, kwargs: dict = kwargs) -> tuple[float, float, int]:
                model = rltab.QLearning("TabularPolicy", gym.make(FROZENLAKE), seed=0, **kwargs)
                callback = RerunCallback(Path(tmp) / f"rec-{next(counter)}.rrd", every=100) if recorded else None
                elapsed, cpu, _ = timed_cpu(lambda: model.learn(UNLIMITED, max_episodes=episodes, callback=callback))
                return elapsed, cpu, model.num_timesteps

            tasks = {"without": lambda: learn(False), "with": lambda: learn(True)}
            if key == "6e":
                tasks["file"] = empty_recording
            runs = interleaved(repeats, tasks)
            t0, t1 = (median([r[0] for r in runs[name]]) for name in ("without", "with"))
            c0, c1 = (median([r[1] for r in runs[name]]) for name in ("without", "with"))
            steps = runs["without"][0][2]
            chunks = ", chunks of 100 episodes" if engine == "compiled" else ""
            report.row(
                key, f"learn, {engine} engine, {episodes:,} episodes{chunks}, no callback",
                f"{seconds(t0)} ({rate(steps / t0)})",
            )  # fmt: skip
            snapshots = f" ({episodes // 100:,} snapshots)" if key == "6h" else ""
            report.row(
                key_rerun, f"learn, {engine} engine, + RerunCallback(every=100){snapshots}", seconds(t1), t1 / t0,
                f"row {key}", c1 / c0,
            )  # fmt: skip
            if key == "6h":
                measured, passed = compiled_goal
                report.goal(
                    f"learn ({engine}): RerunCallback ≤ 1.2× without",
                    f"{measured}; at {episodes:,} episodes (row 6i): {t1 / t0:.2f}×",
                    passed,
                )
                continue
            measured = f"{t1 / t0:.2f}× (CPU time {c1 / c0:.2f}×)"
            if key == "6e":
                fixed, c_fixed = (median([r[i] for r in runs["file"]]) for i in (0, 1))
                report.row(
                    "6g", "learn(0) + RerunCallback(every=100): the recording file's fixed cost (no episode)",
                    seconds(fixed), fixed / t0, "row 6e", c_fixed / c0,
                )  # fmt: skip
                measured += f"; the file's fixed cost alone (row 6g): {fixed / t0:.2f}×"
                compiled_goal = (measured, t1 / t0 <= 1.2)
                continue
            report.goal(f"learn ({engine}): RerunCallback ≤ 1.2× without", measured, t1 / t0 <= 1.2)


# ----------------------------------------------------------------------------------------------- 7. planning
def scipy_matrices(env: object) -> tuple[object, np.ndarray, int, int]:
    """From ``env.unwrapped.P``: the CSR (S*A, S) matrix of non-terminating transitions and R (S, A)."""
    from scipy import sparse

    table = env.unwrapped.P
    n_states, n_actions = env.observation_space.n, env.action_space.n
    rows: list[int] = []
    cols: list[int] = []
    data: list[float] = []
    reward = np.zeros((n_states, n_actions))
    for s in range(n_states):
        for a, outcomes in table[s].items():
            row = s * n_actions + a
            for p, s2, r, done in outcomes:
                reward[s, a] += p * r
                if not done:
                    rows.append(row)
                    cols.append(s2)
                    data.append(p)
    matrix = sparse.csr_matrix((data, (rows, cols)), shape=(n_states * n_actions, n_states))  # sums duplicates
    return matrix, reward, n_states, n_actions


def scipy_value_iteration(matrix: object, reward: np.ndarray, gamma: float, threshold: float) -> tuple[np.ndarray, int]:
    """Plain value iteration: Q = R + γ P V, V = max_a Q, until the largest change is below ``threshold``."""
    values = np.zeros(reward.shape[0])
    sweeps = 0
    while True:
        sweeps += 1
        new = (reward + gamma * (matrix @ values).reshape(reward.shape)).max(axis=1)
        change = np.abs(new - values).max()
        values = new
        if change < threshold:
            return values, sweeps


def bench_planning(report: Report, repeats: int, quick: bool) -> None:
    import gymnasium as gym
    import scipy.sparse  # noqa: F401  (imported before anything is timed)
    from gymnasium.envs.toy_text.frozen_lake import generate_random_map

    from rltab import planning
    from rltab.model import from_env

    gamma, threshold = 0.99, 1e-8
    sizes = (10, 30) if quick else (10, 30, 100, 300)
    table = [
        "| map | states | gym.make | from_env | rltab matrices | own CSR | rltab VI | sweeps | scipy VI | sweeps "
        "| rltab/scipy | rltab µs/sweep | ns/sweep/state |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for size in sizes:
        n = 1 if size >= 300 else repeats
        log(f"row 7: value iteration on a {size}×{size} map, {n} repeats")
        desc = generate_random_map(size, p=0.9, seed=0)
        make_s, env = timed(lambda desc=desc: gym.make(FROZENLAKE, desc=desc, is_slippery=True))
        extract_s, model = timed(lambda env=env: from_env(env))
        matrices_s, _ = timed(lambda model=model: (model.continuing, model.expected_reward))
        own_s, (matrix, reward, n_states, _) = timed(lambda env=env: scipy_matrices(env))
        runs = interleaved(
            n,
            {
                "rltab": lambda model=model: timed_cpu(lambda: planning.value_iteration(model, gamma, threshold)),
                "scipy": lambda m=matrix, r=reward: timed_cpu(lambda: scipy_value_iteration(m, r, gamma, threshold)),
            },
        )
        ours, theirs = [r[0] for r in runs["rltab"]], [r[0] for r in runs["scipy"]]
        cpu_ratio = median([r[1] for r in runs["rltab"]]) / median([r[1] for r in runs["scipy"]])
        solution, (values, sweeps) = runs["rltab"][0][2], runs["scipy"][0][2]
        gap = float(np.max(np.abs(solution.values - values)))
        if gap > 1e-6:
            report.notes.append(f"{size}×{size}: rltab and scipy values differ by {gap:.2e}")
        t_ours, t_theirs = median(ours), median(theirs)
        per_sweep = t_ours / solution.iterations
        kind = "dense" if isinstance(model.continuing, np.ndarray) else "sparse"
        table.append(
            f"| {size}×{size} | {n_states:,} | {seconds(make_s)} | {seconds(extract_s)} | {seconds(matrices_s)} "
            f"({kind}) | {seconds(own_s)} | {seconds(t_ours)} | {solution.iterations} | {seconds(t_theirs)} "
            f"| {sweeps} | {t_ours / t_theirs:.2f}× | {per_sweep * 1e6:,.0f} | {per_sweep / n_states * 1e9:,.1f} |"
        )
        report.row(
            f"7.{size}", f"value iteration γ={gamma} θ={threshold:g}, {size}×{size} slippery map ({n_states:,} states)",
            f"{seconds(t_ours)}, {solution.iterations} sweeps (scipy.sparse loop: {seconds(t_theirs)}, {sweeps})",
            t_ours / t_theirs, "scipy.sparse loop", cpu_ratio,
        )  # fmt: skip
        if size >= 300:
            report.notes.append(
                f"{size}×{size}: building the gymnasium env took {seconds(make_s)} and rltab.model.from_env "
                f"{seconds(extract_s)}; its VI figures are single runs"
            )
        if size == 100:
            ratio = t_ours / t_theirs
            report.goal("value iteration at 10,000 states ≤ 1.5× scipy.sparse", f"{ratio:.2f}×", ratio <= 1.5)
        env.close()
    if not any(g.text.startswith("value iteration") for g in report.goals):
        report.goal("value iteration at 10,000 states ≤ 1.5× scipy.sparse", "not run (--quick)", None)
    report.extra += ["### Value iteration at scale", "", *table, ""]


# ----------------------------------------------------------------------------------------------- 8. start-up
def rltab_command() -> list[str]:
    """The console script installed with this interpreter (not a version-manager shim), else ``python -m``."""
    script = Path(sys.executable).with_name("rltab")
    if script.exists():
        return [str(script)]
    found = shutil.which("rltab")
    return [found] if found else [sys.executable, "-m", "rltab"]


# Commands are timed as they run on a user's machine, where Python caches each module's compiled bytecode on the
# first run (the warm-up run here) and reads it after: without PYTHONDONTWRITEBYTECODE, which some CI machines set.
COMMAND_ENV = {name: value for name, value in os.environ.items() if name != "PYTHONDONTWRITEBYTECODE"}


def wall(command: list[str], check: bool = True) -> tuple[float, float]:
    """(wall seconds, CPU seconds of the child process) of running ``command``, with bytecode caching on."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    subprocess.run(
        command, cwd=ROOT, env=COMMAND_ENV, check=check, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    elapsed = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return elapsed, after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime


def bench_startup(report: Report, repeats: int, quick: bool) -> None:
    rltab = rltab_command()
    if "PYTHONDONTWRITEBYTECODE" in os.environ:
        report.notes.append("PYTHONDONTWRITEBYTECODE is set here; rows 8 and 10 run their commands without it")
    log(f"row 8: start-up of {' '.join(rltab)}, {repeats} repeats")
    with tempfile.TemporaryDirectory(prefix="rltab-bench-") as tmp:
        counter = iter(range(10**9))

        def solve(*flags: str) -> list[str]:
            return [*rltab, "solve", "configs/grid3.yaml", *flags, "--out", str(Path(tmp) / f"s{next(counter)}")]

        wall([*rltab, "--help"])  # warm the file cache
        tasks = {
            "python": lambda: wall([sys.executable, "-c", "pass"]),
            "help": lambda: wall([*rltab, "--help"]),
            "bad": lambda: wall([*rltab, "train", "configs/frozenlake.yaml", "--set", "algo.gamma=2"], check=False),
            "plain": lambda: wall(solve("--no-rerun")),
            "recording": lambda: wall(solve()),
            "gymnasium": lambda: wall([sys.executable, "-c", "import gymnasium"]),
            "rerun": lambda: wall([sys.executable, "-c", "import gymnasium, rerun"]),
            "reader": lambda: wall([sys.executable, "-c", "import yaml, msgspec"]),
        }
        on_path = shutil.which("rltab")
        if on_path and Path(on_path).resolve() != Path(rltab[0]).resolve():
            tasks["path"] = lambda: wall([on_path, "--help"])
        runs = interleaved(repeats, tasks)
    (base, t_help, t_bad, t_plain, t_rerun), (c_base, c_help, c_bad, c_plain, c_rerun) = (
        [median([r[i] for r in runs[n]]) for n in ("python", "help", "bad", "plain", "recording")] for i in (0, 1)
    )
    report.row("8", "python -c pass (interpreter start-up)", seconds(base))
    report.row("8a", "rltab --help", seconds(t_help), t_help / base, "row 8", c_help / c_base)
    report.row("8e", "rltab train with a bad config value (exit 2)", seconds(t_bad), t_bad / t_help, "row 8a",
               c_bad / c_help)  # fmt: skip
    report.row("8b", "rltab solve configs/grid3.yaml --no-rerun", seconds(t_plain), t_plain / base, "row 8",
               c_plain / c_base)  # fmt: skip
    report.row("8c", "rltab solve configs/grid3.yaml (with recording.rrd)", seconds(t_rerun), t_rerun / t_plain,
               "row 8b", c_rerun / c_plain)  # fmt: skip
    (t_gym, t_import), (c_gym, c_import) = ([median([r[i] for r in runs[n]]) for n in ("gymnasium", "rerun")]
                                            for i in (0, 1))  # fmt: skip
    report.row("8f", 'python -c "import gymnasium"', seconds(t_gym), t_gym / base, "row 8", c_gym / c_base)
    report.row("8g", 'python -c "import gymnasium, rerun" (rerun-sdk\'s import: the least a recording adds)',
               seconds(t_import), t_import / t_gym, "row 8f", c_import / c_gym)  # fmt: skip
    t_reader, c_reader = (median([r[i] for r in runs["reader"]]) for i in (0, 1))
    report.row("8h", 'python -c "import yaml, msgspec" (the config\'s parser and validator)', seconds(t_reader),
               t_reader / base, "row 8", c_reader / c_base)  # fmt: skip
    if "path" in runs:
        t_path = median([r[0] for r in runs["path"]])
        report.row("8d", f"rltab --help through PATH ({on_path})", seconds(t_path), t_path / t_help, "row 8a")
    report.goal("rltab --help < 0.3 s", seconds(t_help), t_help < 0.3)
    report.goal("rltab solve grid3 --no-rerun < 0.5 s", seconds(t_plain), t_plain < 0.5)
    floor = f"; row 8b + rerun's import (8g − 8f): {seconds(t_plain + t_import - t_gym)}"
    report.goal("rltab solve grid3 with its recording ≤ 0.6 s", seconds(t_rerun) + floor, t_rerun <= 0.6)
    ratio, floor = t_bad / t_help, (t_help + t_reader - base) / t_help
    measured = f"{ratio:.2f}×; row 8a + the parser's and validator's import (8h − 8): {floor:.2f}×"
    report.goal("a bad train config fails about as fast as --help (≤ 1.5×)", measured, ratio <= 1.5)


# ----------------------------------------------------------------------------------------------- 10. train budget
def bench_train_startup(report: Report, repeats: int, quick: bool) -> None:
    """The whole ``rltab train configs/frozenlake.yaml`` process against the floor every SB3 command pays."""
    rltab = rltab_command()
    log(f"row 10: whole-process rltab train configs/frozenlake.yaml vs import stable_baselines3, {repeats} repeats")
    with tempfile.TemporaryDirectory(prefix="rltab-bench-") as tmp:
        counter = iter(range(10**9))

        def train() -> tuple[float, float]:
            return wall([*rltab, "train", "configs/frozenlake.yaml", "--quiet", "--out", f"{tmp}/t{next(counter)}"])

        train()  # numba's cache and the file cache warm, as for any run after the first
        paused = "import gc; gc.disable(); import stable_baselines3"
        runs = interleaved(repeats, {"floor": lambda: wall([sys.executable, "-c", "import stable_baselines3"]),
                                     "paused": lambda: wall([sys.executable, "-c", paused]),
                                     "train": train})  # fmt: skip
    (floor, paused_floor, whole), (c_floor, c_paused, c_whole) = (
        [median([r[i] for r in runs[n]]) for n in ("floor", "paused", "train")] for i in (0, 1)
    )
    report.row("10", 'python -c "import stable_baselines3" (the floor of any SB3 command)', seconds(floor))
    report.row("10b", "the same import with the cyclic GC off, as rltab train starts up", seconds(paused_floor),
               paused_floor / floor, "row 10", c_paused / c_floor)  # fmt: skip
    report.row(
        "10a", "rltab train configs/frozenlake.yaml, whole process, with its recording",
        f"{seconds(whole)} ({difference(whole - floor)}; CPU time {difference(c_whole - c_floor)})", whole / floor,
        "row 10", c_whole / c_floor,
    )  # fmt: skip
    measured = f"{difference(whole - floor)} (CPU time {difference(c_whole - c_floor)})"
    measured += f"; over row 10b: {difference(whole - paused_floor)}"
    report.goal("rltab train frozenlake ≤ floor + 1.0 s", measured, whole - floor <= 1.0)


# ----------------------------------------------------------------------------------------------- 9. studies
def bench_study(report: Report, repeats: int, quick: bool) -> None:
    """The S&B Figure 6.3 study (3 algorithms × 10 alphas × 50 seeds × 100 episodes on CliffWalking) as one grid
    sweep, against the same points as one sweep call each; and the share of the grid sweep spent plotting."""
    import json

    from rltab.runner.sweep import run_sweep

    config = str(ROOT / "configs" / "cliffwalking_study.yaml")
    seeds, alphas = (10, 3) if quick else (50, 10)
    algos = ["sarsa", "expected_sarsa", "q_learning"]
    grid = [f"algo.learning_rate=0.1:1.0:{alphas}", f"algo.name={','.join(algos)}", "train.episodes=100"]
    runs = len(algos) * alphas * seeds
    log(f"row 9: CliffWalking study, {runs} runs × 100 episodes, grid vs point by point, {repeats} repeats")
    with tempfile.TemporaryDirectory(prefix="rltab-bench-") as tmp:
        counter = iter(range(10**9))

        def sweep(*args: object, **kwargs: object) -> Path:
            with contextlib.redirect_stdout(io.StringIO()):
                return run_sweep(config, *args, out=str(Path(tmp) / f"s{next(counter)}"), **kwargs)  # type: ignore[misc]

        def grid_sweep(plots: bool) -> tuple[float, float, float]:
            elapsed, cpu, run_dir = timed_cpu(lambda: sweep([], seeds, grid_options=grid, plots=plots))
            summary = json.loads((Path(run_dir) / "summary.json").read_text())  # type: ignore[arg-type]
            return elapsed, summary.get("plot_seconds", 0.0), cpu

        def point_by_point() -> tuple[float, float]:
            values = [round(0.1 + i * 0.9 / (alphas - 1), 12) for i in range(alphas)]
            points = [(a, name) for a in values for name in algos]

            def each() -> None:
                for alpha, name in points:  # a grid of one point each (the config's grid holds these keys)
                    point = [f"algo.learning_rate={alpha}", f"algo.name={name}", "train.episodes=100"]
                    sweep([], seeds, grid_options=point, plots=False)

            return timed_cpu(each)[:2]

        grid_sweep(False)  # warm-up: numba load, imports
        results = interleaved(
            repeats,
            {"grid": lambda: grid_sweep(False), "plots": lambda: grid_sweep(True), "points": point_by_point},
        )
    t_grid, c_grid = (median([r[i] for r in results["grid"]]) for i in (0, 2))
    t_points, c_points = (median([r[i] for r in results["points"]]) for i in (0, 1))
    t_plots, c_plots = (median([r[i] for r in results["plots"]]) for i in (0, 2))
    share = median([r[1] / r[0] for r in results["plots"]])
    what = f"{len(algos)} algorithms × {alphas} α × {seeds} seeds × 100 episodes ({runs} runs)"
    report.row(
        "9a", f"rltab sweep CliffWalking study, one grid: {what}, no plots",
        f"{seconds(t_grid)} (CPU time {seconds(c_grid)})",
    )  # fmt: skip
    report.row(
        "9b", f"the same points, one run_sweep call each ({len(algos) * alphas} calls), no plots",
        f"{seconds(t_points)} (CPU time {seconds(c_points)})", t_points / t_grid, "row 9a (speed-up of the grid)",
        c_points / c_grid,
    )  # fmt: skip
    report.row(
        "9c", "row 9a with study.png, curves.png and recording.rrd",
        f"{seconds(t_plots)}; plotting {share:.0%} of it", t_plots / t_grid, "row 9a", c_plots / c_grid,
    )  # fmt: skip
    report.goal("CliffWalking study (1,500 runs × 100 episodes) in seconds: < 10 s with plots", seconds(t_plots),
                None if quick else t_plots < 10)  # fmt: skip


# ----------------------------------------------------------------------------------------------- 11. tune
TUNE_SECTION = """
tune:
  space:
    algo.learning_rate: {low: 0.01, high: 0.5, log: true}
    algo.exploration.decay: {low: 0.99, high: 0.9999, log: true}
  seed: 0
"""


def bench_tune(report: Report, repeats: int, quick: bool) -> None:
    from rltab.runner.tune import run_tune

    trials, episodes = (4, 2000) if quick else (20, 10_000)
    log(f"row 11: rltab tune of the chapter's config, {trials} trials × 10 seeds × {episodes:,} episodes, {repeats}×")
    with tempfile.TemporaryDirectory(prefix="rltab-bench-") as tmp:
        config = Path(tmp) / "frozenlake_tune.yaml"
        config.write_text((ROOT / "configs" / "frozenlake.yaml").read_text() + TUNE_SECTION, encoding="utf-8")
        counter = iter(range(10**9))

        def tune(pruner: str) -> dict:
            out = Path(tmp) / f"t{next(counter)}"
            overrides = [f"train.episodes={episodes}", f"tune.pruner={pruner}"]
            with contextlib.redirect_stdout(io.StringIO()):
                run_tune(str(config), overrides, trials, None, None, 1, 10, str(out), None)
            return json.loads((out / "summary.json").read_text())

        tune("none")  # warm-up (numba load)
        runs = interleaved(
            repeats, {"none": lambda: tune("none"), "successive_halving": lambda: tune("successive_halving")}
        )
    for key, pruner in (("11", "none"), ("11a", "successive_halving")):
        rate_, share = (median([r[k] for r in runs[pruner]]) for k in ("trials_per_second", "optuna_share"))
        train = median([r["training_seconds"] / r["seconds"] for r in runs[pruner]])
        report.row(
            key, f"rltab tune, chapter config, {trials} trials × 10 seeds × {episodes:,} episodes, pruner {pruner}",
            f"{rate_:.2f} trials/s; Optuna {share:.1%} of the time, training and exact judging {train:.1%}",
            rate_ / median([r["trials_per_second"] for r in runs["none"]]) if key == "11a" else None,
            "row 11 (no pruning)" if key == "11a" else "",
        )  # fmt: skip


# ----------------------------------------------------------------------------------------------- main
def render(report: Report, started: float, repeats: int, quick: bool) -> str:
    lines = [
        "## rltab benchmarks" + (" (--quick smoke run)" if quick else ""),
        "",
        f"Machine: {machine_line()}",
        "",
        f"Medians over {repeats} repeat(s), baseline and measurement interleaved; ratios from medians measured in "
        "this run. Ratio: by wall time (the figures); ratio (CPU time): by CPU time of this process (rows 8 and 10: of "
        "the command run), all threads, "
        "which a busy shared machine disturbs less.",
        "",
        "| # | what | median | ratio | ratio (CPU time) | vs |",
        "| --- | --- | --- | ---: | ---: | --- |",
    ]
    lines += [f"| {r.key} | {r.what} | {r.figure} | {r.ratio} | {r.cpu_ratio} | {r.against} |" for r in report.rows]
    lines.append("")
    lines += report.extra
    if report.notes:
        lines += ["Notes:", "", *(f"- {note}" for note in report.notes), ""]
    lines += ["### Goals", ""]
    if quick:
        lines += ["(--quick: workloads too small for the goals; indicative only)", ""]
    lines += ["| goal | measured | result |", "| --- | ---: | --- |"]
    for goal in report.goals:
        result = "n/a" if goal.passed is None else "pass" if goal.passed else "**miss**"
        result += " (quick)" if quick and goal.passed is not None else ""
        lines.append(f"| {goal.text} | {goal.measured} | {result} |")
    lines += ["", f"Total benchmark wall time: {time.perf_counter() - started:.0f} s"]
    return "\n".join(lines)


SECTIONS = {
    "engines": bench_engines,
    "many": bench_many,
    "rerun": bench_rerun,
    "planning": bench_planning,
    "startup": bench_startup,
    "study": bench_study,
    "tune": bench_tune,
    "train-startup": bench_train_startup,
    "model-free": bench_model_free,
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="a short smoke run (small workloads, 1 repeat)")
    parser.add_argument("--repeats", type=int, default=None, metavar="N", help="repeats per figure (default 5)")
    parser.add_argument("--only", action="append", choices=list(SECTIONS), help="run only these sections (repeatable)")
    args = parser.parse_args(argv)
    repeats = args.repeats or (1 if args.quick else 5)
    if repeats < 1:
        parser.error("--repeats must be >= 1")
    os.chdir(ROOT)
    started = time.perf_counter()
    report = Report()
    load_before = load_average()
    for name in args.only or SECTIONS:
        SECTIONS[name](report, repeats, args.quick)
    report.notes.append(f"load average (1 min) before the run: {load_before}, after: {load_average()}")
    print(render(report, started, repeats, args.quick))
    return 0


if __name__ == "__main__":
    sys.exit(main())
