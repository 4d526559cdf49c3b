"""Start-up and shutdown details of place_node that are not ROS logic: ROS argument errors as one line, signals
during shutdown, and the gate that lets one service job run at a time while every other call is answered."""

from __future__ import annotations

import os
import re
import signal
import threading
from typing import Any

_LOCATION = re.compile(r",? at /\S+:\d+")


def ros_argument_error(exc: BaseException) -> str:
    """One line for an rcl error raised by rclpy.init on bad ROS arguments (params file, `-p` rule)."""
    text = _LOCATION.sub("", str(exc)).replace("failed to initialize rcl: ", "")
    text = " ".join(text.split())
    if "parameter override rule" in text:
        text += " (expected -p name:=value)"
    match = re.search(r"--params-file (\S+?)'", text)
    if match and not os.path.exists(match.group(1)):
        text += f" ({match.group(1)} does not exist)"
    return text


class ShutdownSignals:
    """SIGINT / SIGTERM: the first raises KeyboardInterrupt (the node then closes and autosaves); every later one
    during shutdown is reported on stderr and ignored, so repeated signals from systemd or launch cannot interrupt
    the save. `restore()` puts the previous handlers back."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, name: str):
        self._name = name
        self._previous = {sig: signal.signal(sig, self._first) for sig in self.SIGNALS}

    def _first(self, signum: int, frame: Any) -> None:
        self.shutting_down()
        raise KeyboardInterrupt

    def shutting_down(self) -> None:
        """From now on signals are ignored (called by the first signal, or when the node stops for another reason)."""
        for sig in self.SIGNALS:
            signal.signal(sig, self._later)

    def _later(self, signum: int, frame: Any) -> None:
        name = signal.Signals(signum).name
        os.write(2, f"[{self._name}] {name} ignored: shutting down (saving first)\n".encode())

    def ignore(self) -> None:
        """Ignore the signals outright (kept by the interpreter's finalisation, which resets Python handlers)."""
        for sig in self.SIGNALS:
            signal.signal(sig, signal.SIG_IGN)

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


class JobGate:
    """At most one service job at a time; a call that finds one running is answered at once (busy)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.running: str | None = None

    def try_enter(self, action: str) -> bool:
        if not self._lock.acquire(blocking=False):
            return False
        self.running = action
        return True

    def leave(self) -> None:
        self.running = None
        self._lock.release()

    def close(self, timeout: float) -> bool:
        """Wait for the running job and keep the gate shut (calls during shutdown are answered busy)."""
        if self._lock.acquire(timeout=timeout):
            self.running = "shutdown"
            return True
        return False
