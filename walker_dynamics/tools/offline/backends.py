"""Where the per-bag (``offline``) and per-evaluation (``identify``) tasks run: this process, local
worker processes, or a Dask distributed cluster; the same task functions and the same results in all.

- ``serial()``: in this process, in order;
- ``local(jobs)``: ``jobs`` spawned worker processes (``concurrent.futures.ProcessPoolExecutor``;
  spawned, not forked: the parent has had an rclpy context and its DDS threads), each with one BLAS
  thread (WORKER_ENVIRONMENT, as Dask's nanny starts its workers: no oversubscription, and the same
  floating-point results on both backends);
- ``dask(address)``: the workers of the Dask scheduler at ``address`` (``dask.distributed.Client``,
  the optional extra ``pip install .[fleet]``); they must import walker_dynamics and see the paths
  the tasks name (a shared file system).

``backend.map(function, tasks, shared=None)`` yields ``(index, result)`` as tasks finish (any order);
``function(task)`` or, with ``shared``, ``function(shared, task)``: a value each worker gets once (Dask
scatters it to every worker, a local pool hands it to each worker process as it starts). A task whose
worker died (killed, out of memory) runs once more on a fresh worker (locally: alone, so that only the
task that kills its worker is blamed); lost again, its result is ``lost(task, reason)``, or
WorkerLostError without ``lost``. Local workers die with their parent and
leave SIGINT to it: a Ctrl-C or SIGTERM of the parent lets the running tasks finish, cancels the rest.
"""
from __future__ import annotations

import argparse
import concurrent.futures
import contextlib
import multiprocessing
import os
import signal
import socket
import urllib.parse
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Callable, Iterator, Optional, Sequence

from walker_dynamics.optional import require
from walker_dynamics.processes import STOP_SIGNALS, die_with_parent, signals_held

FLEET_EXTRA = "'.[fleet]' (walker_dynamics' extra: dask[distributed])"
"""How to get the Dask backend, for its missing-library error."""


def positive_int(text: str) -> int:
    """``text`` as an int of at least 1: the argparse type of ``--jobs`` (offline, identify) and
    ``--max-evaluations`` (identify)."""
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f'must be >= 1, got {text}')
    return value


def default_jobs() -> int:
    """The cores this process may run on (at least 1)."""
    return max(1, len(os.sched_getaffinity(0)) if hasattr(os, 'sched_getaffinity') else os.cpu_count() or 1)


WORKER_ENVIRONMENT = {'OMP_NUM_THREADS': '1', 'MKL_NUM_THREADS': '1', 'OPENBLAS_NUM_THREADS': '1'}
"""The environment local workers start with (dask.distributed's default ``nanny.pre-spawn-environ``)."""

SCHEDULER_SCHEMES = ('tcp', 'tls')
"""The address schemes of a Dask scheduler that ``--scheduler`` takes (``tcp://host:8786``)."""
CONNECT_TIMEOUT_S = 10.0
"""s to reach the scheduler before ``--scheduler`` fails."""
LOST = 'its worker process died twice (killed, or out of memory)'
"""The reason of a task lost with its worker on both tries."""

_SHARED: dict[int, Any] = {}


class WorkerLostError(RuntimeError):
    """A task's worker died on both tries and the caller gave no ``lost``."""


class SchedulerAddressError(ValueError):
    """A ``--scheduler`` that is not a Dask scheduler address (exit 2)."""


class SchedulerUnreachableError(OSError):
    """No Dask scheduler answers at a ``--scheduler`` address (exit 1)."""


def _start_worker(key: int, value: Any) -> None:
    """A local worker's start: it dies with its parent, leaves SIGINT and SIGTERM to the parent (which lets
    the running task finish; a signal to the process group too), and keeps the shared value. It was
    started with them blocked (``_spawning``), so one that came before is dropped here, not a traceback."""
    die_with_parent()
    for signum in STOP_SIGNALS:
        signal.signal(signum, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)
    _SHARED[key] = value


