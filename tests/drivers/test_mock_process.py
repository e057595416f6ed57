"""Mock drives in their own process over udp_multicast: the master drives them on the wall clock, the
world follows their axes through shared memory, injected faults reach the master, bad set-ups are refused."""
from __future__ import annotations

import time

import pytest

from needle.drivers.can import BusConfig, StageBus, StageBusConfig, WallClock
from needle.drivers.can.errors import DriveError
from needle.drivers.mock.process import MockRigProcess
from needle.drivers.sim.world import World

def test_master_drives_mock_drive_process_and_world_follows(multicast_bus):
    world = World(seed=3)
    config = StageBusConfig(bus=multicast_bus)
    rig = MockRigProcess(config.bus, world.axes, config.axes)
    world.axes.update(rig.mirrors)
    rig.start()
    clock = WallClock()
    bus = StageBus(config, clock)
    try:
        bus.start()
        bus.enable()
        start = world.axes["needle"].position
        t0 = clock.now()
        samples = None
        while clock.now() - t0 < 1.0:
            t = clock.now() - t0
            bus.set_target("needle", start + 0.005 * t, 0.005)
            samples = bus.cycle()
            time.sleep(config.cycle_period)
        moved = world.axes["needle"].position - start
        assert 0.003 < moved < 0.0065, f"the needle axis moved {moved * 1e3:.2f} mm in 1 s at 5 mm/s"
        assert samples["needle"].position == pytest.approx(world.axes["needle"].position, abs=5e-4)
        world.step(0.1)                     # the world reads the drives' axes; it does not step them itself
        assert world.axes["needle"].position - start == pytest.approx(moved, abs=1e-3)
        with pytest.raises(DriveError, match="over CANopen"):
            world.axes["needle"].command(0.0)

        rig.drives["probe_x"].inject("heartbeat_stop")
        # wait for the heartbeat fault itself: on a loaded machine another fault (a late TPDO) may come
        # first, and the watchdog must still report the silent drive after it
        deadline = time.monotonic() + 3.0
        while not any(f.code == "HEARTBEAT_LOST" for f in bus.faults()) and time.monotonic() < deadline:
            bus.cycle()
            time.sleep(config.cycle_period)
        assert bus.faulted
        lost = [f for f in bus.faults() if f.code == "HEARTBEAT_LOST"]
        assert lost, f"no HEARTBEAT_LOST within 3 s; faults: {[(f.code, f.message) for f in bus.faults()]}"
        assert "probe_x" in lost[0].message
    finally:
        bus.close()
        rig.close()


def test_mock_process_refuses_an_in_process_bus():
    world = World(seed=0)
    config = StageBusConfig(bus=BusConfig(interface="virtual", channel="x"))
    with pytest.raises(DriveError, match="crosses processes"):
        MockRigProcess(config.bus, world.axes, config.axes)


def test_mock_process_reports_a_bad_request(multicast_bus):
    world = World(seed=0)
    config = StageBusConfig(bus=multicast_bus)
    with MockRigProcess(config.bus, world.axes, config.axes) as rig:
        with pytest.raises(DriveError, match="inject"):
            rig.drives["needle"].inject("no_such_fault")


def test_a_late_mock_drive_latches_its_encoder_at_the_sync_edge():
    """A wall-clock mock that gets to a SYNC 5 ms late reports where the axis was when the SYNC went
    out (the master stamps the sample with that time), not where it is now."""
    from needle.drivers.can import cia402 as ds
    from needle.drivers.can.config import AxisConfig
    from needle.drivers.mock.drive import MAX_SYNC_AGE, MockDrive
    from needle.drivers.sim.axis import StageAxis

    axis = StageAxis("needle")
    axis.state.position, axis.state.velocity = 0.010, 0.002
    drive = MockDrive(AxisConfig(name="needle", node_id=1), axis, simulated=False)
    for age, expected in ((0.0, 0.010), (0.005, 0.010 - 0.002 * 0.005), (1.0, 0.010 - 0.002 * MAX_SYNC_AGE)):
        drive._sync_age = min(age, MAX_SYNC_AGE)
        drive._send_tpdos(1)
        assert drive.od.get(ds.POSITION_ACTUAL) == drive.config.to_counts(expected)
