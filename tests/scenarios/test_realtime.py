"""Real-time runs: the tracker off the control thread (thread or process) loses no observation, the
dry run over CANopen to a mock drive process completes and reports its deadlines, bad set-ups are refused."""
from __future__ import annotations

import json
import time
from dataclasses import dataclass

import numpy as np
import pytest

from needle.cli import main
from needle.drivers.can import WallClock
from needle.types import Frame, TipObservation
from needle.errors import ConfigError, UserError
from needle.geometry import ImageGeometry
from needle.perception.backends.background import BackgroundTracker, TrackerProcess
from needle.scenarios.schema import TrackerSection, load_scenario
from scenario_builder import multicast_drives, short_scenario



@dataclass(frozen=True)
class FakeFrame:
    t_acquired: float
    index: int


class EchoTracker:
    name = "echo"

    def init(self, frame, box):
        pass

    def recentre(self, box):
        pass

    def observe(self, frame):
        return TipObservation(t_acquired=frame.t_acquired, box=(float(frame.index), 0.0, 4.0, 4.0),
                              confidence=1.0, latency=0.0)


def _wait_done(tracker, timeout=5.0):
    deadline = time.monotonic() + timeout
    while tracker.busy() and time.monotonic() < deadline:
        time.sleep(0.001)


def test_an_observation_finished_before_the_next_submit_is_not_lost():
    clock = WallClock()
    tracker = BackgroundTracker(EchoTracker(), clock)
    try:
        assert tracker.submit(FakeFrame(clock.now(), 1))
        _wait_done(tracker)
        assert tracker.submit(FakeFrame(clock.now(), 2))    # frame 1 finished but was not polled yet
        first = tracker.poll()
        assert first is not None and first.frame.index == 1 and first.observation.box[0] == 1.0
        _wait_done(tracker)
        second = tracker.poll()
        assert second is not None and second.frame.index == 2
        assert tracker.poll() is None and tracker.skipped == 0
    finally:
        tracker.close()


def test_tracker_process_tracks_frames_and_refuses_a_missing_checkpoint(tmp_path):
    with pytest.raises(UserError, match="not found"):
        TrackerProcess(TrackerSection(kind="mambaxctrack", checkpoint=tmp_path / "none.pt"), WallClock())
    clock = WallClock()
    tracker = TrackerProcess(TrackerSection(kind="ncc"), clock)
    try:
        assert tracker.name == "ncc"
        rng = np.random.default_rng(0)
        image = (rng.random((120, 160)) * 60).astype(np.uint8)
        image[50:56, 70:76] = 255
        geometry = ImageGeometry(160, 120, 1e-4, 1e-4)
        frame = Frame(image=image, t_acquired=clock.now(), geometry=geometry, index=0)
        tracker.init(frame, (68.0, 48.0, 10.0, 10.0))
        shifted = np.roll(image, 3, axis=1)
        assert tracker.submit(Frame(image=shifted, t_acquired=clock.now(), geometry=geometry, index=1))
        _wait_done(tracker, timeout=30.0)
        finished = tracker.poll()
        assert finished is not None and finished.compute_s > 0 and finished.observation.latency > 0
        assert finished.observation.box[0] == pytest.approx(71.0, abs=1.5)
    finally:
        tracker.close()


