"""The ``rltab`` command: train, solve, sweep, plot, tune, eval, view. Heavy imports (torch, SB3, Rerun, Optuna,
Ray) happen in the commands."""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import warnings
from collections.abc import Iterator, Sequence
from typing import Any, TextIO

import rltab

EXIT_BAD_INPUT = 2  # interrupted: 130 after Ctrl-C (SIGINT), 143 after SIGTERM (rltab.signals)


class _Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line and exit status 2, and flags are never abbreviated
    (``--seed`` must not silently mean ``--seeds``)."""

    def __init__(self, *args, **kwargs) -> None:
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(EXIT_BAD_INPUT, f"rltab: error: {message}{_closest_choice(message)} (see '{self.prog} --help')\n")


def _closest_choice(message: str) -> str:
    """``; did you mean train?`` for argparse's ``invalid choice: 'trian' (choose from ...)``, if one is close."""
    import re

    from rltab.errors import closest

    invalid = re.search(r"invalid choice: '([^']*)' \(choose from (.*)\)$", message)
    if invalid is None:
        return ""
    close = closest(invalid[1], [choice.strip(" '\"") for choice in invalid[2].split(",")])
    return f"; did you mean {close[0]}?" if close else ""


def _seed(text: str) -> int:
    """``--seed``: a seed numpy and gymnasium take (32 bits), refused on the flag the user typed."""
    from rltab.config import SEED_LIMIT  # the command reads its config next: no import is wasted

    allowed = f"allowed: an integer in [0, {SEED_LIMIT - 1}]"
    try:
        seed = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"got {text!r}; {allowed}") from None
    if not 0 <= seed < SEED_LIMIT:
        raise argparse.ArgumentTypeError(f"got {seed}; {allowed}")
    return seed


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="rltab",
        description="Tabular reinforcement learning: train agents, solve MDPs exactly, record runs for Rerun.",
        epilog="Open a run's recording with: rltab view runs/<run>",
    )
    parser.add_argument("--version", action="version", version=f"rltab {rltab.__version__}")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND", parser_class=_Parser)

    def common(
        sub: argparse.ArgumentParser, live: bool = True, example: str = "frozenlake.yaml", kind: str = ""
    ) -> None:
        sub.add_argument("config", metavar="CONFIG", help=f"YAML experiment config, e.g. configs/{example}")
        sub.add_argument(
            "--set",
            dest="overrides",
            action="append",
            default=[],
            metavar="KEY=VALUE",
            help="override a config value by its dotted key (repeatable), e.g. --set algo.learning_rate=0.05",
        )
        default = f"runs/<config>-{kind}<time>"
        sub.add_argument("--out", metavar="DIR", help=f"run directory (must not exist); default {default}")
        sub.add_argument("--no-rerun", action="store_true", help="do not write recording.rrd")
        if live:
            sub.add_argument("--spawn", action="store_true", help="also stream live to a Rerun viewer")

    train = commands.add_parser("train", help="train a tabular agent and compare it with the exact optimum")
    common(train)
    train.add_argument("--seed", type=_seed, metavar="N", help="random seed (overrides train.seed)")
    train.add_argument("--quiet", action="store_true", help="no progress bar")

    solve = commands.add_parser("solve", help="solve the environment exactly (value or policy iteration)")
    common(solve)

    sweep = commands.add_parser(
        "sweep", help="train a grid of configs, each over many seeds, judge them exactly, tabulate and plot"
    )
    common(sweep, live=False, example="cliffwalking_study.yaml", kind="sweep-")
    sweep.add_argument(
        "--grid",
        dest="grid",
        action="append",
        default=[],
        metavar="KEY=VALUES",
        help="a grid key (repeatable; the cross product is run): V1,V2,... as YAML scalars, START:STOP:COUNT "
        "(evenly spaced) or log:START:STOP:COUNT, e.g. --grid algo.learning_rate=0.1:1.0:10",
    )
    sweep.add_argument("--seeds", type=int, metavar="N", help="seeds per grid point (default sweep.seeds, 100)")
    sweep.add_argument("--seed", type=_seed, metavar="N", help="the first seed (overrides train.seed)")
    sweep.add_argument("--workers", type=int, metavar="N", help="parallel workers (default: all cores)")
    sweep.add_argument(
        "--metric",
        choices=["exact_success", "exact_return", "train_return", "train_return_last100"],
        help="the metric that sorts the table and makes study.png (default sweep.metric, else exact success)",
    )
    sweep.add_argument("--no-plots", action="store_true", help="write no PNGs (and no recording.rrd)")
    ray_help = "run on Ray: a local instance, or the cluster at ADDRESS (e.g. auto, HOST:6379); needs rltab[ray]"
    sweep.add_argument("--ray", nargs="?", const="", metavar="ADDRESS", help=ray_help)

    plot = commands.add_parser("plot", help="compare the learning curves of saved runs and sweeps on one figure")
    plot.add_argument("runs", nargs="+", metavar="RUN_DIR", help="run directories of rltab train or rltab sweep")
    plot.add_argument(
        "--metric",
        choices=["success", "return", "train_return"],
        help="success or return of the greedy policy (exact for sweeps, sampled for train runs), or the return "
        "while training (default: success where the env has goals)",
    )
    plot.add_argument(
        "--out", metavar="FILE.png", help="where to write the figure (default plot-<time>.png beside the first run)"
    )

    tune = commands.add_parser("tune", help="search the config's tune: space with Optuna, judging trials exactly")
    common(tune, live=False, example="frozenlake8x8_tune.yaml", kind="tune-")
    tune.add_argument("--trials", type=int, default=20, metavar="N", help="trials to run here (default 20)")
    tune.add_argument("--storage", metavar="URL", help="Optuna storage URL (default: SQLite in the run directory)")
    tune.add_argument("--study-name", metavar="NAME", help="study to create or resume (default: the config's stem)")
    tune.add_argument("--jobs", type=int, default=1, metavar="N", help="trials at once in this process (default 1)")
    tune.add_argument("--seeds", type=int, default=10, metavar="N", help="seeds per trial (default 10)")
    tune.add_argument("--ray", nargs="?", const="", metavar="ADDRESS", help=ray_help)

    evaluate = commands.add_parser("eval", help="evaluate a trained model by sampling and exactly")
    evaluate.add_argument("run", metavar="RUN_DIR|MODEL.zip", help="a run directory or a saved model")
    evaluate.add_argument("--episodes", type=int, default=1000, metavar="N", help="sampled episodes (default 1000)")
    evaluate.add_argument("--seed", type=_seed, default=0, metavar="N", help="seed of the sampled episodes")
    evaluate.add_argument(
        "--allow-import",
        action="store_true",
        help="import the module a run or model names in its env id ('module:Env'); only for files you trust",
    )

    view = commands.add_parser(
        "view",
        help="open runs' recordings in the Rerun viewer (in a browser where there is no display)",
        description="Open recordings in the native Rerun viewer when a display exists; otherwise serve the web "
        "viewer on 127.0.0.1 and print the URL to open (Ctrl-C stops it). Several runs open as several "
        "recordings of one application, in one layout.",
    )
    view.add_argument("runs", nargs="+", metavar="RUN_DIR|FILE.rrd", help="run directories or .rrd files")
    mode = view.add_mutually_exclusive_group()
    mode.add_argument("--web", action="store_true", default=None, help="serve the web viewer even with a display")
    mode.add_argument("--native", dest="web", action="store_false", help="open the native viewer")
    view.add_argument(
        "--bind",
        default="127.0.0.1",
        metavar="ADDR",
        help="address the viewer listens on: the web viewer's pages, the native viewer's gRPC port (default 127.0.0.1)",
    )
    view.add_argument("--port", type=int, default=9090, metavar="N", help="web viewer page port (0: any free port)")
    view.add_argument(
        "--data-port",
        type=int,
        default=9876,
        metavar="N",
        help="port the page loads recordings from (0: any free port)",
    )
    view.add_argument("--grpc-port", type=int, dest="data_port", help=argparse.SUPPRESS)  # --data-port's earlier name
    return parser


