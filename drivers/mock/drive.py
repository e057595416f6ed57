"""A mock CiA 402 drive: a canopen LocalNode with the shipped object dictionary, backed by a StageAxis.

It behaves like a servo drive on the bus: NMT, SDO configuration, PDO mapping read from its own
object dictionary when it goes OPERATIONAL, RPDOs taking effect at SYNC, TPDOs answering SYNC,
heartbeat production, EMCY on faults, the CiA 402 state machine, CSP / profile position / homing,
software position limits, quick stop and fault reaction ramps.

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
from needle.drivers.mock.faults import ENCODER_JUMP_M, MockFault
from needle.drivers.sim.axis import StageAxis

STILL_VELOCITY = 5e-5   # m/s: a stop ramp is over when the axis is this slow
SERVO_PERIOD = 0.001    # s: the drive's internal position loop rate (sim clock sub-steps)
MAX_SYNC_AGE = 0.02     # s: a SYNC older than this is latched as if this old (a stalled mock, not a real edge)
RAMP_MARGIN = 0.9       # stop ramps use at most this fraction of the axis' acceleration limit
NMT_RESET_NODE, NMT_RESET_COMMUNICATION = 129, 130
EMCY_PDO_LENGTH, EMCY_PDO_LENGTH_EXCEEDED = 0x8210, 0x8220     # CiA 301: PDO not processed (length)
ERROR_REGISTER_COMMUNICATION = 0x10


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
        self._pending: dict[tuple[int, int], bytes] = {}
        self._last_cw = 0
        self._counter = 0
        self._sync_age = 0.0
        self._offset_counts = 0           # homing re-reference: counts = scaled position + offset
        self._ferr_time = 0.0
        self._ramp: Optional[list[float]] = None   # [position, velocity] of a stop / profile ramp
        self._pp_target: Optional[float] = None
        self._homing = False
        self._homing_attained = False
        self._homing_error = False
        self._following_error_flag = False
        self._last_heartbeat: Optional[float] = None
        self._pdo_ready = False
        self._limit_before: Optional[str] = None
        self._since_sync = 0.0
        self._csp_from: Optional[float] = None     # CSP: interpolate from the previous target ...
        self._csp_to: Optional[float] = None       # ... to this one over one cycle
        self._rpdo_callbacks_added = False
        self._sync_count = 0                       # SYNCs since OPERATIONAL (TPDO types 2..240)
        self._sent_tpdo: dict[int, bytes] = {}     # last data of each TPDO (type 0: send on change)
        self._pdo_length_error = False
        self.fault_code = 0
        self.faults: dict[MockFault, dict] = {}
        self._frozen: Optional[tuple[int, int]] = None
        self._delayed: list[tuple[int, bytes]] = []
        self.log: list[tuple[float, str]] = []   # (mock time, what happened), for tests and benches

    # --- bus attachment -----------------------------------------------------------------------
    def attach(self, network: canopen.Network) -> None:
        network.add_node(self.node)
        if self.simulated:
            # the master writes 0x1017; canopen would start a wall-clock heartbeat thread, the sim
            # clock produces heartbeats from SYNC time instead
            self.node._write_callbacks.remove(self.node.nmt.on_write)
        self.node.add_write_callback(self._on_sdo_write)
        network.subscribe(0, self._on_nmt)

    def _on_sdo_write(self, index, subindex, od, data) -> None:
        """CiA 402: the state machine follows the controlword however it arrives, in any NMT state
        (PDOs need OPERATIONAL, an SDO write does not); 0x6061 shows the mode 0x6060 selects."""
        with self.lock:
            if index == ds.CONTROLWORD:
                cw = od.decode_raw(data)
                self._state_machine(cw)
                self._last_cw = cw
            elif index == ds.MODES_OF_OPERATION:
                self._store(ds.MODES_DISPLAY, od.decode_raw(data))

    def boot(self) -> None:
        """Power-on: boot-up message, PRE-OPERATIONAL, SWITCH ON DISABLED."""
        with self.lock:
            self.node.network.send_message(0x700 + self.node.id, [0])
            self.node.nmt._state = 127
            self._last_heartbeat = None
            if not self.simulated:
                self.node.nmt.start_heartbeat(self._param(ds.HEARTBEAT_PRODUCER_TIME))
            self.state = ds.SWITCH_ON_DISABLED
            self._store(ds.MODES_DISPLAY, self._param(ds.MODES_OF_OPERATION))
            self._store(ds.STATUSWORD, self._statusword())
            # the encoder reads from power-on, not from the first SYNC: a master sets its first CSP
            # target from 0x6064 in PRE-OPERATIONAL
            self._store(ds.POSITION_ACTUAL, self._position_counts())
            self._note("boot")

    def _on_nmt(self, can_id, data, timestamp) -> None:
        with self.lock:
            if len(data) == 2 and data[1] in (0, self.node.id) and data[0] in (NMT_RESET_NODE, NMT_RESET_COMMUNICATION):
                self._reset(communication_only=data[0] == NMT_RESET_COMMUNICATION)
                return
            if self.node.nmt.state == "OPERATIONAL" and not self._pdo_ready:
                self._load_pdo_maps()
            elif self.node.nmt.state != "OPERATIONAL":
                self._pdo_ready = False

    def _reset(self, communication_only: bool) -> None:
        """CiA 301 NMT reset: the object dictionary back to its defaults (reset communication: the
        communication objects 0x1000-0x1FFF only), drive de-energised (SWITCH ON DISABLED), then the
        boot-up message and PRE-OPERATIONAL with the default heartbeat time."""
        self.node.nmt.stop_heartbeat()
        for index in list(self.node.data_store):
            if not communication_only or 0x1000 <= index <= 0x1FFF:
                del self.node.data_store[index]
        if not communication_only:
            self._offset_counts = 0
        self._pending, self._delayed, self._last_cw, self._sync_count = {}, [], 0, 0
        self._ramp = self._pp_target = self._csp_to = None
        self._homing = self._homing_attained = self._homing_error = False
        self.fault_code = 0
        self._pdo_ready = False
        if self.state != ds.SWITCH_ON_DISABLED:
            self._enter(ds.SWITCH_ON_DISABLED)
        self._note("NMT reset" + (" communication" if communication_only else ""))
        self.boot()

    def _load_pdo_maps(self) -> None:
        """PDO layout as configured (by the master's SDO writes, else the EDS defaults)."""
        self.node.rpdo.read(from_od=False)
        self.node.tpdo.read(from_od=False)
        self._sync_count = 0
        self._sent_tpdo = {}
        if not self._rpdo_callbacks_added:
            for pdo in self.node.rpdo.map.values():
                pdo.add_callback(self._on_rpdo)
            self._rpdo_callbacks_added = True
        self._pdo_ready = True

    def _on_rpdo(self, pdo) -> None:
        with self.lock:
            if MockFault.DROP_RPDO in self.faults:
                return
            expected = sum(var.length for var in pdo.map) // 8
            if len(pdo.data) != expected:
                # CiA 301: a PDO of the wrong length is not processed; EMCY 0x8210 (too short) or
                # 0x8220 (too long), communication error in the error register
                self._pdo_length_error = True
                register = ds.ERROR_REGISTER_GENERIC | ERROR_REGISTER_COMMUNICATION | self._param(0x1001)
                self._store(0x1001, register)
                self.node.emcy.send(EMCY_PDO_LENGTH if len(pdo.data) < expected else EMCY_PDO_LENGTH_EXCEEDED,
                                    register)
                self._note(f"RPDO 0x{pdo.cob_id:X} of {len(pdo.data)} bytes (expected {expected}) not processed")
                return
            if self._pdo_length_error:        # the communication error is gone
                self._pdo_length_error = False
                register = self._param(0x1001) & ~ERROR_REGISTER_COMMUNICATION
                register = 0 if register == ds.ERROR_REGISTER_GENERIC and not self.fault_code else register
                self._store(0x1001, register)
                if not self.fault_code:
                    self.node.emcy.reset(register)
            for var in pdo.map:
                if var.length:
                    self._pending[(var.index, var.subindex)] = bytes(var.get_data())

    # --- object dictionary access ---------------------------------------------------------------
    def _param(self, index: int, subindex: int = 0) -> int:
        obj = self.node._find_object(index, subindex)
        return obj.decode_raw(self.node.get_data(index, subindex))

    def _store(self, index: int, value: int, subindex: int = 0) -> None:
        obj = self.node._find_object(index, subindex)
        self.node.data_store.setdefault(index, {})[subindex] = obj.encode_raw(int(value))

    def _note(self, what: str) -> None:
        self.log.append((self.t, what))

    # --- fault injection ---------------------------------------------------------------------
    def inject(self, kind: MockFault | str, cycles: int = 1, side: str = "max") -> None:
        """Give the drive a fault (see drivers/mock/faults.py for what each one does)."""
        kind = MockFault(kind)
        with self.lock:
            self.faults[kind] = {"cycles": cycles, "side": side, "at": self.t,
                                 "position": self.axis.position}
            if kind == MockFault.FROZEN_ENCODER:
                # velocity actual is derived from the encoder too, so it reads zero
                self._frozen = (self._position_counts(), 0)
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
                    self.node.nmt.start_heartbeat(self._param(ds.HEARTBEAT_PRODUCER_TIME))
            self._note("clear " + ",".join(k.value for k in kinds))

    # --- the SYNC ----------------------------------------------------------------------------------
    def on_sync(self, counter: int, sync_age: float = 0.0) -> None:
        """`sync_age`: wall clock, how long ago the SYNC was sent. A real drive latches its encoder at
        the SYNC edge; a mock that gets to the SYNC late reports where the axis was at that edge."""
        with self.lock:
            self._counter = counter
            self._sync_age = min(max(0.0, sync_age), MAX_SYNC_AGE)
            operational = self.node.nmt.state == "OPERATIONAL" and self._pdo_ready
            if operational:
                self._apply_rpdos()
            self._supervise()
            if self.simulated:
                self._produce_heartbeat()
            if operational:
                self._send_tpdos(counter)
            self._since_sync = 0.0
            if self.simulated:
                dt = self._cycle_period()
                if self.steps_axis:
                    self.step(dt)
                else:   # the world steps the axis: command the end-of-cycle setpoint once
                    self._since_sync = dt
                    self._drive_axis(dt)
                    jam = self.faults.get(MockFault.FOLLOWING_ERROR)
                    if jam is not None:   # a jammed mechanism: undo what the world moved
                        self.axis.state.position, self.axis.state.velocity = jam["position"], 0.0
                self.t += dt
            self._count_down()

    def _count_down(self) -> None:
        for kind in (MockFault.DROP_TPDO, MockFault.DELAY_TPDO, MockFault.DROP_RPDO):
            entry = self.faults.get(kind)
            if entry is not None:
                entry["cycles"] -= 1
                if entry["cycles"] <= 0:
                    del self.faults[kind]

    def _apply_rpdos(self) -> None:
        pending, self._pending = self._pending, {}
        for (index, subindex), data in pending.items():
            self.node.data_store.setdefault(index, {})[subindex] = data
        cw = self._param(ds.CONTROLWORD)
        self._state_machine(cw)
        self._last_cw = cw

    def _state_machine(self, cw: int) -> None:
        state = self.state
        shutdown = cw & 0x87 == 0x06
        switch_on = cw & 0x8F == 0x07
        enable = cw & 0x8F == 0x0F
        disable_voltage = cw & 0x82 == 0x00
        quick_stop = cw & 0x86 == 0x02
        fault_reset = bool(cw & ds.CW_FAULT_RESET_BIT) and not self._last_cw & ds.CW_FAULT_RESET_BIT
        new_state = state
        if state == ds.FAULT:
            if fault_reset and not self._fault_cause_present():
                new_state = ds.SWITCH_ON_DISABLED
                self.fault_code = 0
                self._store(ds.ERROR_CODE, 0)
                self._store(0x1001, 0)
                self.node.emcy.reset()
        elif state == ds.FAULT_REACTION_ACTIVE:
            pass
        elif disable_voltage:
            new_state = ds.SWITCH_ON_DISABLED
        elif state == ds.SWITCH_ON_DISABLED:
            new_state = ds.READY_TO_SWITCH_ON if shutdown else state
        elif state == ds.READY_TO_SWITCH_ON:
            # enable operation from READY TO SWITCH ON is transition 3 then 4
            new_state = (ds.SWITCHED_ON if switch_on else ds.OPERATION_ENABLED if enable
                         else ds.SWITCH_ON_DISABLED if quick_stop else state)
        elif state == ds.SWITCHED_ON:
            new_state = (ds.OPERATION_ENABLED if enable else ds.READY_TO_SWITCH_ON if shutdown
                         else ds.SWITCH_ON_DISABLED if quick_stop else state)
        elif state == ds.OPERATION_ENABLED:
            new_state = (ds.QUICK_STOP_ACTIVE if quick_stop else ds.SWITCHED_ON if switch_on
                         else ds.READY_TO_SWITCH_ON if shutdown else state)
        elif state == ds.QUICK_STOP_ACTIVE:
            stopped = self._ramp is None
            if enable and stopped and self._param(ds.QUICK_STOP_OPTION) in (5, 6, 7, 8):
                new_state = ds.OPERATION_ENABLED   # transition 16
        if new_state != state:
            self._enter(new_state)
        if self.state == ds.OPERATION_ENABLED:
            self._mode_commands(cw)

    def _enter(self, state: str) -> None:
        old, self.state = self.state, state
        self._store(ds.STATUSWORD, self._statusword())
        if state in (ds.QUICK_STOP_ACTIVE, ds.FAULT_REACTION_ACTIVE):
            self._ramp = [self.axis.position, self.axis.velocity]
        if state == ds.OPERATION_ENABLED:
            self.axis.hold()      # enabling never jumps: start from where the axis is
            self._csp_to = None
            self._pp_target = None
            self._ferr_time = 0.0
            self._following_error_flag = False
        self._note(f"{old} -> {state}")

    def _mode_commands(self, cw: int) -> None:
        mode = self._param(ds.MODES_OF_OPERATION)
        self._store(ds.MODES_DISPLAY, mode)
        rising = bool(cw & ds.CW_NEW_SETPOINT_BIT) and not self._last_cw & ds.CW_NEW_SETPOINT_BIT
        if mode == ds.CSP:
            self._csp_from = self.axis.state.setpoint if self._csp_to is not None else self.axis.position
            self._csp_to = self._limit(self._target_metres())
        else:
            self._csp_to = None
        if mode == ds.PROFILE_POSITION and rising:
            self._pp_target = self._limit(self._target_metres())
            if self._ramp is None:
                self._ramp = [self.axis.position, self.axis.velocity]
        if mode == ds.HOMING:
            if rising:
                self._start_homing()
        else:
            self._homing = False

    # --- supervision --------------------------------------------------------------------------
    def _fault_cause_present(self) -> bool:
        # a forced switch persists until cleared; a real end-of-travel hit may be reset to move away
        return MockFault.LIMIT_SWITCH in self.faults

    def _limit_switch(self) -> Optional[str]:
        forced = self.faults.get(MockFault.LIMIT_SWITCH)
        if forced is not None:
            return "min" if forced["side"] == "min" else "max"
        if self.axis.state.at_limit_min:
            return "min"
        if self.axis.state.at_limit_max:
            return "max"
        return None

    def _supervise(self) -> None:
        limit = self._limit_switch()
        hit = limit is not None and limit != self._limit_before   # a switch that just became active
        self._limit_before = limit
        self._store(ds.DIGITAL_INPUTS, (1 if limit == "min" else 0) | (2 if limit == "max" else 0))
        if self.state in (ds.FAULT, ds.FAULT_REACTION_ACTIVE):
            return
        if MockFault.OVER_CURRENT in self.faults:
            del self.faults[MockFault.OVER_CURRENT]   # a one-off event; the reset clears it
            self._fault(ds.EMCY_CONTINUOUS_OVER_CURRENT, ds.ERROR_REGISTER_CURRENT)
            return
        if hit and not self._homing and self.state == ds.OPERATION_ENABLED:
            self._fault(ds.EMCY_REFERENCE_LIMIT, ds.ERROR_REGISTER_GENERIC, data=limit.encode())
            return
        if self.state == ds.OPERATION_ENABLED and not self._homing:
            window = self._param(ds.FOLLOWING_ERROR_WINDOW)
            timeout = self._param(ds.FOLLOWING_ERROR_TIMEOUT) * 1e-3
            ferr = abs(self.config.to_counts(self.axis.following_error))
            self._ferr_time = self._ferr_time + self._dt_since_sync() if ferr > window else 0.0
            self._following_error_flag = ferr > window
            if ferr > window and self._ferr_time >= timeout:
                self._fault(ds.EMCY_FOLLOWING_ERROR, ds.ERROR_REGISTER_DEVICE_PROFILE)

    def _dt_since_sync(self) -> float:
        return self._cycle_period()

    def _cycle_period(self) -> float:
        return self._param(ds.COMMUNICATION_CYCLE_PERIOD) * 1e-6

    def _fault(self, code: int, register: int, data: bytes = b"") -> None:
        register |= ds.ERROR_REGISTER_GENERIC      # CiA 301: bit 0 is set whenever any error is
        self.fault_code = code
        self._store(ds.ERROR_CODE, code)
        self._store(0x1001, register)
        self.node.emcy.send(code, register, data[:5])
        self._enter(ds.FAULT_REACTION_ACTIVE)
        self._note(f"fault 0x{code:04X}")

    def _produce_heartbeat(self) -> None:
        period = self._param(ds.HEARTBEAT_PRODUCER_TIME) * 1e-3
        if period <= 0 or MockFault.HEARTBEAT_STOP in self.faults:
            return
        if self._last_heartbeat is None or self.t - self._last_heartbeat >= period - 1e-9:
            self.node.network.send_message(0x700 + self.node.id, [self.node.nmt._state])
            self._last_heartbeat = self.t

    # --- actual values --------------------------------------------------------------------------
    def _position_counts(self) -> int:
        return self.config.to_counts(self.axis.position) + self._offset_counts

    def _velocity_counts(self) -> int:
        return self.config.to_counts(self.axis.velocity)

    def _statusword(self) -> int:
        sw = ds.STATE_BITS[self.state] | ds.SW_REMOTE
        if self.state in (ds.SWITCHED_ON, ds.OPERATION_ENABLED, ds.QUICK_STOP_ACTIVE, ds.FAULT_REACTION_ACTIVE):
            sw |= ds.SW_VOLTAGE_ENABLED
        mode = self._param(ds.MODES_OF_OPERATION)
        if self._limit_switch() is not None:
            sw |= ds.SW_INTERNAL_LIMIT
        if self.state == ds.OPERATION_ENABLED:
            if mode == ds.HOMING:
                sw |= (ds.SW_OP_SPECIFIC_12 if self._homing_attained else 0)
                sw |= (ds.SW_TARGET_REACHED if self._homing_attained or self._homing_error else 0)
                sw |= (ds.SW_OP_SPECIFIC_13 if self._homing_error else 0)
            elif mode == ds.CSP:
                sw |= ds.SW_OP_SPECIFIC_12 | (ds.SW_OP_SPECIFIC_13 if self._following_error_flag else 0)
                if abs(self.axis.following_error) * self.config.counts_per_metre <= self._param(0x6067):
                    sw |= ds.SW_TARGET_REACHED
            elif mode == ds.PROFILE_POSITION:
                if self._pp_target is not None and self._ramp is None:
                    sw |= ds.SW_TARGET_REACHED
                if self._last_cw & ds.CW_NEW_SETPOINT_BIT:
                    sw |= ds.SW_OP_SPECIFIC_12
        elif self.state == ds.QUICK_STOP_ACTIVE and self._ramp is None:
            sw |= ds.SW_TARGET_REACHED
        return sw

    def _send_tpdos(self, counter: int) -> None:
        if self._frozen is not None:
            position, velocity = self._frozen
        else:
            latched = self.axis.velocity * self._sync_age
            position, velocity = self._position_counts() - self.config.to_counts(latched), self._velocity_counts()
        if MockFault.ENCODER_JUMP in self.faults:
            position += self.config.to_counts(ENCODER_JUMP_M)
        self._store(ds.STATUSWORD, self._statusword())
        self._store(ds.POSITION_ACTUAL, position)
        self._store(ds.VELOCITY_ACTUAL, velocity)
        self._store(ds.FOLLOWING_ERROR_ACTUAL, self.config.to_counts(self.axis.following_error))
        self._store(0x6062, self.config.to_counts(self.axis.state.setpoint) + self._offset_counts)
        self._store(ds.SYNC_COUNTER_ECHO, counter)
        self._sync_count += 1
        frames = []
        for pdo in self.node.tpdo.map.values():
            kind = pdo.trans_type
            if not pdo.enabled or kind is None:
                continue
            for var in pdo.map:
                if var.length:
                    var.set_data(self.node.get_data(var.index, var.subindex))
            data = bytes(pdo.data)
            if 1 <= kind <= 240:       # synchronous: every kind-th SYNC
                due = self._sync_count % kind == 0
            elif kind == 0 or kind >= 254:
                # acyclic synchronous / event-driven: when the data changed (the mock samples its
                # actual values at the SYNC only, so an event-driven TPDO goes out at the SYNC after a change)
                due = data != self._sent_tpdo.get(pdo.cob_id)
            else:                      # 252/253: on remote request only
                due = False
            if due:
                self._sent_tpdo[pdo.cob_id] = data
                frames.append((pdo.cob_id, data))
        if MockFault.DROP_TPDO in self.faults:
            return
        network = self.node.network
        if MockFault.DELAY_TPDO in self.faults:
            late, self._delayed = self._delayed, frames
            for cob_id, data in late:
                network.send_message(cob_id, data)
            return
        for cob_id, data in self._delayed + frames:
            network.send_message(cob_id, data)
        self._delayed = []

    # --- motion -----------------------------------------------------------------------------------
    def _target_metres(self) -> float:
        return self.config.to_metres(self._param(ds.TARGET_POSITION) - self._offset_counts)

    def _limit(self, position: float) -> float:
        low = self._param(ds.SOFTWARE_POSITION_LIMIT, 1) - self._offset_counts
        high = self._param(ds.SOFTWARE_POSITION_LIMIT, 2) - self._offset_counts
        a, b = sorted((self.config.to_metres(low), self.config.to_metres(high)))
        return min(max(position, a), b)

    def step(self, dt: float) -> None:
        """Advance the drive's servo and the axis by dt in servo-rate sub-steps
        (sim: one cycle per SYNC; wall: called by the rig's servo thread)."""
        with self.lock:
            n = max(1, int(math.ceil(dt / SERVO_PERIOD - 1e-9)))
            h = dt / n
            for _ in range(n):
                self._since_sync += h
                self._drive_axis(h)
                jam = self.faults.get(MockFault.FOLLOWING_ERROR)
                if jam is None:
                    self.axis.step(h)
                else:  # jammed mechanism: the axis does not move whatever the drive does
                    self.axis.state.velocity = 0.0
                    self.axis.state.position = jam["position"]

    def _ramp_step(self, dt: float, deceleration: float, target: Optional[float] = None,
                   max_velocity: float = math.inf) -> bool:
        """Advance the ramp toward standstill (target None) or to `target`; True when finished."""
        p, v = self._ramp
        deceleration = min(deceleration, RAMP_MARGIN * self.axis.limits.max_acceleration)
        dv = deceleration * dt
        if target is None:
            v = math.copysign(max(abs(v) - dv, 0.0), v)
        else:
            remaining = target - p
            v_des = math.copysign(min(max_velocity, math.sqrt(2.0 * deceleration * abs(remaining))), remaining)
            v = v + min(max(v_des - v, -dv), dv)
        p += v * dt
        done = v == 0.0 if target is None else abs(target - p) <= abs(v) * dt + 1e-9 and abs(v) <= dv
        if target is not None and done:
            p, v = target, 0.0
        self._ramp = [p, v]
        self.axis.command(p, v)
        return done and abs(self.axis.velocity) <= STILL_VELOCITY

    def _drive_axis(self, dt: float) -> None:
        """What the drive's position loop is told to do this step, by state and mode."""
        cpm = self.config.counts_per_metre
        state = self.state
        self.axis.enabled = state in (ds.OPERATION_ENABLED, ds.QUICK_STOP_ACTIVE, ds.FAULT_REACTION_ACTIVE)
        if state == ds.QUICK_STOP_ACTIVE and self._ramp is not None:
            if self._ramp_step(dt, self._param(ds.QUICK_STOP_DECELERATION) / cpm):
                self._ramp = None
                self._note("quick stop complete")
                if self._param(ds.QUICK_STOP_OPTION) in (1, 2, 3, 4):
                    self._enter(ds.SWITCH_ON_DISABLED)
            return
        if state == ds.FAULT_REACTION_ACTIVE:
            if self._ramp is None or self._ramp_step(dt, self._param(ds.QUICK_STOP_DECELERATION) / cpm):
                self._ramp = None
                self._enter(ds.FAULT)
            return
        if state != ds.OPERATION_ENABLED:
            return
        mode = self._param(ds.MODES_OF_OPERATION)
        if mode == ds.CSP and self._csp_to is not None:
            # linear interpolation: the target sent with one SYNC is reached at the next one
            alpha = min(self._since_sync / self._cycle_period(), 1.0)
            setpoint = self._csp_from + alpha * (self._csp_to - self._csp_from)
            velocity = self.config.to_metres(self._param(ds.VELOCITY_OFFSET))
            self.axis.command(setpoint, velocity if self._csp_to == self._target_metres() else 0.0)
        elif mode == ds.PROFILE_POSITION and self._pp_target is not None and self._ramp is not None:
            if self._ramp_step(dt, self._param(ds.PROFILE_ACCELERATION) / cpm, self._pp_target,
                               self._param(ds.PROFILE_VELOCITY) / cpm):
                self._ramp = None
        elif mode == ds.HOMING and self._homing:
            self._homing_step(dt)

    # --- homing ------------------------------------------------------------------------------------
    def _start_homing(self) -> None:
        self._homing, self._homing_attained, self._homing_error = True, False, False
        method = self._param(ds.HOMING_METHOD)
        if method in (35, 37):       # the current position is the home position
            self._set_home()
        elif method in (17, 18):     # move to the negative / positive limit switch
            self._ramp = [self.axis.position, self.axis.velocity]
        else:
            self._homing, self._homing_error = False, True
            self._note(f"homing method {method} not supported")

    def _set_home(self) -> None:
        home = self._param(ds.HOME_OFFSET)
        self._offset_counts = home - self.config.to_counts(self.axis.position)
        self._homing, self._homing_attained = False, True
        self._limit_before = self._limit_switch()   # homed on the switch: no "hit" to report
        self.axis.hold()
        self._note("homing attained")

    def _homing_step(self, dt: float) -> None:
        method = self._param(ds.HOMING_METHOD)
        side = "min" if method == 17 else "max"
        if self._limit_switch() == side:
            self._ramp = None
            self._set_home()
            return
        speed = self._param(ds.HOMING_SPEEDS, 1) / self.config.counts_per_metre
        direction = -1.0 if side == "min" else 1.0
        if self.config.invert:
            direction = -direction
        p, v = self._ramp
        acc = self._param(ds.HOMING_ACCELERATION) / self.config.counts_per_metre
        v = v + min(max(direction * speed - v, -acc * dt), acc * dt)
        p += v * dt
        self._ramp = [p, v]
        self.axis.command(p, v)
