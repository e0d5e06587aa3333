"""Run independent tasks on local processes or on Ray, results in task order.

:func:`run_tasks` is the one entry point: the caller gives a picklable function, its
arguments and a :class:`Backend`, and gets the results back in the order of the arguments
whichever backend ran them and in whatever order they finished. Nothing outside this module
knows which backend runs.

- ``processes`` (the default, nothing to install): one worker runs the tasks in this process;
  more run them in local worker processes.
- ``ray`` (``pip install 'saber-sim[ray]'``): Ray tasks on a local Ray instance started
  for the run (``workers`` CPUs, default all), on the instance this process already joined,
  or on the cluster at ``address``. Every node needs saber-sim installed and, for tasks
  that write files, the output folder on storage it can reach.

Results are consumed as they finish, with a bounded number of tasks in flight, so the
driver holds only those results that wait for an earlier one. A task whose worker dies
(killed, out of memory, a lost node) runs again, up to ``retries`` times; every task's
result is yielded exactly once. An exception raised by the task itself is not retried:
it is re-raised here.

Ray never hangs a run: a cluster ``address`` is checked reachable (:data:`RAY_CONNECT_TIMEOUT_S`)
when the backend is made, before any work; starting or joining Ray has a deadline
(:data:`RAY_INIT_TIMEOUT_S`); waiting for tasks polls every :data:`RAY_POLL_S` and checks that
the cluster still answers, and fetching a finished result has a timeout. A cluster that is not
there, or goes away, is a one-line error naming its address.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import re
import signal
import socket
import threading
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

from saber_sim.util.errors import UserError
from saber_sim.util.limits import check_workers
from saber_sim.util.portable import portable_numpy_environment, portable_torch_environment

BACKENDS = ("processes", "ray")
RAY_MISSING = "the ray backend needs Ray, an optional extra: pip install 'saber-sim[ray]'"
IN_FLIGHT_PER_SLOT = 2  # tasks queued per parallel slot: enough to keep every slot busy
RAY_CONNECT_TIMEOUT_S = 5.0  #: [s] to open a connection to a Ray cluster's head
RAY_POLL_S = 10.0  #: [s] between checks that the cluster still answers while tasks run
RAY_GET_TIMEOUT_S = 120.0  #: [s] to fetch the result of a finished task
RAY_INIT_TIMEOUT_S = 60.0  #: [s] to start a local Ray instance or join a cluster


@dataclass(frozen=True)
class Backend:
    """Where tasks run: ``kind`` ``processes`` or ``ray``; ``workers`` processes, or a local Ray's CPUs."""

    kind: str = "processes"
    workers: int | None = None  # processes: default 1 (this process); local Ray: default all CPUs
    address: str | None = None  # ray only: a running cluster (``ray start --head`` prints it)
    retries: int = 3  # reruns of a task whose worker died

    def __post_init__(self) -> None:
        if self.kind not in BACKENDS:
            raise UserError(f"unknown backend {self.kind!r}; choose from {list(BACKENDS)}")
        if self.workers is not None and self.address is not None:
            raise UserError(
                "--workers sizes the local Ray saber-sim starts; the cluster at --address brings its own CPUs: "
                "drop --workers"
            )
        if self.workers is not None:
            check_workers(self.workers)
        if self.address is not None and self.kind != "ray":
            raise UserError("--address names a Ray cluster; use it with --backend ray")
        if self.retries < 0:
            raise UserError(f"retries must be >= 0, got {self.retries}")
        if self.kind == "ray":
            _import_ray()  # a missing extra fails here, before any work
            if self.address is not None:
                check_reachable(self.address)


def run_tasks(
    fn: Callable[..., Any],
    args: Sequence[tuple],
    backend: Backend,
    *,
    cpus: float = 1,
    gpus: float = 0,
    on_done: Callable[[int], None] | None = None,
) -> Iterator[Any]:
    """Yield ``fn(*args[i])`` for ``i = 0, 1, ...`` in that order.

    Each task holds ``cpus`` CPUs and ``gpus`` GPUs (Ray schedules by them; local processes
    run one task each). ``on_done(i)`` is called as task ``i`` finishes, in finishing order
    (for progress bars).
    """
    if backend.kind == "ray":
        return _run_ray(fn, args, backend, cpus, gpus, on_done)
    if (backend.workers or 1) == 1:
        return _run_here(fn, args, on_done)
    return _run_processes(fn, args, backend, on_done)


def _run_here(fn, args, on_done) -> Iterator[Any]:
    for i, a in enumerate(args):
        result = fn(*a)
        if on_done is not None:
            on_done(i)
        yield result