def _one_line_warning(message: Warning | str, category: type[Warning], *args: object, **kwargs: object) -> str:
    return f"rltab: warning: {message}\n"


@contextlib.contextmanager
def _each_warning_once() -> Iterator[None]:
    """Print each distinct warning once in the block (one command). A config warns the same way for every env it
    makes, and Python's once-per-place registry forgets what it showed whenever an import changes the filters."""
    shown: set[tuple[type[Warning], str]] = set()
    show = warnings.showwarning

    def show_once(message: Warning | str, category: type[Warning], *args: object, **kwargs: object) -> None:
        if (category, str(message)) not in shown:
            shown.add((category, str(message)))
            show(message, category, *args, **kwargs)  # type: ignore[arg-type]

    warnings.showwarning = show_once
    try:
        yield
    finally:
        warnings.showwarning = show


class _PipeSafeStream:
    """``sys.stdout`` or ``sys.stderr`` during a command: once the reader of a pipe has gone (``rltab train ... |
    head``, also with ``2>&1``), further output is dropped instead of raising, so the run still finishes (or saves
    what it learned when interrupted) and is saved whole."""

    def __init__(self, stream: TextIO) -> None:
        self._stream = stream
        self.reader_gone = False

    def write(self, text: str) -> int:
        if not self.reader_gone:
            try:
                return self._stream.write(text)
            except BrokenPipeError:
                self._drop()
        return len(text)

    def flush(self) -> None:
        if not self.reader_gone:
            try:
                self._stream.flush()
            except BrokenPipeError:
                self._drop()

    def _drop(self) -> None:
        """From now on write nowhere, also what the stream still buffers (Python flushes it at exit)."""
        self.reader_gone = True
        with contextlib.suppress(OSError, ValueError):  # a stream without a file descriptor (captured output)
            devnull = os.open(os.devnull, os.O_WRONLY)
            try:
                os.dup2(devnull, self._stream.fileno())
            finally:
                os.close(devnull)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._stream, name)


