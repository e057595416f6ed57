"""The canopen behaviour drivers/mock/canopen_adapter.py relies on, checked on a real LocalNode on a
virtual bus: a canopen upgrade that changes it fails here, not somewhere inside the mock drive."""
from __future__ import annotations

import can
import canopen
import pytest

from needle.drivers.can import cia402 as ds
from needle.drivers.can.config import DEFAULT_EDS
from needle.drivers.mock.canopen_adapter import drop_heartbeat_write_handler, enter_pre_operational, nmt_state_code

NODE_ID = 5
HEARTBEAT = 0x700 + NODE_ID
RECEIVE_TIMEOUT_S = 5.0      # only bounds a wait for a frame that should come at once


@pytest.fixture
def bus(channel):
    """A LocalNode with the shipped EDS on a virtual bus, and a master's SDO client for it."""
    network = canopen.Network()
    network.connect(interface="virtual", channel=channel)
    node = canopen.LocalNode(NODE_ID, str(DEFAULT_EDS))
    network.add_node(node)
    master = canopen.Network()
    master.connect(interface="virtual", channel=channel)
    remote = master.add_node(NODE_ID, str(DEFAULT_EDS))
    yield node, remote
    node.nmt.stop_heartbeat()
    master.disconnect()
    network.disconnect()


def record_heartbeat_starts(monkeypatch, node) -> list[int]:
    started: list[int] = []
    monkeypatch.setattr(node.nmt, "start_heartbeat", started.append)
    return started


def test_a_heartbeat_time_write_starts_canopens_heartbeat_until_the_handler_is_dropped(bus, monkeypatch):
    node, remote = bus
    started = record_heartbeat_starts(monkeypatch, node)
    seen: list[tuple[int, bytes]] = []
    node.add_write_callback(lambda index, subindex, od, data: seen.append((index, bytes(data))))

    remote.sdo[ds.HEARTBEAT_PRODUCER_TIME].raw = 100
    assert started == [100]          # the reason for the adapter: LocalNode starts its own heartbeat

    drop_heartbeat_write_handler(node)
    remote.sdo[ds.HEARTBEAT_PRODUCER_TIME].raw = 200
    assert started == [100]          # no heartbeat started by the second write
    assert [data for index, data in seen if index == ds.HEARTBEAT_PRODUCER_TIME] == [b"\x64\x00", b"\xc8\x00"]
    assert remote.sdo[ds.HEARTBEAT_PRODUCER_TIME].raw == 200     # the write itself still takes effect


def test_dropping_the_handler_twice_fails_loudly(bus):
    node, _ = bus
    drop_heartbeat_write_handler(node)
    with pytest.raises(ValueError):
        drop_heartbeat_write_handler(node)


def test_enter_pre_operational_changes_the_state_and_starts_no_heartbeat(bus, monkeypatch):
    node, _ = bus
    started = record_heartbeat_starts(monkeypatch, node)
    assert node.nmt.state == "INITIALISING"
    enter_pre_operational(node)
    assert node.nmt.state == "PRE-OPERATIONAL"
    assert started == []


@pytest.mark.parametrize("command, code", [("PRE-OPERATIONAL", 0x7F), ("OPERATIONAL", 0x05), ("STOPPED", 0x04)])
def test_the_state_code_is_what_canopens_own_heartbeat_carries(channel, command, code):
    """The mock's sim-clock heartbeat sends nmt_state_code(node); canopen's heartbeat thread sends its
    private state byte. Both must be the CiA 301 code of the state."""
    network = canopen.Network()
    network.connect(interface="virtual", channel=channel)
    node = canopen.LocalNode(NODE_ID, str(DEFAULT_EDS))
    network.add_node(node)
    listener = can.Bus(interface="virtual", channel=channel)
    try:
        node.nmt.on_command(0, bytes([canopen.nmt.NMT_COMMANDS[command], NODE_ID]), 0.0)
        assert nmt_state_code(node) == code
        node.nmt.start_heartbeat(10)
        message = listener.recv(timeout=RECEIVE_TIMEOUT_S)
        while message is not None and message.arbitration_id != HEARTBEAT:
            message = listener.recv(timeout=RECEIVE_TIMEOUT_S)
        assert message is not None, "no heartbeat from canopen's heartbeat thread"
        assert list(message.data) == [code]
    finally:
        node.nmt.stop_heartbeat()
        listener.shutdown()
        network.disconnect()
