"""`needle bench can`: CAN traffic per control cycle for the 4 stage axes and fault-to-stop times.

Master (`StageBus`) and mock drives (`MockRig`) exchange real CANopen frames on a python-can bus
(the in-process `virtual` bus unless --interface/--channel say otherwise, e.g. socketcan vcan0);
a third connection on the same bus counts every frame by CANopen service.

Fault-to-stop: while all axes move at --speed, one fault is injected into one drive; the time from
the injection to the first cycle in which every axis reports standstill outside OPERATION ENABLED
is measured on the sim clock (deterministic) and on the wall clock (real threads, real timing).
"""
from __future__ import annotations

import argparse
import math
import os
import threading
import time

import can

from needle.drivers.can import BusConfig, SimClock, StageBus, StageBusConfig, WallClock
from needle.drivers.mock import MockFault, MockRig
from needle.types import AXES
from needle.errors import UserError

SIM_FAULTS = (MockFault.HEARTBEAT_STOP, MockFault.OVER_CURRENT, MockFault.FOLLOWING_ERROR,
              MockFault.LIMIT_SWITCH, MockFault.FROZEN_ENCODER, MockFault.DROP_TPDO)
WALL_FAULTS = (MockFault.HEARTBEAT_STOP, MockFault.OVER_CURRENT)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--rate", type=float, default=100.0, metavar="HZ", help="control cycle rate (default 100)")
    parser.add_argument("--seconds", type=float, default=2.0, metavar="S",
                        help="steady-state traffic window per clock (default 2)")
    parser.add_argument("--speed", type=float, default=0.01, metavar="M_S", help="axis speed while faults hit (m/s)")
    parser.add_argument("--clock", choices=("sim", "wall", "both"), default="both")
    parser.add_argument("--interface", default="virtual", help="python-can interface (default virtual)")
    parser.add_argument("--channel", default=None, help="python-can channel (default: a private virtual bus)")


class FrameCounter(can.Listener):
    """Counts frames by CANopen service (function code of the 11-bit COB-ID)."""

    def __init__(self):
        self.counts: dict[str, int] = {}
        self.bits = 0
        self.lock = threading.Lock()

    @staticmethod
    def service(cob_id: int) -> str:
        if cob_id == 0:
            return "nmt"
        if cob_id == 0x80:
            return "sync"
        base = cob_id & 0x780
        return {0x80: "emcy", 0x180: "tpdo", 0x280: "tpdo", 0x380: "tpdo", 0x480: "tpdo",
                0x200: "rpdo", 0x300: "rpdo", 0x400: "rpdo", 0x500: "rpdo",
                0x580: "sdo", 0x600: "sdo", 0x700: "heartbeat"}.get(base, "other")

    def on_message_received(self, msg: can.Message) -> None:
        n = len(msg.data)
        # classic CAN base frame: 44 + 8n bits plus worst-case stuff bits, 3 bits interframe space
        bits = 44 + 8 * n + (34 + 8 * n - 1) // 4 + 3
        with self.lock:
            kind = self.service(msg.arbitration_id)
            self.counts[kind] = self.counts.get(kind, 0) + 1
            self.bits += bits

    def snapshot(self) -> tuple[dict[str, int], int]:
        with self.lock:
            return dict(self.counts), self.bits


def _setup(interface: str, channel: str, rate: float, simulated: bool):
    config = StageBusConfig(bus=BusConfig(interface=interface, channel=channel), cycle_period=1.0 / rate)
    rig = MockRig.for_stage_bus(config, simulated=simulated).start()
    clock = SimClock() if simulated else WallClock()
    bus = StageBus(config, clock)
    bus.start()
    bus.enable(timeout=2.0)
    return config, rig, bus, clock


def _move_all(bus: StageBus, t0: float, speed: float, base: dict[str, float]) -> None:
    if bus.faulted:
        return
    t = bus.clock.now() - t0
    for name in AXES:
        bus.set_target(name, base[name] + speed * t, speed)


