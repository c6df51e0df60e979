"""Where the onboard vehicle's flight plans are computed: off the 200 Hz loop (ThreadPlanner, the app's) or at
once on the caller's thread (InlinePlanner: deterministic, for tests and lockstep use).

A minimum-snap experiment plan takes 0.1-0.3 s (CasADi, control/minsnap.py; the first one about 0.9 s); on the
loop thread that stalls the setpoint stream to the autopilot for as long. On a worker thread the loop goes on:
the solver holds Python's GIL only in short stretches, so the loop's steps are delayed by milliseconds, not by
the plan (benchmarks/bench_planner.py measures both).
"""
from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor
from typing import Callable, Protocol, TypeVar

T = TypeVar("T")


class Planner(Protocol):
    def submit(self, fn: Callable[[], T]) -> "Future[T]": ...

    def close(self) -> None: ...


class InlinePlanner:
    """Runs each job when it is submitted; the future is done on return."""

    def submit(self, fn: Callable[[], T]) -> "Future[T]":
        fut: Future = Future()
        try:
            fut.set_result(fn())
        except BaseException as e:  # handed over with the future, as an executor does
            fut.set_exception(e)
        return fut

    def close(self) -> None:
        pass


class ThreadPlanner:
    """One worker thread, jobs in submission order."""

    def __init__(self) -> None:
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="phonepilot-planner")

    def submit(self, fn: Callable[[], T]) -> "Future[T]":
        return self._pool.submit(fn)

    def close(self) -> None:
        """Drop queued jobs; a running one finishes on its own (its result is never installed)."""
        self._pool.shutdown(wait=False, cancel_futures=True)