def _in_order(n: int, pool: _Pool, slots: int, on_done) -> Iterator[Any]:
    """Tasks ``0..n-1`` through ``pool`` with at most ``IN_FLIGHT_PER_SLOT * slots`` waiting, yielded in order."""
    running: set[int] = set()
    results: dict[int, Any] = {}
    next_submit = next_yield = 0
    limit = max(1, IN_FLIGHT_PER_SLOT * slots)
    try:
        while next_yield < n:
            while next_submit < n and len(running) + len(results) < limit:
                pool.submit(next_submit)
                running.add(next_submit)
                next_submit += 1
            if next_yield not in results:
                _collect(pool, running, results, on_done)
            while next_yield in results:
                yield results.pop(next_yield)
                next_yield += 1
    finally:
        pool.close(running)


def _collect(pool: _Pool, running: set[int], results: dict[int, Any], on_done) -> None:
    """Wait for tasks to finish and move their results into ``results`` (no other reference is left)."""
    for i, result in pool.finished(running):
        running.discard(i)
        results[i] = result
        if on_done is not None:
            on_done(i)


class _Pool:
    """A backend's three operations for :func:`_in_order`."""

    def submit(self, i: int) -> None:
        """Start task ``i``."""

    def finished(self, running: set[int]) -> list[tuple[int, Any]]:
        """Block until at least one running task is done; ``(index, result)`` of those done."""

    def close(self, running: set[int]) -> None:
        """Stop the tasks still running and release the pool."""


class _ProcessPool(_Pool):
    """Local worker processes; a dead worker breaks the pool, which restarts with the unfinished tasks."""

    def __init__(self, fn, args: Sequence[tuple], workers: int, retries: int) -> None:
        self.fn, self.args, self.workers, self.retries = fn, args, workers, retries
        self.ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
        self.executor = ProcessPoolExecutor(workers, mp_context=self.ctx)
        self.futures: dict[int, Future] = {}
        self.restarts = 0

    def submit(self, i: int) -> None:
        try:
            self.futures[i] = self.executor.submit(self.fn, *self.args[i])
        except BrokenProcessPool as err:  # a worker died since the last wait: finished() restarts the pool
            self.futures[i] = Future()
            self.futures[i].set_exception(err)

    def finished(self, running: set[int]) -> list[tuple[int, Any]]:
        wait([self.futures[i] for i in running], return_when=FIRST_COMPLETED)
        done, broken = [], False
        for i in sorted(running):
            f = self.futures[i]
            if f.done():
                try:
                    done.append((i, f.result()))
                    del self.futures[i]  # the future holds its result: drop it with the handover
                except BrokenProcessPool:
                    broken = True
        if broken:
            self._restart()
            for i in sorted(running - {i for i, _ in done}):
                self.submit(i)
        return done

    def _restart(self) -> None:
        self.restarts += 1
        if self.restarts > self.retries:
            raise RuntimeError(f"worker processes died {self.restarts} times; giving up (see the log for the cause)")
        self.executor.shutdown(wait=True, cancel_futures=True)
        self.executor = ProcessPoolExecutor(self.workers, mp_context=self.ctx)

    def close(self, running: set[int]) -> None:
        self.executor.shutdown(wait=True, cancel_futures=True)


def _run_processes(fn, args, backend: Backend, on_done) -> Iterator[Any]:
    workers = backend.workers or 1
    yield from _in_order(len(args), _ProcessPool(fn, args, workers, backend.retries), workers, on_done)


def _import_ray():
    try:
        import ray
    except ImportError:
        raise UserError(RAY_MISSING) from None
    return ray


def _host_port(address: str) -> tuple[str, int] | None:
    """``(host, port)`` of a Ray address (``HOST:PORT``, ``[IPv6]:PORT``, ``ray://HOST:PORT``); None for
    ``auto`` / ``local``, which Ray resolves itself; a UserError for anything else."""
    if address in ("auto", "local"):
        return None
    m = re.fullmatch(r"(?:ray://)?(?:\[([^\]]+)\]|([^:/\[\]]+)):(\d{1,5})", address)
    if m is None or not 0 < int(m.group(3)) < 2**16:
        raise UserError(
            f"--address {address!r} is not a Ray address; give HOST:PORT (as `ray start --head` prints it), "
            "ray://HOST:PORT or auto"
        )
    return m.group(1) or m.group(2), int(m.group(3))


def check_reachable(address: str, timeout: float = RAY_CONNECT_TIMEOUT_S) -> None:
    """A one-line UserError unless the Ray cluster head at ``address`` accepts a connection within ``timeout`` s."""
    target = _host_port(address)
    if target is None:
        return
    try:
        socket.create_connection(target, timeout=timeout).close()
    except OSError as err:  # refused, timed out, unknown host, no route
        reason = f"no answer within {timeout:g} s" if isinstance(err, TimeoutError) else err.strerror or str(err)
        raise UserError(
            f"no Ray cluster answers at {address} ({reason.lower()}); start one there (`ray start --head`) "
            "or fix --address"
        ) from None


