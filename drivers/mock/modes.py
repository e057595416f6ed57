"""What the mock drive's position loop is told to do, by state and mode of operation: cyclic synchronous
position (CSP), profile position (PP), homing, and the quick stop / fault reaction stop ramps. Also the
position scaling the drive reports (homing re-references it) and the software position limits."""
from __future__ import annotations

import math
from typing import Callable, Optional

from needle.drivers.can import cia402 as ds
from needle.drivers.can.config import AxisConfig
from needle.drivers.mock.dictionary import DriveDictionary
from needle.drivers.mock.supervision import LimitSwitches
from needle.drivers.sim.axis import StageAxis

STILL_VELOCITY = 5e-5   # m/s: a stop ramp is over when the axis is this slow
RAMP_MARGIN = 0.9       # stop ramps use at most this fraction of the axis' acceleration limit
QUICK_STOP_OPTIONS_DISABLING = (1, 2, 3, 4)    # 0x605A: SWITCH ON DISABLED once stopped
POSITION_WINDOW = 0x6067                       # CSP target reached within this many counts
HOMING_ON_POSITION = (35, 37)                  # the current position is the home position
HOMING_ON_SWITCH = {17: "min", 18: "max"}      # move to the negative / positive limit switch
ENABLED_STATES = (ds.OPERATION_ENABLED, ds.QUICK_STOP_ACTIVE, ds.FAULT_REACTION_ACTIVE)


