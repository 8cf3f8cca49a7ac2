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
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor, as_completed, wait
from typing import Any, Protocol, TypeVar

from rltab import signals
from rltab.errors import RltabError, install_hint

T = TypeVar("T")
CONNECT_TIMEOUT = 5.0  # seconds to reach a Ray head before giving up


class Executor(Protocol):
    """Runs jobs; ``slots`` of them at once, each with ``threads`` threads of its own."""

    slots: int
    threads: int

    def submit(self, fn: Callable[..., T], *args: Any) -> Future[T]: ...

    def stop(self, futures: list[Future[Any]]) -> list[Future[Any]]:
        """Cancel the jobs of ``futures`` that have not started; the futures of those that will still finish."""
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
        """Cancel every task not done, running ones too: a cluster's tasks are not waited for."""
        for future in futures:
            if not future.done():
                self._ray.cancel(future.object_ref)
        return []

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


Report = Callable[[Any, int, int], None]  # (a job's result, how many jobs have finished, of how many)


Stop = Callable[[list[Future[Any]]], list[Future[Any]]]  # cancel what has not started; what will still finish


class MapInterrupted(KeyboardInterrupt):
    """Ctrl-C (or SIGTERM) during a map: ``stop(futures)`` cancels the jobs not started (``cancel_queued`` on a
    thread pool) and says which will still finish; ``finish()`` waits for those and returns the result of every
    job that finished, in job order. A job may run as several pieces (``groups`` holds each job's futures,
    ``merge`` joins their results): it finished when all its pieces did."""

    def __init__(self, groups: Sequence[Sequence[Future[Any]]], merge: Callable[[list[Any]], Any], stop: Stop) -> None:
        super().__init__()
        every = [future for group in groups for future in group]
        done = {future for future in every if future.done()}  # before stop: a cancelled Ray task ends at once
        self._groups, self._merge, self._running = groups, merge, stop(every)
        self._kept = done | set(self._running)
        self.running = sum(any(future in self._running for future in group) for group in groups)
        self.failed: list[BaseException] = []

    def finish(self) -> list[Any]:
        """Wait for the running jobs (threads cannot be stopped; signals wait too), then the finished ones' results.
        A job that failed meanwhile is in ``failed``."""
        with signals.deferred():
            wait(self._running)
        results = []
        for group in self._groups:
            if not all(future in self._kept and not future.cancelled() for future in group):
                continue
            error = next((f.exception() for f in group if f.exception() is not None), None)
            if error is not None:
                self.failed.append(error)
            else:
                results.append(self._merge([future.result() for future in group]))
        return results


def cancel_queued(futures: list[Future[Any]]) -> list[Future[Any]]:
    """Cancel the futures of a thread pool's jobs that have not started; the ones still running."""
    for future in futures:
        future.cancel()
    return [future for future in futures if not future.done()]


def run_groups(
    groups: Sequence[Sequence[Future[T]]],
    merge: Callable[[list[T]], Any],
    stop: Stop,
    report: Report | None = None,
) -> list[Any]:
    """The merged results of each group of futures, in order, calling ``report`` as each group completes. A failed
    future stops the map there, and Ctrl-C raises ``MapInterrupted``: ``stop(futures)`` then cancels what has not
    started and returns the futures that will still finish (``cancel_queued`` for a thread pool)."""
    owner = {future: index for index, group in enumerate(groups) for future in group}
    left = [len(group) for group in groups]
    done = 0
    try:
        for future in as_completed(owner):
            future.result()  # a failed job stops the map here
            index = owner[future]
            left[index] -= 1
            if left[index] == 0:
                done += 1
                if report is not None:
                    report(merge([f.result() for f in groups[index]]), done, len(groups))
    except KeyboardInterrupt:
        raise MapInterrupted(groups, merge, stop) from None
    except BaseException:
        stop(list(owner))
        raise
    return [merge([future.result() for future in group]) for group in groups]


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
        groups: list[list[Future[Any]]] = []
        try:
            for job in jobs:
                groups.append([executor.submit(fn, piece) for piece in split(job, parts)])
        except KeyboardInterrupt:
            raise MapInterrupted(groups, merge, executor.stop) from None
        return run_groups(groups, merge, executor.stop, report)

    return map_fn