@contextlib.contextmanager
def _spawning() -> Iterator[None]:
    """Submits that may start local workers: the worker environment, and SIGINT and SIGTERM held here so
    that the workers start with them blocked (the mask is inherited) until ``_start_worker`` ignores them."""
    with _environment(WORKER_ENVIRONMENT), signals_held():
        yield


def _call_shared(function: Callable, key: int, task: Any) -> Any:
    """``function(shared, task)`` in a local worker, the shared value being the one set at its start."""
    return function(_SHARED[key], task)


def _call(function: Callable, shared: Any, task: Any) -> Any:
    return function(task) if shared is None else function(shared, task)


class SerialBackend:
    """Tasks in this process, in order."""

    workers = 1

    def map(self, function: Callable, tasks: Sequence, shared: Any = None,
            lost: Optional[Callable[[Any, str], Any]] = None) -> Iterator[tuple[int, Any]]:
        for index, task in enumerate(tasks):
            yield index, _call(function, shared, task)

    def close(self) -> None:
        """Nothing to stop."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class LocalBackend(SerialBackend):
    """Tasks in ``jobs`` spawned worker processes of this machine; a new pool for each ``shared``."""

    def __init__(self, jobs: int) -> None:
        self.workers = jobs
        self._pool: Optional[concurrent.futures.ProcessPoolExecutor] = None
        self._shared: Any = None

    def _pool_for(self, shared: Any) -> concurrent.futures.ProcessPoolExecutor:
        if self._pool is None or self._shared is not shared:
            self.close()
            self._pool = self._new_pool(self.workers, shared)
            self._shared = shared
        return self._pool

    def map(self, function: Callable, tasks: Sequence, shared: Any = None,
            lost: Optional[Callable[[Any, str], Any]] = None) -> Iterator[tuple[int, Any]]:
        pool = self._pool_for(shared)
        with _spawning():      # the workers start at the first submit
            futures = {self._submit(pool, function, shared, task): index for index, task in enumerate(tasks)}
        again = []
        try:
            for future in concurrent.futures.as_completed(futures):
                try:
                    result = future.result()
                except BrokenProcessPool:       # a worker died: the tasks unfinished then are lost with it
                    again.append(futures[future])
                    continue
                yield futures[future], result
        finally:
            for future in futures:
                future.cancel()
        if again:
            self.close()
            yield from self._alone(function, tasks, sorted(again), shared, lost)

    def _alone(self, function: Callable, tasks: Sequence, indices: list[int], shared: Any,
               lost: Optional[Callable[[Any, str], Any]]) -> Iterator[tuple[int, Any]]:
        """``tasks[indices]`` again, one at a time on a fresh worker (a new one after each that died):
        a task lost there is the one that kills its worker."""
        pool = None
        try:
            for index in indices:
                if pool is None:
                    pool = self._new_pool(1, shared)
                with _spawning():
                    future = self._submit(pool, function, shared, tasks[index])
                try:
                    result = future.result()
                except BrokenProcessPool:
                    pool.shutdown(wait=True)
                    pool = None
                    if lost is None:
                        raise WorkerLostError(f'task {index}: {LOST}') from None
                    result = lost(tasks[index], LOST)
                yield index, result
        finally:
            if pool is not None:
                pool.shutdown(wait=True, cancel_futures=True)

    @staticmethod
    def _new_pool(workers: int, shared: Any) -> concurrent.futures.ProcessPoolExecutor:
        return concurrent.futures.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context('spawn'),
                                                      initializer=_start_worker, initargs=(id(shared), shared))

    @staticmethod
    def _submit(pool, function: Callable, shared: Any, task: Any) -> concurrent.futures.Future:
        return (pool.submit(function, task) if shared is None
                else pool.submit(_call_shared, function, id(shared), task))

    def close(self) -> None:
        """Stop the workers (pending tasks are cancelled, running ones finish)."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


