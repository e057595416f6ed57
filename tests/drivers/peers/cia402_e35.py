"""An independent CiA 402 servo drive on canopen's LocalNode with the example EDS `e35.eds`.

Written from CiA 301 (NMT, heartbeat, SDO, PDO, SYNC, EMCY, error register) and CiA 402 (the
power drive state machine, statusword, CSP / PP / homing), not from the project's mock drive: it
shares no code or constants with `drivers/`. It has none of the project's objects (no SYNC counter
echo 0x2010, no velocity offset 0x60B1), as a drive from another vendor would not.

The mechanics are ideal: in CSP the target sent with one SYNC is the position actual at the next
(the drive interpolates linearly over the interpolation period 0x60C2, by its own clock from the
SYNC's arrival: a SYNC that comes early starts the next segment before the last is done, and the
axis then catches up faster than the setpoints move); PP moves at the profile velocity; quick stop
and fault reaction brake at 0x6085. Everything advances at SYNC. Heartbeats come from canopen's own producer
on the wall clock, as a real drive's come from its own clock.

Faults for tests: `jam()` (the mechanism stops: following error -> FAULT, EMCY 0x8611),
`overheat()` (EMCY 0x4310, FAULT), `stop_heartbeat()` / `start_heartbeat()`.

Run four of them on a bus for a dry run:
    python tests/drivers/peers/cia402_e35.py --interface udp_multicast --channel 239.74.163.9 \\
        --port 43129 --nodes 1 2 3 4
"""
from __future__ import annotations

import argparse
import math
import signal
import struct
import threading
import time
from pathlib import Path

import canopen

EDS = Path(__file__).resolve().parent / "e35.eds"

# CiA 402 states and the statusword bits that identify them (bits 0-3, 5, 6)
NOT_READY, SWITCH_ON_DISABLED, READY, SWITCHED_ON = "not ready", "switch on disabled", "ready", "switched on"
ENABLED, QUICK_STOP, FAULT_REACTION, FAULT = "operation enabled", "quick stop active", "fault reaction", "fault"
STATUS = {NOT_READY: 0x00, SWITCH_ON_DISABLED: 0x40, READY: 0x21, SWITCHED_ON: 0x23, ENABLED: 0x27,
          QUICK_STOP: 0x07, FAULT_REACTION: 0x0F, FAULT: 0x08}
VOLTAGE_ENABLED, REMOTE, TARGET_REACHED, INTERNAL_LIMIT = 0x10, 0x200, 0x400, 0x800
BIT12, BIT13 = 0x1000, 0x2000
MODE_PP, MODE_HOMING, MODE_CSP = 1, 6, 8

# CiA 301 error register bits; EMCY codes
ERR_GENERIC, ERR_TEMPERATURE, ERR_COMMUNICATION, ERR_PROFILE = 0x01, 0x08, 0x10, 0x20
EMCY_FOLLOWING, EMCY_TEMPERATURE, EMCY_PDO_LENGTH, EMCY_PDO_TOO_LONG = 0x8611, 0x4310, 0x8210, 0x8220

NMT_START, NMT_STOP, NMT_PREOP, NMT_RESET_NODE, NMT_RESET_COMM = 1, 2, 128, 129, 130
PREOP, OPERATIONAL = 127, 5


