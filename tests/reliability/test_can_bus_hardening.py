"""The cross-process CAN bus (udp_multicast) of the HIL dry run: on loopback only, a stray or malformed
datagram is dropped and counted (the receive thread lives on), a frame from an unknown sender never
reaches the drives or the master, closing the bus never raises past the run's end, and a second run
on the same port is refused at start with a message naming the port."""
from __future__ import annotations

import json
import socket
import threading
from pathlib import Path

import can
import pytest

from needle.cli import main
from needle.drivers.can import cia402 as ds
from needle.drivers.can import StageBus, StageBusConfig, WallClock
from needle.drivers.can.errors import DriveError
from needle.drivers.can.udp_wire import pack_message
from needle.drivers.sim.axis import StageAxis
from scenario_builder import multicast_drives, short_scenario

STRAYS = [b"", b"\x00", b"not msgpack at all", b"\xc1\xc1\xc1", bytes(range(256)) * 4,
          b"\x81\xa1a\x01",                                  # msgpack, but no CAN frame
          b"\x8b" + b"\xa3dlc\xff" * 11]                      # msgpack map with nonsense fields


def _stranger() -> socket.socket:
    """Another program on this host sending to the group from its own (ephemeral) port."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
    return sock


def _member(group: str, port: int) -> socket.socket:
    """A broken member: bound to the bus port like every drive, sending garbage."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
    sock.bind((group, port))
    return sock


def _open(bus_config, claim=False):
    return bus_config.open(claim=claim)


def test_the_bus_is_bound_to_loopback_only(multicast_bus):
    from needle.drivers.can.loopback_bus import LoopbackMulticastBus

    bus = _open(multicast_bus)
    try:
        assert isinstance(bus, LoopbackMulticastBus)
        sock = bus._socket
        assert sock.getsockname() == (multicast_bus.channel, multicast_bus.port)     # not 0.0.0.0
        assert socket.inet_ntoa(sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, 4)) == "127.0.0.1"
        assert sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL) == 0          # never leaves the host
    finally:
        bus.shutdown()


def test_malformed_and_foreign_datagrams_are_dropped_and_counted(multicast_bus):
    receiver, sender = _open(multicast_bus), _open(multicast_bus)
    group, port = multicast_bus.channel, multicast_bus.port
    stranger, broken = _stranger(), _member(group, port)
    nmt_stop_all = can.Message(arbitration_id=0x000, data=[0x02, 0x00], is_extended_id=False)
    try:
        for payload in STRAYS:
            broken.sendto(payload, (group, port))
            stranger.sendto(payload, (group, port))
        stranger.sendto(pack_message(nmt_stop_all), (group, port))     # a valid frame, from no member
        sender.send(can.Message(arbitration_id=0x181, data=[1, 2, 3, 4], is_extended_id=False))
        received = receiver.recv(timeout=2.0)
        assert received is not None and received.arbitration_id == 0x181      # the receive path lives on
        assert receiver.recv(timeout=0.2) is None                            # the foreign NMT never came
        assert receiver.malformed == len(STRAYS)
        (sender_address, count), = receiver.foreign.items()
        assert sender_address[1] == stranger.getsockname()[1] and count == len(STRAYS) + 1
        codes = {code: data for code, _, data in receiver.drain_dropped()}
        assert codes["CAN_DATAGRAM_MALFORMED"]["count"] == len(STRAYS)
        assert codes["CAN_FOREIGN_SENDER"]["count"] == len(STRAYS) + 1
        assert receiver.drain_dropped() == []          # reported once; again only when more come
    finally:
        for sock in (stranger, broken):
            sock.close()
        receiver.shutdown()
        sender.shutdown()


def test_stray_datagrams_neither_kill_the_master_nor_stop_the_drives(multicast_bus):
    """The master and the mock drives on their own connections to the loopback bus, flooded with
    garbage and a foreign 'NMT stop all nodes' every cycle: no fault, the drives stay enabled, the
    events name what was dropped, close does not raise. Sim clock (the master waits for each cycle's
    TPDOs), so a loaded machine cannot turn late frames into faults: what is checked is only what
    the strays do."""
    from needle.drivers.can import SimClock
    from needle.drivers.mock import MockRig

    config = StageBusConfig(bus=multicast_bus, pdo_wait=2.0, sdo_timeout=2.0)
    rig = MockRig(config.bus, {a.name: StageAxis(a.name) for a in config.axes}, config.axes,
                  simulated=True, steps_axes=True).start()
    clock = SimClock()
    bus = StageBus(config, clock)
    group, port = multicast_bus.channel, multicast_bus.port
    stranger, broken = _stranger(), _member(group, port)
    nmt_stop_all = pack_message(can.Message(arbitration_id=0x000, data=[0x02, 0x00], is_extended_id=False))

    def flood(samples=None) -> None:
        for payload in STRAYS:
            broken.sendto(payload, (group, port))
            stranger.sendto(payload, (group, port))
        stranger.sendto(nmt_stop_all, (group, port))

    try:
        bus.start()
        bus.enable()
        bus.run_until(lambda: False, timeout=100 * config.cycle_period, each_cycle=flood)
        assert not bus.faults(), [f.code for f in bus.faults()]
        assert all(axis.state == ds.OPERATION_ENABLED for axis in bus.axes.values())
        assert all(drive.node.nmt.state == "OPERATIONAL" for drive in rig.drives.values())
        codes = [e.code for e in bus.events]
        assert "CAN_DATAGRAM_MALFORMED" in codes and "CAN_FOREIGN_SENDER" in codes
        assert codes.count("CAN_DATAGRAM_MALFORMED") <= 12       # a flood costs a few log lines, not one per cycle
    finally:
        stranger.close()
        broken.close()
        bus.close()              # never raises
        rig.close()
    assert "BUS_CLOSE_FAILED" not in [e.code for e in bus.events]


