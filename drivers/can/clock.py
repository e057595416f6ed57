"""The two clocks a run can use (docs/ARCHITECTURE.md, "Clocks"): a simulation clock advanced by the
runner, and the monotonic wall clock of a hardware-in-the-loop run. Drivers only ever call `now()`."""
from __future__ import annotations

import threading
import time
from typing import Protocol


class Clock(Protocol):
    def now(self) -> float: ...


class SimClock:
    """Simulated time in seconds; only `advance` moves it, so a run is deterministic."""

    is_simulated = True

    def __init__(self, t: float = 0.0):
        self._t = float(t)
        self._lock = threading.Lock()

    def now(self) -> float:
        with self._lock:
            return self._t

    def advance(self, dt: float) -> float:
        if dt < 0:
            raise ValueError(f"SimClock.advance: dt must be >= 0, got {dt}")
        with self._lock:
            self._t += dt
            return self._t


class WallClock:
    """Monotonic wall-clock seconds, counted from `origin` (a time.monotonic() value; default 0, the
    raw monotonic clock). A run starts its own clock at 0 so its logs read like sim-clock runs."""

    is_simulated = False

    def __init__(self, origin: float = 0.0):
        self.origin = float(origin)

    def now(self) -> float:
        return time.monotonic() - self.origin


def is_simulated(clock) -> bool:
    return bool(getattr(clock, "is_simulated", False))
