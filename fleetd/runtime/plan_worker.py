"""Planning off the control thread: a planner process (or thread) where the latest request wins.

The control loop must not wait for a planner: a goal over a 50-obstacle map or a replan around
sensed points takes milliseconds to a tenth of a second, a few periods of a 50 Hz loop. So the
daemon hands each :class:`PlanRequest` to a worker and goes on ticking; it polls the result at
the start of every tick (``poll``). One request at a time: a request submitted while another
waits replaces it, and a result that a newer submission (or ``cancel``) made obsolete is
dropped, so the loop only ever applies the plan of the operator's latest request.

Two workers with the same interface:

* :class:`ProcessPlanWorker` (the default, ``planning.worker: process``): a planner process
  forked once from the daemon when the worker is made, before the loop starts (so the fork's
  page-table copy never lands in a tick); it inherits the planner already built and closes every
  other descriptor (it never touches the daemon's Zenoh session). A plan then never holds the
  interpreter lock the control loop needs: on a loaded machine a planning *thread* that the
  kernel preempts while it holds that lock stalls the tick (measured here: tick work p99 53 ms
  instead of 18 ms, ``tools/bench/tick_load.py``). A process that dies, or takes longer than
  :data:`PLAN_TIMEOUT_S`, is killed and forked again for the next request; its request is
  refused with that reason. It runs :data:`PLANNER_NICE` steps nicer than the daemon, so that
  on a busy machine the loop gets the core first. The process ends with the daemon (it exits
  when its pipe closes, also after a ``kill -9`` of the daemon).
* :class:`ThreadPlanWorker` (``planning.worker: thread``, and where ``os.fork`` is missing):
  one thread; while it plans, the interpreter's switch interval is lowered to
  :data:`SWITCH_INTERVAL_S` so that the loop gets the lock back within half a millisecond.
"""

from __future__ import annotations

import gc
import logging
import os
import pickle
import signal
import sys
import threading
import time
from dataclasses import dataclass
from multiprocessing.connection import Connection, Pipe
from typing import Any, Protocol

import numpy as np

from fleetd.errors import FleetError, PlanningError

log = logging.getLogger("fleetd.planning")

SWITCH_INTERVAL_S = 0.0005
"""The interpreter's switch interval while a thread worker plans [s] (Python's default: 5 ms)."""
PLAN_TIMEOUT_S = 30.0
"""A plan that takes longer is given up: the planner process is killed [s]."""
PLANNER_NICE = 10
"""The planner process's niceness above the daemon's: on a busy machine the control loop gets
the core first (a process holds no lock the loop needs, so a lower priority is safe)."""


class Planner(Protocol):
    """What a worker plans with (:class:`fleetd.control.planner.TeamPlanner`)."""

    def plan(self, start: Any, goals: Any) -> Any:
        """Plan from ``start`` through ``goals``."""
        ...

    def with_points(self, points: Any, radius: float) -> Any:
        """This planner plus a circle around each point."""
        ...


@dataclass(frozen=True)
class PlanRequest:
    """One plan to make (plain data: it crosses to the planner process).

    Attributes:
        start: ``(x [m], y [m], theta [rad])`` of the fleet's centroid and team heading.
        goals: the waypoints ``[(x [m], y [m], theta [rad]), ...]``.
        points: sensed obstacle points ``(k, 2)`` [m] added as circles (a replan), or None.
        radius: the circles' radius [m] (``planning.point_radius``).
    """

    start: tuple[float, float, float]
    goals: tuple[tuple[float, float, float], ...]
    points: np.ndarray | None = None
    radius: float = 0.1

    def run(self, planner: Planner) -> Any:
        """Plan it with ``planner`` (the map; the sensed points added)."""
        p = planner
        if self.points is not None and len(self.points):
            p = planner.with_points(self.points, self.radius)
        return p.plan(self.start, list(self.goals))


@dataclass(frozen=True)
class Outcome:
    """A finished request.

    Attributes:
        ticket: the request's number (``submit``).
        tag: what the submitter attached (e.g. ``("goal", waypoints)``).
        value: the plan (None when it failed).
        error: why it failed (a :class:`~fleetd.errors.PlanningError` for a refusal), or None.
        seconds: how long the planning took [s].
    """

    ticket: int
    tag: Any
    value: Any
    error: BaseException | None
    seconds: float


