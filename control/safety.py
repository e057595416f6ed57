"""The independent safety layer: checks every command after the MPC and after ruckig, and the
freshness of the inputs, whatever the controller wants.

It knows the limits and the mode, not the controller. A command is approved only if it
- is finite, within the axis' software position limits (and the needle within the insertion depth
  limit), within the velocity and acceleration limits, consistent with the previous approved state
  (no jumps in position or velocity), and leaves room to brake inside the position limits;
- moves an axis only in a mode that allows it (APPROACH, INSERT, RETRACT; SEARCH for the probe), and
  advances the needle only while the tip estimate is tight, tracking not lost for long, and the
  needle not further than the blind-advance budget (plus one plan step at the top insertion speed)
  past the depth the last confirmed tip observation accounts for, nor than that budget behind the
  shortest cut the tip can have at the needle's depth (plausibility.TipRegion from the calibration and
  the encoder, with the largest compression lag): the second does not rest on what the estimator
  says it has confirmed, so a tip estimate that stays put while the needle advances (a false lock)
  stops the needle even from an estimator that claims every depth.
Where motion is not allowed, an axis must be braking: its speed must stay inside a braking envelope
that starts when the stop was required (the speed then plus what a jerk-limited ramp-down of the
acceleration adds, for a grace period of one MPC step plus that ramp, then falling at least at half
the axis' deceleration limit); an axis at rest must stay there.
Any violation is a Fault (reaction "quick_stop"): the layer trips, replaces every axis' command
with its own full-deceleration brake from the last approved state, and keeps doing so, ignoring the
controller, until `reset`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Mapping, Optional

import numpy as np

from needle.events import Event, Fault

from needle.control.config import AxisLimit, ControlConfig
from needle.control.kinematics import brake, braking_distance
from needle.control.plausibility import TipRegion
from needle.control.supervisor import MOVING_AXES, Mode, tip_sigma_max
from needle.types import AXES, StageCommand, StateEstimate, TrackingStatus

SOURCE = "control.safety"
IMAGING_MODES = frozenset({Mode.INSERT, Mode.TRACKING_LOST, Mode.SEARCH, Mode.STUCK_CHECK, Mode.TARGET_REACHED})
TRACKING_MODES = frozenset({Mode.INSERT, Mode.SEARCH, Mode.STUCK_CHECK})
ENCODER_JUMP_SLACK = 2e-4   # m: encoder quantisation and sampling jitter on top of what the axis can move


@dataclass(frozen=True)
class InputTimes:
    """When each input was last refreshed (s, same clock as t): encoder sample time per axis, last
    frame acquisition, last tracker output arrival. None = never."""

    encoders: Mapping[str, Optional[float]]
    frame: Optional[float] = None
    tracker: Optional[float] = None


@dataclass(frozen=True)
class Verdict:
    commands: tuple            # approved (or replaced) StageCommands, one per axis
    faults: tuple = ()
    tripped: bool = False


@dataclass
class _Stop:
    """When an axis was first required to stop, and its velocity and acceleration then."""

    t: float
    velocity: float
    acceleration: float


class SafetyMonitor:
    def __init__(self, config: ControlConfig, on_event: Optional[Callable[[Event], None]] = None):
        self.config = config
        self.limits = config.limits
        self.cfg = config.safety
        self.on_event = on_event
        self.tripped = False
        self.last: dict[str, StageCommand] = {}
        self._stops: dict[str, _Stop] = {}
        self._lost_since: Optional[float] = None
        self._samples: dict[str, tuple[float, Optional[float]]] = {}   # input stream -> (t, position)
        # the braking envelope allows one supervisor period plus the jerk ramp before deceleration
        self._grace = {a: config.mpc.dt + self.limits.axis(a).max_acceleration / self.limits.axis(a).max_jerk
                       for a in AXES}
        # the supervisor stops the needle before the budget; this independent check allows one plan
        # step at the top insertion speed on top
        sup = config.supervisor
        self._step_allowance = sup.insertion_speed_range[1] * config.mpc.dt
        self._blind_allowance = sup.blind_advance + self._step_allowance
        self._check_from: Optional[float] = None   # needle depth when a stuck-tip check began (STUCK_CHECK)
        self._region = TipRegion(config)
        self._largest_lag = config.needle.axial_lag_time * sup.insertion_speed_range[1]

    def allow_blind_advance(self, budget: float) -> None:
        """Raise the blind-advance budget (a held tip the supervisor checked: control/supervisor.py,
        STUCK_CHECK), never past the configured blind_advance_max, whoever asks."""
        budget = min(float(budget), self.config.supervisor.blind_advance_max)
        self._blind_allowance = max(self._blind_allowance, budget + self._step_allowance)

    # -------------------------------------------------------------- set-up
    def reset(self, t: float, positions: Mapping[str, float], velocities: Mapping[str, float] | None = None) -> None:
        """Start (or restart after a trip) from the measured state."""
        velocities = velocities or {a: 0.0 for a in AXES}
        self.last = {a: StageCommand(t, a, float(positions[a]), float(velocities[a])) for a in AXES}
        self._stops.clear()
        self.tripped = False

    # -------------------------------------------------------------- inputs
    def check_inputs(self, t: float, mode: Mode, times: InputTimes) -> list[Fault]:
        faults = []
        if mode not in (Mode.IDLE, Mode.FAULT, Mode.QUICK_STOP):
            for axis in AXES:
                stamp = times.encoders.get(axis)
                if stamp is None or t - stamp > self.cfg.encoder_timeout:
                    faults.append(self._fault(t, "ENCODER_STALE", f"encoder '{axis}': {_age(t, stamp)} "
                                              f"(limit {self.cfg.encoder_timeout} s)", axis=axis))
        if mode in IMAGING_MODES and (times.frame is None or t - times.frame > self.cfg.frame_timeout):
            faults.append(self._fault(t, "FRAME_STALE", f"ultrasound frames: {_age(t, times.frame)} "
                                      f"(limit {self.cfg.frame_timeout} s)"))
        if mode in TRACKING_MODES and (times.tracker is None or t - times.tracker > self.cfg.tracker_timeout):
            faults.append(self._fault(t, "TRACKER_STALE", f"tracker output: {_age(t, times.tracker)} "
                                      f"(limit {self.cfg.tracker_timeout} s)"))
        if faults:
            self.tripped = True
        return faults

    def check_sample(self, stream: str, t: float, position: Optional[float] = None,
                     axis: Optional[str] = None, now: Optional[float] = None) -> list[Fault]:
        """Plausibility of one input sample against the previous one of its stream: a timestamp
        earlier than the last one (a clock that went backwards) and, for an encoder, a position step
        that the axis cannot make in the time between the samples (an encoder jump: lost counts, a
        slipped coupling) are faults (`position` None: no jump check, e.g. while the drives home and
        re-reference their positions). A repeated timestamp is not (stale inputs are caught by age)."""
        faults = []
        previous = self._samples.get(stream)
        if previous is not None:
            t0, p0 = previous
            if t < t0:
                faults.append(self._fault(t0 if now is None else now, "CLOCK_BACKWARDS", f"{stream}: timestamp {t:.6f} s is "
                                          f"{t0 - t:.6f} s earlier than the previous one ({t0:.6f} s)",
                                          stream=stream, previous=t0, received=t))
                return faults     # keep the latest good stamp: later samples are judged against it
            if position is not None and p0 is not None and axis is not None and t > t0:
                lim = self.limits.axis(axis)
                dt = t - t0
                reach = (lim.max_velocity * (1 + self.cfg.rate_tolerance) * dt + 0.5 * lim.max_acceleration * dt * dt
                         + ENCODER_JUMP_SLACK)
                if abs(position - p0) > reach:
                    faults.append(self._fault(t, "ENCODER_JUMP", f"encoder '{axis}': position moved "
                                              f"{(position - p0) * 1e3:+.3f} mm in {dt * 1e3:.1f} ms (at most "
                                              f"{reach * 1e3:.3f} mm possible)", axis=axis, previous=p0,
                                              received=position))
        self._samples[stream] = (t, position)
        return faults

    def plan_failed(self, t: float, status: str) -> Fault:
        """No verified plan while the stages may move: the controller cannot be trusted to steer."""
        return self._fault(t, "MPC_FAILURE", f"no verified MPC plan in a motion mode ({status})", status=status)

    # ------------------------------------------------------------ commands
    def check_plan(self, t: float, mode: Mode, start: Mapping[str, tuple],
                   plan: Mapping[str, StageCommand], estimate: Optional[StateEstimate], dt: float) -> Verdict:
        """Check the MPC's next reference (state one MPC step ahead) against the plan's start state
        (position, velocity[, acceleration]) per axis."""
        return self._check(t, mode, {a: StageCommand(t, a, *start[a]) for a in AXES}, plan, estimate, dt,
                           stage="mpc", remember=False)

    def check_commands(self, t: float, mode: Mode, commands: Mapping[str, StageCommand],
                       estimate: Optional[StateEstimate], dt: float) -> Verdict:
        """Check the setpoints for the drives (one drive cycle after the last approved ones)."""
        if not self.last:
            raise RuntimeError("SafetyMonitor.reset(...) must be called with the measured positions first")
        return self._check(t, mode, self.last, commands, estimate, dt, stage="trajectory", remember=True)

    # ------------------------------------------------------------ internals
    def _check(self, t, mode, previous, commands, estimate, dt, stage, remember) -> Verdict:
        faults: list[Fault] = []
        needle = commands.get("needle")
        if mode is not Mode.STUCK_CHECK:
            self._check_from = None
        elif self._check_from is None:
            self._check_from = previous["needle"].position   # where the needle stood when the check began
        needle_blocked, reason = self._needle_blocked(t, mode, estimate, None if needle is None else needle.position)
        if not self.tripped:
            for axis in AXES:
                command = commands.get(axis)
                if command is None:
                    faults.append(self._fault(t, "COMMAND_MISSING", f"{stage}: no command for '{axis}'", axis=axis))
                    continue
                allowed = axis in MOVING_AXES.get(mode, ()) and not (axis == "needle" and needle_blocked)
                why = reason if axis == "needle" and needle_blocked else f"mode {mode.value}"
                if axis == "needle" and mode is Mode.STUCK_CHECK and \
                        command.position > self._check_from + self.cfg.position_tolerance:
                    # the check withdraws the needle; it never advances on the tip it is checking
                    allowed, why = False, (f"mode STUCK_CHECK: the needle only withdraws (from "
                                           f"{self._check_from * 1e3:.3f} mm)")
                problem = self._violation(axis, command, previous[axis], dt, allowed, why, t)
                if problem is not None:
                    faults.append(self._fault(t, problem[0], f"{stage}: {axis}: {problem[1]}", axis=axis,
                                              command=(command.position, command.velocity, command.acceleration)))
            if faults:
                self.tripped = True
        if self.tripped:
            approved = {a: self._brake(t, previous[a], dt) for a in AXES}
        else:
            approved = {a: commands[a] for a in AXES}
        if remember:
            self.last = dict(approved)
        return Verdict(tuple(approved[a] for a in AXES), tuple(faults), self.tripped)

    def _violation(self, axis: str, c: StageCommand, prev: StageCommand, dt: float, allowed: bool,
                   why: str, t: float) -> Optional[tuple[str, str]]:
        lim: AxisLimit = self.limits.axis(axis)
        tol, rtol = self.cfg.position_tolerance, self.cfg.rate_tolerance
        if not all(math.isfinite(x) for x in (c.position, c.velocity, c.acceleration)):
            return "NON_FINITE", f"command ({c.position}, {c.velocity}, {c.acceleration}) is not finite"
        lo, hi = lim.position_min, lim.position_max
        if axis == "needle":
            hi = min(hi, self.limits.insertion_depth_limit)
            if c.position > hi + tol:
                return "DEPTH_LIMIT", f"depth {c.position * 1e3:.3f} mm beyond the limit {hi * 1e3:.3f} mm"
        if not lo - tol <= c.position <= hi + tol:
            return "POSITION_LIMIT", f"position {c.position * 1e3:.3f} mm outside [{lo * 1e3:.3f}, {hi * 1e3:.3f}] mm"
        vmax, amax = lim.max_velocity * (1 + rtol), lim.max_acceleration * (1 + rtol)
        if abs(c.velocity) > vmax:
            return "VELOCITY_LIMIT", f"velocity {c.velocity * 1e3:.3f} mm/s beyond {lim.max_velocity * 1e3:.3f} mm/s"
        if abs(c.acceleration) > amax:
            return "ACCELERATION_LIMIT", f"acceleration {c.acceleration:.4f} m/s^2 beyond {lim.max_acceleration} m/s^2"
        if abs(c.velocity - prev.velocity) > amax * dt + tol:
            return "ACCELERATION_LIMIT", (f"velocity step {abs(c.velocity - prev.velocity) * 1e3:.3f} mm/s in "
                                          f"{dt * 1e3:.1f} ms exceeds the acceleration limit")
        reach = max(abs(c.velocity), abs(prev.velocity)) * dt + 0.5 * amax * dt * dt + tol
        if abs(c.position - prev.position) > reach:
            return "POSITION_JUMP", f"position step {abs(c.position - prev.position) * 1e3:.3f} mm in {dt * 1e3:.1f} ms"
        stop_at = c.position + braking_distance(c.velocity, lim.max_acceleration)
        if not lo - tol <= stop_at <= hi + tol:
            return "BRAKING_DISTANCE", f"cannot stop inside the limits (would stop at {stop_at * 1e3:.3f} mm)"
        if axis == "needle" and c.velocity > self.config.supervisor.insertion_speed_range[1] * (1 + rtol):
            return "INSERTION_SPEED", (f"insertion speed {c.velocity * 1e3:.3f} mm/s beyond the scenario's "
                                       f"{self.config.supervisor.insertion_speed_range[1] * 1e3:.3f} mm/s")
        if allowed:
            self._stops.pop(axis, None)
            return None
        # motion not allowed: the axis must be braking, and its position must follow its velocity
        # (a jerk-limited or a final braking step differs from the trapezoid by at most this slack)
        if prev.velocity == 0.0 and prev.acceleration == 0.0:
            if abs(c.velocity) > tol or abs(c.position - prev.position) > tol:
                return "MOTION_NOT_ALLOWED", f"starts moving from rest ({why})"
            return None
        slack = tol + lim.max_jerk * dt ** 3 + 0.125 * amax * dt * dt
        if abs(c.position - prev.position - 0.5 * (c.velocity + prev.velocity) * dt) > slack:
            return "MOTION_NOT_ALLOWED", f"position moves without matching velocity ({why})"
        stop = self._stops.setdefault(axis, _Stop(t - dt, prev.velocity, prev.acceleration))
        # a jerk-limited stop may first gain (or, braking hard, overshoot zero by) a^2 / (2 j)
        ramp = stop.acceleration ** 2 / (2.0 * lim.max_jerk)
        peak = abs(stop.velocity) + ramp
        envelope = max(0.0, peak - 0.5 * lim.max_acceleration * max(0.0, t - stop.t - self._grace[axis]))
        if c.velocity * stop.velocity < 0 and abs(c.velocity) > ramp + tol:
            return "MOTION_NOT_ALLOWED", f"reverses motion ({why})"
        # within the envelope, speed may only grow as a still-positive acceleration ramps down: at
        # most a * dt in one cycle (the envelope alone would allow the whole a^2 / (2 j) in one step)
        if c.velocity * prev.velocity > 0 or prev.velocity == 0.0:
            push = prev.acceleration * math.copysign(1.0, prev.velocity if prev.velocity else c.velocity)
            if abs(c.velocity) - abs(prev.velocity) > max(push, 0.0) * dt + tol:
                return "MOTION_NOT_ALLOWED", (f"speeds up by {(abs(c.velocity) - abs(prev.velocity)) * 1e3:.3f} "
                                              f"mm/s in one cycle while it must brake ({why})")
        if abs(c.velocity) > envelope + tol:
            return "MOTION_NOT_ALLOWED", (f"speed {abs(c.velocity) * 1e3:.3f} mm/s is not braking "
                                          f"(envelope {envelope * 1e3:.3f} mm/s; {why})")
        return None

    def _needle_blocked(self, t: float, mode: Mode, estimate: Optional[StateEstimate],
                        depth: Optional[float] = None) -> tuple[bool, str]:
        """The needle may advance in INSERT only with a tight estimate, tracking not lost for long and
        within the blind-advance budget of the last confirmed tip."""
        if mode is not Mode.INSERT:
            self._lost_since = None
            return False, ""
        if estimate is None:
            return True, "no tip estimate"
        if estimate.status is TrackingStatus.TRACKING:
            self._lost_since = None
        elif self._lost_since is None:
            self._lost_since = t
        sup = self.config.supervisor
        if self._lost_since is not None and t - self._lost_since > sup.lost_timeout:
            return True, f"tracking lost for {t - self._lost_since:.2f} s"
        sigma = tip_sigma_max(estimate)
        if sigma > sup.max_tip_sigma:
            return True, f"tip uncertainty {sigma * 1e3:.2f} mm > {sup.max_tip_sigma * 1e3:.2f} mm"
        if estimate.confirmed_depth is None:
            return True, "no confirmed tip"
        if depth is not None and depth > estimate.confirmed_depth + self._blind_allowance:
            return True, (f"{(depth - estimate.confirmed_depth) * 1e3:.2f} mm past the last confirmed tip "
                          f"(budget {sup.blind_advance * 1e3:.2f} mm)")
        if depth is not None:
            band = self._region.band(depth, self._largest_lag)
            needle = self._region.needle
            cut = needle.along_path_distance(needle.entry_point, estimate.tip_position)   # the estimate's cut length
            if band.shortest - cut > self._blind_allowance:
                return True, (f"the tip estimate is {(band.shortest - cut) * 1e3:.2f} mm behind the shortest cut the "
                              f"tip can have at depth {depth * 1e3:.2f} mm (budget {sup.blind_advance * 1e3:.2f} mm): "
                              f"it does not move with the needle")
        return False, ""

    def _brake(self, t: float, prev: StageCommand, dt: float) -> StageCommand:
        lim = self.limits.axis(prev.axis)
        p, v, a = brake(prev.position, prev.velocity, lim.max_acceleration, dt)
        lo, hi = lim.position_min, lim.position_max
        if prev.axis == "needle":
            hi = min(hi, self.limits.insertion_depth_limit)
        return StageCommand(t, prev.axis, float(np.clip(p, lo, hi)), v, a)

    def _fault(self, t: float, code: str, message: str, **data) -> Fault:
        fault = Fault(t, SOURCE, code, message, data=data, reaction="quick_stop")
        if self.on_event is not None:
            self.on_event(fault)
        return fault


def _age(t: float, stamp: Optional[float]) -> str:
    return "never received" if stamp is None else f"last one {t - stamp:.3f} s old"
