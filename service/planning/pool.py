"""Planning off the event loop: a pool of worker processes with a bounded queue and hard wall-time limits.

PyBullet is not thread-safe and its clients cannot be pickled, so planning runs in worker processes
(`concurrent.futures.ProcessPoolExecutor`, forkserver or spawn context: never fork a process that holds
a simulator client or threads). Each worker creates its own simulator client in its initializer
(`service.planning.usecases.init_worker`) and keeps the worlds it built for recent scenes.

Admission is a counter, not a queue object: a call is admitted while fewer than `capacity` calls are
running or waiting for a worker; past that `run` raises `QueueFull` at once (the API answers 503 with
Retry-After) instead of letting requests pile up. A call's slot is released when its worker really
finishes it, not when the caller stops waiting, so the counter always reflects the work the processes
still have to do.

Wall time is enforced here too: `run(..., timeout=...)` stops waiting at the timeout and raises
`DeadlineExceeded`; the worker (which got the same deadline) normally finishes by then anyway. A task
still running `hang_grace_s` after its timeout means a stuck worker: the executor is replaced (its
processes terminated) so that the pool cannot silt up with runaway tasks.

Clocks: deadlines cross the process boundary as `time.monotonic()` values, which on Linux (and macOS,
Windows) is one system-wide clock shared by all processes.
"""
from __future__ import annotations

import asyncio
import logging
import multiprocessing
import os
import threading
import time
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Callable

log = logging.getLogger("pickbrain.pool")

_THREAD_ENV = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


class QueueFull(Exception):
    """Every slot is taken (running or waiting); retry later."""


class DeadlineExceeded(Exception):
    """The caller's timeout passed before the worker answered."""


class PoolUnavailable(Exception):
    """The pool is not started, shutting down, or its worker died on this task."""


