"""Where training jobs run: threads in this process, or Ray tasks on a local Ray instance or a cluster.

Both executors hand out ``concurrent.futures.Future`` objects, so a caller (the sweep, the tuner) has one code
path for both. A job is a plain module-level function and its arguments; Ray pickles it by reference, so every
node of a cluster needs rltab installed. Training is deterministic per seed, so where a job runs never changes
its result.
"""

from __future__ import annotations

import logging
import os
import socket
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor
from typing import Any, Protocol, TypeVar

from rltab import signals
from rltab.errors import RltabError, install_hint

T = TypeVar("T")
CONNECT_TIMEOUT = 5.0  # seconds to reach a Ray head before giving up
ABANDON_SECONDS = 60.0  # how long a second Ctrl-C waits for the running jobs to stop (a chunk takes far less)


class Executor(Protocol):
    """Runs jobs; ``slots`` of them at once, each with ``threads`` threads of its own."""

    slots: int
    threads: int

    def submit(self, fn: Callable[..., T], *args: Any) -> Future[T]: ...

    def stop(self, futures: list[Future[Any]]) -> list[Future[Any]]:
        """Cancel the jobs of ``futures`` that have not started; the futures to keep (done, or to wait for)."""
        ...

    def close(self) -> None: ...


class LocalExecutor:
    """``slots`` jobs at once on a thread pool (the compiled kernel releases the GIL); the cores shared out."""

    def __init__(self, slots: int = 1, threads: int | None = None) -> None:
        self.slots = max(1, slots)
        self.threads = threads or max(1, (os.cpu_count() or 1) // self.slots)
        self._pool = ThreadPoolExecutor(max_workers=self.slots)

    def submit(self, fn: Callable[..., T], *args: Any) -> Future[T]:
        return self._pool.submit(fn, *args)

    def stop(self, futures: list[Future[Any]]) -> list[Future[Any]]:
        return cancel_queued(futures)

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)


class RayExecutor:
    """One Ray task per job, one CPU each; ``slots`` is the cluster's CPU count.

    ``address`` None: Ray's own lookup (``RAY_ADDRESS``, else a cluster started with ``ray start`` on this
    machine, else a new local instance that ends with this executor); else ``auto`` or ``HOST:PORT`` of a head.
    """

    threads = 1

    def __init__(self, address: str | None = None, num_cpus: int | None = None) -> None:
        try:
            import ray
        except ImportError:
            raise RltabError(f"--ray needs Ray: {install_hint('ray')}") from None
        self._ray = ray
        self._started = not ray.is_initialized()
        if self._started and address and address != "auto":
            _reachable(address)
        if self._started:
            try:
                ray.init(
                    address=address, num_cpus=num_cpus, include_dashboard=False, logging_level=logging.WARNING,
                    log_to_driver=False,
                )  # fmt: skip
            except (ConnectionError, RuntimeError, ValueError) as exc:
                first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
                where = f"--ray {address}" if address else "--ray"
                raise RltabError(f"{where}: cannot start or reach Ray: {first}") from None
        self.slots = max(1, int(ray.cluster_resources().get("CPU", 1)))
        self._remote: dict[Callable[..., Any], Any] = {}

    def submit(self, fn: Callable[..., T], *args: Any) -> Future[T]:
        if fn not in self._remote:
            self._remote[fn] = self._ray.remote(num_cpus=1, max_retries=0)(fn)
        return self._remote[fn].remote(*args).future()

    def stop(self, futures: list[Future[Any]]) -> list[Future[Any]]:
        """Keep the tasks done; cancel the others, running ones too: a cluster's tasks are not waited for."""
        kept = []
        for future in futures:
            if future.done():
                kept.append(future)
            else:
                self._ray.cancel(future.object_ref)
        return kept

    def close(self) -> None:
        if self._started:
            self._ray.shutdown()


def _reachable(address: str) -> None:
    """Fail in seconds, not after Ray's minute of retries, where nothing listens at ``[ray://]HOST:PORT``."""
    host, _, port = address.split("://")[-1].rpartition(":")
    try:
        socket.create_connection((host, int(port)), timeout=CONNECT_TIMEOUT).close()
    except ValueError:
        raise RltabError(f"--ray {address}: expected auto, HOST:PORT or ray://HOST:PORT") from None
    except OSError as exc:
        raise RltabError(f"--ray {address}: cannot reach a Ray head there: {exc.strerror or exc}") from None


def open_executor(ray: str | None, slots: int = 1, threads: int | None = None) -> Executor:
    """The executor the command line asked for: ``ray`` None for threads here, ``""`` for Ray's default, or an
    address."""
    if ray is None:
        return LocalExecutor(slots, threads)
    return RayExecutor(ray or None)


R = TypeVar("R")
Report = Callable[[Any, int, int], None]  # (a job's result, how many jobs have finished, of how many)
Stop = Callable[[list[Future[Any]]], list[Future[Any]]]  # cancel what has not started; the futures to keep
Tell = Callable[[int], None]  # told how many jobs are running