class Motion:
    def __init__(self, config: AxisConfig, axis: StageAxis, od: DriveDictionary, switches: LimitSwitches,
                 note: Callable[[str], None]):
        self.config, self.axis, self.od, self.switches, self.note = config, axis, od, switches, note
        self.offset_counts = 0           # homing re-reference: counts = scaled position + offset
        self.ramp: Optional[list[float]] = None   # [position, velocity] of a stop / profile ramp
        self.pp_target: Optional[float] = None
        self.csp_from: Optional[float] = None     # CSP: interpolate from the previous target ...
        self.csp_to: Optional[float] = None       # ... to this one over one cycle
        self.homing = False
        self.homing_attained = False
        self.homing_error = False
        self.since_sync = 0.0

    def reset(self, communication_only: bool) -> None:
        """NMT reset: motion stops; a reset node loses its homing reference too."""
        if not communication_only:
            self.offset_counts = 0
        self.ramp = self.pp_target = self.csp_to = None
        self.homing = self.homing_attained = self.homing_error = False

    # --- scaling and limits ------------------------------------------------------------------------
    def position_counts(self) -> int:
        return self.config.to_counts(self.axis.position) + self.offset_counts

    def velocity_counts(self) -> int:
        return self.config.to_counts(self.axis.velocity)

    def demand_counts(self) -> int:
        return self.config.to_counts(self.axis.state.setpoint) + self.offset_counts

    def target_metres(self) -> float:
        return self.config.to_metres(self.od.get(ds.TARGET_POSITION) - self.offset_counts)

    def limit(self, position: float) -> float:
        low = self.od.get(ds.SOFTWARE_POSITION_LIMIT, 1) - self.offset_counts
        high = self.od.get(ds.SOFTWARE_POSITION_LIMIT, 2) - self.offset_counts
        a, b = sorted((self.config.to_metres(low), self.config.to_metres(high)))
        return min(max(position, a), b)

    # --- state changes and commands ----------------------------------------------------------------
    def on_enable(self) -> None:
        self.axis.hold()      # enabling never jumps: start from where the axis is
        self.csp_to = None
        self.pp_target = None

    def start_ramp(self) -> None:
        """A stop or profile ramp from where the axis is and how fast it moves."""
        self.ramp = [self.axis.position, self.axis.velocity]

    def commands(self, controlword: int, previous: int) -> None:
        """In OPERATION ENABLED: the mode's commands from the controlword and the target position."""
        mode = self.od.get(ds.MODES_OF_OPERATION)
        self.od.put(ds.MODES_DISPLAY, mode)
        rising = bool(controlword & ds.CW_NEW_SETPOINT_BIT) and not previous & ds.CW_NEW_SETPOINT_BIT
        if mode == ds.CSP:
            self.csp_from = self.axis.state.setpoint if self.csp_to is not None else self.axis.position
            self.csp_to = self.limit(self.target_metres())
        else:
            self.csp_to = None
        if mode == ds.PROFILE_POSITION and rising:
            self.pp_target = self.limit(self.target_metres())
            if self.ramp is None:
                self.start_ramp()
        if mode == ds.HOMING:
            if rising:
                self._start_homing()
        else:
            self.homing = False

    def status_bits(self, state: str, controlword: int, following_error: bool) -> int:
        """The statusword's mode-specific bits (target reached, bits 12 and 13)."""
        sw = 0
        if state == ds.OPERATION_ENABLED:
            mode = self.od.get(ds.MODES_OF_OPERATION)
            if mode == ds.HOMING:
                sw |= (ds.SW_OP_SPECIFIC_12 if self.homing_attained else 0)
                sw |= (ds.SW_TARGET_REACHED if self.homing_attained or self.homing_error else 0)
                sw |= (ds.SW_OP_SPECIFIC_13 if self.homing_error else 0)
            elif mode == ds.CSP:
                sw |= ds.SW_OP_SPECIFIC_12 | (ds.SW_OP_SPECIFIC_13 if following_error else 0)
                if abs(self.axis.following_error) * self.config.counts_per_metre <= self.od.get(POSITION_WINDOW):
                    sw |= ds.SW_TARGET_REACHED
            elif mode == ds.PROFILE_POSITION:
                if self.pp_target is not None and self.ramp is None:
                    sw |= ds.SW_TARGET_REACHED
                if controlword & ds.CW_NEW_SETPOINT_BIT:
                    sw |= ds.SW_OP_SPECIFIC_12
        elif state == ds.QUICK_STOP_ACTIVE and self.ramp is None:
            sw |= ds.SW_TARGET_REACHED
        return sw

    # --- the position loop -------------------------------------------------------------------------
    def servo(self, dt: float, state: str) -> Optional[str]:
        """Command the axis for the next dt; returns the state to enter when a stop ramp ends."""
        self.since_sync += dt
        cpm = self.config.counts_per_metre
        self.axis.enabled = state in ENABLED_STATES
        if state == ds.QUICK_STOP_ACTIVE and self.ramp is not None:
            if self._ramp_step(dt, self.od.get(ds.QUICK_STOP_DECELERATION) / cpm):
                self.ramp = None
                self.note("quick stop complete")
                if self.od.get(ds.QUICK_STOP_OPTION) in QUICK_STOP_OPTIONS_DISABLING:
                    return ds.SWITCH_ON_DISABLED
            return None
        if state == ds.FAULT_REACTION_ACTIVE:
            if self.ramp is None or self._ramp_step(dt, self.od.get(ds.QUICK_STOP_DECELERATION) / cpm):
                self.ramp = None
                return ds.FAULT
            return None
        if state != ds.OPERATION_ENABLED:
            return None
        mode = self.od.get(ds.MODES_OF_OPERATION)
        if mode == ds.CSP and self.csp_to is not None:
            # linear interpolation: the target sent with one SYNC is reached at the next one
            alpha = min(self.since_sync / self.od.cycle_period(), 1.0)
            setpoint = self.csp_from + alpha * (self.csp_to - self.csp_from)
            velocity = self.config.to_metres(self.od.get(ds.VELOCITY_OFFSET))
            self.axis.command(setpoint, velocity if self.csp_to == self.target_metres() else 0.0)
        elif mode == ds.PROFILE_POSITION and self.pp_target is not None and self.ramp is not None:
            if self._ramp_step(dt, self.od.get(ds.PROFILE_ACCELERATION) / cpm, self.pp_target,
                               self.od.get(ds.PROFILE_VELOCITY) / cpm):
                self.ramp = None
        elif mode == ds.HOMING and self.homing:
            self._homing_step(dt)
        return None

    def _ramp_step(self, dt: float, deceleration: float, target: Optional[float] = None,
                   max_velocity: float = math.inf) -> bool:
        """Advance the ramp toward standstill (target None) or to `target`; True when finished."""
        p, v = self.ramp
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
        self.ramp = [p, v]
        self.axis.command(p, v)
        return done and abs(self.axis.velocity) <= STILL_VELOCITY

    # --- homing ------------------------------------------------------------------------------------
    def _start_homing(self) -> None:
        self.homing, self.homing_attained, self.homing_error = True, False, False
        method = self.od.get(ds.HOMING_METHOD)
        if method in HOMING_ON_POSITION:
            self._set_home()
        elif method in HOMING_ON_SWITCH:
            self.start_ramp()
        else:
            self.homing, self.homing_error = False, True
            self.note(f"homing method {method} not supported")

    def _set_home(self) -> None:
        home = self.od.get(ds.HOME_OFFSET)
        self.offset_counts = home - self.config.to_counts(self.axis.position)
        self.homing, self.homing_attained = False, True
        self.switches.rearm()
        self.axis.hold()
        self.note("homing attained")

    def _homing_step(self, dt: float) -> None:
        side = HOMING_ON_SWITCH.get(self.od.get(ds.HOMING_METHOD), "max")
        if self.switches.active() == side:
            self.ramp = None
            self._set_home()
            return
        speed = self.od.get(ds.HOMING_SPEEDS, 1) / self.config.counts_per_metre
        direction = -1.0 if side == "min" else 1.0
        if self.config.invert:
            direction = -direction
        p, v = self.ramp
        acc = self.od.get(ds.HOMING_ACCELERATION) / self.config.counts_per_metre
        v = v + min(max(direction * speed - v, -acc * dt), acc * dt)
        p += v * dt
        self.ramp = [p, v]
        self.axis.command(p, v)