class PlanningPool:
    def __init__(self, size: int, capacity: int, initializer: Callable[..., None] | None = None,
                 initargs: tuple = (), start_method: str = "forkserver", hang_grace_s: float = 30.0):
        if size < 1 or capacity < 1:
            raise ValueError("pool size and capacity must be >= 1")
        self.size = size
        self.capacity = max(capacity, size)
        self.start_method = start_method
        self.hang_grace_s = hang_grace_s
        self._initializer = initializer
        self._initargs = initargs
        self._executor: ProcessPoolExecutor | None = None
        self._lock = threading.Lock()
        self._in_flight = 0
        self._rejected = 0
        self._restarts = 0
        self._closed = False
        self.workers: dict[int, dict[str, Any]] = {}
        """What each worker reported when warmed up, by pid."""

    # -- lifecycle ---------------------------------------------------------------------------------
    def _new_executor(self) -> ProcessPoolExecutor:
        # One BLAS/OpenMP thread per worker: the pool already runs one process per core. Set before the fork
        # server (which imports NumPy) starts; values set by the operator are kept.
        for var in _THREAD_ENV:
            os.environ.setdefault(var, "1")
        ctx = multiprocessing.get_context(self.start_method)
        if self.start_method == "forkserver":
            # The fork server imports these once; every worker forked from it starts with them loaded.
            ctx.set_forkserver_preload(["service.planning.usecases"])
        return ProcessPoolExecutor(self.size, mp_context=ctx, initializer=self._initializer,
                                   initargs=self._initargs)

    async def start(self, warm_up: Callable[[], dict] | None = None, timeout_s: float = 120.0) -> None:
        """Start the processes; with `warm_up`, run it on every worker (all `size` of them) and keep what
        each reports in `workers`. Raises TimeoutError if the pool is not warm within `timeout_s`."""
        self._executor = self._new_executor()
        if warm_up is not None:
            await self._warm(warm_up, timeout_s)

    async def _warm(self, warm_up: Callable[[], dict], timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        loop = asyncio.get_running_loop()
        self.workers = {}
        # ProcessPoolExecutor starts a process per submitted task while none is idle; tasks that each
        # hold their worker for a moment reach every process (a worker already seen is asked again).
        while len(self.workers) < self.size:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"{len(self.workers)} of {self.size} workers warm after {timeout_s} s")
            futures = [loop.run_in_executor(self._executor, warm_up) for _ in range(self.size)]
            done = await asyncio.wait_for(asyncio.gather(*futures), left)
            for report in done:
                self.workers[report["pid"]] = report

    @property
    def warm(self) -> bool:
        return self._executor is not None and len(self.workers) >= self.size and not self._closed

    async def close(self, grace_s: float = 10.0) -> None:
        """Stop taking calls, let running ones finish for up to `grace_s`, then end the processes."""
        self._closed = True
        ex, self._executor = self._executor, None
        if ex is None:
            return
        done = asyncio.get_running_loop().run_in_executor(None, _shutdown, ex)
        try:
            await asyncio.wait_for(asyncio.shield(done), grace_s)
        except asyncio.TimeoutError:
            log.warning("planning workers still busy after %.0f s: terminating them", grace_s)
            await asyncio.get_running_loop().run_in_executor(None, _terminate, ex)

    # -- calls -------------------------------------------------------------------------------------
    @property
    def in_flight(self) -> int:
        return self._in_flight

    def stats(self) -> dict[str, Any]:
        return {"size": self.size, "capacity": self.capacity, "in_flight": self._in_flight,
                "rejected": self._rejected, "restarts": self._restarts, "warm": self.warm}

    def _release(self, _future: Future) -> None:
        with self._lock:
            self._in_flight -= 1

    async def run(self, fn: Callable[..., Any], *args: Any, timeout: float | None = None) -> Any:
        """fn(*args) in a worker. QueueFull when no slot is free, DeadlineExceeded after `timeout`
        seconds, PoolUnavailable if the pool is closed or the worker died; fn's own exceptions pass."""
        executor = self._executor
        if executor is None or self._closed:
            raise PoolUnavailable("planning pool is not running")
        with self._lock:
            if self._in_flight >= self.capacity:
                self._rejected += 1
                raise QueueFull(f"{self._in_flight} requests running or queued (limit {self.capacity})")
            self._in_flight += 1
        try:
            future = executor.submit(fn, *args)
        except (RuntimeError, BrokenProcessPool) as exc:  # shut down or broken between the check and here
            with self._lock:
                self._in_flight -= 1
            raise PoolUnavailable(f"planning pool unavailable: {exc}") from exc
        future.add_done_callback(self._release)
        try:
            # Cancelling the wrapper cancels a task still waiting for a worker; a running one finishes.
            return await asyncio.wait_for(asyncio.wrap_future(future), timeout)
        except asyncio.TimeoutError:
            self._watch(future, executor)
            raise DeadlineExceeded(f"no answer from the worker within {timeout:.3f} s") from None
        except BrokenProcessPool as exc:
            self._replace(executor, "a worker process died")
            raise PoolUnavailable("a planning worker died; it has been restarted, retry") from exc

    def _watch(self, future: Future, executor: ProcessPoolExecutor) -> None:
        """Replace the executor if `future` is still running `hang_grace_s` from now."""
        loop = asyncio.get_running_loop()

        def check() -> None:
            if not future.done() and self._executor is executor:
                self._replace(executor, f"a task ran {self.hang_grace_s} s past its deadline")

        loop.call_later(self.hang_grace_s, check)

    def _replace(self, executor: ProcessPoolExecutor, why: str) -> None:
        with self._lock:
            if self._executor is not executor or self._closed:
                return
            self._restarts += 1
            self._executor = self._new_executor()
        log.warning("replacing the planning pool: %s", why)
        # Workers of the new executor start lazily; the old one's processes are ended now. Their pending
        # futures fail with BrokenProcessPool, which releases their slots.
        threading.Thread(target=_terminate, args=(executor,), daemon=True).start()


def _terminate(executor: ProcessPoolExecutor) -> None:
    for p in list(getattr(executor, "_processes", {}).values()):
        try:
            p.terminate()
        except (OSError, ValueError, AttributeError):
            pass
    _shutdown(executor)


def _shutdown(executor: ProcessPoolExecutor) -> None:
    executor.shutdown(wait=True, cancel_futures=True)


def default_pool_size() -> int:
    return max(1, os.cpu_count() or 1)
