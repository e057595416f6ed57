"""The project's master against a CiA 402 drive it did not write (tests/drivers/peers/cia402_e35.py on
canopen's example EDS e35.eds), configured only through a scenario's [drives] table. Wall clock:
the peer's heartbeats come from its own clock, as a real drive's do."""
from __future__ import annotations

import importlib.util
import time
from pathlib import Path

import pytest

from needle.config import loads_toml
from needle.drivers.can import StageBus, WallClock
from needle.drivers.can import cia402 as ds
from needle.drivers.can.errors import DriveError, MotionRefused
from needle.types import AXES
from needle.scenarios.schema import Scenario
from needle.drivers.stages.canopen import stage_bus_config


def _load_peer():
    """The peer drive, by path (the tests folder is not a package; pytest runs with importlib)."""
    spec = importlib.util.spec_from_file_location("cia402_e35", Path(__file__).parent / "peers" / "cia402_e35.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


peer = _load_peer()
EDS, E35Rack = peer.EDS, peer.E35Rack
CYCLE = 0.02
NODES = {"needle": 21, "probe_x": 22, "probe_y": 23, "probe_z": 24}
CPM = 2.0e5          # counts per metre of the e35 axes (not the project's default 1e6)


def scenario_text(channel: str, extra: str = "", configure_pdos: bool = True) -> str:
    text = f"""
[drives]
transport = "canopen"
interface = "virtual"
channel = "{channel}"
mocks = []
configure_pdos = {str(configure_pdos).lower()}
"""
    for name, node in NODES.items():
        text += f"""
[drives.axes.{name}]
node_id = {node}
eds = "{EDS}"
counts_per_metre = {CPM}
invert = {"true" if name == "probe_y" else "false"}
homing_method = 35
following_error_window = 0.001
following_error_timeout = 0.04
"""
    return text + extra


def master_config(channel: str, **kwargs):
    scenario = loads_toml(scenario_text(channel, **kwargs), Scenario, source="e35 test scenario")
    config = stage_bus_config(scenario.drives, CYCLE, scenario.control.limits, simulated=False)
    # the wall clock on a shared 2-core CI machine: generous supervision so load is not a fault
    return config.model_copy(update={"heartbeat_period": 0.05, "heartbeat_timeout": 0.5,
                                     "max_missed_cycles": 25, "sdo_timeout": 1.0})


@pytest.fixture
def e35(channel):
    made = []

    def make(**kwargs):
        rack = E35Rack(list(NODES.values()), interface="virtual", channel=channel).start()
        bus = StageBus(master_config(channel, **kwargs), WallClock())
        made.append((rack, bus))
        return rack, bus

    yield make
    for rack, bus in made:
        bus.close()
        rack.close()


def test_identity_and_layout_come_from_the_drive_and_its_eds(e35):
    rack, bus = e35()
    bus.start()
    identity = [e for e in bus.events if e.code == "DRIVE_IDENTITY"]
    assert len(identity) == 4
    data = identity[0].data
    assert data["vendor_id"] == 0xFF and data["device_type"] == 0x20192 and data["supported_modes"] == 197615
    # no SYNC counter echo and no velocity offset on this drive: neither is mapped
    assert data["tpdo"] == {"1": [ds.STATUSWORD, ds.POSITION_ACTUAL], "2": [ds.VELOCITY_ACTUAL,
                                                                          ds.FOLLOWING_ERROR_ACTUAL]}
    assert data["rpdo"] == {"1": [ds.CONTROLWORD, ds.TARGET_POSITION]}
    assert "freshness from TPDO arrival" in identity[0].message


def test_enable_and_csp_move(e35):
    rack, bus = e35()
    bus.start()
    bus.enable(timeout=3.0)
    assert all(axis.state == ds.OPERATION_ENABLED for axis in bus.axes.values())
    start = {name: axis.last_sample.position for name, axis in bus.axes.items()}
    speed = 0.005
    t0 = bus.clock.now()

    def move(samples):
        t = bus.clock.now() - t0 + CYCLE
        for name in AXES:
            bus.set_target(name, start[name] + speed * min(t, 0.5), speed if t < 0.5 else 0.0)

    bus.run_until(lambda: bus.clock.now() - t0 > 0.8, timeout=5.0, each_cycle=move)
    assert not bus.faults()
    for name, node in NODES.items():
        assert bus.axes[name].last_sample.position == pytest.approx(start[name] + 0.0025, abs=2 / CPM)
        counts = rack.drives[node].position
        expected = (start[name] + 0.0025) * CPM * (-1 if name == "probe_y" else 1)
        assert counts == pytest.approx(expected, abs=2)      # scaling and inversion reach the wire


def test_heartbeat_loss_is_a_fault_and_stops_every_axis(e35):
    rack, bus = e35()
    bus.start()
    bus.enable(timeout=3.0)
    rack.drives[NODES["probe_x"]].stop_heartbeat()
    assert bus.run_until(lambda: bus.faulted, timeout=3.0)
    fault = bus.faults()[0]
    assert fault.code == "HEARTBEAT_LOST" and "node 22" in fault.message
    with pytest.raises(MotionRefused):
        bus.set_target("needle", 0.0)
    bus.run_until(lambda: False, timeout=0.3)
    assert all(rack.drives[n].state != "operation enabled" for n in NODES.values())


def test_emcy_fault_and_reset(e35):
    rack, bus = e35()
    bus.start()
    bus.enable(timeout=3.0)
    drive = rack.drives[NODES["needle"]]
    drive.overheat()
    assert bus.run_until(lambda: bus.faulted, timeout=3.0)
    emcy = [f for f in bus.faults() if f.code == "EMCY"][0]
    assert emcy.data["emcy_code"] == 0x4310 and emcy.data["error_register"] & 0x01
    assert bus.run_until(lambda: bus.axes["needle"].state == ds.FAULT, timeout=3.0)
    assert drive.node.sdo[0x1001].raw & 0x01 and drive.node.sdo[0x603F].raw == 0x4310
    drive.overheat(False)
    bus.reset_faults()
    bus.enable(timeout=3.0)
    assert bus.axes["needle"].state == ds.OPERATION_ENABLED and not bus.faulted
    assert drive.node.sdo[0x1001].raw == 0 and drive.emcy_sent[-1] == (0, 0)


def test_following_error_on_the_third_party_drive(e35):
    rack, bus = e35()
    bus.start()
    bus.enable(timeout=3.0)
    rack.drives[NODES["needle"]].jam()
    start = bus.axes["needle"].last_sample.position
    bus.run_until(lambda: bus.faulted, timeout=3.0,
                  each_cycle=lambda s: None if bus.faulted else bus.set_target("needle", start + 0.003))
    assert any(f.code == "EMCY" and f.data["emcy_code"] == 0x8611 for f in bus.faults())


def test_close_leaves_the_drives_switch_on_disabled_then_pre_operational(e35):
    rack, bus = e35()
    bus.start()
    bus.enable(timeout=3.0)
    bus.close()
    time.sleep(0.2)
    for node in NODES.values():
        drive = rack.drives[node]
        assert drive.state == "switch on disabled"
        assert drive.node.nmt.state == "PRE-OPERATIONAL"
    assert any(e.code == "PARKED" for e in bus.events)


def test_eds_layout_without_target_position_is_one_line_error(e35):
    # e35's own RPDO1 maps target velocity + controlword: no target position
    rack, bus = e35(configure_pdos=False)
    with pytest.raises(DriveError) as error:
        bus.start()
    message = str(error.value)
    assert "\n" not in message and "0x607A (target position)" in message and "configure_pdos = true" in message


def test_master_refuses_a_drive_that_is_not_cia402(e35):
    rack, bus = e35()
    drive = rack.drives[NODES["needle"]]
    drive._store(0x1000, 0x20191)
    with pytest.raises(DriveError, match="not a CiA 402 drive"):
        bus.start()


def test_the_world_follows_drives_that_are_not_mocks(channel):
    from needle.drivers.sim.world import World
    from needle.drivers.stages.canopen import CanStages

    rack = E35Rack(list(NODES.values()), start_counts=[int(0.02 * CPM), 0, 0, 0], interface="virtual",
                   channel=channel).start()
    world = World(seed=1)
    stages = CanStages(world, WallClock(), master_config(channel), mocks=())
    try:
        stages.start()
        samples = stages.cycle()
        bus = stages.bus
        t0 = bus.clock.now()
        bus.run_until(lambda: bus.clock.now() - t0 > 0.4, timeout=3.0,
                      each_cycle=lambda s: bus.set_target("needle", 0.02 + 0.002 * min(bus.clock.now() - t0, 0.2)))
        samples = stages.cycle()
        assert world.axes["needle"].position == pytest.approx(samples["needle"].position)
        assert world.axes["needle"].position == pytest.approx(0.0204, abs=2 / CPM)
        world.step(0.1)                      # the world does not move a drive's axis by itself
        assert world.axes["needle"].position == pytest.approx(samples["needle"].position)
        with pytest.raises(DriveError, match="over CANopen"):
            world.axes["probe_x"].command(0.01)
    finally:
        stages.close()
        rack.close()


def test_master_refuses_a_drive_without_the_configured_mode(e35):
    rack, bus = e35()
    rack.drives[NODES["probe_z"]]._store(0x6502, 0x21)        # PP and homing only, no CSP
    with pytest.raises(DriveError, match=r"node 24.*does not support CSP \(0x6502 = 0x21\)"):
        bus.start()


def test_master_checks_the_expected_identity(channel):
    rack = E35Rack(list(NODES.values()), interface="virtual", channel=channel).start()
    extra = "vendor_id = 0x29C\n"       # the last axis table in the text is probe_z's
    bus = StageBus(master_config(channel, extra=extra), WallClock())
    try:
        with pytest.raises(DriveError, match=r"vendor_id is 0xFF, the configuration expects 0x29C"):
            bus.start()
    finally:
        bus.close()
        rack.close()


def test_e35_drives_in_their_own_process_over_udp_multicast(multicast_bus):
    """The peer as a separate program (as the dry run starts it), the master in this process."""
    import subprocess
    import sys

    command = [sys.executable, str(Path(__file__).parent / "peers" / "cia402_e35.py"), "--interface", "udp_multicast",
               "--channel", multicast_bus.channel, "--port", str(multicast_bus.port),
               "--nodes", *map(str, NODES.values())]
    peers = subprocess.Popen(command, stdout=subprocess.PIPE, text=True)
    bus = None
    try:
        assert "e35 drives" in peers.stdout.readline()
        text = scenario_text("unused").replace('interface = "virtual"', 'interface = "udp_multicast"')
        scenario = loads_toml(text, Scenario, source="e35 multicast scenario")
        config = stage_bus_config(scenario.drives, CYCLE, scenario.control.limits, simulated=False)
        config = config.model_copy(update={"bus": multicast_bus, "heartbeat_timeout": 0.5, "max_missed_cycles": 25,
                                           "sdo_timeout": 1.0})
        bus = StageBus(config, WallClock())
        bus.start()
        bus.enable(timeout=3.0)
        start = bus.axes["needle"].last_sample.position
        bus.run_until(lambda: False, timeout=0.5,
                      each_cycle=lambda s: bus.set_target("needle", start + 0.001))
        assert bus.axes["needle"].last_sample.position == pytest.approx(start + 0.001, abs=2 / CPM)
        assert not bus.faults()
    finally:
        if bus is not None:
            bus.close()
        peers.terminate()
        peers.wait(timeout=5)


def test_a_csp_drive_on_its_own_clock_catches_up_after_an_early_sync(channel):
    """Why the master sends each SYNC at its deadline: the e35 interpolates each setpoint over the
    communication period by its own clock, so a SYNC that comes early starts the next segment with
    part of the last still to go, and the axis then moves faster than the setpoints do."""
    rack = E35Rack([31], interface="virtual", channel=channel).start()
    drive = rack.drives[31]
    clock = [100.0]                               # the SYNCs' arrival stamps, as the bus gives them
    period, step = 0.02, 100                      # counts per SYNC: 5 mm/s at 2e5 counts/m
    try:
        drive._store(0x60C2, 20, 1)
        drive._store(0x60C2, -3, 2)
        drive._store(0x6060, 8)                   # CSP
        drive.node.nmt.state = "OPERATIONAL"

        def sync(interval: float, controlword: int = 0x0F, target: int | None = None) -> float:
            drive._store(0x6040, controlword)
            drive._store(0x607A, int(drive.position) if target is None else target)
            clock[0] += interval
            drive._on_sync(0x80, b"", clock[0])
            return drive.velocity * period / step     # speed over the setpoints' speed

        sync(period, 0x06)
        sync(period)
        assert drive.state == "operation enabled"
        target = int(drive.position)
        regular = [sync(period, target=(target := target + step)) for _ in range(6)]
        assert regular[2:] == pytest.approx([1.0] * 4)         # SYNCs at the period: the setpoints' speed
        early = [sync(interval, target=(target := target + step)) for interval in (period - 0.003, period, period)]
        assert early[0] == pytest.approx(1.0) and early[1] == pytest.approx(1.15)   # 3 ms early: 15 % faster
    finally:
        rack.close()