def test_a_bus_whose_receive_thread_died_closes_without_raising(multicast_bus):
    """Whatever ended the receive thread, closing the master logs it and returns."""
    bus = StageBus(StageBusConfig(bus=multicast_bus), WallClock())
    bus.network.notifier.exception = can.CanOperationError("could not unpack received message")
    bus.close()
    (event,) = [e for e in bus.events if e.code == "BUS_CLOSE_FAILED"]
    assert "could not unpack" in event.message


def test_a_second_master_on_the_same_port_is_refused_with_the_port_named(multicast_bus):
    first = StageBus(StageBusConfig(bus=multicast_bus), WallClock())
    try:
        with pytest.raises(DriveError, match=rf"drives.port {multicast_bus.port}: .*already in use"):
            StageBus(StageBusConfig(bus=multicast_bus), WallClock())
    finally:
        first.close()
    StageBus(StageBusConfig(bus=multicast_bus), WallClock()).close()      # free again once the first is closed




def _realtime_scenario(tmp_path, bus) -> Path:
    path = tmp_path / "stray.toml"
    path.write_text(short_scenario("stray", duration=6.0, clock={"mode": "realtime", "cycles_per_frame": 1},
                                   drives=multicast_drives(bus, mock_process=True)))
    return path


def test_second_run_on_the_same_port_is_refused_before_any_folder(tmp_path, multicast_bus, capsys):
    scenario = _realtime_scenario(tmp_path, multicast_bus)
    holder = _open(multicast_bus, claim=True)           # a run already on this port
    try:
        status = main(["run", str(scenario), "--out", str(tmp_path / "second")])
    finally:
        holder.shutdown()
    err = capsys.readouterr().err
    assert status == 2 and f"drives.port {multicast_bus.port}" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "second").exists()


def test_stray_packets_during_a_realtime_run(tmp_path, multicast_bus):
    """Non-msgpack datagrams to the group throughout a real-time HIL dry run (mock drives in their own
    process): the run completes or stops safely, and writes metrics.json and report.png."""
    scenario = _realtime_scenario(tmp_path, multicast_bus)
    group, port = multicast_bus.channel, multicast_bus.port
    stop = threading.Event()
    sent = [0]

    def flood() -> None:
        stranger, broken = _stranger(), _member(group, port)
        try:
            while not stop.wait(0.02):
                for sock in (stranger, broken):
                    sock.sendto(b"\xff not a CAN frame \xff", (group, port))
                    sent[0] += 1
        finally:
            stranger.close()
            broken.close()

    thread = threading.Thread(target=flood, daemon=True)
    thread.start()
    out = tmp_path / "run"
    try:
        status = main(["run", str(scenario), "--out", str(out), "--json", "--no-video"])
    finally:
        stop.set()
        thread.join()
    assert sent[0] > 100
    metrics = json.loads((out / "metrics.json").read_text())
    assert status == (0 if metrics["target_reached"] else 1)
    assert (out / "report.png").stat().st_size > 0
    counts = metrics["event_counts"]
    assert counts.get("CAN_DATAGRAM_MALFORMED", 0) >= 1 and counts.get("CAN_FOREIGN_SENDER", 0) >= 1
    codes = [f["code"] for f in metrics["faults"]]
    assert "BUS_ERROR" not in codes and "BUS_CLOSE_FAILED" not in counts
    # on a busy machine the real-time loop may fall behind: then a fault stopped it safely, and says so
    if metrics["end_reason"].startswith("stopped"):
        assert metrics["faults"] and all(f["reaction"] for f in metrics["faults"])
        assert metrics["final_mode"] == "QUICK_STOP"
    else:
        assert metrics["end_reason"] in ("duration", "target reached")