class _RayPool(_Pool):
    """Ray tasks; Ray itself reruns a task whose worker died (``max_retries``).

    ``address``: the cluster's head, checked reachable whenever :data:`RAY_POLL_S` pass without a result.
    """

    def __init__(self, ray, fn, args: Sequence[tuple], cpus: float, gpus: float, retries: int, address: str) -> None:
        self.ray, self.args, self.address = ray, args, address
        self.remote = ray.remote(num_cpus=cpus, num_gpus=gpus, max_retries=retries)(fn)
        self.refs: dict[int, Any] = {}

    def submit(self, i: int) -> None:
        self.refs[i] = self.remote.remote(*self.args[i])

    def finished(self, running: set[int]) -> list[tuple[int, Any]]:
        index = {self.refs[i]: i for i in running}
        ready: list = []
        while not ready:
            ready, _ = self.ray.wait(list(index), num_returns=1, timeout=RAY_POLL_S)
            if not ready:
                self._check_cluster(len(index))
        done = []
        for ref in ready:
            done.append((index[ref], self._result(ref)))
            del self.refs[index[ref]]  # a result leaves the object store once no reference is left
        return done

    def _check_cluster(self, running: int) -> None:
        try:
            check_reachable(self.address)
        except UserError:
            raise UserError(
                f"the Ray cluster at {self.address} stopped answering while {running} tasks ran (its head node is "
                "down?); restart it and run again"
            ) from None

    def _result(self, ref) -> Any:
        """The task's result; the task's own exception re-raised as itself."""
        try:
            return self.ray.get(ref, timeout=RAY_GET_TIMEOUT_S)
        except self.ray.exceptions.GetTimeoutError:
            raise UserError(
                f"the result of a finished task did not arrive from the Ray cluster at {self.address} within "
                f"{RAY_GET_TIMEOUT_S:g} s (a lost node or a full object store?); check the cluster and run again"
            ) from None
        except self.ray.exceptions.RayTaskError as err:
            cause = getattr(err, "cause", None)
            if isinstance(cause, BaseException):
                raise cause from None
            raise

    def close(self, running: set[int]) -> None:
        for ref in self.refs.values():  # tasks without a result yet
            self.ray.cancel(ref, force=True)
        self.refs.clear()


def init_ray(address: str | None = None, num_cpus: int | None = None, **kwargs: Any) -> None:
    """Join the Ray cluster at ``address``, or start a local instance of ``num_cpus`` CPUs (default: all).

    A local instance runs its workers at the niceness of this process: Ray's default (15) lets any
    other process on the machine preempt them, which slowed local runs on 2 cores by 5-12 %
    (docs/results.md, Scale). Its workers start with numpy's and torch's AVX-512 kernels off
    (:mod:`saber_sim.util.portable`), added to any ``runtime_env`` given.
    """
    ray = _import_ray()
    local = {"_system_config": {"worker_niceness": 0}} if address is None else {}
    # workers import numpy before any task runs: the kernels are pinned through their environment
    runtime_env = dict(kwargs.pop("runtime_env", None) or {})
    env_vars = dict(runtime_env.get("env_vars", {}))
    environ = {**os.environ, **env_vars}
    runtime_env["env_vars"] = {**env_vars, **portable_numpy_environment(environ), **portable_torch_environment(environ)}
    where = "start a local Ray instance" if address is None else f"join the Ray cluster at {address}"
    try:
        with _deadline(RAY_INIT_TIMEOUT_S, f"could not {where} within {RAY_INIT_TIMEOUT_S:g} s; check --address"):
            ray.init(
                address=address,
                num_cpus=num_cpus,
                include_dashboard=False,
                log_to_driver=False,
                runtime_env=runtime_env,
                **local,
                **kwargs,
            )
    except ConnectionError as err:
        raise UserError(f"cannot reach the Ray cluster at {address} ({err}); check --address") from None


class _Expired(BaseException):
    """A :func:`_deadline` passed (a BaseException, so that no ``except Exception`` retry loop swallows it)."""


@contextmanager
def _deadline(seconds: float, message: str) -> Iterator[None]:
    """A one-line UserError ``message`` if the block runs longer than ``seconds`` (SIGALRM: in the main thread;
    elsewhere the block runs unbounded)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def expire(signum, frame) -> None:
        raise _Expired

    previous = signal.signal(signal.SIGALRM, expire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    except _Expired:
        raise UserError(message) from None
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def _run_ray(fn, args, backend: Backend, cpus: float, gpus: float, on_done) -> Iterator[Any]:
    ray = _import_ray()
    started = not ray.is_initialized()
    if started:
        init_ray(backend.address, backend.workers if backend.address is None else None)
    try:
        resources = ray.cluster_resources()
        if gpus > resources.get("GPU", 0):
            raise UserError(
                f"the Ray cluster has {resources.get('GPU', 0):g} GPUs, a task needs {gpus:g}; use a CPU device"
            )
        slots = max(1, int(resources.get("CPU", 1) // max(cpus, 1e-9)))
        address = backend.address or ray.get_runtime_context().gcs_address
        pool = _RayPool(ray, fn, args, cpus, gpus, backend.retries, address)
        yield from _in_order(len(args), pool, slots, on_done)
    finally:
        if started:
            ray.shutdown()