@contextlib.contextmanager
def _output_survives_its_reader() -> Iterator[None]:
    """Standard output and error as ``_PipeSafeStream`` for the block; what they still buffer is flushed at its
    end, where a broken pipe is dropped too (at exit it would print a traceback)."""
    streams = sys.stdout, sys.stderr
    safe = _PipeSafeStream(sys.stdout), _PipeSafeStream(sys.stderr)
    sys.stdout, sys.stderr = safe  # type: ignore[assignment]
    try:
        yield
    finally:
        for stream in safe:
            stream.flush()
        sys.stdout, sys.stderr = streams


def main(argv: Sequence[str] | None = None) -> int:
    from rltab import signals

    status = _main(argv)
    if rltab._launched_as_command():  # done and saved: a late Ctrl-C ends the process without a traceback
        signals.exit_at_once_on_signal()
        signals.pause_for_test("exit")
    return status


def _main(argv: Sequence[str] | None) -> int:
    from rltab import signals

    signals.install()
    with _output_survives_its_reader():
        try:
            args = build_parser().parse_args(argv)
            with _each_warning_once():
                status = _run(args)
        except KeyboardInterrupt:  # before a run directory exists (start-up, imports, loading): nothing to save
            print("rltab: interrupted", file=sys.stderr)
            return signals.exit_status()
    if args.command == "view":  # Ctrl-C is how a viewer is stopped: a clean exit
        return status
    return signals.exit_status() if signals.received() else status


def _overrides(args: argparse.Namespace) -> list[str]:
    """The ``--set`` overrides, with ``--seed`` as ``train.seed``."""
    seed = getattr(args, "seed", None)
    return args.overrides + ([f"train.seed={seed}"] if seed is not None else [])


def _set_by(error: Exception, args: argparse.Namespace) -> str:
    """`` (--set KEY=VALUE)`` (or ``(--seed N)``) when that flag gave the key a config error names: the config's
    own checks and an env's keyword arguments alike. Not for an error that already names its flag, a sweep's
    grid point, or a flag's own refusal."""
    from rltab.config import override_of
    from rltab.errors import ConfigError

    if not isinstance(error, ConfigError) or error.source.startswith("--"):
        return ""
    if any(told in error.message for told in ("--set ", "(grid point ")):
        return ""
    shown = {item: f"--set {item}" for item in getattr(args, "overrides", None) or []}
    if getattr(args, "seed", None) is not None and "overrides" in args:
        shown[f"train.seed={args.seed}"] = f"--seed {args.seed}"  # applied last, as _overrides does
    item = override_of(error.key, list(shown))
    return f" ({shown[item]})" if item else ""


def _run(args: argparse.Namespace) -> int:
    """One command; bad input is one line and exit status 2."""
    from rltab import signals, startup
    from rltab.errors import RltabError

    warnings.formatwarning = _one_line_warning  # a terminal user wants the message, not the source line
    signals.pause_for_test("startup")
    try:
        if args.command in ("solve", "train"):  # a bad config is reported before gymnasium or anything heavy loads
            from rltab.config import load_config

            load_config(args.config, _overrides(args))
        if args.command == "solve":
            with startup.collector_paused():  # until run_solve has loaded rerun
                from rltab.runner.solve import run_solve

                run_solve(args.config, args.overrides, args.out, rerun=not args.no_rerun, spawn=args.spawn)
        elif args.command == "train":
            with startup.collector_paused():  # until run_train has loaded torch, SB3, numba and rerun
                from rltab.runner.train import run_train

                run_train(
                    args.config, _overrides(args), args.out, rerun=not args.no_rerun, spawn=args.spawn, quiet=args.quiet
                )
        elif args.command == "sweep":
            from rltab.runner.sweep import run_sweep

            run_sweep(
                args.config,
                _overrides(args),
                args.seeds,
                args.out,
                args.workers,
                args.grid,
                args.metric,
                plots=not args.no_plots,
                rerun=not args.no_rerun,
                ray=args.ray,
            )
        elif args.command == "plot":
            from rltab.runner.plot import run_plot

            run_plot(args.runs, args.metric, args.out)
        elif args.command == "tune":
            from rltab.runner.tune import run_tune

            interrupted = run_tune(
                args.config, args.overrides, args.trials, args.storage, args.study_name, args.jobs, args.seeds,
                args.out, args.ray, rerun=not args.no_rerun,
            )  # fmt: skip
            return signals.exit_status() if interrupted else 0
        elif args.command == "view":
            from rltab.runner.view import run_view

            return run_view(args.runs, args.web, args.bind, args.port, args.data_port)
        else:
            from rltab.runner.evaluate import run_eval

            run_eval(args.run, args.episodes, args.seed, allow_import=args.allow_import)
    except RltabError as exc:
        print(f"rltab: error: {exc}{_set_by(exc, args)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    return 0


if __name__ == "__main__":
    sys.exit(main())
