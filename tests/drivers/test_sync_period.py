"""The master's SYNC period in a real-time run: each SYNC goes out at its cycle deadline, whatever the
frame's work (rendering, tracker hand-off, estimate, MPC) takes that cycle, and never sooner than one
period after the previous SYNC, even after a cycle that came late.

A CSP drive that interpolates over the communication period on its own clock starts the next
segment when a SYNC comes early and catches up the rest of the last one faster than the setpoints
move (tests/drivers/test_third_party_drive.py shows it on the e35 drive; the four-e35 dry run
measured 21.2 mm/s on a 20 mm/s axis commanded at 19.6 mm/s). A SYNC sent after a varying amount of
work is late by that amount, and the one after it early; so is a SYNC that catches up on a schedule
after a late cycle.

The run's clock and its sleeps run on one virtual timeline here, and the frame's work advances it by
a set amount, so the SYNC times are exact, not measured.
"""
from __future__ import annotations

import time
from types import SimpleNamespace

import numpy as np
import pytest

from needle.scenarios.run import runner as runner_module
from needle.scenarios.run.runner import ClosedLoopRun
from needle.scenarios.schema import load_scenario


class VirtualTime:
    """A wall clock that moves only when the runner sleeps or the test says work took time."""

    is_simulated = False

    def __init__(self):
        self.t = 0.0

    def now(self) -> float:
        return self.t

    def sleep(self, seconds: float) -> None:
        self.t += max(seconds, 0.0)


def _run_with_work(tmp_path, monkeypatch, work_s):
    """A short real-time run of the default scenario in which the k-th frame's planning takes
    work_s(k) virtual seconds. Returns the closed loop's SYNC times, the drive cycle and the metrics."""
    clock = VirtualTime()
    monkeypatch.setattr(runner_module, "WallClock", lambda origin=0.0: clock)
    monkeypatch.setattr(runner_module, "time", SimpleNamespace(sleep=clock.sleep, perf_counter=time.perf_counter,
                                                               monotonic=time.monotonic))
    scenario = load_scenario(None)
    # only what the default scenario sets, so that nothing the runner fills reads as set by the user
    scenario = scenario.model_validate({**scenario.model_dump(mode="python", exclude_unset=True),
                                        "tracker": {"kind": "simulated"},
                                        "clock": {"mode": "realtime", "cycles_per_frame": 2, "duration": 1.5},
                                        "injections": [], "output": {"video": False}})
    out = tmp_path / "run"
    out.mkdir()
    run = ClosedLoopRun(scenario, out)
    assert run.clock is clock and scenario.drives.transport == "direct"
    syncs: list[float] = []
    send = run.stages.cycle

    def cycle():
        syncs.append(clock.now())
        return send()

    run.stages.cycle = cycle
    plan = run._plan
    planned: list[float] = []

    def timed_plan(*args, **kwargs):
        clock.t += work_s(len(planned))
        planned.append(clock.now())
        return plan(*args, **kwargs)

    run._plan = timed_plan
    result = run.run()
    dt = scenario.drive_cycle
    assert len(planned) > 10
    # the closed loop's cycles: from the first one after the start-up plan to the last before closing
    start = next(i for i, t in enumerate(syncs) if t > planned[0])
    loop = np.asarray(syncs[start:start + int(0.8 * scenario.clock.duration / dt)])
    assert len(loop) > 20
    return loop, dt, result.metrics


def test_each_sync_goes_out_at_its_deadline_whatever_the_frame_work_takes(tmp_path, monkeypatch):
    loop, dt, metrics = _run_with_work(tmp_path, monkeypatch, lambda k: (0.002, 0.009)[k % 2])
    intervals = np.diff(loop)
    assert intervals == pytest.approx(np.full(len(intervals), dt), abs=1e-9), \
        f"SYNC intervals {np.round(intervals * 1e3, 3).tolist()} ms, period {dt * 1e3:.3f} ms"
    assert metrics["deadline_misses"].get("drive_cycle", 0) == 0


def test_a_late_cycle_is_not_followed_by_early_syncs(tmp_path, monkeypatch):
    overrun = 0.025                      # one frame's planning takes longer than a drive cycle
    loop, dt, metrics = _run_with_work(tmp_path, monkeypatch, lambda k: overrun if k == 8 else 0.002)
    intervals = np.diff(loop)
    late = intervals > dt + 1e-9
    assert late.sum() == 1, f"SYNC intervals {np.round(intervals * 1e3, 3).tolist()} ms"
    assert intervals[late][0] == pytest.approx(overrun, abs=1e-9)      # the SYNC after the overrun
    assert intervals[~late] == pytest.approx(np.full(int((~late).sum()), dt), abs=1e-9)   # none early
    assert metrics["deadline_misses"]["drive_cycle"] == 1
