"""A thread that runs an agent's mapping jobs (map a keyframe, finish a submap) beside tracking.

Jobs run one at a time in submission order, so the mapper's random stream and every submap's
history are the same on every run; only *when* a job runs depends on timing. `wait(ticket)` blocks
until the job with that ticket (and every job before it) has run. A job's exception stops the
thread from running later jobs; the next `submit` or `wait` in the caller's thread raises it.
"""

from __future__ import annotations

import atexit
import queue
import threading
from collections.abc import Callable


class MappingThreadError(RuntimeError):
    """A mapping job failed on the mapping thread (the original exception is the cause)."""


class MappingThread:
    def __init__(self, name: str = "mapping") -> None:
        self._jobs: queue.SimpleQueue[tuple[int, Callable[[], None]] | None] = queue.SimpleQueue()
        self._done = threading.Condition()
        self._finished = 0  # jobs run (or skipped after a failure), in ticket order
        self._submitted = 0
        self._error: BaseException | None = None
        self._cancelled = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()
        # If the caller fails and never closes us, stop before the interpreter finalises: a daemon
        # thread still inside native code then aborts the whole process.
        atexit.register(self.stop)

    def submit(self, job: Callable[[], None]) -> int:
        """Queue `job`; returns its ticket (0, 1, 2, ...)."""
        self._raise_if_failed()
        if not self._thread.is_alive():
            raise MappingThreadError("the mapping thread was closed")
        ticket = self._submitted
        self._submitted += 1
        self._jobs.put((ticket, job))
        return ticket

    def wait(self, ticket: int | None = None) -> None:
        """Block until job `ticket` (default: every submitted job) has run."""
        target = self._submitted - 1 if ticket is None else ticket
        with self._done:
            self._done.wait_for(lambda: self._finished > target or self._error is not None)
        self._raise_if_failed()

    def close(self) -> None:
        """Run what is queued, then stop the thread. Raises a job's failure, if any."""
        atexit.unregister(self.stop)
        if self._thread.is_alive():
            self._jobs.put(None)
            self._thread.join()
        self._raise_if_failed()

    def stop(self) -> None:
        """Skip the queued jobs, let the running one end, and stop the thread; raises nothing (for
        when the caller is already failing)."""
        self._cancelled = True
        atexit.unregister(self.stop)
        if self._thread.is_alive():
            self._jobs.put(None)
            self._thread.join()

    def _raise_if_failed(self) -> None:
        if self._error is not None:
            raise MappingThreadError(f"a mapping job failed: {self._error!r}") from self._error

    def _run(self) -> None:
        while (item := self._jobs.get()) is not None:
            _, job = item
            if self._error is None and not self._cancelled:
                try:
                    job()
                except BaseException as e:  # noqa: BLE001 - handed to the caller's thread
                    self._error = e
            with self._done:
                self._finished += 1
                self._done.notify_all()
