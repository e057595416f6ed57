"""The tracker on its own thread, for real-time runs: the drive cycles keep their 90 Hz deadlines while
the tracker works on a frame (~25 ms on this CPU), and each observation reaches the estimator when it
is done, with its measured latency. One frame in flight at a time: a frame that arrives while the
tracker is still busy is not tracked (counted), as on a real scanner feeding a slower tracker."""
from __future__ import annotations

import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, replace
from typing import Optional


@dataclass(frozen=True)
class Finished:
    observation: object
    frame: object
    compute_s: float


class BackgroundTracker:
    def __init__(self, tracker, clock):
        self.tracker = tracker
        self.clock = clock
        self.name = getattr(tracker, "name", "tracker")
        # one core for the tracker, the other for the drive cycles: numba's thread count is per thread, and
        # its parallel scan would otherwise take both cores and starve the 90 Hz loop on a 2-core machine
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="tracker",
                                            initializer=_one_numba_thread)
        self._future: Optional[Future] = None
        self._frame = None
        self._recentre = None
        self._lock = threading.Lock()
        self.skipped = 0

    def init(self, frame, box) -> None:
        self.tracker.init(frame, box)

    def recentre(self, box) -> None:
        with self._lock:          # applied between frames, never during a forward pass
            self._recentre = box

    def busy(self) -> bool:
        return self._future is not None and not self._future.done()

    def submit(self, frame) -> bool:
        if self.busy():
            self.skipped += 1
            return False
        with self._lock:
            box, self._recentre = self._recentre, None
        if box is not None:
            self.tracker.recentre(box)
        self._frame = frame
        self._future = self._executor.submit(self._run, frame)
        return True

    def _run(self, frame) -> tuple[object, float]:
        started = time.perf_counter()
        observation = self.tracker.observe(frame)
        return observation, time.perf_counter() - started

    def poll(self) -> Optional[Finished]:
        """The finished observation, stamped with its real latency (acquisition to now), if any."""
        if self._future is None or not self._future.done():
            return None
        observation, compute = self._future.result()
        self._future = None
        latency = max(0.0, self.clock.now() - observation.t_acquired)
        return Finished(replace(observation, latency=latency), self._frame, compute)

    def close(self) -> None:
        self._executor.shutdown(wait=True, cancel_futures=True)


def _one_numba_thread() -> None:
    # the drive cycles and the CAN threads must win the CPU over the tracker: lower this thread's
    # scheduling priority (Linux applies nice values per thread)
    try:
        import os
        import threading
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 10)
    except (AttributeError, OSError):
        pass
    try:
        import numba
        numba.set_num_threads(1)
    except ImportError:   # the scan has no numba kernel to restrict
        pass
