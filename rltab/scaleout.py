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
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, Protocol, TypeVar

from rltab.errors import RltabError, install_hint

T = TypeVar("T")
CONNECT_TIMEOUT = 5.0  # seconds to reach a Ray head before giving up


class Executor(Protocol):
    """Runs jobs; ``slots`` of them at once, each with ``threads`` threads of its own."""

    slots: int
    threads: int

    def submit(self, fn: Callable[..., T], *args: Any) -> Future[T]: ...

    def close(self) -> None: ...


class LocalExecutor:
    """``slots`` jobs at once on a thread pool (the compiled kernel releases the GIL); the cores shared out."""

    def __init__(self, slots: int = 1, threads: int | None = None) -> None:
        self.slots = max(1, slots)
        self.threads = threads or max(1, (os.cpu_count() or 1) // self.slots)
        self._pool = ThreadPoolExecutor(max_workers=self.slots)

    def submit(self, fn: Callable[..., T], *args: Any) -> Future[T]:
        return self._pool.submit(fn, *args)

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


def map_jobs(executor: Executor, fn: Callable[..., T], jobs: Sequence[tuple[Any, ...]]) -> list[T]:
    """``fn(*job)`` for every job, run on ``executor``; the results in the order of ``jobs``."""
    futures = [executor.submit(fn, *job) for job in jobs]
    try:
        return [future.result() for future in futures]
    except BaseException:
        for future in futures:
            future.cancel()
        raise


def chunked_map(
    executor: Executor, split: Callable[[Any, int], list[Any]], merge: Callable[[list[Any]], Any]
) -> Callable[[Callable[[Any], Any], Sequence[Any]], list[Any]]:
    """A ``map_fn(fn, jobs)`` on ``executor`` that keeps every slot busy: each job is cut by ``split(job, parts)``
    into enough pieces (e.g. chunks of its seeds), the pieces run as separate jobs, and ``merge`` joins each
    job's results again."""

    def map_fn(fn: Callable[[Any], Any], jobs: Sequence[Any]) -> list[Any]:
        parts = max(1, -(-executor.slots // max(len(jobs), 1)))
        pieces = [split(job, parts) for job in jobs]
        results = iter(map_jobs(executor, fn, [(piece,) for group in pieces for piece in group]))
        return [merge([next(results) for _ in group]) for group in pieces]

    return map_fn
