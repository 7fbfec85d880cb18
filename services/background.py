"""The one background loop of the service: a named daemon thread that calls a step function
until it is stopped (scheduler, training runner, leader election, suggestion precompute).

Every wait goes through the loop's stop event, so :meth:`BackgroundLoop.stop` is prompt however
long the pause between steps; a step that blocks on something else (a condition variable, a
Ray wait) wakes itself when :meth:`BackgroundLoop.stop` calls the ``wake`` it is handed.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable


class BackgroundLoop:
    """Calls ``step`` in thread ``paampc-<name>`` every ``interval_s`` seconds (the pause
    between the end of one step and the start of the next; 0: back to back, for a step that
    paces itself with :meth:`wait`) until :meth:`stop`.

    A step that raises is logged on ``log``; then the loop goes on after ``retry_after_s``
    seconds, or, with ``retry_after_s`` None, ends (``alive`` turns False: for a loop whose
    failure a health check is to see).
    """

    def __init__(
        self,
        name: str,
        step: Callable[[], None],
        log: logging.Logger,
        interval_s: float = 0.0,
        retry_after_s: float | None = 1.0,
        join_timeout_s: float = 30.0,
    ) -> None:
        self.name = name
        self._step, self._log = step, log
        self.interval_s, self.retry_after_s, self.join_timeout_s = interval_s, retry_after_s, join_timeout_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        """Start the thread (again, after a :meth:`stop`)."""
        if self.alive:
            raise RuntimeError(f"the {self.name} loop runs already")
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"paampc-{self.name}", daemon=True)
        self._thread.start()

    def stop(self, wake: Callable[[], None] | None = None) -> None:
        """Ask the loop to stop, call ``wake`` (what unblocks a step waiting on something other
        than :meth:`wait`), and wait up to ``join_timeout_s`` for the thread to end."""
        self._stop.set()
        if wake is not None:
            wake()
        if self._thread is not None:
            self._thread.join(timeout=self.join_timeout_s)

    @property
    def stopping(self) -> bool:
        """Whether :meth:`stop` was called (and no :meth:`start` since)."""
        return self._stop.is_set()

    @property
    def alive(self) -> bool:
        """Whether the thread runs."""
        return self._thread is not None and self._thread.is_alive()

    def wait(self, seconds: float) -> bool:
        """Pause up to ``seconds``; returns early, True, once :meth:`stop` is called."""
        return self._stop.wait(seconds)

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            try:
                self._step()
            except Exception:
                self._log.exception("%s step failed", self.name)
                if self.retry_after_s is None:
                    return
                self._stop.wait(self.retry_after_s)