@contextlib.contextmanager
def _environment(values: dict[str, str]) -> Iterator[None]:
    """``os.environ`` with ``values`` set, as it was afterwards (for the processes started meanwhile)."""
    before = {name: os.environ.get(name) for name in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for name, value in before.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


class DaskBackend(SerialBackend):
    """Tasks on the workers of a Dask distributed scheduler (``tcp://host:8786``)."""

    def __init__(self, address: str) -> None:
        require('distributed', '--scheduler', package=FLEET_EXTRA)
        from distributed import Client
        reach_scheduler(address)
        try:
            self.client = Client(address, set_as_default=False, timeout=CONNECT_TIMEOUT_S)
        except OSError as error:
            raise SchedulerUnreachableError(f'--scheduler {address}: cannot reach it ({error})') from None
        self.workers = max(1, len(self.client.scheduler_info().get('workers', {})))
        self._held: dict[int, Any] = {}

    def map(self, function: Callable, tasks: Sequence, shared: Any = None,
            lost: Optional[Callable[[Any, str], Any]] = None) -> Iterator[tuple[int, Any]]:
        from distributed import KilledWorker, as_completed
        held = None
        if shared is not None:      # scattered once per value: identify maps over the same bags many times
            if id(shared) not in self._held:     # the value is kept with it: its id is not reused
                self._held = {id(shared): (shared, self.client.scatter(shared, broadcast=True))}
            held = self._held[id(shared)][1]
        futures = [self.client.submit(_call, function, held, task, pure=False) for task in tasks]
        index = {future.key: k for k, future in enumerate(futures)}
        try:
            for future in as_completed(futures, loop=self.client.loop):
                k = index[future.key]
                try:
                    result = future.result()
                except KilledWorker:            # the scheduler ran it on a fresh worker, which died too
                    if lost is None:
                        raise WorkerLostError(f'task {k}: {LOST}') from None
                    result = lost(tasks[k], LOST)
                yield k, result
        finally:
            self.client.cancel(futures)

    def close(self) -> None:
        """Disconnect from the scheduler (the cluster keeps running)."""
        self.client.close()


def scheduler_address(address: str) -> tuple[str, int]:
    """(host, port) of a Dask scheduler address ``tcp://host:port`` (or ``tls://``, or ``host:port``);
    raises SchedulerAddressError naming what is wrong."""
    parsed = urllib.parse.urlsplit(address if '://' in address else f'tcp://{address}')
    if parsed.scheme not in SCHEDULER_SCHEMES:
        raise SchedulerAddressError(f'--scheduler {address}: a Dask scheduler address is tcp://HOST:PORT '
                                    f'(not {parsed.scheme}://)')
    try:
        port = parsed.port
    except ValueError:
        port = None
    if not parsed.hostname or port is None or port == 0 or parsed.path not in ('', '/') or parsed.query:
        raise SchedulerAddressError(f'--scheduler {address}: a Dask scheduler address is tcp://HOST:PORT '
                                    '(e.g. tcp://127.0.0.1:8786)')
    return parsed.hostname, port


def reach_scheduler(address: str) -> None:
    """Check that ``address`` is a scheduler address (SchedulerAddressError) and that something listens
    there (SchedulerUnreachableError at once if refused, after CONNECT_TIMEOUT_S if silent)."""
    host, port = scheduler_address(address)
    try:
        with socket.create_connection((host, port), timeout=CONNECT_TIMEOUT_S):
            pass
    except OSError as error:
        raise SchedulerUnreachableError(f'--scheduler {address}: cannot reach it ({error.strerror or error})') from None


def backend(jobs: Optional[int] = None, scheduler: Optional[str] = None,
            tasks: Optional[int] = None) -> SerialBackend:
    """The backend of ``--jobs N`` (default: the cores; 1 = this process) or ``--scheduler ADDRESS``;
    local workers at most ``tasks`` and the cores (``local_workers``)."""
    if scheduler:
        return DaskBackend(scheduler)
    jobs = local_workers(jobs, tasks)
    return SerialBackend() if jobs <= 1 else LocalBackend(jobs)


def local_workers(jobs: Optional[int], tasks: Optional[int] = None) -> int:
    """The local worker processes of ``--jobs`` (None: the cores): at most the cores and ``tasks``
    (more would only wait for a core or a task)."""
    cores = default_jobs()
    return max(1, min(cores if jobs is None else jobs, cores, tasks if tasks is not None else cores))
