"""Hostile input and rough endings: crafted model files, signals at every stage, shared and full disks, huge
values. Every case ends with one line and exit status 2, or a saved run; never a traceback or a hang."""

from __future__ import annotations

import base64
import csv
import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
import threading
import time
import warnings
import zipfile
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from conftest import run_here
from rerun.chunk import RrdReader

from rltab import signals
from rltab.algos import ALGORITHMS, QLearning, TabularAlgorithm, load_model, model_file
from rltab.errors import RltabError
from rltab.rundir import MIN_FREE_BYTES

ROOT = Path(__file__).resolve().parents[1]
TIMEOUT = 600  # generous: a busy machine is slow, and no test waits for a fixed time


def rltab(*args: str, cwd: Path = ROOT, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "rltab", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=TIMEOUT,
        check=False,
        env={**os.environ, **(env or {})},
    )


def one_line_error(result: subprocess.CompletedProcess) -> str:
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr
    lines = result.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("rltab: error: "), result.stderr
    return lines[0]


# ------------------------------------------------------------------------------------------------ model files
class _CreatesFile:
    """A pickle that creates a file when unpickled: the shape of a real attack (any callable would do)."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __reduce__(self) -> tuple:
        return (open, (str(self.path), "w"))


@pytest.fixture(scope="module")
def model_zip(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("model") / "model.zip"
    model = QLearning("TabularPolicy", gym.make("FrozenLake-v1"), seed=0)
    model.learn(total_timesteps=200)
    model.save(path)
    return path


def tampered(source: Path, target: Path, change) -> Path:
    """A copy of ``source`` whose ``data`` JSON went through ``change``."""
    with zipfile.ZipFile(source) as archive:
        entries = {name: archive.read(name) for name in archive.namelist()}
    data = json.loads(entries["data"])
    change(data)
    entries["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(target, "w") as archive:
        for name, content in entries.items():
            archive.writestr(name, content)
    return target


def pickled(obj: object) -> dict[str, str]:
    return {":type:": "<class 'object'>", ":serialized:": base64.b64encode(pickle.dumps(obj)).decode()}


@pytest.mark.parametrize("field", ["_rng", "_last_obs", "ep_info_buffer", "an_extra_field"])
def test_a_crafted_pickle_in_a_model_never_runs(model_zip, tmp_path, field):
    marker = tmp_path / "pwned"
    bad = tampered(model_zip, tmp_path / "model.zip", lambda data: data.update({field: pickled(_CreatesFile(marker))}))
    with pytest.raises(RltabError, match="refused"):
        load_model(bad)
    assert not marker.exists()
    line = one_line_error(run_here("eval", str(bad), "--episodes", "5"))
    assert str(bad) in line and "refused" in line
    assert not marker.exists()
    QLearning.load(bad)  # SB3's own load trusts the file: it runs the payload, so the test above means something
    assert marker.exists()


def test_pickled_spaces_and_class_are_rebuilt_from_plain_fields(model_zip, tmp_path):
    marker = tmp_path / "pwned"

    def change(data: dict) -> None:
        for field in ("observation_space", "policy_class", "lr_schedule"):
            data[field] = {**data[field], ":serialized:": pickled(_CreatesFile(marker))[":serialized:"]}

    model = load_model(tampered(model_zip, tmp_path / "model.zip", change))
    assert not marker.exists()
    assert model.observation_space == gym.spaces.Discrete(16) and model.lr_schedule(1.0) == 0.1
    assert model.q_tables.tolist() == load_model(model_zip).q_tables.tolist()


def test_a_model_loads_the_same_through_the_safe_path(model_zip):
    safe, plain = load_model(model_zip), QLearning.load(model_zip)
    assert safe.q_tables.tolist() == plain.q_tables.tolist()
    assert safe._rng.random() == plain._rng.random()
    assert list(safe.ep_info_buffer) == list(plain.ep_info_buffer) and safe.num_timesteps == plain.num_timesteps


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
def test_every_pickled_field_an_algorithm_saves_is_one_the_safe_loader_knows(tmp_path, name):
    model = ALGORITHMS[name]("TabularPolicy", gym.make("FrozenLake-v1"), seed=0)
    model.learn(total_timesteps=50)
    model.save(tmp_path / "m.zip")
    with zipfile.ZipFile(tmp_path / "m.zip") as archive:
        data = json.loads(archive.read("data"))
    pickled_fields = {key for key, value in data.items() if isinstance(value, dict) and ":serialized:" in value}
    assert pickled_fields <= model_file.PICKLED | model_file.REBUILT, "teach rltab/algos/model_file.py the new field"
    assert load_model(tmp_path / "m.zip").q_tables.tolist() == model.q_tables.tolist()


def test_env_kwargs_holding_numpy_arrays_are_saved_as_plain_data_the_safe_loader_reads(tmp_path):
    """gymnasium keeps a ``desc`` array as given; SB3 pickled the spec, and load_model refused rltab's own file."""
    desc = np.asarray(["SFFF", "FHFH", "FFFH", "HFFG"], dtype="c")
    model = QLearning("TabularPolicy", gym.make("FrozenLake-v1", desc=desc, is_slippery=np.bool_(False)), seed=0)
    model.learn(total_timesteps=200)
    model.save(tmp_path / "m.zip")
    with zipfile.ZipFile(tmp_path / "m.zip") as archive:
        spec = json.loads(archive.read("data"))["env_spec"]
    assert spec["kwargs"]["desc"] == [list(row) for row in ("SFFF", "FHFH", "FFFH", "HFFG")]
    assert spec["kwargs"]["is_slippery"] is False
    loaded = load_model(tmp_path / "m.zip")
    rebuilt, trained = loaded.tabular_model, model.tabular_model
    assert np.array_equal(rebuilt.next_states, trained.next_states) and np.array_equal(rebuilt.probs, trained.probs)
    assert rebuilt.probs.tolist() == [1.0] * 64  # not slippery, as saved


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda d: d["env_spec"].update(max_episode_steps=-5), "max_episode_steps"),
        (lambda d: d["env_spec"].update(max_episode_steps="soon"), "max_episode_steps"),
        (lambda d: d.update(env_spec=[1, 2]), "env spec"),
        (lambda d: d["observation_space"].update(n="16; rm"), "observation_space"),
        (lambda d: d.update(predict=1), "'predict'"),
        (lambda d: d.update(env="FrozenLake-v1"), "'env'"),
        (lambda d: d.update(learning_rate="fast"), "learning_rate"),
        (lambda d: d.update(learning_rate=float("inf")), "learning_rate"),
        (lambda d: d.update(seed=-1), "seed must be None or an integer in [0, 2**32), got -1"),
        (lambda d: d.update(seed="x"), "seed"),
        (lambda d: d.update(exploration_decay=None), "exploration_decay must be a number, got None"),
        (lambda d: d.update(exploration_final_eps=[]), "exploration_final_eps must be a number, got []"),
        (lambda d: d.update(exploration_initial_eps=float("nan")), "exploration_initial_eps must be a number"),
        (lambda d: d.update(gamma="0.9"), "gamma must be a number, got '0.9'"),
        (lambda d: d.update(use_sde=True), "use_sde"),
        (lambda d: d.update(chunk_episodes=0), "chunk_episodes"),
        (lambda d: d.pop("policy_class"), "'policy_class' is missing"),
        (lambda d: d.update(mask_rows=[[16, 0]]), "mask_rows is not a list of [state, allowed actions...]"),
        (lambda d: d.update(mask_rows=[[0, 4]]), "mask_rows is not a list of [state, allowed actions...]"),
        (lambda d: d.update(reported_masks="all"), "reported_masks is not a list of [state, allowed actions...]"),
        (lambda d: (d.clear(), d.update(algorithm=[1, 2])), "not a model saved by rltab"),
    ],
)
def test_a_tampered_model_is_one_line(model_zip, tmp_path, change, message):
    line = one_line_error(run_here("eval", str(tampered(model_zip, tmp_path / "model.zip", change)), "--episodes", "5"))
    assert message in line