def _traffic(interface: str, channel: str, rate: float, seconds: float, simulated: bool) -> dict:
    counter = FrameCounter()
    monitor = can.Bus(interface=interface, channel=channel)
    notifier = can.Notifier(monitor, [counter], timeout=0.1)
    config, rig, bus, clock = _setup(interface, channel, rate, simulated)
    try:
        time.sleep(0.05)
        before, bits_before = counter.snapshot()
        cycles0, t0, wall0 = bus.cycles, clock.now(), time.monotonic()
        amplitude, omega = 0.005, 2 * math.pi * 0.5   # every axis on a 5 mm, 0.5 Hz sine

        def sine(_samples) -> None:
            t = clock.now() - t0
            for name in AXES:
                bus.set_target(name, amplitude * math.sin(omega * t), amplitude * omega * math.cos(omega * t))

        bus.run_until(lambda: clock.now() - t0 >= seconds, seconds + 1.0, each_cycle=sine)
        time.sleep(0.05)   # let the last TPDOs land in the counter
        after, bits_after = counter.snapshot()
        cycles = bus.cycles - cycles0
        wall = time.monotonic() - wall0
        per_kind = {k: after.get(k, 0) - before.get(k, 0) for k in set(after) | set(before)}
        total = sum(per_kind.values())
        bus_seconds = cycles / rate   # bus time the window covers, at the nominal cycle rate
        result = {
            "cycles": cycles,
            "frames_per_cycle": total / cycles,
            "frames_per_cycle_by_service": {k: v / cycles for k, v in sorted(per_kind.items()) if v},
            "frames_per_s_at_rate": total / bus_seconds,
            "bus_load_1mbit_percent_worst_case": 100.0 * (bits_after - bits_before) / bus_seconds / 1e6,
        }
        if not simulated:
            result["achieved_cycle_rate_hz"] = cycles / wall
            result["frames_per_s_measured"] = total / wall
        else:
            result["wall_time_per_cycle_ms"] = 1e3 * wall / cycles
        return result
    finally:
        bus.close()
        rig.close()
        notifier.stop()
        monitor.shutdown()


def _fault_to_stop(interface: str, channel: str, rate: float, speed: float, kind: MockFault,
                   simulated: bool) -> dict:
    config, rig, bus, clock = _setup(interface, channel, rate, simulated)
    try:
        t0 = clock.now()
        base = {name: 0.0 for name in AXES}
        bus.run_until(lambda: clock.now() - t0 >= 0.3, 1.0, each_cycle=lambda s: _move_all(bus, t0, speed, base))
        rig.drives["probe_x"].inject(kind, cycles=10)
        t_inject = clock.now()
        stopped = bus.run_until(lambda: bus.faulted and bus.all_stopped(), 3.0,
                                each_cycle=lambda s: _move_all(bus, t0, speed, base))
        faults = bus.faults()
        if not stopped or not faults:
            return {"stopped": False, "events": [e.code for e in bus.events]}
        t_stop = bus.stopped_time if bus.stopped_time is not None else clock.now()
        return {
            "fault": faults[0].code,
            "detect_ms": 1e3 * (faults[0].t - t_inject),
            "fault_to_stop_ms": 1e3 * (t_stop - t_inject),
        }
    finally:
        bus.close()
        rig.close()


def run(args: argparse.Namespace) -> dict:
    rate = float(getattr(args, "rate", 100.0))
    seconds = float(getattr(args, "seconds", 2.0))
    if not 1.0 <= rate <= 2000.0:
        raise UserError(f"--rate {rate:g}: allowed 1..2000 Hz")
    if seconds <= 0:
        raise UserError(f"--seconds {seconds:g}: must be > 0")
    if getattr(args, "quick", False):
        seconds = min(seconds, 0.5)
    speed = float(getattr(args, "speed", 0.01))
    interface = getattr(args, "interface", "virtual")
    clocks = {"sim": (True,), "wall": (False,), "both": (True, False)}[getattr(args, "clock", "both")]
    serial = [0]

    def channel() -> str:
        if getattr(args, "channel", None):
            return args.channel
        serial[0] += 1
        return f"bench-can-{os.getpid()}-{serial[0]}"

    figures: dict = {"axes": len(AXES), "cycle_rate_hz": rate, "speed_mm_s": speed * 1e3,
                     "heartbeat_period_ms": 1e3 * StageBusConfig().heartbeat_period,
                     "heartbeat_timeout_ms": 1e3 * StageBusConfig().heartbeat_timeout}
    for simulated in clocks:
        label = "sim_clock" if simulated else "wall_clock"
        section = {"traffic": _traffic(interface, channel(), rate, seconds, simulated)}
        kinds = SIM_FAULTS if simulated else WALL_FAULTS
        if getattr(args, "quick", False):
            kinds = kinds[:2]
        section["fault_to_stop"] = {kind.value: _fault_to_stop(interface, channel(), rate, speed, kind, simulated)
                                    for kind in kinds}
        figures[label] = section
    return figures