class PlanWorker(Protocol):
    """The interface of both workers."""

    jobs: int
    dropped: int

    @property
    def busy(self) -> bool:
        """A request is waiting or being planned for the latest submission."""
        ...

    def submit(self, request: Any, tag: Any = None) -> int:
        """Queue ``request``, replacing one not started; returns its ticket."""
        ...

    def cancel(self) -> None:
        """Forget the latest submission."""
        ...

    def poll(self) -> Outcome | None:
        """The latest submission's outcome once done (given once), else None."""
        ...

    def wait(self, timeout: float) -> bool:
        """Wait until the latest submission is done; False on the time-out [s]."""
        ...

    def close(self, timeout: float = 2.0) -> None:
        """Stop the worker."""
        ...


def make_worker(planner: Planner, kind: str = "process") -> PlanWorker:
    """A worker for ``planner``: ``process`` (forked, where ``os.fork`` exists) or ``thread``."""
    if kind == "process" and hasattr(os, "fork"):
        return ProcessPlanWorker(planner)
    return ThreadPlanWorker(planner)


# ------------------------------------------------------------------------------ the thread
_switch_lock = threading.Lock()
_switch_users = 0
_switch_default = 0.005


def _fast_switch(on: bool) -> None:
    """Lower the switch interval while any thread worker of the process plans (counted)."""
    global _switch_users, _switch_default
    with _switch_lock:
        if on:
            if _switch_users == 0:
                _switch_default = sys.getswitchinterval()
                sys.setswitchinterval(min(_switch_default, SWITCH_INTERVAL_S))
            _switch_users += 1
        else:
            _switch_users -= 1
            if _switch_users == 0:
                sys.setswitchinterval(_switch_default)


class ThreadPlanWorker:
    """Plans one request at a time in a background thread (started on the first request).

    Args:
        planner: what the requests are planned with.
        name: the thread's name.
    """

    def __init__(self, planner: Planner, name: str = "fleetd-planner") -> None:
        self.planner = planner
        self.name = name
        self._cv = threading.Condition()
        self._job: tuple[int, Any, Any] | None = None
        self._done: Outcome | None = None
        self._ticket = 0
        self._wanted = 0  # the ticket whose outcome the loop wants (0: none)
        self._closed = False
        self._thread: threading.Thread | None = None
        self.jobs = 0
        """Requests planned, in all."""
        self.dropped = 0
        """Requests replaced before they ran, or whose outcome was obsolete."""

    @property
    def busy(self) -> bool:
        """A request is waiting or being planned for the latest submission."""
        with self._cv:
            return self._wanted != 0 and (self._done is None or self._done.ticket != self._wanted)

    def submit(self, request: Any, tag: Any = None) -> int:
        """Queue ``request`` (anything with ``run(planner)``); returns its ticket.

        Raises:
            RuntimeError: the worker is closed.
        """
        with self._cv:
            if self._closed:
                raise RuntimeError("the planning worker is closed")
            self._ticket += 1
            if self._job is not None:
                self.dropped += 1
            self._job = (self._ticket, tag, request)
            self._wanted = self._ticket
            self._done = None
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
                self._thread.start()
            self._cv.notify_all()
            return self._ticket

    def cancel(self) -> None:
        """Forget the latest submission: it does not run, or its outcome is dropped."""
        with self._cv:
            if self._job is not None:
                self.dropped += 1
            self._job = None
            self._wanted = 0
            self._done = None

    def poll(self) -> Outcome | None:
        """The outcome of the latest submission once it is done (returned once), else None."""
        with self._cv:
            done = self._done
            if done is None or done.ticket != self._wanted:
                return None
            self._done = None
            self._wanted = 0
            return done

    def wait(self, timeout: float) -> bool:
        """Wait until the latest submission is done (tests, tools); False on the time-out [s]."""
        deadline = time.monotonic() + timeout
        with self._cv:
            while self._wanted and (self._done is None or self._done.ticket != self._wanted):
                left = deadline - time.monotonic()
                if left <= 0.0:
                    return False
                self._cv.wait(left)
            return True

    def close(self, timeout: float = 2.0) -> None:
        """Stop the thread (a running plan is let finish, up to ``timeout`` [s]); idempotent."""
        with self._cv:
            self._closed = True
            self._job = None
            self._wanted = 0
            self._cv.notify_all()
            thread = self._thread
        if thread is not None:
            thread.join(timeout)

    def _run(self) -> None:
        while True:
            with self._cv:
                while self._job is None and not self._closed:
                    self._cv.wait()
                if self._closed:
                    return
                assert self._job is not None
                ticket, tag, request = self._job
                self._job = None
            _fast_switch(True)
            t0 = time.perf_counter()
            value: Any = None
            error: BaseException | None = None
            try:
                value = request.run(self.planner)
            except Exception as exc:  # the request's failure is its outcome, not the thread's end
                error = exc
            finally:
                _fast_switch(False)
            seconds = time.perf_counter() - t0
            with self._cv:
                self.jobs += 1
                if ticket == self._wanted:
                    self._done = Outcome(ticket, tag, value, error, seconds)
                else:
                    self.dropped += 1
                self._cv.notify_all()
            if error is not None and not isinstance(error, FleetError):
                log.error("planning failed: %s: %s", type(error).__name__, error)


