"""How time passes in a closed-loop run: on a simulation clock or on the wall clock.

The runner (scenarios/run/runner.py) wires the world, scanner, tracker, estimator, controller,
stages and recorder together and runs the drive cycles; every decision that depends on which clock
drives the run is made by the one policy chosen when the run is set up (docs/ARCHITECTURE.md, Clocks):
- `SimClockPolicy`: the clock advances by exactly one drive cycle per cycle and the world by the
  same step, so a run is deterministic for a seed. The tracker runs inline and its latency is the
  scenario's modelled value; the CAN master waits for every TPDO of a SYNC.
- `RealtimeClockPolicy`: every cycle is paced on the monotonic wall clock, the world advances by
  the wall time that really passed, the tracker works beside the loop (its latency is measured),
  every missed cycle deadline is counted and a control step that takes too long is a fault.
"""
from __future__ import annotations

import gc
import time
from dataclasses import replace
from typing import Callable

from needle.drivers.can.clock import Clock, SimClock
from needle.types import Frame

# real time: a control step (estimate + MPC + checks) longer than this many frame periods faults
STEP_OVERRUN_PERIODS = 2.0

DeadlineRecord = Callable[[float, float], None]     # (slack s, run time s) of one cycle deadline


class ClockPolicy:
    """The clock-dependent half of a run. The runner asks it, never the scenario's clock mode."""

    clock: Clock
    simulated: bool             # the CAN master waits for each SYNC's TPDOs (drivers/stages/canopen.py)
    background_tracker: bool    # the tracker runs beside the loop; each drive cycle collects what it finished
    acquire_slot: int           # which drive cycle of the frame period acquires the image
    plan_slot: int              # which one plans the next frame period

    def hold_collector(self) -> None:
        """Before the loop: keep the garbage collector from pausing it (released by `release_collector`)."""

    def release_collector(self) -> None:
        """After the loop: undo `hold_collector`."""

    def start_schedule(self, cycle_index: int, dt: float) -> None:
        """The loop starts after drive cycle `cycle_index - 1`: cycle deadlines count from here, not
        from the start-up (drives, tracker warm-up)."""

    def sync_due(self, cycle_index: int, dt: float) -> float:
        """When the coming cycle's SYNC goes out."""
        return self.clock.now()

    def wait_for_cycle(self, cycle_index: int, dt: float, record: DeadlineRecord) -> float:
        """Wait until drive cycle `cycle_index` is due (its setpoints are ready); the seconds slept."""
        return 0.0

    def pass_cycle(self, dt: float, step: Callable[[float], None]) -> None:
        """One drive cycle of `dt` has gone by: `step(seconds)` moves the world (and the stages with it)."""
        raise NotImplementedError

    def stamp(self, frame: Frame) -> Frame:
        """The frame as acquired, stamped on the run clock where the source's own stamp is not."""
        return frame

    def overran(self, compute_s: float) -> bool:
        """Whether a control step that took `compute_s` (measured) overran its period."""
        return False


class SimClockPolicy(ClockPolicy):
    """A simulation clock: both the image and the plan come after the frame period's last cycle."""

    simulated = True
    background_tracker = False

    def __init__(self, cycles_per_frame: int, clock: SimClock | None = None):
        self.clock = clock if clock is not None else SimClock()
        self.acquire_slot = cycles_per_frame - 1
        self.plan_slot = cycles_per_frame - 1

    def pass_cycle(self, dt: float, step: Callable[[float], None]) -> None:
        step(dt)
        self.clock.advance(dt)


class RealtimeClockPolicy(ClockPolicy):
    """The monotonic wall clock. The frame's work is spread over the period's first two drive cycles
    (the image in the first, the plan in the second), so that no one cycle carries all of it."""

    simulated = False
    background_tracker = True

    def __init__(self, clock: Clock, cycles_per_frame: int, frame_period: float, restamp_frames: bool,
                 sleep: Callable[[float], None] = time.sleep):
        self.clock = clock
        self.acquire_slot = 0
        self.plan_slot = min(1, cycles_per_frame - 1)
        self._frame_period = frame_period
        self._restamp = restamp_frames
        self._sleep = sleep
        self._cycle_origin = 0.0        # when cycle 0 was due (set as the loop starts)
        self._world_synced = 0.0        # run-clock time the world was last stepped to

    def hold_collector(self) -> None:
        # what was built (world, tracker process, configs) lives for the whole run: keep it out of the
        # collector's full passes, which are long, and collect now, before the drives' heartbeats are
        # supervised (a long pass holds the interpreter lock the CAN receive thread needs)
        gc.collect()
        gc.freeze()

    def release_collector(self) -> None:
        gc.unfreeze()

    def start_schedule(self, cycle_index: int, dt: float) -> None:
        self._cycle_origin = self.clock.now() - (cycle_index - 1) * dt   # the first one due in one cycle
        self._world_synced = self.clock.now()

    def sync_due(self, cycle_index: int, dt: float) -> float:
        """At the cycle's deadline (now, if that has passed)."""
        return max(self.clock.now(), self._cycle_origin + cycle_index * dt)

    def wait_for_cycle(self, cycle_index: int, dt: float, record: DeadlineRecord) -> float:
        """Sleep until the cycle's deadline, so that its SYNC goes out then and the cycle's other work
        (frame, plan) follows it: sent after that work, SYNCs come late by a varying amount, and a CSP
        drive that interpolates over the communication period on its own clock catches up after every
        early one, faster than the setpoints move. A late cycle is recorded, and the schedule moves
        with it, so that the next SYNC still comes a full period after this one: never a run of early
        SYNCs to catch up."""
        deadline = self._cycle_origin + cycle_index * dt
        now = self.clock.now()
        remaining = deadline - now
        record(remaining, now)
        slept = 0.0
        if remaining > 0:
            started = time.perf_counter()
            self._sleep(remaining)
            slept = time.perf_counter() - started
        self._cycle_origin += max(0.0, self.clock.now() - deadline)
        return slept

    def pass_cycle(self, dt: float, step: Callable[[float], None]) -> None:
        # the bench moves in real time: the world advances by the wall time that really passed
        now = self.clock.now()
        step(max(0.0, now - self._world_synced))
        self._world_synced = now

    def stamp(self, frame: Frame) -> Frame:
        # the simulated scanner's own stamp is the world's time, which only matches the wall clock
        # while no cycle overruns
        return replace(frame, t_acquired=self.clock.now()) if self._restamp else frame

    def overran(self, compute_s: float) -> bool:
        return compute_s > STEP_OVERRUN_PERIODS * self._frame_period
