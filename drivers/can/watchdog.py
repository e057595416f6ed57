"""Heartbeat consumer: the canopen master records heartbeats but never times them out, so this does.

Each monitored node must beat within `timeout` seconds on the given clock. `check(now)` returns the
nodes that went silent since the last check (each loss is reported once, until the node beats again).
With a sim clock the runner calls `check` every cycle; with the wall clock `start_thread` also checks
in the background so that a stalled control loop cannot hide a lost drive.
"""
from __future__ import annotations

import threading
from typing import Callable, Iterable


class HeartbeatWatchdog:
    def __init__(self, timeout: float, clock, on_lost: Callable[[int, float, float], None] | None = None):
        self.timeout = float(timeout)
        self.clock = clock
        self.on_lost = on_lost
        self._last: dict[int, float] = {}
        self._lost: set[int] = set()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    def arm(self, node_ids: Iterable[int]) -> None:
        """Start supervising: every node gets a full timeout from now for its first beat."""
        now = self.clock.now()
        with self._lock:
            for node_id in node_ids:
                self._last[node_id] = now
                self._lost.discard(node_id)

    def beat(self, node_id: int) -> None:
        with self._lock:
            if node_id in self._last:
                self._last[node_id] = self.clock.now()
                self._lost.discard(node_id)

    def last_beat(self, node_id: int) -> float | None:
        with self._lock:
            return self._last.get(node_id)

    def is_lost(self, node_id: int) -> bool:
        with self._lock:
            return node_id in self._lost

    def check(self, now: float | None = None) -> list[tuple[int, float]]:
        """Newly lost nodes as (node_id, time of the last beat); calls `on_lost` for each."""
        now = self.clock.now() if now is None else now
        lost = []
        with self._lock:
            for node_id, last in self._last.items():
                if node_id not in self._lost and now - last > self.timeout:
                    self._lost.add(node_id)
                    lost.append((node_id, last))
        for node_id, last in lost:
            if self.on_lost is not None:
                self.on_lost(node_id, last, now)
        return lost

    def start_thread(self, interval: float | None = None) -> None:
        if self._thread is not None:
            return
        interval = interval if interval is not None else self.timeout / 5.0
        self._stop.clear()

        def loop():
            while not self._stop.wait(interval):
                self.check()

        self._thread = threading.Thread(target=loop, name="heartbeat-watchdog", daemon=True)
        self._thread.start()

    def stop_thread(self) -> None:
        if self._thread is not None:
            self._stop.set()
            self._thread.join(timeout=1.0)
            self._thread = None
