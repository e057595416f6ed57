"""The tracker's side of the loop: each accepted frame goes to the tracker, and each observation
reaches the estimator at its arrival time (acquisition + latency). Inline (sim clock) the tracker runs
on the frame at once and its observation arrives after the scenario's modelled latency; in the
background (real time) the frame is submitted and a later drive cycle collects the observation with
its measured latency. A tracker that raises or whose process ends is a fault: no frame goes to it again.
"""
from __future__ import annotations

import time
from dataclasses import replace
from typing import Callable

from needle.events import Event, Fault
from needle.geometry import box_around
from needle.perception.backends.background import TrackerFailed

ARRIVAL_TOLERANCE = 1e-12    # s: an observation due now is delivered now, whatever the float rounding


class TrackerFeed:
    def __init__(self, tracker, *, background: bool, latency: float, clock, loop, recorder,
                 filter_observation: Callable, on_event: Callable[[Event], None]):
        self.tracker = tracker
        self.background = background
        self.latency = float(latency)         # inline: the scenario's modelled tracker latency
        self.clock = clock
        self.loop = loop
        self.recorder = recorder
        self.filter_observation = filter_observation    # the scenario's injections
        self.on_event = on_event
        self.failed = False
        self.latest = None                    # background: the last observation it finished
        self.pending: list = []               # observations on their way to the estimator
        self.box_size: tuple[float, float] | None = None    # set by init

    def init(self, frame, box) -> None:
        """The operator marks the tip once; that box's size is the tracker's box size from then on."""
        self.box_size = (float(box[2]), float(box[3]))
        self.tracker.init(frame, box)

    def recentre(self, u: float, v: float) -> None:
        """Move the tracker's search to (u, v) px (where the estimate predicts the tip), same box size."""
        self.tracker.recentre(box_around(u, v, *self.box_size))

    def track(self, frame):
        """The frame's observation (inline), or the last finished one (background)."""
        if self.background:
            if not self.failed:
                try:
                    self.tracker.submit(frame)
                except (TrackerFailed, OSError) as exc:
                    self._failure(exc)
            return self.latest
        started = time.perf_counter()
        observation = self.filter_observation(self.tracker.observe(frame), frame)
        compute = time.perf_counter() - started
        observation = replace(observation, latency=self.latency)
        self.recorder.timing("tracker", compute)
        self.pending.append(observation)
        self.deliver(self.clock.now())
        return observation

    def after_cycle(self, now: float) -> None:
        """After each drive cycle: collect what the background tracker finished, deliver what is due."""
        if self.background:
            self._collect()
        self.deliver(now)

    def deliver(self, now: float) -> None:
        due = [o for o in self.pending if o.t_arrival <= now + ARRIVAL_TOLERANCE]
        if not due:
            return
        self.pending = [o for o in self.pending if o.t_arrival > now + ARRIVAL_TOLERANCE]
        for observation in due:
            result = self.loop.add_observation(observation, now=observation.t_arrival)
            self.recorder.journal("observation", observation.t_arrival, observation)
            self.recorder.observation(observation, result)

    def close(self) -> None:
        if self.background:
            self.tracker.close()

    def _collect(self) -> None:
        if self.failed:
            return
        try:
            finished = self.tracker.poll()
        except (TrackerFailed, OSError) as exc:
            self._failure(exc)
            return
        if finished is None:
            return
        observation = self.filter_observation(finished.observation, finished.frame)
        self.recorder.timing("tracker", finished.compute_s)
        self.pending.append(observation)
        self.latest = observation

    def _failure(self, error: Exception) -> None:
        self.failed = True
        self.on_event(Fault(self.clock.now(), "scenarios.tracker", "TRACKER_FAILED", str(error),
                            reaction="quick stop of every axis"))