class E35Drive:
    def __init__(self, node_id: int, start_counts: int = 0):
        self.node = canopen.LocalNode(node_id, str(EDS))
        self.start_counts = start_counts
        self.lock = threading.RLock()
        self.emcy_sent: list[tuple[int, int]] = []
        self._heartbeat_stopped = False
        self._jammed = False
        self._hot = False
        self._power_on()

    # --- power-on / NMT reset --------------------------------------------------------------
    def _power_on(self, communication_only: bool = False) -> None:
        """Object dictionary to its defaults (communication objects only for a communication reset),
        drive in SWITCH ON DISABLED with the motion state of a fresh start."""
        with self.lock:
            store = self.node.data_store
            for index in list(store):
                if not communication_only or 0x1000 <= index <= 0x1FFF:
                    del store[index]
            if not communication_only:
                self.position = float(self.start_counts)   # counts
                self.velocity = 0.0                         # counts/s
                self.demand = self.position
            self.csp_goal = None                            # CSP: the target being interpolated to
            self.last_sync = None                           # arrival time of the last SYNC
            self.state = SWITCH_ON_DISABLED
            self.last_cw = 0
            self.pending: dict[int, bytes] = {}             # RPDO data until the next SYNC
            self.syncs = 0
            self.pp_target = None
            self.homed = False
            self.ferr_time = 0.0
            self.error_code = 0
            self.error_register = 0
            self.pdo_error = False
            self._publish()

    def attach(self, network: canopen.Network) -> None:
        network.add_node(self.node)
        network.subscribe(0, self._on_nmt)          # after canopen's own NMT handling
        network.subscribe(0x80, self._on_sync)
        self.node.add_write_callback(self._on_sdo_write)

    def boot(self) -> None:
        self.node.nmt.state = "INITIALISING"
        self.node.nmt.state = "PRE-OPERATIONAL"     # canopen sends the boot-up message and starts heartbeats

    def _on_nmt(self, can_id, data, timestamp) -> None:
        if len(data) != 2 or data[1] not in (0, self.node.id):
            return
        command = data[0]
        if command in (NMT_RESET_NODE, NMT_RESET_COMM):
            self.node.nmt.stop_heartbeat()
            self._power_on(communication_only=command == NMT_RESET_COMM)
            # canopen's NMT slave: INITIALISING sends the boot-up message; PRE-OPERATIONAL starts the
            # heartbeat with 0x1017 as it is now (its default after the reset)
            self.node.nmt.send_command(NMT_RESET_NODE)
            self.node.nmt.send_command(NMT_PREOP)
        elif command == NMT_START:
            with self.lock:
                self.node.rpdo.read(from_od=False)
                self.node.tpdo.read(from_od=False)
                for pdo in self.node.rpdo.map.values():
                    pdo.callbacks = [self._on_rpdo]
        if self._heartbeat_stopped:
            self.node.nmt.stop_heartbeat()

    # --- SDO: controlword and mode act at once (the state machine does not wait for a SYNC) ----
    def _on_sdo_write(self, index, subindex, od, data) -> None:
        if index == 0x6040:
            with self.lock:
                self._controlword(struct.unpack("<H", data)[0])
                self._publish()
        elif index == 0x6060:
            with self.lock:
                self._store(0x6061, struct.unpack("<b", data)[0])

    def _param(self, index: int, subindex: int = 0) -> int:
        obj = self.node.object_dictionary[index]
        if not isinstance(obj, canopen.objectdictionary.ODVariable):
            obj = obj[subindex]
        return obj.decode_raw(self.node.get_data(index, subindex))

    def _option(self, index: int, default: int) -> int:
        """An optional object: its value, or what the standard prescribes when the EDS lacks it."""
        return self._param(index) if index in self.node.object_dictionary else default

    def _store(self, index: int, value, subindex: int = 0) -> None:
        obj = self.node.object_dictionary[index]
        if not isinstance(obj, canopen.objectdictionary.ODVariable):
            obj = obj[subindex]
        self.node.data_store.setdefault(index, {})[subindex] = obj.encode_raw(value)

    # --- PDO reception ------------------------------------------------------------------------
    def _on_rpdo(self, pdo) -> None:
        with self.lock:
            expected = sum(var.length for var in pdo.map) // 8
            if len(pdo.data) != expected:
                # CiA 301: not processed; EMCY 0x8210 (too short) / 0x8220 (too long)
                self.pdo_error = True
                self._emcy(EMCY_PDO_LENGTH if len(pdo.data) < expected else EMCY_PDO_TOO_LONG,
                           self._register() | ERR_GENERIC | ERR_COMMUNICATION)
                return
            if self.pdo_error:
                self.pdo_error = False
                self._emcy(0, self._register())
            for var in pdo.map:
                if var.length:
                    self.pending[var.index] = bytes(var.get_data())

    # --- the SYNC ----------------------------------------------------------------------------
    def _on_sync(self, can_id, data, timestamp) -> None:
        with self.lock:
            if self.node.nmt.state != "OPERATIONAL":
                return
            self.syncs += 1
            # when the SYNC arrived (the bus' receive stamp): a drive latches the SYNC as it comes off
            # the wire, not when this process gets round to this node (after the other drives of the
            # rack, and whatever else holds the interpreter)
            now = timestamp if timestamp else time.time()
            period = self._cycle()
            # the time since the last SYNC, as the drive's own clock measures it (a late or early
            # SYNC moves the axis for the time that really passed, not for the nominal period)
            elapsed = period if self.last_sync is None else min(now - self.last_sync, 4 * period)
            self.last_sync = now
            for index, raw in self.pending.items():
                self.node.data_store.setdefault(index, {})[0] = raw
            self.pending = {}
            if 0x6040 in self.node.data_store:
                self._controlword(self._param(0x6040))
            self._move(elapsed, period)
            self._supervise(elapsed)
            self._publish()
            for pdo in self.node.tpdo.map.values():
                kind = pdo.trans_type
                if pdo.enabled and kind is not None and 1 <= kind <= 240 and self.syncs % kind == 0:
                    for var in pdo.map:
                        if var.length:
                            var.set_data(self.node.get_data(var.index, var.subindex))
                    self.node.network.send_message(pdo.cob_id, bytes(pdo.data))

    def _cycle(self) -> float:
        value, exponent = self._param(0x60C2, 1), self._param(0x60C2, 2)
        if value > 0:
            return value * 10.0 ** exponent
        period = self._param(0x1006)
        return period * 1e-6 if period else 0.01

    # --- CiA 402 state machine ------------------------------------------------------------------
    def _controlword(self, cw: int) -> None:
        state = self.state
        reset_edge = cw & 0x80 and not self.last_cw & 0x80
        new_setpoint = cw & 0x10 and not self.last_cw & 0x10
        self.last_cw = cw
        shutdown, switch_on = cw & 0x87 == 0x06, cw & 0x8F == 0x07
        enable, no_voltage, quick = cw & 0x8F == 0x0F, cw & 0x82 == 0x00, cw & 0x86 == 0x02
        if state == FAULT:
            if reset_edge and not self._jammed and not self._hot:           # transition 15
                self.error_code, self.error_register = 0, 0
                self._emcy(0, 0)
                state = SWITCH_ON_DISABLED
        elif state == FAULT_REACTION:
            pass
        elif state == SWITCH_ON_DISABLED:
            state = READY if shutdown else state                              # 2
        elif state == READY:
            if no_voltage or quick:
                state = SWITCH_ON_DISABLED                                    # 7
            elif enable:
                state = ENABLED                                               # 3 + 4
            elif switch_on:
                state = SWITCHED_ON                                           # 3
        elif state == SWITCHED_ON:
            if no_voltage or quick:
                state = SWITCH_ON_DISABLED                                    # 10
            elif shutdown:
                state = READY                                                 # 6
            elif enable:
                state = ENABLED                                               # 4
        elif state == ENABLED:
            if no_voltage:
                state = SWITCH_ON_DISABLED                                    # 9
            elif quick:
                state = QUICK_STOP                                            # 11
            elif shutdown:
                state = READY                                                 # 8
            elif switch_on:
                state = SWITCHED_ON                                           # 5
        elif state == QUICK_STOP:
            if no_voltage:
                state = SWITCH_ON_DISABLED                                    # 12
            elif enable and self._option(0x605A, 2) in (5, 6, 7, 8) and self.velocity == 0.0:
                state = ENABLED                                               # 16
        if state == ENABLED and self.state != ENABLED:
            self.demand, self.pp_target, self.ferr_time, self.csp_goal = self.position, None, 0.0, None
        self.state = state
        if state == ENABLED and new_setpoint:
            mode = self._param(0x6060)
            if mode == MODE_PP:
                self.pp_target = float(self._limit(self._param(0x607A)))
            elif mode == MODE_HOMING and self._param(0x6098) in (35, 37):
                self.position = self.demand = float(self._param(0x607C))
                self.homed = True

    def _limit(self, counts: float) -> float:
        return min(max(counts, self._param(0x607D, 1)), self._param(0x607D, 2))

    # --- motion --------------------------------------------------------------------------------
    def _move(self, dt: float, period: float) -> None:
        before = self.position
        if self.state in (QUICK_STOP, FAULT_REACTION):
            slower = max(abs(self.velocity) - self._param(0x6085) * dt, 0.0)
            self.velocity = math.copysign(slower, self.velocity)
            self.demand = self.position = self.position + self.velocity * dt
            if slower == 0.0:
                if self.state == FAULT_REACTION:
                    self.state = FAULT                                        # 14
                elif self._option(0x605A, 2) in (1, 2, 3, 4):
                    self.state = SWITCH_ON_DISABLED                           # 12 (automatic)
            return
        if self.state != ENABLED:
            self.velocity = 0.0
            return
        mode = self._param(0x6060)
        if mode == MODE_CSP:
            # linear interpolation over the interpolation period (0x60C2) toward the target of the
            # previous SYNC; the target received for this SYNC is the next goal
            if self.csp_goal is not None:
                self.demand += (self.csp_goal - self.demand) * min(dt / period, 1.0)
            self.csp_goal = float(self._limit(self._param(0x607A)))
        elif mode == MODE_PP and self.pp_target is not None:
            step = self._param(0x6081) * dt
            remaining = self.pp_target - self.demand
            self.demand += math.copysign(min(step, abs(remaining)), remaining)
        if not self._jammed:
            self.position = self.demand
        self.velocity = (self.position - before) / dt if dt > 0 else 0.0

    def _supervise(self, dt: float) -> None:
        if self.state in (FAULT, FAULT_REACTION):
            return
        if self._hot:
            self._fault(EMCY_TEMPERATURE, ERR_GENERIC | ERR_TEMPERATURE)
            return
        if self.state == ENABLED:
            window = self._param(0x6065)
            if abs(self.demand - self.position) > window:
                self.ferr_time += dt
                if self.ferr_time * 1000.0 >= self._param(0x6066):
                    self._fault(EMCY_FOLLOWING, ERR_GENERIC | ERR_PROFILE)
            else:
                self.ferr_time = 0.0

    def _fault(self, code: int, register: int) -> None:
        self.error_code, self.error_register = code, register
        self.state = FAULT_REACTION                                           # 13
        self._emcy(code, register)

    def _register(self) -> int:
        return self.error_register

    def _emcy(self, code: int, register: int) -> None:
        self._store(0x1001, register)
        self._store(0x603F, self.error_code)
        if code:
            count = min(self._param(0x1003, 0) + 1, 4)
            for sub in range(count, 1, -1):         # newest error in sub-index 1
                self.node.data_store.setdefault(0x1003, {})[sub] = self.node.get_data(0x1003, sub - 1)
            self._store(0x1003, code, 1)
            self._store(0x1003, count, 0)
        self.node.emcy.send(code, register)
        self.emcy_sent.append((code, register))

    def _publish(self) -> None:
        sw = STATUS[self.state] | REMOTE
        if self.state in (SWITCHED_ON, ENABLED, QUICK_STOP, FAULT_REACTION):
            sw |= VOLTAGE_ENABLED
        mode = self._param(0x6060)
        if self.state == ENABLED:
            if mode == MODE_CSP:
                sw |= BIT12 | (BIT13 if self.ferr_time > 0 else 0)
                sw |= TARGET_REACHED if abs(self.demand - self.position) <= self._param(0x6067) else 0
            elif mode == MODE_PP:
                sw |= TARGET_REACHED if self.pp_target is not None and self.demand == self.pp_target else 0
            elif mode == MODE_HOMING and self.homed:
                sw |= BIT12 | TARGET_REACHED
        if self.position in (self._param(0x607D, 1), self._param(0x607D, 2)):
            sw |= INTERNAL_LIMIT
        self._store(0x6041, sw)
        self._store(0x6061, mode)
        self._store(0x6064, int(round(self.position)))
        self._store(0x6062, int(round(self.demand)))
        self._store(0x606C, int(round(self.velocity)))
        self._store(0x60F4, int(round(self.demand - self.position)))

    # --- faults for tests ------------------------------------------------------------------------
    def jam(self, on: bool = True) -> None:
        with self.lock:
            self._jammed = on

    def overheat(self, on: bool = True) -> None:
        with self.lock:
            self._hot = on

    def stop_heartbeat(self) -> None:
        self._heartbeat_stopped = True
        self.node.nmt.stop_heartbeat()

    def start_heartbeat(self) -> None:
        self._heartbeat_stopped = False
        self.node.nmt.start_heartbeat(self._param(0x1017))

    def close(self) -> None:
        self.node.nmt.stop_heartbeat()


