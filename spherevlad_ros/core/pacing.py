"""`Pacer`: hands items on no sooner than `interval` seconds apart, in order (LIO-SAM takes one loop pair a second
and keeps five; a burst would overwrite its depth-1 subscription or overflow that buffer)."""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable
from typing import Any


class Pacer:
    """`offer` from any thread; `poll(now)` (a timer) hands on what is due. `interval` 0 hands on at once."""

    def __init__(self, interval: float, emit: Callable[[Any], None], max_waiting: int = 1000):
        self.interval = float(interval)
        self._emit = emit
        self._waiting: deque[Any] = deque(maxlen=max_waiting)
        self._last = float("-inf")
        self._lock = threading.Lock()

    def offer(self, item: Any, now: float) -> None:
        """Emit now if the last emission is `interval` old and nothing waits, else queue it."""
        with self._lock:
            if not self._waiting and now - self._last >= self.interval:
                self._last = now
            else:
                self._waiting.append(item)
                return
        self._emit(item)

    def poll(self, now: float) -> int:
        """Emit the oldest waiting item if it is due; returns how many still wait."""
        with self._lock:
            if not self._waiting or now - self._last < self.interval:
                return len(self._waiting)
            item = self._waiting.popleft()
            self._last = now
            left = len(self._waiting)
        self._emit(item)
        return left


def paced_times(ready: list[float], interval: float) -> list[float]:
    """When a Pacer polled continuously emits items offered at `ready` (sorted) times."""
    out: list[float] = []
    last = float("-inf")
    for t in ready:
        last = max(t, last + interval)
        out.append(last)
    return out
