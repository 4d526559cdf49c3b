"""Counted, rate-limited warnings: every bad input is counted by kind, but each kind is logged at most once a period.

A robot that receives a malformed cloud at 10 Hz must not flood its log (or slow itself down writing it), yet the
operator must see that it happens and how often: the counts go to /diagnostics, the log gets one line per kind and
period saying how many were suppressed.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable


class WarningCounter:
    """Thread-safe per-kind counters with a per-kind log rate limit."""

    def __init__(self, log: Callable[[str], None], period: float = 5.0, clock: Callable[[], float] = time.monotonic):
        self._log = log
        self._period = float(period)
        self._clock = clock
        self._lock = threading.Lock()
        self._counts: dict[str, int] = {}
        self._last_logged: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def warn(self, kind: str, message: str) -> bool:
        """Count one `kind` event; log `message` unless this kind was logged less than a period ago. True if logged."""
        now = self._clock()
        with self._lock:
            self._counts[kind] = self._counts.get(kind, 0) + 1
            last = self._last_logged.get(kind)
            if last is not None and now - last < self._period:
                self._suppressed[kind] = self._suppressed.get(kind, 0) + 1
                return False
            suppressed = self._suppressed.pop(kind, 0)
            self._last_logged[kind] = now
            total = self._counts[kind]
        extra = f" ({suppressed} more since the last report)" if suppressed else ""
        self._log(f"[{kind}] {message} — {total} so far{extra}")
        return True

    def counts(self) -> dict[str, int]:
        """Copy of the counts by kind."""
        with self._lock:
            return dict(self._counts)

    def total(self) -> int:
        with self._lock:
            return sum(self._counts.values())

    def reset(self) -> None:
        with self._lock:
            self._counts.clear()
            self._last_logged.clear()
            self._suppressed.clear()
