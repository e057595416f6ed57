"""The mock drive against a master written from plain canopen (RemoteNode, canopen's own BaseNode402):
each point where a CiA 301 / CiA 402 device must behave a certain way, one test each."""
from __future__ import annotations

import time

import can
import canopen
import pytest
from canopen.profiles.p402 import BaseNode402

from needle.drivers.can import cia402 as ds
from needle.drivers.can.config import DEFAULT_EDS, AxisConfig, BusConfig
from needle.drivers.mock import MockFault, MockRig
from needle.drivers.sim.axis import AxisState, StageAxis
from waiting import wait_for

NODE = 5



def _wait(condition, timeout=2.0):
    return wait_for(condition, timeout)

class PlainMaster:
    """A mock drive (sim clock: it advances at each SYNC) and a canopen master on one virtual bus."""

    def __init__(self, channel: str, four02: bool = False, axis: StageAxis | None = None):
        config = AxisConfig(name="needle", node_id=NODE)
        self.rig = MockRig(BusConfig(channel=channel), {"needle": axis or StageAxis("needle")}, [config]).start()
        self.drive = self.rig.drives["needle"]
        self.network = canopen.Network()
        self.network.connect(interface="virtual", channel=channel)
        self.node = (BaseNode402 if four02 else canopen.RemoteNode)(NODE, str(DEFAULT_EDS))
        self.node.sdo.RESPONSE_TIMEOUT = 1.0
        self.network.add_node(self.node)
        self.emcy = []
        self.node.emcy.add_callback(self.emcy.append)
        self.heartbeats = []
        self.node.nmt.add_heartbeat_callback(self.heartbeats.append)
        self.counter = 0

    def sync(self, n: int = 1) -> None:
        for _ in range(n):
            self.counter = self.counter % 240 + 1
            self.network.sync.transmit(self.counter)
            time.sleep(0.01)

    def state(self) -> str:
        return ds.state_from_statusword(self.node.sdo[ds.STATUSWORD].raw)

    def close(self) -> None:
        self.network.disconnect()
        self.rig.close()


@pytest.fixture
def plain(channel):
    made = []

    def make(**kwargs):
        m = PlainMaster(channel, **kwargs)
        made.append(m)
        return m

    yield make
    for m in made:
        m.close()




def test_sdo_controlword_runs_the_state_machine_in_pre_operational(plain):
    m = plain()
    assert m.node.nmt.state != "OPERATIONAL"
    assert m.state() == ds.SWITCH_ON_DISABLED         # 0x6041 is valid before any SYNC
    m.node.sdo[ds.CONTROLWORD].raw = ds.CW_SHUTDOWN
    assert m.state() == ds.READY_TO_SWITCH_ON
    m.node.sdo[ds.CONTROLWORD].raw = ds.CW_SWITCH_ON
    assert m.state() == ds.SWITCHED_ON


def test_position_actual_reads_the_encoder_before_any_sync(channel):
    axis = StageAxis("needle")
    axis.state = AxisState(position=0.02, setpoint=0.02)
    m = PlainMaster(channel, axis=axis)
    try:
        assert m.node.sdo[ds.POSITION_ACTUAL].raw == 20000         # 20 mm at 1e6 counts/m, PRE-OPERATIONAL
    finally:
        m.close()


def test_base_node_402_drives_the_mock_by_sdo(plain):
    m = plain(four02=True)
    m.node.state = "OPERATION ENABLED"        # canopen's own transition logic, statusword by SDO
    assert m.node.state == "OPERATION ENABLED"
    m.node.op_mode = "PROFILED POSITION"      # waits for 0x6061 to show it
    assert m.node.op_mode == "PROFILED POSITION"


def test_modes_display_mirrors_modes_of_operation(plain):
    m = plain()
    assert m.node.sdo[ds.MODES_DISPLAY].raw == m.node.sdo[ds.MODES_OF_OPERATION].raw == ds.CSP
    m.node.sdo[ds.MODES_OF_OPERATION].raw = ds.PROFILE_POSITION
    assert m.node.sdo[ds.MODES_DISPLAY].raw == ds.PROFILE_POSITION


