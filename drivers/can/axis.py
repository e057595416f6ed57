"""Master side of one CiA 402 axis: a canopen RemoteNode, its PDOs, and the state machine.

Per cycle the bus calls `write_rpdos` (controlword + target before the SYNC), then, once the TPDOs of
that SYNC are in, `finish_cycle` which turns them into an `EncoderSample` and runs the master-side
supervision (missed PDOs, frozen encoder, drive fault seen in the statusword). Faults are returned
to the bus, which owns the reaction (quick stop of every axis).

Positions cross this module in metres; counts exist only on the wire (`AxisConfig` scales them).
"""
from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Optional

import canopen

from needle.drivers.can import cia402 as ds
from needle.drivers.can.config import DEFAULT_EDS, AxisConfig, StageBusConfig
from needle.drivers.can.errors import DriveError, MotionRefused
from needle.drivers.types import AxisStatus, EncoderSample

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


class Cia402Axis:
    def __init__(self, config: AxisConfig, bus_config: StageBusConfig, network: canopen.Network):
        self.config = config
        self.bus_config = bus_config
        self.name = config.name
        eds = str(config.eds or DEFAULT_EDS)
        self.node = canopen.RemoteNode(config.node_id, eds)
        self.node.sdo.RESPONSE_TIMEOUT = bus_config.sdo_timeout
        network.add_node(self.node)
        self._cond = threading.Condition()
        self._pending_tpdo2 = False
        self._partial: tuple[int, int, int] | None = None   # TPDO1 (statusword, position, counter)
        self._latest: Optional[Feedback] = None             # last complete TPDO1 + TPDO2 pair
        self._fresh_counter: Optional[int] = None
        self._velocity_counts = 0
        self._ferr_counts = 0
        # commanded side
        self.target_state = ds.SWITCH_ON_DISABLED
        self.mode = ds.CSP if bus_config.mode == "csp" else ds.PROFILE_POSITION
        self._target_counts: Optional[int] = None
        self._target_velocity_counts = 0
        self._pp_new_setpoint = False
        self._homing_requested = False
        self._homing_started_with: Optional[Feedback] = None
        self.homed = False
        self.quick_stop_latched = False
        self.fault_latched: Optional[str] = None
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

    # --- configuration over SDO (pre-operational) ------------------------------------------
    def configure(self) -> None:
        cfg, bus = self.config, self.bus_config
        sdo = self.node.sdo
        cpm = cfg.counts_per_metre
        try:
            sdo[ds.HEARTBEAT_PRODUCER_TIME].raw = int(round(bus.heartbeat_period * 1000))
            sdo[ds.COMMUNICATION_CYCLE_PERIOD].raw = int(round(bus.cycle_period * 1e6))
            sdo[ds.INTERPOLATION_TIME_PERIOD][1].raw = int(round(bus.cycle_period * 1000))
            sdo[ds.INTERPOLATION_TIME_PERIOD][2].raw = -3
            sdo[ds.FOLLOWING_ERROR_WINDOW].raw = int(round(cfg.following_error_window * cpm))
            sdo[ds.FOLLOWING_ERROR_TIMEOUT].raw = int(round(cfg.following_error_timeout * 1000))
            low, high = sorted((cfg.to_counts(cfg.soft_limit_min), cfg.to_counts(cfg.soft_limit_max)))
            sdo[ds.SOFTWARE_POSITION_LIMIT][1].raw = low
            sdo[ds.SOFTWARE_POSITION_LIMIT][2].raw = high
            sdo[ds.QUICK_STOP_DECELERATION].raw = int(round(cfg.quick_stop_deceleration * cpm))
            sdo[ds.PROFILE_VELOCITY].raw = int(round(cfg.profile_velocity * cpm))
            sdo[ds.PROFILE_ACCELERATION].raw = int(round(cfg.profile_acceleration * cpm))
            sdo[ds.PROFILE_DECELERATION].raw = int(round(cfg.profile_acceleration * cpm))
            sdo[ds.HOMING_METHOD].raw = cfg.homing_method
            sdo[ds.HOMING_SPEEDS][1].raw = int(round(cfg.homing_speed * cpm))
            sdo[ds.MODES_OF_OPERATION].raw = self.mode
            if bus.configure_pdos:
                self._write_pdo_layout()
            else:
                self.node.rpdo.read(from_od=True)
                self.node.tpdo.read(from_od=True)
            self.node.rpdo.subscribe()
        except (canopen.SdoCommunicationError, canopen.SdoAbortedError) as exc:
            raise DriveError(f"axis '{self.name}' (node {cfg.node_id}): configuration by SDO failed: {exc}") from None
        self.node.tpdo[1].add_callback(self._on_tpdo1)
        self.node.tpdo[2].add_callback(self._on_tpdo2)

    def _write_pdo_layout(self) -> None:
        for maps, layout in ((self.node.rpdo, ds.RPDO_LAYOUT), (self.node.tpdo, ds.TPDO_LAYOUT)):
            for number, indices in layout.items():
                pdo = maps[number]
                pdo.clear()
                for index in indices:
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
    def _on_tpdo1(self, pdo) -> None:
        with self._cond:
            self._partial = (pdo[ds.STATUSWORD].raw, pdo[ds.POSITION_ACTUAL].raw, pdo[ds.SYNC_COUNTER_ECHO].raw)
            self._pending_tpdo2 = True

    def _on_tpdo2(self, pdo) -> None:
        with self._cond:
            self._velocity_counts = pdo[ds.VELOCITY_ACTUAL].raw
            self._ferr_counts = pdo[ds.FOLLOWING_ERROR_ACTUAL].raw
            if self._pending_tpdo2 and self._partial is not None:
                statusword, position, counter = self._partial
                self._latest = Feedback(counter, statusword, position, self._velocity_counts, self._ferr_counts)
                self._pending_tpdo2 = False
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
        self.set_mode(ds.CSP if self.bus_config.mode == "csp" else ds.PROFILE_POSITION)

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

    def _controlword(self) -> int:
        state = self.state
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

    def write_rpdos(self) -> None:
        """Fill and send RPDO1 (+ RPDO2) for the coming SYNC. Called with the bus' send lock held."""
        fb = self.feedback
        if fb is not None and (self._target_counts is None or not self.accepts_motion):
            # not in motion control: hold the target on the actual position so enabling never jumps
            self._target_counts = fb.position
            self._target_velocity_counts = 0
        cw = self._controlword()
        self._last_cw = cw
        rpdo1 = self.node.rpdo[1]
        rpdo1[ds.CONTROLWORD].raw = cw
        rpdo1[ds.TARGET_POSITION].raw = self._target_counts if self._target_counts is not None else 0
        rpdo1.transmit()
        if self.bus_config.velocity_feedforward:
            rpdo2 = self.node.rpdo[2]
            rpdo2[ds.VELOCITY_OFFSET].raw = self._target_velocity_counts if self.mode == ds.CSP else 0
            rpdo2.transmit()

    def send_quick_stop_now(self) -> None:
        """Out-of-cycle RPDO1 with the quick-stop controlword (fault reaction, not waiting for the cycle)."""
        rpdo1 = self.node.rpdo[1]
        rpdo1[ds.CONTROLWORD].raw = ds.CW_QUICK_STOP
        rpdo1.transmit()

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