class MapInterrupted(KeyboardInterrupt):
    """Ctrl-C (or SIGTERM) during a map, once the jobs not started were cancelled: ``finish()`` waits for the
    running jobs among ``kept`` and returns the result of every job that finished, in job order. A job may run as
    several pieces (``groups`` holds each job's futures, ``merge`` joins their results): it finished when all its
    pieces did."""

    def __init__(
        self, groups: Sequence[Sequence[Future[Any]]], merge: Callable[[list[Any]], Any], kept: set[Future[Any]]
    ) -> None:
        super().__init__()
        self._merge, self._kept = merge, kept
        self._whole = [group for group in groups if all(future in kept for future in group)]
        self.running = sum(any(not future.done() for future in group) for group in self._whole)
        self.failed: list[BaseException] = []

    def finish(self, waiting: Tell = lambda running: None, abandoning: Tell = lambda running: None) -> list[Any]:
        """Wait for the running jobs (``waiting`` is told how many), then the finished ones' results. A second signal
        meanwhile gives up on the jobs still running (``abandoning`` is told how many): they stop at their next
        chunk of episodes and are not kept. A job that failed, before or meanwhile, is in ``failed``."""
        pending = [future for group in self._whole for future in group]
        try:
            waiting(self.running)
            signals.wait(pending)
        except KeyboardInterrupt:
            abandon(pending, lambda: abandoning(sum(any(not f.done() for f in group) for group in self._whole)))
        errors = {future: future.exception() for future in self._kept if future.done()}
        self.failed = [e for e in errors.values() if e is not None and not isinstance(e, signals.Abandoned)]
        return [
            self._merge([future.result() for future in group])
            for group in self._whole
            if all(future in errors and errors[future] is None for future in group)  # done, and without an error
        ]


def abandon(futures: list[Future[Any]], announce: Callable[[], None] = lambda: None) -> None:
    """Give up on running jobs: those running in this process stop at their next chunk of episodes, which is waited
    for (up to ``ABANDON_SECONDS``) with the stop asked of them all along; a further signal meanwhile waits (the
    flag must not be cleared before every job has seen it). Ray's tasks are cancelled by ``stop``."""
    with signals.abandoning(), signals.deferred():
        announce()
        signals.wait(futures, timeout=ABANDON_SECONDS)


def waiting_for(what: str) -> Tell:
    """What a first Ctrl-C prints while ``what`` (points, trials) run on: how many, and how to stop them."""

    def tell(running: int) -> None:
        if running:
            print(
                f"\nInterrupted: waiting for the {running} running {what}(s) to finish (Ctrl-C again to stop them).",
                file=sys.stderr,
                flush=True,
            )

    return tell


def cancel_queued(futures: list[Future[Any]]) -> list[Future[Any]]:
    """``Stop`` for a thread pool: cancel the jobs that have not started; keep the rest (done, or running)."""
    return [future for future in futures if not future.cancel()]


def run_pieces(
    submit: Callable[[Any], Future[T]],
    pieces: Sequence[Sequence[Any]],
    merge: Callable[[list[T]], R],
    stop: Stop,
    report: Report | None = None,
) -> list[R]:
    """Submit each job's pieces, then each job's merged result in job order, calling ``report`` as each job
    completes. A failed piece stops the map there, ``stop`` cancelling the rest; Ctrl-C, while submitting too,
    raises ``MapInterrupted`` once ``stop`` has cancelled what had not started."""
    groups: list[list[Future[T]]] = []
    submitted: list[Future[T]] = []  # a job's pieces handed out before a Ctrl-C are stopped, not kept
    try:
        for job in pieces:
            group = []
            for piece in job:
                group.append(submit(piece))
                submitted.append(group[-1])
            groups.append(group)
        owner = {future: index for index, group in enumerate(groups) for future in group}
        left = [len(group) for group in groups]
        merged: dict[int, R] = {}
        pending: set[Future[T]] = set(owner)
        while pending:
            done, pending = signals.wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                future.result()  # a failed piece stops the map here
                index = owner[future]
                left[index] -= 1
                if left[index] == 0:
                    merged[index] = merge([f.result() for f in groups[index]])
                    if report is not None:
                        report(merged[index], len(merged), len(groups))
    except KeyboardInterrupt:
        with signals.deferred():  # a second signal waits until the cancelling is done
            kept = set(stop(submitted))
        raise MapInterrupted(groups, merge, kept) from None
    except BaseException:
        stop(submitted)
        raise
    return [merged[index] for index in range(len(groups))]


def chunked_map(
    executor: Executor,
    split: Callable[[Any, int], list[Any]],
    merge: Callable[[list[Any]], Any],
    report: Report | None = None,
) -> Callable[[Callable[[Any], Any], Sequence[Any]], list[Any]]:
    """A ``map_fn(fn, jobs)`` on ``executor`` that keeps every slot busy: each job is cut by ``split(job, parts)``
    into enough pieces (e.g. chunks of its seeds), the pieces run as separate jobs, and ``merge`` joins each
    job's results again; ``report`` hears of each job as it completes. Ctrl-C raises ``MapInterrupted``."""

    def map_fn(fn: Callable[[Any], Any], jobs: Sequence[Any]) -> list[Any]:
        parts = max(1, -(-executor.slots // max(len(jobs), 1)))
        pieces = [split(job, parts) for job in jobs]
        return run_pieces(lambda piece: executor.submit(fn, piece), pieces, merge, executor.stop, report)

    return map_fn