def test_enable_operation_from_ready_to_switch_on(plain):
    m = plain()
    m.node.sdo[ds.CONTROLWORD].raw = ds.CW_SHUTDOWN
    m.node.sdo[ds.CONTROLWORD].raw = ds.CW_ENABLE_OPERATION     # 0x0F: transitions 3 and 4
    assert m.state() == ds.OPERATION_ENABLED


def test_tpdo_transmission_type_is_honoured(plain):
    m = plain()
    m.node.tpdo.read()
    m.node.tpdo[1].trans_type = 2
    m.node.tpdo[1].save()
    m.node.tpdo[2].trans_type = 0            # acyclic synchronous: only when the data changed
    m.node.tpdo[2].save()
    seen = {1: 0, 2: 0}
    m.node.tpdo[1].add_callback(lambda pdo: seen.__setitem__(1, seen[1] + 1))
    m.node.tpdo[2].add_callback(lambda pdo: seen.__setitem__(2, seen[2] + 1))
    m.node.nmt.state = "OPERATIONAL"
    time.sleep(0.05)
    m.sync(8)
    assert _wait(lambda: seen[1] >= 4)
    time.sleep(0.1)
    assert seen[1] == 4            # every second SYNC (and the echo makes each one differ)
    assert seen[2] == 1            # velocity and following error stay 0: sent once


def test_emcy_sets_the_generic_bit_and_reset_clears_the_error_register(plain):
    m = plain()
    m.node.sdo[ds.CONTROLWORD].raw = ds.CW_SHUTDOWN
    m.node.sdo[ds.CONTROLWORD].raw = ds.CW_ENABLE_OPERATION
    m.node.nmt.state = "OPERATIONAL"
    time.sleep(0.05)
    m.drive.inject(MockFault.OVER_CURRENT)
    m.sync(3)
    assert _wait(lambda: m.emcy)
    assert m.emcy[0].code == ds.EMCY_CONTINUOUS_OVER_CURRENT
    assert m.emcy[0].register & ds.ERROR_REGISTER_GENERIC and m.emcy[0].register & ds.ERROR_REGISTER_CURRENT
    assert m.node.sdo[0x1001].raw & ds.ERROR_REGISTER_GENERIC
    assert _wait(lambda: (m.sync(), m.state())[1] == ds.FAULT)
    m.node.sdo[ds.CONTROLWORD].raw = 0
    m.node.sdo[ds.CONTROLWORD].raw = ds.CW_FAULT_RESET_BIT
    assert m.state() == ds.SWITCH_ON_DISABLED
    assert m.node.sdo[0x1001].raw == 0 and m.node.sdo[ds.ERROR_CODE].raw == 0
    assert _wait(lambda: m.emcy[-1].code == 0)


@pytest.mark.parametrize("command", ["RESET", "RESET COMMUNICATION"])
def test_nmt_reset_boots_again_with_default_dictionary_switch_on_disabled(plain, command):
    m = plain()
    window_default = m.node.sdo[ds.FOLLOWING_ERROR_WINDOW].raw
    m.node.sdo[ds.HEARTBEAT_PRODUCER_TIME].raw = 20
    m.node.sdo[ds.FOLLOWING_ERROR_WINDOW].raw = window_default + 123
    m.node.sdo[ds.CONTROLWORD].raw = ds.CW_SHUTDOWN
    m.node.sdo[ds.CONTROLWORD].raw = ds.CW_ENABLE_OPERATION
    m.node.nmt.state = "OPERATIONAL"
    m.sync(3)
    assert m.state() == ds.OPERATION_ENABLED
    m.heartbeats.clear()
    m.node.nmt.state = command
    assert _wait(lambda: 0 in m.heartbeats)                    # the boot-up message
    m.heartbeats.clear()
    m.sync(12)
    assert _wait(lambda: m.heartbeats) and set(m.heartbeats) == {127}   # PRE-OPERATIONAL, not 00
    assert m.node.sdo[ds.HEARTBEAT_PRODUCER_TIME].raw == 50                # communication object: default
    application = m.node.sdo[ds.FOLLOWING_ERROR_WINDOW].raw
    assert application == (window_default if command == "RESET" else window_default + 123)
    assert m.state() == ds.SWITCH_ON_DISABLED


