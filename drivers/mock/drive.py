"""A mock CiA 402 drive: a canopen LocalNode with the shipped object dictionary, backed by a StageAxis.

It behaves like a servo drive on the bus: NMT, SDO configuration, PDO mapping read from its own
object dictionary when it goes OPERATIONAL, RPDOs taking effect at SYNC, TPDOs answering SYNC,
heartbeat production, EMCY on faults, the CiA 402 state machine, CSP / profile position / homing,
software position limits, quick stop and fault reaction ramps. This module wires the parts:
state_machine (controlword -> state), modes (the position loop by mode), supervision (faults, EMCY,
heartbeat), pdo (process data), dictionary (object dictionary values) and canopen_adapter (what the
LocalNode's public API does not offer).

On every SYNC (in this order, so that a master reading the TPDOs has already seen the EMCY and the
heartbeat of the same SYNC): apply the RPDO data received since the last SYNC, run the state machine,
supervise (following error, limit switches, injected faults -> EMCY), send the heartbeat when due
(sim clock), sample and send TPDOs, then (sim clock) step the axis by one cycle. With the wall clock
a servo thread steps the axis in real time instead (`MockRig`).
"""
from __future__ import annotations

import math
import threading
from typing import Optional

import canopen

from needle.drivers.can import cia402 as ds
from needle.drivers.can.config import DEFAULT_EDS, AxisConfig
from needle.drivers.mock import state_machine
from needle.drivers.mock.canopen_adapter import drop_heartbeat_write_handler, enter_pre_operational
from needle.drivers.mock.dictionary import DriveDictionary
from needle.drivers.mock.faults import ENCODER_JUMP_M, Faults, MockFault, count_down
from needle.drivers.mock.modes import RAMP_MARGIN, STILL_VELOCITY, Motion  # noqa: F401 (importable here)
from needle.drivers.mock.pdo import PdoPlumbing
from needle.drivers.mock.supervision import (  # noqa: F401 (importable here)
    EMCY_PDO_LENGTH, EMCY_PDO_LENGTH_EXCEEDED, ERROR_REGISTER_COMMUNICATION, LimitSwitches, SimHeartbeat,
    Supervision)
from needle.drivers.sim.axis import StageAxis

SERVO_PERIOD = 0.001    # s: the drive's internal position loop rate (sim clock sub-steps)
MAX_SYNC_AGE = 0.02     # s: a SYNC older than this is latched as if this old (a stalled mock, not a real edge)
NMT_RESET_NODE, NMT_RESET_COMMUNICATION = 129, 130
POSITION_DEMAND = 0x6062


