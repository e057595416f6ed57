"""Each injectable mock-drive fault produces the documented reaction: the fault is logged as a
needle.events.Fault, every axis is quick-stopped, and no motion command is accepted until reset."""
from __future__ import annotations

import pytest

from needle.drivers.can import MotionRefused, WallClock
from needle.drivers.can import cia402 as ds
from needle.drivers.mock import MockFault
from needle.types import AXES, AxisStatus
from needle.events import Fault

V = 0.01


def moving(t0):
    return lambda t: {name: (V * (t - t0), V) for name in AXES}


def run_to_stop(b, max_cycles=150):
    """Keep commanding motion (refused once faulted) until every axis is stopped."""
    t0 = b.clock.now()
    for _ in range(max_cycles):
        if not b.bus.faulted:
            for name in AXES:
                b.bus.set_target(name, V * (b.clock.now() - t0) + b.bus.axes[name].last_sample.position, V)
        b.bus.cycle()
        b.clock.advance(b.config.cycle_period)
        if b.bus.faulted and b.bus.all_stopped():
            return True
    return False


EXPECTED = {
    MockFault.OVER_CURRENT: ("EMCY", ds.EMCY_CONTINUOUS_OVER_CURRENT),
    MockFault.FOLLOWING_ERROR: ("EMCY", ds.EMCY_FOLLOWING_ERROR),
    MockFault.LIMIT_SWITCH: ("EMCY", ds.EMCY_REFERENCE_LIMIT),
    MockFault.HEARTBEAT_STOP: ("HEARTBEAT_LOST", None),
    MockFault.FROZEN_ENCODER: ("ENCODER_FROZEN", None),
    MockFault.DROP_TPDO: ("PDO_TIMEOUT", None),
}


@pytest.mark.parametrize("kind", list(EXPECTED), ids=lambda k: k.value)
def test_fault_stops_every_axis_until_reset(bench, kind):
    b = bench(pdo_wait=0.1)
    b.bus.enable()
    b.step(20, moving(b.clock.now()))
    assert not b.bus.faults()
    b.rig.drives["probe_x"].inject(kind, cycles=6)
    assert run_to_stop(b), [(e.code, e.message) for e in b.bus.events]

    faults = b.bus.faults()
    code, emcy = EXPECTED[kind]
    first = faults[0]
    assert isinstance(first, Fault)
    assert (first.code, first.source) == (code, "drivers.can.probe_x")
    assert first.reaction == "quick stop of every axis"
    if emcy is not None:
        assert first.data["emcy_code"] == emcy
    for name, axis in b.bus.axes.items():
        assert axis.is_stopped(), name
        assert b.rig.drives[name].state in (ds.QUICK_STOP_ACTIVE, ds.FAULT)
        assert axis.last_sample.status & AxisStatus.QUICK_STOP
        with pytest.raises(MotionRefused):
            b.bus.set_target(name, 0.0)
    with pytest.raises(MotionRefused):
        b.bus.enable()

    # nothing moves while latched (beyond the position loop settling on the stop point)
    positions = {n: d.axis.position for n, d in b.rig.drives.items()}
    b.step(10)
    assert {n: d.axis.position for n, d in b.rig.drives.items()} == pytest.approx(positions, abs=1e-5)

    b.rig.drives["probe_x"].clear()
    b.step(6)   # let dropped/delayed traffic drain
    b.bus.reset_faults()
    b.bus.enable()
    start = b.bus.axes["probe_x"].last_sample.position
    b.step(20, lambda t: {"probe_x": (start + 0.001, 0.0)})
    assert not b.bus.faulted
    assert b.rig.drives["probe_x"].axis.position > start + 0.0005


def test_heartbeat_loss_detected_within_the_configured_timeout(bench):
    b = bench()
    b.bus.enable()
    b.step(10)
    b.rig.drives["needle"].inject(MockFault.HEARTBEAT_STOP)
    b.step(40)
    lost = [f for f in b.bus.faults() if f.code == "HEARTBEAT_LOST"]
    assert len(lost) == 1
    silence = lost[0].t - lost[0].data["last_beat"]
    # detected on the first cycle after the timeout expired (sim clock: exact)
    assert b.config.heartbeat_timeout < silence <= b.config.heartbeat_timeout + b.config.cycle_period + 1e-9
    assert all(a.is_stopped() for a in b.bus.axes.values())


def test_delayed_tpdos_give_stale_samples_stamped_with_their_sync_time(bench):
    b = bench(pdo_wait=0.15)
    b.bus.enable()
    b.step(5)
    b.rig.drives["probe_y"].inject(MockFault.DELAY_TPDO, cycles=2)
    times = []
    for _ in range(4):
        times.append(b.clock.now())
        samples = b.step(1)[-1]
        s = samples["probe_y"]
        times[-1] = (times[-1], s.t, bool(s.status & AxisStatus.STALE))
    (t0, s0, stale0), (t1, s1, stale1), (t2, s2, stale2), (t3, s3, stale3) = times
    assert stale0 and stale1 and not stale2 and not stale3
    assert s1 == t0            # the late pair of the first delayed SYNC, with that SYNC's time
    assert s2 == t2 and s3 == t3
    assert not b.bus.faults()  # fewer than max_missed_cycles


def test_dropped_rpdos_keep_the_old_setpoint(bench):
    b = bench()
    b.bus.enable()
    b.rig.drives["needle"].inject(MockFault.DROP_RPDO, cycles=5)
    b.step(5, lambda t: {"needle": (0.0005, 0.0)})
    assert b.rig.drives["needle"].axis.state.setpoint == pytest.approx(0.0, abs=1e-9)
    b.step(30, lambda t: {"needle": (0.0005, 0.0)})
    assert b.rig.drives["needle"].axis.position == pytest.approx(0.0005, abs=5e-6)


def test_wall_clock_emcy_quick_stops_every_axis(bench):
    b = bench(clock=WallClock(), simulated=False)
    b.bus.enable(timeout=2.0)
    t0 = b.clock.now()
    b.bus.run_until(lambda: b.clock.now() - t0 > 0.15, 1.0,
                    each_cycle=lambda s: [b.bus.set_target(n, V * (b.clock.now() - t0), V) for n in AXES])
    b.rig.drives["probe_z"].inject(MockFault.OVER_CURRENT)
    assert b.bus.run_until(lambda: b.bus.faulted and b.bus.all_stopped(), 2.0)
    assert b.bus.faults()[0].data["emcy_code"] == ds.EMCY_CONTINUOUS_OVER_CURRENT
    with pytest.raises(MotionRefused):
        b.bus.set_target("needle", 0.0)


def test_wall_clock_heartbeat_loss_is_caught_by_the_watchdog_thread(bench):
    b = bench(clock=WallClock(), simulated=False)
    b.bus.enable(timeout=2.0)
    b.rig.drives["needle"].inject(MockFault.HEARTBEAT_STOP)
    assert b.bus.run_until(lambda: b.bus.faulted and b.bus.all_stopped(), 3.0)
    lost = [f for f in b.bus.faults() if f.code == "HEARTBEAT_LOST"]
    assert lost and lost[0].t - lost[0].data["last_beat"] > b.config.heartbeat_timeout