def test_wrong_length_rpdo_is_not_applied_gets_emcy_and_tpdos_continue(bench):
    b = bench()
    b.bus.enable()
    before = b.step(2)[-1]
    drive = b.rig.drives["needle"]
    target = drive.od.get(ds.TARGET_POSITION)
    intruder = can.Bus(interface="virtual", channel=b.config.bus.channel)
    try:
        intruder.send(can.Message(arbitration_id=0x200 + b.config.axis("needle").node_id,
                                  data=bytes([0x0F, 0, 0x34, 0x12]), is_extended_id=False))
    finally:
        intruder.shutdown()
    time.sleep(0.1)
    samples = b.step(5)
    emcy = [f for f in b.bus.faults() if f.code == "EMCY"]
    assert emcy and emcy[0].data["emcy_code"] == 0x8210
    assert drive.od.get(ds.TARGET_POSITION) in (target, b.bus.axes["needle"]._target_counts)
    assert drive.od.get(ds.TARGET_POSITION) != 0x1234
    assert len(samples[-1]) == 4 and all(not s.status & s.status.STALE for s in samples[-1].values())
    assert samples[-1]["needle"].position == pytest.approx(before["needle"].position, abs=1e-4)


def test_plain_canopen_master_drives_the_mock_drive_process_over_udp_multicast(multicast_bus):
    """The same plain master against the mock drive as separate hardware (its own process, the
    cross-process bus): boot-up and heartbeat, SDO, TPDOs at SYNC in OPERATIONAL, canopen's
    BaseNode402 to OPERATION ENABLED and its op_mode, CSP holding position, and quick stop."""
    from needle.drivers.mock.process import MockRigProcess
    from needle.drivers.sim.world import World

    world = World(seed=3)
    config = AxisConfig(name="needle", node_id=NODE)
    rig = MockRigProcess(multicast_bus, world.axes, [config])
    network = canopen.Network()
    network.bus = multicast_bus.open()          # the project's loopback-only bus, python-can's wire format
    network.connect()
    node = BaseNode402(NODE, str(DEFAULT_EDS))
    node.sdo.RESPONSE_TIMEOUT = 1.0
    network.add_node(node)
    heartbeats: list[int] = []
    node.nmt.add_heartbeat_callback(heartbeats.append)
    actual: list[tuple[int, int]] = []          # (statusword, position actual) per TPDO1
    counter = [0]

    def sync(n: int) -> None:
        for _ in range(n):
            counter[0] = counter[0] % 240 + 1
            network.sync.transmit(counter[0])
            time.sleep(0.02)

    try:
        rig.start()
        assert _wait(lambda: heartbeats, timeout=5.0)            # the drive is up and beating
        assert node.sdo[0x1000].raw & 0xFFFF == 402
        node.tpdo.read(from_od=False)
        node.tpdo[1].add_callback(lambda pdo: actual.append((pdo[ds.STATUSWORD].raw, pdo[ds.POSITION_ACTUAL].raw)))
        node.nmt.state = "OPERATIONAL"
        sync(5)
        assert _wait(lambda: actual) and ds.state_from_statusword(actual[-1][0]) == ds.SWITCH_ON_DISABLED
        position = actual[-1][1]
        assert position == round(world.axes["needle"].position * config.counts_per_metre)
        node.sdo[ds.TARGET_POSITION].raw = position             # CSP: hold where it is
        node.state = "OPERATION ENABLED"                          # 6 -> 7 -> 15 by SDO, canopen's own logic
        assert node.state == "OPERATION ENABLED"
        node.op_mode = "CYCLIC SYNCHRONOUS POSITION"
        assert node.op_mode == "CYCLIC SYNCHRONOUS POSITION"
        sync(10)
        assert _wait(lambda: ds.state_from_statusword(actual[-1][0]) == ds.OPERATION_ENABLED)
        assert actual[-1][1] == position
        node.sdo[ds.CONTROLWORD].raw = ds.CW_QUICK_STOP
        sync(5)
        assert _wait(lambda: ds.state_from_statusword(actual[-1][0]) in (ds.QUICK_STOP_ACTIVE, ds.SWITCH_ON_DISABLED))
    finally:
        network.disconnect()
        rig.close()