class E35Rack:
    """Several e35 drives on their own connection to a bus (like separate hardware)."""

    def __init__(self, nodes, start_counts=None, **bus):
        self.network = canopen.Network()
        self.network.NOTIFIER_CYCLE = 0.1
        self.bus = bus
        start_counts = list(start_counts or [0] * len(nodes))
        self.drives = {node: E35Drive(node, counts) for node, counts in zip(nodes, start_counts)}

    def start(self) -> "E35Rack":
        if self.bus.get("interface") == "udp_multicast":
            # python-can's own udp_multicast listens on every interface and cannot bind to loopback;
            # the master's bus is loopback-only, so the peer joins it with the same (wire-compatible) bus
            from needle.drivers.can.config import BusConfig
            self.network.bus = BusConfig(**self.bus).open()
        self.network.connect(**self.bus)
        for drive in self.drives.values():
            drive.attach(self.network)
        for drive in self.drives.values():
            drive.boot()
        return self

    def close(self) -> None:
        for drive in self.drives.values():
            drive.close()
        self.network.disconnect()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.close()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--interface", default="udp_multicast")
    parser.add_argument("--channel", default="239.74.163.9")
    parser.add_argument("--port", type=int, default=None)
    parser.add_argument("--nodes", type=int, nargs="+", default=[1, 2, 3, 4])
    parser.add_argument("--start-counts", type=int, nargs="+", default=None,
                        help="position actual at power-on, per node (an absolute encoder)")
    args = parser.parse_args()
    bus = {"interface": args.interface, "channel": args.channel}
    if args.port is not None:
        bus["port"] = args.port
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with E35Rack(args.nodes, args.start_counts, **bus):
        print(f"e35 drives {args.nodes} on {args.interface}:{args.channel}", flush=True)
        try:
            while not stop.wait(0.5):
                pass
        except KeyboardInterrupt:
            pass
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
