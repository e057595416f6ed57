"""The tracker off the control thread, for real-time runs: the drive cycles keep their 90 Hz deadlines
while the tracker works on a frame (on a CPU, a large part of a frame period), and each observation
reaches the estimator when it is done, with its measured latency. One frame in flight at a time: a
frame that arrives while the tracker is still busy is not tracked (counted), as on a real scanner
feeding a slower tracker.

Two ways to run it, with the same calls (`init`, `recentre`, `submit`, `busy`, `poll`, `close`):
- `TrackerProcess` (image trackers): the tracker in its own process. Its Python work (a forward pass
  of the lite model is thousands of small ops) then never holds the control process's interpreter
  lock, so the CANopen master, the mock drives and their receive threads get their slots on time.
- `BackgroundTracker` (the simulated tracker, which reads the world's ground truth): a thread.
"""
from __future__ import annotations

import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, replace
from typing import Optional

import numpy as np

from needle.child_process import SPAWN, ChildProcess, error_reply, serve
from needle.errors import UserError

START_TIMEOUT_S = 120.0      # spawn + imports + model load + numba compile on a slow, busy machine
# the tracker thread shares the control process: lower its priority so that the drive cycles win the CPU.
# A tracker process keeps the default: it holds no lock the control process needs, and a lowered
# priority there only starves it (frames skipped) while the control process sleeps most of each cycle.
THREAD_NICENESS = 10


@dataclass(frozen=True)
class Finished:
    observation: object
    frame: object
    compute_s: float


class TrackerFailed(RuntimeError):
    """The tracker raised, or its process ended: the run stops (the runner's fault path)."""


class _OneFrameInFlight:
    """What both ways share: at most one frame in flight, re-centring applied between frames, and no
    finished observation lost (one that finishes between a poll and the next submit is kept)."""

    def __init__(self, clock):
        self.clock = clock
        self._frame = None
        self._recentre = None
        self._in_flight = False
        self._finished: Optional[Finished] = None
        self.skipped = 0

    def recentre(self, box) -> None:
        self._recentre = box          # sent with the next frame, never applied during a forward pass

    def busy(self) -> bool:
        return self._in_flight and not self._done()

    def submit(self, frame) -> bool:
        if self.busy():
            self.skipped += 1
            return False
        if self._in_flight:
            self._finished = self._collect()     # done but not yet polled: the next poll delivers it
        box, self._recentre = self._recentre, None
        self._frame = frame
        self._in_flight = True
        self._start(frame, box)
        return True

    def poll(self) -> Optional[Finished]:
        """The finished observation, stamped with its real latency (acquisition to now), if any."""
        if self._finished is not None:
            finished, self._finished = self._finished, None
            return finished
        if not self._in_flight or not self._done():
            return None
        return self._collect()

    def _collect(self) -> Finished:
        observation, compute = self._result()
        self._in_flight = False
        latency = max(0.0, self.clock.now() - observation.t_acquired)
        return Finished(replace(observation, latency=latency), self._frame, compute)

    # the way's own part
    def _start(self, frame, box) -> None:
        raise NotImplementedError

    def _done(self) -> bool:
        raise NotImplementedError

    def _result(self) -> tuple[object, float]:
        raise NotImplementedError


class BackgroundTracker(_OneFrameInFlight):
    """The tracker on one worker thread of this process."""

    def __init__(self, tracker, clock):
        super().__init__(clock)
        self.tracker = tracker
        self.name = getattr(tracker, "name", "tracker")
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="tracker",
                                            initializer=_tracker_thread_setup, initargs=(THREAD_NICENESS,))
        self._future: Optional[Future] = None

    def init(self, frame, box) -> None:
        self.tracker.init(frame, box)

    def _start(self, frame, box) -> None:
        self._future = self._executor.submit(_observe, self.tracker, frame, box)

    def _done(self) -> bool:
        return self._future.done()

    def _result(self) -> tuple[object, float]:
        try:
            return self._future.result()
        except Exception as exc:
            raise TrackerFailed(f"tracker {self.name}: {exc}") from exc

    def close(self) -> None:
        self._executor.shutdown(wait=True, cancel_futures=True)


