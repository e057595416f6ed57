"""The run's clock policies on their own: how a drive cycle passes, when it is due, what counts as
late. The whole runs are tests/scenarios/test_realtime.py and tests/drivers/test_sync_period.py."""
from __future__ import annotations

import pytest

from needle.drivers.can import SimClock
from needle.scenarios.run.clock_policy import STEP_OVERRUN_PERIODS, RealtimeClockPolicy, SimClockPolicy

DT = 0.01


class VirtualTime:
    """A wall clock that moves only when the policy sleeps or the test says time passed."""

    is_simulated = False

    def __init__(self, t: float = 0.0):
        self.t = t

    def now(self) -> float:
        return self.t

    def sleep(self, seconds: float) -> None:
        self.t += max(seconds, 0.0)


def test_the_sim_clock_moves_the_world_and_the_clock_by_exactly_one_cycle():
    policy = SimClockPolicy(cycles_per_frame=3)
    steps = []
    for _ in range(4):
        policy.pass_cycle(DT, steps.append)
    assert steps == [DT] * 4 and policy.clock.now() == pytest.approx(4 * DT)
    assert (policy.acquire_slot, policy.plan_slot) == (2, 2)
    assert policy.simulated and not policy.background_tracker
    assert not policy.overran(1e3)            # a sim-clock step's compute time is not the run's time


def test_the_sim_clock_never_waits_and_the_sync_is_due_now():
    clock = SimClock(1.5)
    policy = SimClockPolicy(cycles_per_frame=1, clock=clock)
    deadlines = []
    assert policy.wait_for_cycle(7, DT, lambda slack, t: deadlines.append((slack, t))) == 0.0
    assert deadlines == [] and policy.sync_due(7, DT) == 1.5


def _realtime(clock: VirtualTime, cycles_per_frame: int = 3) -> RealtimeClockPolicy:
    return RealtimeClockPolicy(clock, cycles_per_frame, frame_period=3 * DT, restamp_frames=True, sleep=clock.sleep)


def test_real_time_sleeps_to_each_deadline_and_a_late_cycle_moves_the_schedule():
    clock = VirtualTime(5.0)
    policy = _realtime(clock)
    deadlines = []

    def record(slack, t):
        deadlines.append((round(slack, 9), round(t, 9)))

    policy.start_schedule(cycle_index=1, dt=DT)           # cycle 1 is due one cycle from now
    policy.wait_for_cycle(1, DT, record)
    assert clock.now() == pytest.approx(5.0 + DT)
    clock.t += 0.025                                      # the frame's work overruns the next deadline
    assert policy.sync_due(2, DT) == pytest.approx(clock.now())       # late: due now
    policy.wait_for_cycle(2, DT, record)
    assert clock.now() == pytest.approx(5.035)            # no sleep, and the lateness is recorded
    policy.wait_for_cycle(3, DT, record)
    # the schedule moved with the late cycle: the next one is a full period after it, not early
    assert clock.now() == pytest.approx(5.045)
    assert deadlines == [(DT, 5.0), (-0.015, 5.035), (DT, 5.035)]


def test_real_time_steps_the_world_by_the_wall_time_that_passed():
    clock = VirtualTime(2.0)
    policy = _realtime(clock)
    policy.start_schedule(cycle_index=1, dt=DT)
    steps = []
    clock.t += 0.004
    policy.pass_cycle(DT, steps.append)
    clock.t += 0.013
    policy.pass_cycle(DT, steps.append)
    assert steps == pytest.approx([0.004, 0.013]) and clock.now() == pytest.approx(2.017)   # the clock is not advanced


def test_real_time_spreads_the_frame_work_and_faults_a_long_control_step():
    policy = _realtime(VirtualTime(), cycles_per_frame=3)
    assert (policy.acquire_slot, policy.plan_slot) == (0, 1)
    assert _realtime(VirtualTime(), cycles_per_frame=1).plan_slot == 0
    assert not policy.simulated and policy.background_tracker
    limit = STEP_OVERRUN_PERIODS * 3 * DT
    assert not policy.overran(limit) and policy.overran(limit * 1.01)