def test_realtime_dry_run_over_canopen_to_a_mock_drive_process(tmp_path, multicast_bus):
    text = short_scenario("realtime-short", tracker="ncc", video=None,
                          clock={"mode": "realtime", "cycles_per_frame": 2},
                          drives=multicast_drives(multicast_bus, mock_process=True))
    path = tmp_path / "realtime.toml"
    path.write_text(text)
    out = tmp_path / "run"
    status = main(["run", str(path), "--out", str(out), "--json", "--no-video"])
    metrics = json.loads((out / "metrics.json").read_text())
    # a run that ends without reaching its target (cut by its duration, or stopped) exits non-zero
    assert status == (0 if metrics["target_reached"] else 1)
    assert (metrics["clock"], metrics["transport"], metrics["tracker"]) == ("realtime", "canopen", "ncc")
    assert metrics["frames"] > 20           # start-up (SDO set-up of 4 drives, two processes) takes seconds when busy
    # observations came back from the tracker process, stamped with their measured latency
    assert metrics["compute_s"]["tracker"]["count"] > 10
    lateness = metrics["deadline_lateness_s"]["drive_cycle"]
    assert lateness["count"] > 20
    # the miss count and the lateness figures agree: a cycle is missed exactly when it came late
    misses, listed = metrics["deadline_misses"]["drive_cycle"], metrics["deadline_missed_at_s"].get("drive_cycle", [])
    assert (misses == 0) == (lateness["max"] == 0.0), (misses, lateness)
    assert len(listed) == min(misses, 20) and all(0 <= t <= metrics["duration_s"] + 1 for t in listed)
    # on a busy machine the real-time loop may fall behind: then a fault stopped it, and says so
    if metrics["end_reason"].startswith("stopped"):
        assert metrics["faults"] and all(f["reaction"] for f in metrics["faults"])
    else:
        assert metrics["end_reason"] in ("duration", "target reached")
    assert (out / "log.mcap").stat().st_size > 0 and (out / "report.png").stat().st_size > 0


def test_mock_process_needs_a_cross_process_bus_and_the_wall_clock(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text('[clock]\nmode = "realtime"\n[drives]\ntransport = "canopen"\nmock_process = true\n')
    with pytest.raises(ConfigError, match="udp_multicast"):
        load_scenario(path)
    path.write_text('[drives]\ntransport = "canopen"\ninterface = "udp_multicast"\nmock_process = true\n')
    with pytest.raises(ConfigError, match="realtime"):
        load_scenario(path)


def test_timer_bench_reports_each_rate(capsys):
    assert main(["bench", "timer", "--quick", "--json"]) == 0
    figures = json.loads(capsys.readouterr().out)
    assert set(figures) == {"30 Hz", "60 Hz", "90 Hz"}
    assert [figures[f"{hz} Hz"]["cycles"] for hz in (30, 60, 90)] == [60, 120, 180]     # 2 s each


def test_timer_bench_measures_the_lateness_of_each_wake_up(monkeypatch):
    """On a fake clock whose sleeps overshoot by known amounts (1 ms, and 50 ms once): the figures are
    those amounts, and the one wake-up later than a period is counted."""
    from needle.scenarios.run import timer_benchmark as bench

    clock = {"now": 100.0, "sleeps": 0}

    def sleep(seconds):
        clock["sleeps"] += 1
        clock["now"] += seconds + (0.050 if clock["sleeps"] == 7 else 0.001)

    monkeypatch.setattr(bench.time, "monotonic", lambda: clock["now"])
    monkeypatch.setattr(bench.time, "sleep", sleep)
    figures = bench.wakeup_lateness(30.0, 1.0)
    assert figures["cycles"] == 30
    assert figures["median_ms"] == pytest.approx(1.0) and figures["max_ms"] == pytest.approx(50.0)
    # 50 ms > 33.3 ms; the cycle after it is due before that wake-up and comes 16.7 ms late: not a period
    assert figures["late_by_a_period"] == 1


def test_a_tracker_process_that_dies_stops_the_run_with_a_fault(tmp_path):
    from needle.scenarios.run.runner import ClosedLoopRun

    scenario = load_scenario(None).model_copy(deep=True)
    # only what the default scenario sets, so that nothing the runner fills reads as set by the user
    scenario = scenario.model_validate({**scenario.model_dump(mode="python", exclude_unset=True),
                                        "tracker": {"kind": "ncc"},
                                        "clock": {"mode": "realtime", "cycles_per_frame": 1, "duration": 15.0},
                                        "injections": [], "output": {"video": False}})
    out = tmp_path / "run"
    out.mkdir()
    killed = []

    def progress(state):
        if state["t"] > 2.0 and not killed:
            run.feed.tracker._child.process.kill()
            killed.append(state["t"])

    run = ClosedLoopRun(scenario, out, progress=progress)
    result = run.run()
    assert killed and result.end_reason.startswith("stopped")
    failed = [f for f in result.metrics["faults"] if f["code"] == "TRACKER_FAILED"]
    assert failed and "ended" in failed[0]["message"] and failed[0]["t"] < killed[0] + 1.0