def test_a_model_with_values_outside_the_constructors_ranges_still_loads(model_zip, tmp_path):
    """Models trained before the constructor checked its ranges: the loader refuses only what cannot run."""

    def change(data: dict) -> None:
        data.update(learning_rate=1.5, exploration_initial_eps=0.0, exploration_final_eps=0.01, max_states=1e5)

    model = load_model(tampered(model_zip, tmp_path / "model.zip", change))
    assert (model.learning_rate, model.exploration_initial_eps, model.max_states) == (1.5, 0.0, 1e5)
    assert model.q_tables.tolist() == load_model(model_zip).q_tables.tolist()


def test_a_model_whose_data_is_not_an_object_is_one_line(model_zip, tmp_path):
    with zipfile.ZipFile(model_zip) as archive:
        entries = {name: archive.read(name) for name in archive.namelist()}
    with zipfile.ZipFile(tmp_path / "list.zip", "w") as archive:
        for name, content in {**entries, "data": b"[1, 2, 3]"}.items():
            archive.writestr(name, content)
    with pytest.raises(RltabError, match=r"list\.zip: not a model saved by rltab \(algorithm: 'None'\)"):
        load_model(tmp_path / "list.zip")


def test_a_model_whose_table_is_not_finite_is_refused(tmp_path):
    model = QLearning("TabularPolicy", gym.make("FrozenLake-v1"), seed=0)
    model.q_tables[0, 3, 1] = float("nan")
    model.save(tmp_path / "nan.zip")
    with pytest.raises(RltabError, match=r"nan\.zip: policy\.pth: its q_table holds values that are not finite"):
        load_model(tmp_path / "nan.zip")


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_a_damaged_policy_file_is_named_in_one_line(model_zip, tmp_path):
    with zipfile.ZipFile(model_zip) as archive:
        entries = {name: archive.read(name) for name in archive.namelist()}
    damaged = pickle.dumps(_CreatesFile(tmp_path / "pwned"))  # torch's weights-only reader refuses it, at length
    with zipfile.ZipFile(tmp_path / "model.zip", "w") as archive:
        for name, content in {**entries, "policy.pth": damaged}.items():
            archive.writestr(name, content)
    with pytest.raises(RltabError) as info:
        load_model(tmp_path / "model.zip")
    assert "policy.pth is damaged" in str(info.value) and "\n" not in str(info.value)
    assert not (tmp_path / "pwned").exists()


def test_a_bug_while_loading_is_not_called_a_damaged_file(model_zip, monkeypatch):
    def broken(self: TabularAlgorithm) -> None:
        raise AttributeError("a bug in rltab")

    monkeypatch.setattr(TabularAlgorithm, "_setup_model", broken)
    with pytest.raises(AttributeError, match="a bug in rltab"):
        load_model(model_zip)