class MockDrive:
    def __init__(self, config: AxisConfig, axis: StageAxis, simulated: bool = True, steps_axis: bool = True):
        self.config = config
        self.axis = axis
        self.simulated = simulated
        self.steps_axis = steps_axis
        self.node = canopen.LocalNode(config.node_id, str(config.eds or DEFAULT_EDS))
        self.lock = threading.RLock()
        self.state = ds.NOT_READY
        self.t = 0.0
        self.faults: Faults = {}   # one dict the parts share: inject / clear change it in place
        self.log: list[tuple[float, str]] = []   # (mock time, what happened), for tests and benches
        self.od = DriveDictionary(self.node)
        self.switches = LimitSwitches(axis, self.faults)
        self.supervision = Supervision(self.node, self.od, config, axis, self.faults, self.switches,
                                       on_fault=lambda: self._enter(ds.FAULT_REACTION_ACTIVE), note=self._note)
        self.heartbeat = SimHeartbeat(self.node, self.od, self.faults)
        self.motion = Motion(config, axis, self.od, self.switches, self._note)
        self.pdo = PdoPlumbing(self.node, self.lock, self.faults, self.supervision)
        self._last_cw = 0
        self._sync_age = 0.0
        self._frozen: Optional[tuple[int, int]] = None   # FROZEN_ENCODER: the (position, velocity) it reports

    @property
    def fault_code(self) -> int:
        return self.supervision.fault_code

    @fault_code.setter
    def fault_code(self, code: int) -> None:
        self.supervision.fault_code = code

    def _note(self, what: str) -> None:
        self.log.append((self.t, what))

    # --- bus attachment -----------------------------------------------------------------------
    def attach(self, network: canopen.Network) -> None:
        network.add_node(self.node)
        if self.simulated:
            # the master writes 0x1017; canopen would start a wall-clock heartbeat thread, the sim
            # clock produces heartbeats from SYNC time instead
            drop_heartbeat_write_handler(self.node)
        self.node.add_write_callback(self._on_sdo_write)
        network.subscribe(0, self._on_nmt)

    def _on_sdo_write(self, index, subindex, od, data) -> None:
        """CiA 402: the state machine follows the controlword however it arrives, in any NMT state
        (PDOs need OPERATIONAL, an SDO write does not); 0x6061 shows the mode 0x6060 selects."""
        with self.lock:
            if index == ds.CONTROLWORD:
                self._controlword(od.decode_raw(data))
            elif index == ds.MODES_OF_OPERATION:
                self.od.put(ds.MODES_DISPLAY, od.decode_raw(data))

    def boot(self) -> None:
        """Power-on: boot-up message, PRE-OPERATIONAL, SWITCH ON DISABLED."""
        with self.lock:
            self.node.network.send_message(0x700 + self.node.id, [0])
            enter_pre_operational(self.node)
            self.heartbeat.last = None
            if not self.simulated:
                self.node.nmt.start_heartbeat(self.od.get(ds.HEARTBEAT_PRODUCER_TIME))
            self.state = ds.SWITCH_ON_DISABLED
            self.od.put(ds.MODES_DISPLAY, self.od.get(ds.MODES_OF_OPERATION))
            self.od.put(ds.STATUSWORD, self._statusword())
            # the encoder reads from power-on, not from the first SYNC: a master sets its first CSP
            # target from 0x6064 in PRE-OPERATIONAL
            self.od.put(ds.POSITION_ACTUAL, self.motion.position_counts())
            self._note("boot")

    def _on_nmt(self, can_id, data, timestamp) -> None:
        with self.lock:
            if len(data) == 2 and data[1] in (0, self.node.id) and data[0] in (NMT_RESET_NODE, NMT_RESET_COMMUNICATION):
                self._reset(communication_only=data[0] == NMT_RESET_COMMUNICATION)
                return
            if self.node.nmt.state == "OPERATIONAL" and not self.pdo.ready:
                self.pdo.load_maps()
            elif self.node.nmt.state != "OPERATIONAL":
                self.pdo.ready = False

    def _reset(self, communication_only: bool) -> None:
        """CiA 301 NMT reset: the object dictionary back to its defaults (reset communication: the
        communication objects 0x1000-0x1FFF only), drive de-energised (SWITCH ON DISABLED), then the
        boot-up message and PRE-OPERATIONAL with the default heartbeat time."""
        self.node.nmt.stop_heartbeat()
        for index in list(self.node.data_store):
            if not communication_only or 0x1000 <= index <= 0x1FFF:
                del self.node.data_store[index]
        self.motion.reset(communication_only)
        self.pdo.reset()
        self._last_cw = 0
        self.supervision.fault_code = 0
        if self.state != ds.SWITCH_ON_DISABLED:
            self._enter(ds.SWITCH_ON_DISABLED)
        self._note("NMT reset" + (" communication" if communication_only else ""))
        self.boot()

    # --- fault injection ---------------------------------------------------------------------
    def inject(self, kind: MockFault | str, cycles: int = 1, side: str = "max") -> None:
        """Give the drive a fault (see drivers/mock/faults.py for what each one does)."""
        kind = MockFault(kind)
        with self.lock:
            self.faults[kind] = {"cycles": cycles, "side": side, "at": self.t,
                                 "position": self.axis.position}
            if kind == MockFault.FROZEN_ENCODER:
                # velocity actual is derived from the encoder too, so it reads zero
                self._frozen = (self.motion.position_counts(), 0)
            if kind == MockFault.HEARTBEAT_STOP and not self.simulated:
                self.node.nmt.stop_heartbeat()
            self._note(f"inject {kind.value}")

    def clear(self, kind: MockFault | str | None = None) -> None:
        with self.lock:
            kinds = list(self.faults) if kind is None else [MockFault(kind)]
            for k in kinds:
                self.faults.pop(k, None)
                if k == MockFault.FROZEN_ENCODER:
                    self._frozen = None
                if k == MockFault.HEARTBEAT_STOP and not self.simulated:
                    self.node.nmt.start_heartbeat(self.od.get(ds.HEARTBEAT_PRODUCER_TIME))
            self._note("clear " + ",".join(k.value for k in kinds))

    # --- the SYNC ----------------------------------------------------------------------------------
    def on_sync(self, counter: int, sync_age: float = 0.0) -> None:
        """`sync_age`: wall clock, how long ago the SYNC was sent. A real drive latches its encoder at
        the SYNC edge; a mock that gets to the SYNC late reports where the axis was at that edge."""
        with self.lock:
            self._sync_age = min(max(0.0, sync_age), MAX_SYNC_AGE)
            operational = self.node.nmt.state == "OPERATIONAL" and self.pdo.ready
            if operational:
                self.pdo.apply_received()
                self._controlword(self.od.get(ds.CONTROLWORD))
            self.supervision.check(self.state, self.motion.homing)
            if self.simulated:
                self.heartbeat.produce(self.t)
            if operational:
                self._send_tpdos(counter)
            self.motion.since_sync = 0.0
            if self.simulated:
                dt = self.od.cycle_period()
                if self.steps_axis:
                    self.step(dt)
                else:   # the world steps the axis: command the end-of-cycle setpoint once
                    self._servo(dt)
                    jam = self.faults.get(MockFault.FOLLOWING_ERROR)
                    if jam is not None:   # a jammed mechanism: undo what the world moved
                        self.axis.state.position, self.axis.state.velocity = jam["position"], 0.0
                self.t += dt
            count_down(self.faults)

    def _send_tpdos(self, counter: int) -> None:
        """Sample the actual values (as the encoder reports them, faults included) and send the TPDOs."""
        if self._frozen is not None:
            position, velocity = self._frozen
        else:
            latched = self.axis.velocity * self._sync_age
            position = self.motion.position_counts() - self.config.to_counts(latched)
            velocity = self.motion.velocity_counts()
        if MockFault.ENCODER_JUMP in self.faults:
            position += self.config.to_counts(ENCODER_JUMP_M)
        self.od.put(ds.STATUSWORD, self._statusword())
        self.od.put(ds.POSITION_ACTUAL, position)
        self.od.put(ds.VELOCITY_ACTUAL, velocity)
        self.od.put(ds.FOLLOWING_ERROR_ACTUAL, self.config.to_counts(self.axis.following_error))
        self.od.put(POSITION_DEMAND, self.motion.demand_counts())
        self.od.put(ds.SYNC_COUNTER_ECHO, counter)
        self.pdo.send()

    # --- the state machine ----------------------------------------------------------------------
    def _controlword(self, cw: int) -> None:
        state = self.state
        new_state = state_machine.next_state(
            state, cw, self._last_cw, fault_cause_present=self.supervision.fault_cause_present(),
            stopped=self.motion.ramp is None, quick_stop_option=lambda: self.od.get(ds.QUICK_STOP_OPTION))
        if state == ds.FAULT and new_state != state:   # the fault reset
            self.supervision.reset_fault()
        if new_state != state:
            self._enter(new_state)
        if self.state == ds.OPERATION_ENABLED:
            self.motion.commands(cw, self._last_cw)
        self._last_cw = cw

    def _enter(self, state: str) -> None:
        old, self.state = self.state, state
        self.od.put(ds.STATUSWORD, self._statusword())
        if state in (ds.QUICK_STOP_ACTIVE, ds.FAULT_REACTION_ACTIVE):
            self.motion.start_ramp()
        if state == ds.OPERATION_ENABLED:
            self.motion.on_enable()
            self.supervision.on_enable()
        self._note(f"{old} -> {state}")

    def _statusword(self) -> int:
        sw = state_machine.state_bits(self.state)
        if self.switches.active() is not None:
            sw |= ds.SW_INTERNAL_LIMIT
        return sw | self.motion.status_bits(self.state, self._last_cw, self.supervision.following_error_flag)

    # --- the servo ---------------------------------------------------------------------------------
    def step(self, dt: float) -> None:
        """Advance the drive's servo and the axis by dt in servo-rate sub-steps
        (sim: one cycle per SYNC; wall: called by the rig's servo thread)."""
        with self.lock:
            n = max(1, int(math.ceil(dt / SERVO_PERIOD - 1e-9)))
            h = dt / n
            for _ in range(n):
                self._servo(h)
                jam = self.faults.get(MockFault.FOLLOWING_ERROR)
                if jam is None:
                    self.axis.step(h)
                else:  # jammed mechanism: the axis does not move whatever the drive does
                    self.axis.state.velocity = 0.0
                    self.axis.state.position = jam["position"]

    def _servo(self, dt: float) -> None:
        next_state = self.motion.servo(dt, self.state)
        if next_state is not None:
            self._enter(next_state)
