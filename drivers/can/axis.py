"""Master side of one CiA 402 axis: a canopen RemoteNode, its PDOs, and the state machine.

Per cycle the bus calls `write_rpdos` (controlword + target before the SYNC), then, once the TPDOs of
that SYNC are in, `finish_cycle` which turns them into an `EncoderSample` and runs the master-side
supervision (missed PDOs, frozen encoder, drive fault seen in the statusword). Faults are returned
to the bus, which owns the reaction (quick stop of every axis).

Positions cross this module in metres; counts exist only on the wire (`AxisConfig` scales them).
"""
from __future__ import annotations

import struct
import threading
from dataclasses import dataclass
from typing import Optional

import canopen

from needle.drivers.can import cia402 as ds
from needle.drivers.can import pdo_layout
from needle.drivers.can.config import DEFAULT_EDS, AxisConfig, StageBusConfig
from needle.drivers.can.errors import DriveError, MotionRefused
from needle.types import AxisStatus, EncoderSample

FROZEN_ENCODER_CYCLES = 5   # identical position counts this many cycles while the setpoint is away


@dataclass(frozen=True)
class Feedback:
    """The actual values of one SYNC, as sent by the drive (counts)."""

    counter: int
    statusword: int
    position: int
    velocity: int
    following_error: int


@dataclass(frozen=True)
class AxisFault:
    code: str
    message: str
    data: dict


@dataclass(frozen=True)
class DriveIdentity:
    """What the drive says it is (0x1000, 0x1018, 0x6502), read at start."""

    device_type: int
    vendor_id: int
    product_code: int
    revision: Optional[int]
    serial: Optional[int]
    supported_modes: Optional[int]      # None: the drive has no 0x6502

    def describe(self) -> str:
        modes = "?" if self.supported_modes is None else " ".join(
            name for mode, name in ds.MODE_NAMES.items() if self.supported_modes >> ds.MODE_SUPPORT_BIT[mode] & 1)
        revision = "?" if self.revision is None else f"0x{self.revision:X}"
        return (f"vendor 0x{self.vendor_id:X}, product 0x{self.product_code:X}, revision {revision}, "
                f"device type 0x{self.device_type:X}, modes {modes}")


SKIPPABLE_SETTINGS = (ds.COMMUNICATION_CYCLE_PERIOD, ds.INTERPOLATION_TIME_PERIOD, ds.FOLLOWING_ERROR_WINDOW,
                      ds.FOLLOWING_ERROR_TIMEOUT, ds.SOFTWARE_POSITION_LIMIT, ds.PROFILE_DECELERATION,
                      ds.HOMING_SPEEDS)