def test_eval_imports_no_module_a_model_names_unless_allowed(model_zip, tmp_path, monkeypatch, request):
    marker = tmp_path / "imported"
    (tmp_path / "evil_env_module.py").write_text(f"open({str(marker)!r}, 'w').close()\n")
    bad = tampered(model_zip, tmp_path / "model.zip", lambda d: d["env_spec"].update(id="evil_env_module:Evil-v0"))
    monkeypatch.syspath_prepend(tmp_path)  # importable, as from the user's working directory
    request.addfinalizer(lambda: sys.modules.pop("evil_env_module", None))  # and forgotten afterwards
    line = one_line_error(run_here("eval", str(bad), "--episodes", "5"))
    assert "--allow-import" in line and "evil_env_module" in line and not marker.exists()
    assert "evil_env_module" not in sys.modules
    allowed = run_here("eval", str(bad), "--episodes", "5", "--allow-import")
    assert marker.exists()  # the user vouched for it: imported (the env itself does not exist)
    assert "unknown environment" in one_line_error(allowed)


# ------------------------------------------------------------------------------------------------ signals
def interrupt(
    args: list[str],
    wait_for: str,
    sig: int,
    hook: str = "",
    again: bool = False,
    buffered: bool = False,
    then: str = "",
    then_times: int = 1,
) -> tuple[int, str]:
    """Start ``rltab``, wait for a line starting with ``wait_for`` (stdout or stderr), send ``sig`` (twice with
    ``again``; ``then_times`` more once a line starts with ``then``, with ``then``) and return (exit status,
    everything printed). ``buffered``: stdout buffered, as in a pipe."""
    env = {**os.environ, "RLTAB_TEST_PAUSE": hook, "PYTHONUNBUFFERED": "" if buffered else "1"}
    process = subprocess.Popen(
        [sys.executable, "-m", "rltab", *args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
    )
    assert process.stdout is not None
    printed = []
    for line in process.stdout:
        printed.append(line)
        if line.startswith(wait_for):
            break
    process.send_signal(sig)
    if again:
        process.send_signal(sig)
    for line in process.stdout if then else ():
        printed.append(line)
        if line.startswith(then):
            for _ in range(then_times):
                process.send_signal(sig)
            break
    rest, _ = process.communicate(timeout=TIMEOUT)
    return process.returncode, "".join(printed) + rest


TRAIN = ["train", "configs/frozenlake.yaml", "--set", "train.episodes=100000000", "--set", "eval.every=2000"]
STATUS = {signal.SIGINT: 130, signal.SIGTERM: 143}


@pytest.mark.parametrize("stage", ["import", "startup"])  # while rltab and gymnasium import; before the command
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_at_start_up_exits_quietly(tmp_path, sig, stage):
    status, printed = interrupt([*TRAIN, "--out", str(tmp_path / "run")], f"rltab-test: at {stage}", sig, stage)
    assert status == STATUS[sig] and "Traceback" not in printed
    assert printed.splitlines()[-1] == "rltab: interrupted"
    assert not (tmp_path / "run").exists()


def test_a_signal_at_start_up_exits_even_with_stderr_closed(tmp_path):
    """``rltab ... 2>&-``: the quick exit cannot print its line, and exits all the same."""
    process = subprocess.Popen(
        [sys.executable, "-m", "rltab", *TRAIN, "--out", str(tmp_path / "run")],
        cwd=ROOT, stdout=subprocess.PIPE, text=True, env={**os.environ, "RLTAB_TEST_PAUSE": "import"},
        preexec_fn=lambda: os.close(2),
    )  # fmt: skip
    assert process.stdout is not None
    assert process.stdout.readline() == "rltab-test: at import\n"  # with no stderr, Python prints it on stdout
    process.send_signal(signal.SIGTERM)
    assert process.wait(timeout=TIMEOUT) == 143 and not (tmp_path / "run").exists()
    process.stdout.close()


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_once_the_command_is_done_exits_quietly(tmp_path, sig):
    """A second Ctrl-C as a run finishes saving lands in the interpreter's shut-down: no traceback there."""
    out = tmp_path / "run"
    args = ["solve", "configs/grid3.yaml", "--out", str(out)]
    status, printed = interrupt(args, "rltab-test: at exit", sig, "exit", buffered=True)
    assert status == STATUS[sig] and "Traceback" not in printed and "Exception ignored" not in printed, printed
    assert printed.splitlines()[-1] == "rltab: interrupted" and f"Run saved to {out}" in printed  # stdout kept
    assert json.loads((out / "summary.json").read_text())["status"] == "complete"


@pytest.mark.parametrize(
    ("stage", "sig", "wait_for", "hook", "engine"),
    [
        ("training", signal.SIGTERM, "  Episode ", "", "python"),
        ("training", signal.SIGTERM, "  Episode ", "", "compiled"),
        ("final evaluation", signal.SIGINT, "rltab-test: at final-evaluation", "final-evaluation", "compiled"),
        ("final evaluation", signal.SIGTERM, "rltab-test: at final-evaluation", "final-evaluation", "compiled"),
    ],
)
def test_a_signal_during_a_run_saves_it_whole(tmp_path, stage, sig, wait_for, hook, engine):
    out = tmp_path / "run"
    args = [*TRAIN, "--out", str(out), "--set", f"algo.engine={engine}"]
    if hook:
        args += ["--set", "train.episodes=3000"]
    status, printed = interrupt(args, wait_for, sig, hook)
    assert status == STATUS[sig] and "Traceback" not in printed, printed
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "interrupted" and summary["interrupted"] is True
    assert summary["engine"] == engine and summary["timesteps"] > 0
    assert ("final_evaluation" in summary) == (stage == "final evaluation")
    assert not (out / "INCOMPLETE").exists() and sorted(p.name for p in out.iterdir()) == [
        "config.yaml", "model.zip", "progress.csv", "recording.rrd", "summary.json"
    ]  # fmt: skip
    assert load_model(out / "model.zip").num_timesteps == summary["timesteps"]
    RrdReader(out / "recording.rrd").store()  # raises unless the file is whole (footer written)
    assert printed.rstrip().endswith(f"Run saved to {out}")


def test_ctrl_c_after_the_pipe_reader_went_still_saves_the_run(tmp_path):
    """``rltab train ... 2>&1 | head -1``, then Ctrl-C: both streams go nowhere, and what was learned is saved."""
    out = tmp_path / "run"
    process = subprocess.Popen(
        [sys.executable, "-m", "rltab", *TRAIN, "--out", str(out)],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )  # fmt: skip
    assert process.stdout is not None
    for line in process.stdout:
        if line.startswith("  Episode "):
            break
    process.stdout.close()  # as head exits: every later write to either stream fails with EPIPE
    process.send_signal(signal.SIGINT)
    assert process.wait(timeout=TIMEOUT) == 130
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "interrupted" and (out / "model.zip").exists() and not (out / "INCOMPLETE").exists()


def test_signals_while_saving_wait_until_the_files_are_whole(tmp_path):
    out = tmp_path / "run"
    args = [*TRAIN, "--out", str(out), "--set", "train.episodes=2000"]
    status, printed = interrupt(args, "rltab-test: at saving", signal.SIGTERM, "saving", again=True)
    assert status == 143 and "Traceback" not in printed
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "complete" and summary["episodes"] == 2000  # training had finished
    assert load_model(out / "model.zip").greedy_policy().tolist() == summary["policy"]
    RrdReader(out / "recording.rrd").store()
    assert not (out / "INCOMPLETE").exists()


CTRL_C_STORM = """
import os, signal, sys, threading, time
import gymnasium as gym
import numpy as np
from rltab.engine import core
from rltab.engine.compiled import Dynamics, run_chunk
from rltab.model import from_env

args = (core.Q_LEARNING.learner(0.9), np.zeros((1, 16, 4)), 0.1, 0.5,
        Dynamics.from_model(from_env(gym.make("FrozenLake-v1"))), core.Exploration.of(1.0, 0.1, 0.99, None),
        core.Clock(0, 0, 1e9, False), core.EnvState.start([0]), *core.generators(0)[:2], 1, 1)
armed, interrupts, stop = False, 0, threading.Event()

def handler(signum, frame):  # a KeyboardInterrupt inside the call only, once per call
    global armed
    if armed:
        armed = False
        raise KeyboardInterrupt

def storm():
    while not stop.is_set():
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.0001)

run_chunk(*args)
sys.setswitchinterval(1e-6)  # the storm thread gets the GIL between any two bytecodes of the call
signal.signal(signal.SIGINT, handler)
threading.Thread(target=storm, daemon=True).start()
while interrupts < 1000:
    try:
        armed = True
        run_chunk(*args)  # one step: little but the call and its arguments
        armed = False
    except KeyboardInterrupt:
        interrupts += 1
stop.set()
print("interrupted", interrupts, "times")
"""


def test_ctrl_c_at_any_moment_of_a_compiled_call_never_crashes():
    """Ctrl-C while numba unboxes the kernel's random generators (Python code: ``ctypes.cast``) used to end the
    process with SIGSEGV, here within a few dozen interrupts: now every one is a KeyboardInterrupt."""
    result = subprocess.run(
        [sys.executable, "-X", "faulthandler", "-c", CTRL_C_STORM],
        cwd=ROOT, capture_output=True, text=True, timeout=TIMEOUT,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.startswith("interrupted 1000 times")


IMPORT_STORM = """
import importlib, os, random, signal, sys, threading, time
from rltab import signals

NAMES = ["csv", "difflib", "fractions", "statistics", "wave", "calendar", "colorsys", "fnmatch"]
rounds, start_round = os.pipe()  # not a threading.Event: a signal inside its lock would leave the lock held

def import_all():
    for name in NAMES:
        sys.modules.pop(name, None)
        importlib.import_module(name)

def one_signal_per_round():
    rng = random.Random(0)
    while True:
        os.read(rounds, 1)
        time.sleep(rng.uniform(0.00005, 0.002))  # somewhere in the imports
        os.kill(os.getpid(), signal.SIGINT)

signals.install()
sys.setswitchinterval(1e-6)  # the signal lands between any two bytecodes of importlib
threading.Thread(target=one_signal_per_round, daemon=True).start()
for _ in range(1000):
    try:
        os.write(start_round, b".")  # the round's signal may come as soon as this returns
        while True:
            import_all()
    except KeyboardInterrupt:  # one per round, raised where rltab's handler finds it safe
        pass
sys.setswitchinterval(0.005)
other = threading.Thread(target=import_all, daemon=True)
other.start()
other.join(120)  # only a hang waits this long
print("another thread's imports:", "hung" if other.is_alive() else "done", flush=True)
os._exit(0)
"""


def test_ctrl_c_during_an_import_never_leaves_imports_locked():
    """A KeyboardInterrupt inside importlib can leave its locks held: another thread (a recorder's writer thread,
    once) then waits for ever on its next import, and Ctrl-C hung ``rltab train`` while saving (seen once in ~75
    runs). The handler raises only once the import is done."""
    result = subprocess.run([sys.executable, "-c", IMPORT_STORM], cwd=ROOT, capture_output=True, text=True,
                            timeout=TIMEOUT)  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout == "another thread's imports: done\n"


def test_held_signals_reach_their_own_handler_when_the_block_ends():
    seen: list[int] = []

    def handler(signum, frame):
        seen.append(signum)

    previous = signal.signal(signal.SIGINT, handler)
    try:
        with signals.held():
            signal.raise_signal(signal.SIGINT)
            assert seen == []  # inside, the signal only waits
        assert seen == [signal.SIGINT] and signal.getsignal(signal.SIGINT) is handler
    finally:
        signal.signal(signal.SIGINT, previous)


class _SignalsCalling:
    """``_signal`` as ``signals.held`` sees it, but the ``call``-th swap of a handler raises ``sig`` just after."""

    def __init__(self, sig: int, call: int) -> None:
        self.sig, self.call, self.calls = sig, call, 0
        self.getsignal = signal.getsignal

    def signal(self, signum, handler):
        previous = signal.signal(signum, handler)
        self.calls += 1
        if self.calls == self.call:
            signal.raise_signal(self.sig)
        return previous


@pytest.mark.parametrize(
    ("call", "stage"), [(1, "between the two swaps on entering"), (3, "between the two swaps on leaving")]
)
def test_a_signal_that_cuts_a_held_block_short_leaves_no_handler_swallowing_signals(monkeypatch, call, stage):
    """A signal that lands while ``held`` swaps its catchers in or out is raised, and the next signals still
    reach their own handlers: no catcher of a finished block is left in place to swallow them."""
    seen: list[int] = []

    def interrupt(signum, frame):
        seen.append(signum)
        raise KeyboardInterrupt

    previous = {signum: signal.signal(signum, interrupt) for signum in signals.HELD}
    try:
        monkeypatch.setattr(signals, "_signal", _SignalsCalling(signal.SIGTERM if call == 1 else signal.SIGINT, call))
        with pytest.raises(KeyboardInterrupt), signals.held():
            pass
        monkeypatch.undo()
        for signum in signals.HELD:
            with pytest.raises(KeyboardInterrupt):
                signal.raise_signal(signum)
        assert seen[-2:] == list(signals.HELD), stage
        assert all(signal.getsignal(signum) is interrupt for signum in signals.HELD), stage
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def test_ctrl_c_while_the_recording_opens_still_saves_the_run_and_its_recording(tmp_path, monkeypatch):
    """The recording's set-up (file, blueprint, static entities) runs with signals held; a Ctrl-C then comes once
    the recorder exists, so the interrupted run keeps its recording like any other."""
    from rltab.recording import RunRecorder

    log_static = RunRecorder._log_static

    def interrupted(self, config):
        signal.raise_signal(signal.SIGINT)
        log_static(self, config)

    monkeypatch.setattr(RunRecorder, "_log_static", interrupted)
    out = tmp_path / "run"
    result = run_here("train", "configs/frozenlake.yaml", "--out", str(out), "--quiet")
    assert result.returncode == 130 and "Traceback" not in result.stderr, result.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "interrupted" and summary["recording"] == str(out / "recording.rrd")
    assert not (out / "recording.rrd.partial").exists()
    store = RrdReader(out / "recording.rrd").store()
    assert "/config" in {str(path) for path in store.schema().entity_paths()}


def test_an_interrupted_sweep_keeps_the_points_that_finished(tmp_path):
    out = tmp_path / "sweep"
    labels = [f"algo.learning_rate=0.{i}" for i in range(1, 10)]
    grid = "algo.learning_rate=" + ",".join(label.partition("=")[2] for label in labels)
    sweep = ["sweep", "configs/frozenlake.yaml", "--seeds", "2", "--grid", grid, "--set", "train.episodes=30000"]
    status, printed = interrupt([*sweep, "--out", str(out)], "  1/9 algo.learning_rate=", signal.SIGINT)
    assert status == 130 and "Traceback" not in printed
    summary = json.loads((out / "summary.json").read_text())
    kept = [point["label"] for point in summary["points"]]
    assert summary["status"] == "interrupted" and 1 <= len(kept) < 9 and not (out / "INCOMPLETE").exists()
    assert sorted(kept + summary["points_not_run"]) == labels and kept == sorted(kept)
    assert f"Interrupted: saving the {len(kept)} of 9 points that finished." in printed
    with (out / "results.csv").open(newline="") as file:
        rows = list(csv.DictReader(file))
    assert sorted(f"algo.learning_rate={row['algo.learning_rate']}" for row in rows) == sorted(kept * 2)  # 2 seeds
    assert (out / "study.png").stat().st_size > 0 and (out / "recording.rrd").stat().st_size > 0


class _Woken(Exception):
    pass


def _waiting_in(code: object, thread_id: int) -> bool:
    frame = sys._current_frames().get(thread_id)
    while frame is not None and frame.f_code is not code:
        frame = frame.f_back
    return frame is not None


def test_a_wait_on_jobs_handles_a_signal_that_another_thread_caught():
    """The kernel may hand a process's signal to any thread; Python runs the handler once the main thread runs
    Python code. A sweep waiting on long points without waking up would not see a Ctrl-C until one finished.
    The job signals its own thread once the main thread is inside the wait, so the test does not race it."""

    def handler(signum: int, frame: object) -> None:
        raise _Woken

    def job() -> None:
        while not release.is_set() and not _waiting_in(signals.wait.__code__, threading.main_thread().ident):
            time.sleep(0.01)
        signal.pthread_kill(threading.get_ident(), signal.SIGUSR1)  # caught here, handled by the main thread
        release.wait(30)

    previous = signal.signal(signal.SIGUSR1, handler)
    release = threading.Event()
    try:
        with ThreadPoolExecutor(1) as pool:
            try:
                running = pool.submit(job)
                started = time.monotonic()
                with pytest.raises(_Woken):
                    signals.wait([running], timeout=30)
                assert not running.done() and time.monotonic() - started < 20  # seen while the job runs
            finally:
                release.set()  # the job ends whatever failed, so the pool's exit cannot wait for ever
    finally:
        signal.signal(signal.SIGUSR1, previous)


@pytest.mark.parametrize("times", [1, 2], ids=["second", "second and third"])
def test_a_second_ctrl_c_stops_the_running_points_of_a_sweep(tmp_path, times):
    """The first Ctrl-C waits for the running point; a second one stops it at its next chunk: the sweep ends in
    seconds (not after its 10^8 episodes) with the point that had finished. A third on the heels of the second
    changes nothing (it used to cut the stop short and leave the points running)."""
    out = tmp_path / "sweep"
    grid = "train.episodes=1000,100000000,100000001"
    sweep = ["sweep", "configs/frozenlake.yaml", "--seeds", "2", "--grid", grid, "--out", str(out), "--no-plots"]
    status, printed = interrupt(
        sweep, "  1/3 train.episodes=1000", signal.SIGINT, then="Interrupted: waiting for", then_times=times
    )
    assert status == 130 and "Traceback" not in printed and "failed" not in printed, printed
    assert "Interrupted again: stopping the " in printed and "Interrupted: saving the 1 of 3 points" in printed
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "interrupted" and [point["label"] for point in summary["points"]] == [
        "train.episodes=1000"
    ]
    assert summary["points_not_run"] == ["train.episodes=100000000", "train.episodes=100000001"]
    assert not (out / "INCOMPLETE").exists()


def test_a_killed_run_is_visibly_incomplete(tmp_path):
    out = tmp_path / "run"
    status, _ = interrupt([*TRAIN, "--out", str(out)], "  Episode ", signal.SIGKILL)
    assert status == -signal.SIGKILL
    assert (out / "INCOMPLETE").exists() and not (out / "summary.json").exists()
    result = run_here("eval", str(out))
    assert result.returncode == 2 and "incomplete run" in result.stderr
    assert result.stderr.endswith(f"rltab: error: {out}: this run has no model.zip: it stopped before saving one\n")


# ------------------------------------------------------------------------------------------------ run directories
def test_exactly_one_of_many_runs_claims_a_shared_out(tmp_path):
    out = str(tmp_path / "shared")
    with ThreadPoolExecutor(6) as pool:
        results = list(pool.map(lambda _: rltab("solve", "configs/grid3.yaml", "--out", out), range(6)))
    winners = [r for r in results if r.returncode == 0]
    assert len(winners) == 1
    for loser in results:
        if loser.returncode != 0:
            assert "rltab never overwrites a run" in one_line_error(loser)
    assert json.loads((tmp_path / "shared" / "summary.json").read_text())["status"] == "complete"
    assert sorted(p.name for p in (tmp_path / "shared").iterdir()) == ["config.yaml", "recording.rrd", "summary.json"]


def test_a_directory_claimed_by_another_run_is_refused_and_eval_says_a_run_is_incomplete(tmp_path, model_zip):
    run = tmp_path / "run"
    run.mkdir()
    (run / "INCOMPLETE").write_text("another run\n")
    assert "another run has claimed" in one_line_error(run_here("solve", "configs/grid3.yaml", "--out", str(run)))
    (run / "model.zip").write_bytes(model_zip.read_bytes())
    result = run_here("eval", str(run), "--episodes", "5")
    assert result.returncode == 0 and "incomplete run" in result.stderr


@pytest.fixture
def small_disk(tmp_path) -> Iterator[Path]:
    """A real 8 MiB filesystem (tmpfs), so writes fail with ENOSPC as on a full disk."""
    mount = tmp_path / "disk"
    mount.mkdir()
    made = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=8m", "tmpfs", str(mount)], capture_output=True)
    if made.returncode != 0:
        pytest.skip("cannot mount a tmpfs here")
    try:
        yield mount
    finally:
        subprocess.run(["umount", str(mount)], check=True)


def fill(disk: Path, leave: int) -> None:
    """Leave ``leave`` bytes free on ``disk``."""
    with open(disk / "filler", "wb") as filler:
        filler.write(b"\0" * (shutil.disk_usage(disk).free - leave))


def test_a_full_disk_is_one_error_and_leaves_the_run_marked_incomplete(small_disk):
    fill(small_disk, MIN_FREE_BYTES + 100 * 1024)  # room to start, not for the recording and the model
    out = small_disk / "run"
    result = rltab("train", "configs/frozenlake.yaml", "--out", str(out), "--quiet", "--set", "logging.every=10")
    assert result.returncode == 2 and "Traceback" not in result.stderr and "Run saved" not in result.stdout
    errors = [line for line in result.stderr.splitlines() if line.startswith("rltab: error:")]
    assert len(errors) == 1 and "INCOMPLETE" in errors[0], result.stderr
    assert "No space left on device" in errors[0] or "recording could not be written whole" in errors[0]
    assert (out / "INCOMPLETE").exists() and not (out / "summary.json").exists()
    assert not (out / "recording.rrd").exists()


CLOSE_ON_A_FULL_DISK = """
import sys, time
from pathlib import Path
import gymnasium as gym, numpy as np, rerun as rr
import rltab.recording
from rltab.model import from_env
from rltab.recording import RunRecorder

rltab.recording.FLUSH_TIMEOUT = rltab.recording.DISCONNECT_TIMEOUT = 1.0
model, path = from_env(gym.make("FrozenLake-v1")), Path(sys.argv[1])
for attempt in range(3):  # the disk fills while the close flushes 9 times in 10, the rest just before
    recorder = RunRecorder.for_solve(path, model, None)
    for _ in range(20):  # 6.4 MB on its way to the disk's 4 MiB when the recording is closed (after the file is open)
        recorder.rec.log("filler", rr.Tensor(np.random.default_rng(0).random((200, 200))))
    started = time.monotonic()
    recorder.close()
    print(f"closed in {time.monotonic() - started:.1f} s")
    if attempt < 2:
        path.unlink()
"""


@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_closing_a_recording_on_a_full_disk_returns_and_the_process_exits(small_disk):
    fill(small_disk, 4 * 1024**2)  # Rerun's disconnect then waits for good on the file sink's writer, which stopped
    result = subprocess.run(
        [sys.executable, "-c", CLOSE_ON_A_FULL_DISK, str(small_disk / "recording.rrd")],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert result.returncode == 0 and result.stdout.count("closed in") == 3, result.stderr
    assert "Rerun:" in result.stderr  # the flush timed out, or the file writer said it stopped
    with pytest.raises(Exception, match="RRD"):
        RrdReader(small_disk / "recording.rrd").store()


def test_a_recording_cut_short_is_one_error_and_keeps_its_partial_name(tmp_path):
    from rltab.model import from_env
    from rltab.recording import RunRecorder
    from rltab.rundir import check_recording, recording_path

    partial = recording_path(tmp_path)
    with RunRecorder.for_solve(partial, from_env(gym.make("FrozenLake-v1")), None):
        pass
    whole = partial.read_bytes()
    partial.write_bytes(whole[: len(whole) * 2 // 3])  # as a full disk leaves it
    with pytest.raises(RltabError, match="the recording could not be written whole") as caught:
        check_recording(tmp_path)
    assert "\n" not in str(caught.value) and partial.exists() and not (tmp_path / "recording.rrd").exists()
    partial.write_bytes(whole)
    assert check_recording(tmp_path) == tmp_path / "recording.rrd" and not partial.exists()


def test_a_sweep_on_a_full_disk_is_one_error_and_keeps_its_run_marked_incomplete(small_disk):
    fill(small_disk, MIN_FREE_BYTES + 50 * 1024)  # room for the tables, not for all the pictures
    out = small_disk / "sweep"
    sweep = (
        "sweep",
        "configs/cliffwalking_study.yaml",
        "--out",
        str(out),
        "--seeds",
        "5",
        "--grid",
        "train.episodes=100",
    )
    line = one_line_error(run_here(*sweep))
    assert "cannot save the run" in line and "No space left on device" in line and "INCOMPLETE" in line
    assert (out / "INCOMPLETE").exists() and not (out / "summary.json").exists()


def test_a_disk_too_full_to_start_is_refused_before_the_run(small_disk):
    fill(small_disk, 16 * 1024)  # Rerun's file sink blocks for good when it cannot write its first bytes
    out = small_disk / "run"
    assert "MiB free on its disk" in one_line_error(run_here("train", "configs/frozenlake.yaml", "--out", str(out)))
    assert not out.exists()


# ------------------------------------------------------------------------------------------------ bounded work
@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("a: &a [1,1,1,1,1,1,1,1,1]\nb: &b [*a,*a,*a,*a,*a,*a,*a,*a,*a]\nc: &c [*b,*b,*b,*b,*b,*b,*b,*b,*b]\n"
         "d: &d [*c,*c,*c,*c,*c,*c,*c,*c,*c]\ne: [*d,*d,*d,*d,*d,*d,*d,*d,*d]\n", "the YAML expands to more"),
        ("env: " + "[" * 5000 + "]" * 5000 + "\n", "the YAML is nested more than"),
        ("env: {id: FrozenLake-v1}\ntrain: {episodes: " + "9" * 5000 + "}\n", "the YAML holds a number too long"),
        ("env: &e {id: FrozenLake-v1, kwargs: {x: *e}}\n", "the YAML holds an alias that refers to"),
        ("env: {id: FrozenLake-v1}\nname: " + "x" * 300_000 + "\n", "at most 256 KiB"),
        ("env: {id: FrozenLake-v1, max_episode_steps: 1000000000}\n", "env.max_episode_steps"),
        ("env: {id: FrozenLake-v1}\neval: {horizon: 9223372036854775808}\n", "eval.horizon"),
        ("env: {id: FrozenLake-v1}\neval: {episodes: 9223372036854775808}\n", "eval.episodes"),
        ("env: {id: FrozenLake-v1}\ntrain: {episodes: 1000000000000000000000000000000}\n", "train.episodes"),
        ("env: {id: FrozenLake-v1}\ntrain: {episodes: 10, seed: 4294967296}\n", "train.seed"),
        ("env: {id: FrozenLake-v1}\ntrain: {episodes: 10, seed: -1}\n", "train.seed"),
    ],
    ids=["alias-bomb", "deep", "digits", "recursive", "big", "steps", "horizon", "episodes", "budget", "seed", "neg"],
)  # fmt: skip
def test_hostile_configs_are_one_line(tmp_path, text, message):
    config = tmp_path / "hostile.yaml"
    config.write_text(text)
    line = one_line_error(run_here("train", str(config), "--out", str(tmp_path / "run")))
    assert message in line and len(line) < 400
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("special", ["fifo", "/dev/zero"])
def test_a_config_that_is_not_a_file_is_refused_at_once(tmp_path, special):
    path = tmp_path / "fifo.yaml"
    if special == "fifo":
        os.mkfifo(path)
    else:
        path = Path(special)
    assert "not a regular file" in one_line_error(run_here("solve", str(path)))


@pytest.mark.parametrize(
    "args",
    [
        ["train", "configs/grid3_qlearning.yaml", "--seed", "4294967296"],
        ["train", "configs/grid3_qlearning.yaml", "--seed", "-1"],
        ["sweep", "configs/frozenlake.yaml", "--seed", "4294967295", "--seeds", "2"],
        ["sweep", "configs/frozenlake.yaml", "--seed", "-3"],
        ["eval", "runs/none", "--seed", "-1"],
        ["eval", "runs/none", "--seed", str(2**32)],
    ],
)
def test_seeds_outside_32_bits_are_one_line(tmp_path, args):
    assert "seed" in one_line_error(run_here(*args))


def test_a_bad_seed_is_refused_on_the_flag_typed():
    result = run_here("train", "configs/grid3_qlearning.yaml", "--seed", "-3")
    assert result.stderr == (
        "rltab: error: argument --seed: got -3; allowed: an integer in [0, 4294967295] (see 'rltab train --help')\n"
    )


@pytest.mark.parametrize(
    ("value", "message"),
    [
        ("9" * 5000, "the YAML holds a number too long"),
        ("[&a [1,1,1,1,1,1,1,1,1,1], [*a,*a,*a,*a,*a,*a,*a,*a,*a,*a]]", "train.episodes"),
        ("&a [*a]", "the YAML holds an alias"),
        ("[" * 100 + "]" * 100, "the YAML is nested more than"),
        (str(2**63), "train.episodes"),
    ],
    ids=["digits", "aliases", "recursive", "deep", "int64"],
)
def test_hostile_set_values_are_one_line(tmp_path, value, message):
    result = run_here(
        "train", "configs/grid3_qlearning.yaml", "--set", f"train.episodes={value}", "--out", str(tmp_path)
    )
    assert message in one_line_error(result)


def test_a_model_too_big_for_the_memory_limit_is_refused_with_the_estimate(tmp_path):
    layout = ['"' + "." * 60 + '"'] * 60
    config = tmp_path / "big.yaml"
    config.write_text(f"env: {{id: rltab/GridWorld-v0, kwargs: {{layout: [{', '.join(layout)}]}}, max_memory_mb: 1}}\n")
    line = one_line_error(run_here("solve", str(config), "--out", str(tmp_path / "run")))
    assert "3,600 states x 4 actions" in line and "env.max_memory_mb" in line
    assert not (tmp_path / "run").exists()


def test_a_render_mode_that_draws_is_ignored_with_a_warning(tmp_path):
    result = rltab(
        "train", "configs/frozenlake.yaml", "--out", str(tmp_path / "run"), "--no-rerun",
        "--set", "train.episodes=20", "--set", "env.kwargs.render_mode=human",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert result.stderr.count("render_mode 'human' is ignored") == 1, result.stderr  # once, not once per env


def test_each_command_shows_each_of_its_warnings_once():
    from rltab.cli import _each_warning_once

    with warnings.catch_warnings(record=True) as shown:
        warnings.simplefilter("always")  # Python's own once-per-place registry out of the way
        show = warnings.showwarning
        for command in range(2):  # two commands in one process: each shows its own warnings
            with _each_warning_once():
                for _ in range(3):
                    warnings.warn(f"ignored in command {command}", stacklevel=1)
                warnings.warn("another", stacklevel=1)
        assert warnings.showwarning is show
    assert [str(w.message) for w in shown] == ["ignored in command 0", "another", "ignored in command 1", "another"]


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # 1e308 rewards overflow on purpose
def test_non_finite_results_are_written_as_strict_json(tmp_path):
    config = tmp_path / "huge.yaml"
    config.write_text(
        "env: {id: rltab/GridWorld-v0, kwargs: {layout: ['S.G'], rewards: {G: 1.0e308, '.': 1.0e308}},"
        " max_episode_steps: 20}\nalgo: {gamma: 0.01}\n"
    )  # the discounted values stay finite (about 1.01e308); 20 steps of 1e308 undiscounted do not
    result = run_here("solve", str(config), "--out", str(tmp_path / "run"), "--no-rerun")
    assert result.returncode == 0, result.stderr
    text = (tmp_path / "run" / "summary.json").read_text()
    summary = json.loads(text, parse_constant=lambda name: pytest.fail(f"{name} in summary.json"))
    replaced = summary["non_finite"]["keys"]
    assert replaced and all(summary_value(summary, key) is None for key in replaced)


def summary_value(summary: dict, key: str) -> object:
    value: object = summary
    for part in key.replace("[", ".").replace("]", "").split("."):
        value = value[int(part)] if isinstance(value, list) else value[part]  # type: ignore[index]
    return value