# ------------------------------------------------------------------------------ the process
class ProcessPlanWorker:
    """Plans in a forked planner process; the loop polls its answers (no thread here).

    Args:
        planner: what the requests are planned with (inherited by the fork, never pickled).
    """

    def __init__(self, planner: Planner) -> None:
        self.planner = planner
        self._lock = threading.Lock()
        self._conn: Connection | None = None
        self._pid: int | None = None
        self._ticket = 0
        self._wanted = 0
        self._tags: dict[int, Any] = {}
        self._since: float | None = None  # when the wanted request was sent [s, monotonic]
        self._done: Outcome | None = None
        self._closed = False
        self.jobs = 0
        """Answers received, in all."""
        self.dropped = 0
        """Requests replaced, cancelled, or whose answer was obsolete."""
        self.restarts = 0
        """Planner processes forked again after one died or hung."""
        self._fork()

    # ------------------------------------------------------------------ the child
    def _fork(self) -> None:
        parent, child = Pipe()
        keep = {child.fileno(), 0, 1, 2}
        pid = os.fork()
        if pid == 0:  # the planner process: plan what comes, until the pipe closes
            code = 0
            try:
                parent.close()
                _serve(child, self.planner, keep)
            except BaseException:
                code = 1
            finally:
                os._exit(code)
        child.close()
        self._conn, self._pid = parent, pid

    def _kill(self, why: str) -> None:
        """End the planner process (it is forked again for the next request)."""
        pid, conn = self._pid, self._conn
        self._pid, self._conn = None, None
        if conn is not None:
            conn.close()
        if pid is not None:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            _reap(pid, 1.0)
            log.warning("planning process %d ended: %s", pid, why)

    # ------------------------------------------------------------------ the loop's side
    @property
    def busy(self) -> bool:
        """A request is being planned for the latest submission."""
        with self._lock:
            return self._wanted != 0 and self._done is None

    def submit(self, request: Any, tag: Any = None) -> int:
        """Send ``request`` (a :class:`PlanRequest`) to the planner process; returns its ticket.

        Raises:
            RuntimeError: the worker is closed.
        """
        with self._lock:
            if self._closed:
                raise RuntimeError("the planning worker is closed")
            self._ticket += 1
            ticket = self._ticket
            if self._wanted and self._done is None:
                self.dropped += 1
            self._wanted, self._done, self._since = ticket, None, time.monotonic()
            self._tags = {ticket: tag}
            if self._conn is None:
                self.restarts += 1
                self._fork()
            assert self._conn is not None
            try:
                self._conn.send((ticket, request))
            except (OSError, ValueError) as exc:  # it died: forked again at the next poll
                self._fail(f"the planning process could not be reached: {exc}")
            return ticket

    def cancel(self) -> None:
        """Forget the latest submission: its answer is dropped."""
        with self._lock:
            if self._wanted and self._done is None:
                self.dropped += 1
            self._wanted, self._done, self._since = 0, None, None
            self._tags = {}

    def _fail(self, why: str) -> None:
        """The wanted request gets ``why`` as its outcome; the process is ended (lock held)."""
        self._kill(why)
        if self._wanted and self._done is None:
            self._done = Outcome(self._wanted, self._tags.get(self._wanted), None,
                                 RuntimeError(why), 0.0)

    def _receive(self) -> None:
        """Take every answer waiting in the pipe (lock held)."""
        conn = self._conn
        if conn is None:
            return
        try:
            while conn.poll():
                ticket, ok, value, seconds = conn.recv()
                self.jobs += 1
                if ticket != self._wanted or self._done is not None:
                    self.dropped += 1
                    continue
                error = None if ok else _error(value)
                self._done = Outcome(ticket, self._tags.get(ticket), value if ok else None,
                                     error, float(seconds))
        except (EOFError, OSError, pickle.UnpicklingError) as exc:
            self._fail(f"the planning process died ({type(exc).__name__})")
            return
        if (
            self._wanted
            and self._done is None
            and self._since is not None
            and time.monotonic() - self._since > PLAN_TIMEOUT_S
        ):
            self._fail(f"planning took longer than {PLAN_TIMEOUT_S:g} s")

    def poll(self) -> Outcome | None:
        """The outcome of the latest submission once it is done (returned once), else None.

        With nothing submitted the pipe is not read (the loop polls every tick: no system call
        then); answers of cancelled requests wait in it and are dropped at the next poll that
        wants one.
        """
        with self._lock:
            if not self._wanted:
                return None
            self._receive()
            done = self._done
            if done is None or done.ticket != self._wanted:
                return None
            self._done, self._wanted, self._since = None, 0, None
            return done

    def wait(self, timeout: float) -> bool:
        """Wait until the latest submission is done (tests, tools); False on the time-out [s]."""
        deadline = time.monotonic() + timeout
        while True:
            with self._lock:
                self._receive()
                if not self._wanted or self._done is not None:
                    return True
                conn = self._conn
            left = deadline - time.monotonic()
            if left <= 0.0:
                return False
            if conn is not None:
                try:
                    conn.poll(min(left, 0.05))
                except (EOFError, OSError):
                    pass

    def close(self, timeout: float = 2.0) -> None:
        """End the planner process (idempotent)."""
        with self._lock:
            self._closed = True
            self._wanted = 0
            pid, conn = self._pid, self._conn
            self._pid, self._conn = None, None
        if conn is not None:
            try:
                conn.close()  # the process sees the pipe close and exits
            except OSError:
                pass
        if pid is not None and not _reap(pid, timeout):
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            _reap(pid, 1.0)