class Cia402Axis:
    def __init__(self, config: AxisConfig, bus_config: StageBusConfig, network: canopen.Network):
        self.config = config
        self.bus_config = bus_config
        self.name = config.name
        eds = config.eds or DEFAULT_EDS
        self.who = f"axis '{self.name}' (node {config.node_id}, {eds.name})"
        self.node = canopen.RemoteNode(config.node_id, pdo_layout.load_od(eds, config.node_id, self.who))
        self.node.sdo.RESPONSE_TIMEOUT = bus_config.sdo_timeout
        network.add_node(self.node)
        self.layout: Optional[pdo_layout.PdoLayout] = None
        self.identity: Optional[DriveIdentity] = None
        self.skipped: list[int] = []             # settings the drive's EDS has no object for
        self._cond = threading.Condition()
        self._echo = False                       # TPDOs carry the SYNC counter (0x2010)
        self._sync_counter = 0                   # the last SYNC sent (freshness without the echo)
        self._assembling: dict[int, int] = {}    # actual values of the SYNC being received
        self._assembling_counter: Optional[int] = None
        self._received: set[int] = set()         # TPDO numbers of that SYNC in so far
        self._latest: Optional[Feedback] = None  # last SYNC whose TPDOs are all in
        self._fresh_counter: Optional[int] = None
        # commanded side
        self.target_state = ds.SWITCH_ON_DISABLED
        self.cyclic_mode = ds.CSP if (config.mode or bus_config.mode) == "csp" else ds.PROFILE_POSITION
        self.mode = self.cyclic_mode
        self._target_counts: Optional[int] = None
        self._target_velocity_counts = 0
        self._pp_new_setpoint = False
        self._homing_requested = False
        self._homing_started_with: Optional[Feedback] = None
        self.homed = False
        self.quick_stop_latched = False
        self.fault_latched: Optional[str] = None
        self.parking = False                     # close(): stop, then SWITCH ON DISABLED
        self._fault_reset_phase = 0
        self._reset_grace = 0
        self._last_cw = 0
        # supervision
        self.missed_cycles = 0
        self._frozen_cycles = 0
        self._last_position_counts: Optional[int] = None
        self._clamped = False
        self.last_sample: Optional[EncoderSample] = None
        self.seen_operational = False   # set by the first OPERATIONAL heartbeat

    # --- SDO access that names what failed ---------------------------------------------------
    def _has(self, index: int, subindex: int = 0) -> bool:
        obj = self.node.object_dictionary.get(index)
        return obj is not None and (subindex == 0 and not hasattr(obj, "subindices") or
                                    hasattr(obj, "subindices") and subindex in obj)

    def _sdo(self, index: int, subindex: int = 0):
        entry = self.node.sdo[index]
        return entry[subindex] if hasattr(self.node.object_dictionary[index], "subindices") else entry

    def _read(self, index: int, subindex: int = 0, required: bool = True) -> Optional[int]:
        if not self._has(index, subindex):
            if required:
                raise DriveError(f"{self.who}: the EDS has no 0x{index:04X}:{subindex}, which every CANopen "
                                 "device must have")
            return None
        try:
            return self._sdo(index, subindex).raw
        except canopen.SdoAbortedError as exc:
            if required:
                raise DriveError(f"{self.who}: reading 0x{index:04X}:{subindex} was refused ({exc})") from None
            return None
        except canopen.SdoCommunicationError as exc:
            raise DriveError(f"{self.who}: no SDO answer reading 0x{index:04X}:{subindex} ({exc}); is the "
                             "drive powered, on this bus and at this node id?") from None

    def _write(self, index: int, value: int, subindex: int = 0) -> None:
        if not self._has(index, subindex):
            if index in SKIPPABLE_SETTINGS:
                self.skipped.append(index)
                return
            raise DriveError(f"{self.who}: the EDS has no 0x{index:04X}:{subindex}, which the master must set")
        try:
            self._sdo(index, subindex).raw = value
        except (canopen.SdoCommunicationError, canopen.SdoAbortedError) as exc:
            raise DriveError(f"{self.who}: writing {value} to 0x{index:04X}:{subindex} failed ({exc})") from None
        except (ValueError, OverflowError, struct.error) as exc:
            raise DriveError(f"{self.who}: {value} does not fit 0x{index:04X}:{subindex} ({exc}); check the "
                             "axis' scaling (counts_per_metre) and limits") from None

    # --- start: identity, then configuration over SDO (pre-operational) ----------------------
    def read_identity(self) -> DriveIdentity:
        cfg = self.config
        identity = DriveIdentity(device_type=self._read(ds.DEVICE_TYPE), vendor_id=self._read(ds.IDENTITY, 1),
                                 product_code=self._read(ds.IDENTITY, 2, required=False) or 0,
                                 revision=self._read(ds.IDENTITY, 3, required=False),
                                 serial=self._read(ds.IDENTITY, 4, required=False),
                                 supported_modes=self._read(ds.SUPPORTED_DRIVE_MODES, required=False))
        if identity.device_type & 0xFFFF != ds.CIA402_PROFILE:
            raise DriveError(f"{self.who}: device type 0x{identity.device_type:X} is not a CiA 402 drive "
                             f"(profile {identity.device_type & 0xFFFF}, expected 402)")
        for key, expected, actual in (("vendor_id", cfg.vendor_id, identity.vendor_id),
                                      ("product_code", cfg.product_code, identity.product_code)):
            if expected is not None and expected != actual:
                raise DriveError(f"{self.who}: {key} is 0x{actual:X}, the configuration expects 0x{expected:X} "
                                 "(wrong drive at this node id?)")
        modes = identity.supported_modes
        if modes is not None and not modes >> ds.MODE_SUPPORT_BIT[self.cyclic_mode] & 1:
            raise DriveError(f"{self.who}: the drive does not support {ds.MODE_NAMES[self.cyclic_mode]} "
                             f"(0x6502 = 0x{modes:X}); set this axis' mode to one it supports")
        self.identity = identity
        return identity

    def configure(self) -> None:
        cfg, bus = self.config, self.bus_config
        cpm = cfg.counts_per_metre
        od = self.node.object_dictionary
        self._write(ds.HEARTBEAT_PRODUCER_TIME, int(round(bus.heartbeat_period * 1000)))
        self._write(ds.COMMUNICATION_CYCLE_PERIOD, int(round(bus.cycle_period * 1e6)))
        self._write(ds.INTERPOLATION_TIME_PERIOD, int(round(bus.cycle_period * 1000)), 1)
        self._write(ds.INTERPOLATION_TIME_PERIOD, -3, 2)
        self._write(ds.FOLLOWING_ERROR_WINDOW, int(round(cfg.following_error_window * cpm)))
        self._write(ds.FOLLOWING_ERROR_TIMEOUT, int(round(cfg.following_error_timeout * 1000)))
        low, high = sorted((cfg.to_counts(cfg.soft_limit_min), cfg.to_counts(cfg.soft_limit_max)))
        self._write(ds.SOFTWARE_POSITION_LIMIT, low, 1)
        self._write(ds.SOFTWARE_POSITION_LIMIT, high, 2)
        self._write(ds.QUICK_STOP_DECELERATION, int(round(cfg.quick_stop_deceleration * cpm)))
        self._write(ds.PROFILE_VELOCITY, int(round(cfg.profile_velocity * cpm)))
        self._write(ds.PROFILE_ACCELERATION, int(round(cfg.profile_acceleration * cpm)))
        self._write(ds.PROFILE_DECELERATION, int(round(cfg.profile_acceleration * cpm)))
        self._write(ds.HOMING_METHOD, cfg.homing_method)
        self._write(ds.HOMING_SPEEDS, int(round(cfg.homing_speed * cpm)), 1)
        self._write(ds.MODES_OF_OPERATION, self.mode)
        try:
            if bus.configure_pdos:
                wanted = pdo_layout.wanted_layout(od, bus.velocity_feedforward)
                pdo_layout.check_writable_layout(od, wanted, self.who)
                self._write_pdo_layout(wanted)
                source = "the layout written"
            else:
                self.node.rpdo.read(from_od=True)
                self.node.tpdo.read(from_od=True)
                source = "the drive's EDS (configure_pdos = false)"
        except (canopen.SdoCommunicationError, canopen.SdoAbortedError) as exc:
            raise DriveError(f"{self.who}: PDO configuration by SDO failed ({exc})") from None
        self.layout = pdo_layout.used_layout(self.node, self.who, source)
        self._echo = ds.SYNC_COUNTER_ECHO in self.layout.tx_objects() and pdo_layout.has_sync_echo(od)
        self.node.rpdo.subscribe()
        for number in self.layout.tpdo:
            self.node.tpdo[number].add_callback(lambda pdo, n=number: self._on_tpdo(n, pdo))

    def _write_pdo_layout(self, layout: pdo_layout.PdoLayout) -> None:
        for maps, wanted in ((self.node.rpdo, layout.rpdo), (self.node.tpdo, layout.tpdo)):
            for number, pdo in maps.map.items():
                if number not in wanted:
                    # a PDO the master does not use must not run (e.g. an EDS default TPDO3 on every SYNC)
                    pdo.read(from_od=True)
                    if pdo.enabled:
                        pdo.enabled = False
                        pdo.save()
                    continue
                pdo.clear()
                for index in wanted[number]:
                    pdo.add_variable(index)
                pdo.cob_id = pdo.predefined_cob_id
                pdo.trans_type = ds.SYNCHRONOUS
                pdo.enabled = True
                pdo.save()

    def set_mode(self, mode: int) -> None:
        try:
            self.node.sdo[ds.MODES_OF_OPERATION].raw = mode
        except (canopen.SdoCommunicationError, canopen.SdoAbortedError) as exc:
            raise DriveError(f"axis '{self.name}': cannot set mode of operation {mode}: {exc}") from None
        self.mode = mode

    # --- reception (notifier thread) --------------------------------------------------------
    def sync_sent(self, counter: int) -> None:
        """The bus is about to send SYNC `counter`: TPDOs without the echo belong to it from now on."""
        with self._cond:
            self._sync_counter = counter

    def _on_tpdo(self, number: int, pdo) -> None:
        with self._cond:
            values = {var.index: var.raw for var in pdo.map if var.length}
            if ds.SYNC_COUNTER_ECHO in values and self._echo:
                counter = values.pop(ds.SYNC_COUNTER_ECHO)
            elif self._echo:     # the echo rides in another TPDO of the same SYNC, sent before this one
                counter = self._assembling_counter if self._assembling_counter is not None else -1
            else:
                counter = self._sync_counter
            if counter != self._assembling_counter:
                self._assembling, self._received, self._assembling_counter = {}, set(), counter
            self._assembling.update(values)
            self._received.add(number)
            if self._received >= set(self.layout.tpdo):
                a = self._assembling
                self._latest = Feedback(counter, a[ds.STATUSWORD], a[ds.POSITION_ACTUAL], a[ds.VELOCITY_ACTUAL],
                                        a.get(ds.FOLLOWING_ERROR_ACTUAL, 0))
                self._received = set()
                self._cond.notify_all()

    def wait_for(self, counter: int, deadline_s: float) -> bool:
        """Block (wall time) until the TPDO pair of SYNC `counter` is in; False on timeout."""
        with self._cond:
            return self._cond.wait_for(lambda: self._latest is not None and self._latest.counter == counter,
                                       timeout=max(deadline_s, 0.0))

    @property
    def feedback(self) -> Optional[Feedback]:
        with self._cond:
            return self._latest

    @property
    def state(self) -> str:
        fb = self.feedback
        return ds.NOT_READY if fb is None else ds.state_from_statusword(fb.statusword)

    # --- commands ---------------------------------------------------------------------------
    @property
    def accepts_motion(self) -> bool:
        return (self.fault_latched is None and not self.quick_stop_latched and not self._homing_requested
                and self.state == ds.OPERATION_ENABLED and self.target_state == ds.OPERATION_ENABLED)

    def set_target(self, position: float, velocity: float = 0.0) -> bool:
        """Setpoint for the next SYNC. Returns True when clamped to the software limits."""
        if not self.accepts_motion:
            reason = (f"fault {self.fault_latched}" if self.fault_latched else
                      "quick stop latched" if self.quick_stop_latched else
                      "homing" if self._homing_requested else f"state {self.state}")
            raise MotionRefused(f"axis '{self.name}': motion command refused ({reason}); "
                                "reset faults and enable the axis first")
        cfg = self.config
        clamped = min(max(position, cfg.soft_limit_min), cfg.soft_limit_max)
        counts = cfg.to_counts(clamped)
        if self.mode == ds.PROFILE_POSITION and counts != self._target_counts:
            self._pp_new_setpoint = True
        self._target_counts = counts
        self._target_velocity_counts = 0 if clamped != position else cfg.to_counts(velocity)
        return clamped != position

    def enable(self) -> None:
        self.target_state = ds.OPERATION_ENABLED

    def disable(self) -> None:
        self.target_state = ds.SWITCH_ON_DISABLED

    def latch_quick_stop(self) -> None:
        self.quick_stop_latched = True

    def latch_fault(self, code: str) -> None:
        if self.fault_latched is None:
            self.fault_latched = code
        self.quick_stop_latched = True

    def request_fault_reset(self) -> None:
        """Clear the master's latches; a drive in FAULT gets a fault-reset edge. Re-enable afterwards."""
        self.fault_latched = None
        self.quick_stop_latched = False
        self.missed_cycles = 0
        self._frozen_cycles = 0
        self._homing_requested = False
        self.target_state = ds.SWITCH_ON_DISABLED
        in_fault = self.state in (ds.FAULT, ds.FAULT_REACTION_ACTIVE)
        self._fault_reset_phase = 2 if in_fault else 0
        # cycles the drive may still report FAULT before the reset counts as failed
        self._reset_grace = 4 if in_fault else 0

    def start_homing(self) -> None:
        if self.fault_latched is not None or self.quick_stop_latched:
            raise MotionRefused(f"axis '{self.name}': homing refused (fault or quick stop latched)")
        self.set_mode(ds.HOMING)
        self.homed = False
        self._homing_requested = True
        # CSP sets the same statusword bits (12: following, 10: target reached) that mean "homing
        # attained": only answers to SYNCs after this point count
        self._homing_started_with = self.feedback
        self.target_state = ds.OPERATION_ENABLED

    def finish_homing(self, succeeded: bool = True) -> None:
        self._homing_requested = False
        fb = self.feedback
        if fb is not None:  # the position was re-referenced: hold the new actual value
            self._target_counts = fb.position
            self._target_velocity_counts = 0
        self.homed = succeeded
        self.set_mode(self.cyclic_mode)

    def _homing_feedback(self) -> Optional[Feedback]:
        fb = self.feedback
        if fb is None or self.mode != ds.HOMING or fb is self._homing_started_with:
            return None
        return fb

    @property
    def homing_done(self) -> bool:
        fb = self._homing_feedback()
        return fb is not None and bool(fb.statusword & ds.SW_OP_SPECIFIC_12) and bool(fb.statusword & ds.SW_TARGET_REACHED)

    @property
    def homing_failed(self) -> bool:
        fb = self._homing_feedback()
        return fb is not None and bool(fb.statusword & ds.SW_OP_SPECIFIC_13)

    def park(self) -> None:
        """Shutting down: brake to standstill with the quick-stop ramp, then disable voltage, so the
        drive is left SWITCH ON DISABLED (a drive in FAULT stays there: its fault is not acknowledged)."""
        self.parking = True
        self.target_state = ds.SWITCH_ON_DISABLED

    def _parking_controlword(self, state: str) -> int:
        fb = self.feedback
        moving = fb is not None and abs(self.config.to_metres(fb.velocity)) > self.bus_config.stopped_velocity
        if moving and state in (ds.OPERATION_ENABLED, ds.QUICK_STOP_ACTIVE):
            return ds.CW_QUICK_STOP
        return ds.CW_DISABLE_VOLTAGE

    def _controlword(self) -> int:
        state = self.state
        if self.parking:
            return self._parking_controlword(state)
        if self._fault_reset_phase == 2:      # bit 7 low first, so the next cycle is a rising edge
            self._fault_reset_phase = 1
            return 0
        if self._fault_reset_phase == 1:
            self._fault_reset_phase = 0
            return ds.CW_FAULT_RESET_BIT
        if self.quick_stop_latched or self.fault_latched:
            return ds.CW_QUICK_STOP
        cw = ds.controlword_towards(state, self.target_state)
        if cw is None:  # already there: keep commanding it
            cw = ds.CW_ENABLE_OPERATION if self.target_state == ds.OPERATION_ENABLED else ds.CW_DISABLE_VOLTAGE
        if cw == ds.CW_ENABLE_OPERATION and state == ds.OPERATION_ENABLED:
            if self.mode == ds.HOMING and self._homing_requested:
                cw |= ds.CW_NEW_SETPOINT_BIT
            elif self.mode == ds.PROFILE_POSITION and self._pp_new_setpoint:
                # the drive takes a set-point on the rising edge of bit 4: after a cycle with it
                # high, send one with it low and keep the new set-point pending
                if not self._last_cw & ds.CW_NEW_SETPOINT_BIT:
                    cw |= ds.CW_NEW_SETPOINT_BIT | ds.CW_CHANGE_IMMEDIATELY_BIT
                    self._pp_new_setpoint = False
        return cw

    def _rpdo_with(self, index: int):
        for number, indices in self.layout.rpdo.items():
            if index in indices:
                return self.node.rpdo[number]
        return None

    def write_rpdos(self) -> None:
        """Fill and send the RPDOs for the coming SYNC. Called with the bus' send lock held."""
        fb = self.feedback
        if fb is not None and (self._target_counts is None or not self.accepts_motion):
            # not in motion control: hold the target on the actual position so enabling never jumps
            self._target_counts = fb.position
            self._target_velocity_counts = 0
        cw = self._controlword()
        self._last_cw = cw
        values = {ds.CONTROLWORD: cw,
                  ds.TARGET_POSITION: self._target_counts if self._target_counts is not None else 0,
                  ds.VELOCITY_OFFSET: self._target_velocity_counts if self.mode == ds.CSP else 0}
        for number, indices in self.layout.rpdo.items():
            rpdo = self.node.rpdo[number]
            for index in indices:
                if index in values:
                    rpdo[index].raw = values[index]
            rpdo.transmit()

    def send_quick_stop_now(self) -> None:
        """Out-of-cycle RPDO with the quick-stop controlword (fault reaction, not waiting for the cycle)."""
        rpdo = self._rpdo_with(ds.CONTROLWORD)
        rpdo[ds.CONTROLWORD].raw = ds.CW_QUICK_STOP
        rpdo.transmit()

    # --- per-cycle evaluation ---------------------------------------------------------------
    def finish_cycle(self, counter: int, sync_times: dict[int, float], now: float,
                     max_age: int = 0) -> tuple[EncoderSample | None, list[AxisFault]]:
        """`max_age`: SYNCs a fresh answer may lag (0 with the sim clock, which waits for it; 1 with
        the wall clock, where this SYNC's answer is usually still on the wire)."""
        faults: list[AxisFault] = []
        fb = self.feedback
        age = None if fb is None else (counter - fb.counter) % 240
        fresh = fb is not None and age <= max_age and fb.counter != self._fresh_counter
        if fresh:
            self._fresh_counter = fb.counter
            self.missed_cycles = 0
        else:
            self.missed_cycles += 1
            if self.missed_cycles == self.bus_config.max_missed_cycles:
                faults.append(AxisFault("PDO_TIMEOUT", f"axis '{self.name}': no actual values for "
                                        f"{self.missed_cycles} cycles", {"missed_cycles": self.missed_cycles}))
        if fb is None:
            return None, faults
        cfg = self.config
        state = ds.state_from_statusword(fb.statusword)
        in_fault = state in (ds.FAULT, ds.FAULT_REACTION_ACTIVE)
        if in_fault and self._reset_grace > 0:
            self._reset_grace -= 1
        elif not in_fault:
            self._reset_grace = 0
        if in_fault and self.fault_latched is None and self._reset_grace == 0:
            faults.append(AxisFault("DRIVE_FAULT", f"axis '{self.name}': drive reports {state}",
                                    {"statusword": fb.statusword}))
        if fresh:
            faults += self._check_encoder(fb)
        status = AxisStatus.NONE
        if state == ds.OPERATION_ENABLED:
            status |= AxisStatus.ENABLED
        if state in (ds.FAULT, ds.FAULT_REACTION_ACTIVE) or self.fault_latched:
            status |= AxisStatus.FAULT
        if state == ds.QUICK_STOP_ACTIVE or self.quick_stop_latched:
            status |= AxisStatus.QUICK_STOP
        if fb.statusword & ds.SW_TARGET_REACHED:
            status |= AxisStatus.TARGET_REACHED
        if self.homed:
            status |= AxisStatus.HOMED
        position = cfg.to_metres(fb.position)
        velocity = cfg.to_metres(fb.velocity)
        if position <= cfg.soft_limit_min or (fb.statusword & ds.SW_INTERNAL_LIMIT and velocity <= 0):
            status |= AxisStatus.LIMIT_MIN
        if position >= cfg.soft_limit_max or (fb.statusword & ds.SW_INTERNAL_LIMIT and velocity > 0):
            status |= AxisStatus.LIMIT_MAX
        if abs(velocity) > self.bus_config.stopped_velocity:
            status |= AxisStatus.MOVING
        if not fresh:
            status |= AxisStatus.STALE
        t = sync_times.get(fb.counter, now)
        self.last_sample = EncoderSample(t=t, axis=self.name, position=position, velocity=velocity, status=status)
        return self.last_sample, faults

    def _check_encoder(self, fb: Feedback) -> list[AxisFault]:
        """A position that does not change by a single count while the setpoint sits beyond the
        following-error window is an encoder that stopped reporting, not a jam (a jam is the
        drive's following-error fault)."""
        window = self.config.following_error_window * self.config.counts_per_metre
        away = self._target_counts is not None and abs(self._target_counts - fb.position) > window
        if self._last_position_counts == fb.position and away:
            self._frozen_cycles += 1
        else:
            self._frozen_cycles = 0
        self._last_position_counts = fb.position
        if self._frozen_cycles == FROZEN_ENCODER_CYCLES and self.fault_latched is None:
            return [AxisFault("ENCODER_FROZEN", f"axis '{self.name}': position actual stuck at "
                              f"{self.config.to_metres(fb.position) * 1e3:.3f} mm while the setpoint is "
                              f"{self.config.to_metres(self._target_counts) * 1e3:.3f} mm",
                              {"position_counts": fb.position})]
        return []

    def is_stopped(self) -> bool:
        """Standing still and not under motion control (the fault reaction is complete)."""
        fb = self.feedback
        if fb is None:
            return False
        state = ds.state_from_statusword(fb.statusword)
        slow = abs(self.config.to_metres(fb.velocity)) <= self.bus_config.stopped_velocity
        return slow and state != ds.OPERATION_ENABLED and state != ds.FAULT_REACTION_ACTIVE