class TrackerProcess(_OneFrameInFlight):
    """An image tracker (MambaXCTrack, NCC) built and run in a spawned process from its scenario section.

    Images of `frame_shape` travel through shared memory and only a small message goes over the pipe:
    a 0.4 MB frame written into a pipe blocks until the other side reads it, and a tracker process that
    is descheduled for a moment must never hold up the drive cycles."""

    def __init__(self, section, clock, frame_shape: Optional[tuple[int, int]] = None):
        super().__init__(clock)
        from needle.perception.backends.image import image_tracker_checkpoint

        if section.kind != "ncc":
            image_tracker_checkpoint(section)        # a missing checkpoint is refused here, in one line
        self._shape = tuple(frame_shape) if frame_shape else None
        self._images = SPAWN.Array("B", int(np.prod(self._shape)), lock=False) if self._shape else None
        self._child = ChildProcess(_serve, (section, self._shape, self._images), "tracker process",
                                   TrackerFailed, user_failure=UserError)
        self._child.start()
        self._reply: Optional[tuple] = None
        self.name = self._child.receive(START_TIMEOUT_S, "start")[1]

    def init(self, frame, box) -> None:
        self._child.request("init", frame, box, timeout=START_TIMEOUT_S)

    def _start(self, frame, box) -> None:
        # the previous frame's reply is in, and the tracker copies a frame out on receipt: the buffer is free
        self._reply = None
        image = np.asarray(frame.image)
        if self._shape is not None and image.shape == self._shape and image.dtype == np.uint8:
            np.frombuffer(self._images, dtype=np.uint8).reshape(self._shape)[...] = image
            frame = replace(frame, image=None)
        self._child.send("observe", frame, box)

    def _done(self) -> bool:
        if self._reply is None and self._child.has_reply():
            self._reply = self._child.receive(0.0, "observe")
        return self._reply is not None

    def _result(self) -> tuple[object, float]:
        _, observation, compute = self._reply
        self._reply = None
        return observation, compute

    def close(self) -> None:
        self._child.close()


def _observe(tracker, frame, box) -> tuple[object, float]:
    if box is not None:
        tracker.recentre(box)
    started = time.perf_counter()
    observation = tracker.observe(frame)
    return observation, time.perf_counter() - started


def _serve(conn, section, shape, images) -> None:
    """The tracker process: build the tracker, then answer init / observe until 'close' or the pipe ends.
    An observe message without an image means: the image is in the shared buffer."""
    import traceback

    from needle.perception.backends.image import build_image_tracker

    _tracker_thread_setup(niceness=0)
    try:
        tracker = build_image_tracker(section)
        conn.send(("ready", tracker.name))
    except UserError as exc:
        conn.send(error_reply(str(exc), user_error=True))
        return
    except Exception:
        conn.send(error_reply(traceback.format_exc(limit=3)))
        return

    def init(frame, box) -> tuple:
        tracker.init(frame, box)
        return ("ok",)

    def observe(frame, box) -> tuple:
        if frame.image is None:
            frame = replace(frame, image=np.frombuffer(images, dtype=np.uint8).reshape(shape).copy())
        return ("observation", *_observe(tracker, frame, box))

    serve(conn, {"init": init, "observe": observe})


def _tracker_thread_setup(niceness: int) -> None:
    # Linux applies nice values per thread: the control thread keeps its own
    if niceness:
        try:
            import os
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), niceness)
        except (AttributeError, OSError):
            pass
    # one core for the tracker: numba's parallel scan would otherwise take both cores of a 2-core machine
    try:
        import numba
        numba.set_num_threads(1)
    except ImportError:   # the scan has no numba kernel to restrict
        pass