def _serve(conn: Connection, planner: Planner, keep: set[int]) -> None:
    """The planner process: answer the latest request, until the pipe closes."""
    gc.disable()  # no collection: nothing of the daemon's is finalized or touched here
    try:
        os.nice(PLANNER_NICE)
    except OSError:
        pass
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the daemon decides when this ends
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    _close_other_fds(keep)
    while True:
        try:
            ticket, request = conn.recv()
            while conn.poll():  # only the latest request is wanted
                ticket, request = conn.recv()
        except (EOFError, OSError):
            return
        t0 = time.perf_counter()
        try:
            answer: tuple[Any, ...] = (ticket, True, request.run(planner))
        except Exception as exc:
            answer = (ticket, False, (type(exc).__name__, str(exc),
                                      isinstance(exc, PlanningError)))
        try:
            conn.send((*answer, time.perf_counter() - t0))
        except (OSError, ValueError):
            return


def _close_other_fds(keep: set[int]) -> None:
    """Close every descriptor but ``keep`` (the daemon's sockets stay the daemon's alone)."""
    try:
        fds = [int(f) for f in os.listdir("/proc/self/fd")]
    except OSError:
        return
    for fd in fds:
        if fd not in keep:
            try:
                os.close(fd)
            except OSError:
                pass


def _error(info: tuple[str, str, bool]) -> BaseException:
    """The exception an answer carries: a PlanningError for a refusal, else what failed."""
    name, message, refusal = info
    if refusal:
        return PlanningError(message)
    return RuntimeError(f"{name}: {message}")


def _reap(pid: int, timeout: float) -> bool:
    """Wait up to ``timeout`` [s] for child ``pid`` to end; True when it did."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            done, _ = os.waitpid(pid, os.WNOHANG)
        except ChildProcessError:
            return True
        if done:
            return True
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)


__all__ = [
    "PLAN_TIMEOUT_S",
    "SWITCH_INTERVAL_S",
    "Outcome",
    "PlanRequest",
    "PlanWorker",
    "ProcessPlanWorker",
    "ThreadPlanWorker",
    "make_worker",
]
