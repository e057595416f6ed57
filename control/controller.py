"""The control layer as the scenario runner sees it: estimator -> supervisor -> MPC -> safety ->
ruckig -> safety -> StageCommands. Feed it encoder samples, frame times and tip observations as they
arrive; call `plan(t)` at the frame rate (the MPC step) and `cycle(t)` at the drive cycle rate.

Every mode change, gated observation, solver failure and fault lands in `events` (and the
`on_event` callback), so the runner can log them as they happen.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable, Optional

import numpy as np

from needle.errors import DataError
from needle.events import Event
from needle.geometry import ImageGeometry
from needle.types import StageCommand, StateEstimate, TipObservation, TrackingStatus

from needle.control.config import ControlConfig
from needle.control.encoder_history import EncoderSample
from needle.control.estimator import ObservationResult, TipEstimator
from needle.control.mpc import AXES, MPCProblem, MPCResult, NeedleProbeMPC
from needle.control.safety import InputTimes, SafetyMonitor
from needle.control.supervisor import MOTION_MODES, Intent, Mode, StageState, Supervisor, Trigger
from needle.control.trajectory import TrajectoryGenerator


@dataclass(frozen=True)
class PlanStep:
    """What one frame-rate step decided (for logs, overlays and metrics)."""

    t: float
    mode: Mode
    estimate: Optional[StateEstimate]
    intent: Intent
    mpc: MPCResult
    remaining: float          # along-path distance from the estimated tip to the target, m
    lateral_miss: float       # distance from the target to the insertion line through the tip, m
    faults: tuple
    mpc_problem: MPCProblem   # what the MPC was asked (for logs and replay)
    # the estimator tracks the tip, tightly (Supervisor.located), whatever the mode: the estimate's
    # status reads SEARCHING for as long as the search goes on, which can outlast the re-acquisition
    # (a search ends only with blind-advance budget left to spend)
    located: bool


class ControlLoop:
    def __init__(self, config: ControlConfig, geometry: ImageGeometry | None = None,
                 mpc: Optional[NeedleProbeMPC] = None, on_event: Optional[Callable[[Event], None]] = None,
                 estimator: str = "fused"):
        """`estimator`: "fused" (the Kalman TipEstimator) or a comparison baseline, "open_loop"
        (encoder kinematics only) or "tracker_only" (raw observations), see baseline_estimators."""
        self.config = config
        self.events: list[Event] = []
        self.on_event = on_event
        if estimator == "fused":
            self.estimator = TipEstimator(config, geometry, self._emit)
        else:
            from needle.control.baseline_estimators import ESTIMATORS
            self.estimator = ESTIMATORS[estimator](config, geometry, self._emit)
        self.supervisor = Supervisor(config, self._emit, geometry)
        self.mpc = mpc if mpc is not None else NeedleProbeMPC(config, self._emit)
        self.trajectory = TrajectoryGenerator(config, self._emit)
        self.safety = SafetyMonitor(config, self._emit)
        self._blind_advance = config.supervisor.blind_advance   # the budget the three agree on
        self._latest: dict[str, EncoderSample] = {}
        self._frame_time: Optional[float] = None
        self._tracker_time: Optional[float] = None
        self._homed = False
        self._started = False
        self._estimate: Optional[StateEstimate] = None
        self._mode_seen = Mode.IDLE

    # ---------------------------------------------------------------- inputs
    def add_encoder(self, sample: EncoderSample, now: float | None = None) -> None:
        """`now`: when the sample arrived (the time a fault about it is logged at)."""
        # homing re-references the positions: no jump check then
        position = None if self.mode is Mode.HOMING else sample.position
        faults = self.safety.check_sample(f"encoder:{sample.axis}", sample.t, position, sample.axis, now=now)
        for fault in faults:
            self.supervisor.report_fault(fault)
        if any(f.code == "CLOCK_BACKWARDS" for f in faults):
            return    # out of order: the encoder history keeps time order
        self.estimator.add_encoder(sample)
        self._latest[sample.axis] = sample
        status = getattr(sample, "status", None)
        if status is not None and "HOMED" in (getattr(status, "name", "") or ""):
            self._homed = all("HOMED" in (getattr(getattr(s, "status", None), "name", "") or "")
                              for s in self._latest.values()) and len(self._latest) == len(AXES)

    def set_homed(self, homed: bool) -> None:
        """For drives whose encoder samples do not carry a HOMED flag."""
        self._homed = bool(homed)

    def add_frame(self, t_acquired: float, now: float | None = None) -> None:
        """`now`: when the frame arrived (the time a fault about it is logged at)."""
        for fault in self.safety.check_sample("frames", float(t_acquired), now=now):
            self.supervisor.report_fault(fault)
        self._frame_time = float(t_acquired) if self._frame_time is None else max(self._frame_time, t_acquired)

    def add_observation(self, obs: TipObservation, now: float | None = None) -> ObservationResult:
        arrival = obs.t_arrival if now is None else now
        self._tracker_time = arrival if self._tracker_time is None else max(self._tracker_time, arrival)
        return self.estimator.add_observation(obs, now)

    def set_target(self, target, t_acquired: float | None = None) -> None:
        """The target point in W now (a point of the tissue: it moves with the tissue motion the image
        shows); the supervisor steers to it from the next plan on. With `t_acquired` (the time of the
        image it was tracked in), its displacement from where it was marked is the tissue motion the
        estimator follows the tip with."""
        target = np.asarray(target, dtype=float)
        if target.shape != (3,) or not np.all(np.isfinite(target)):
            raise DataError(f"control: target must be three finite coordinates in m, got {target.tolist()}")
        self.supervisor.target = target
        if t_acquired is not None:
            self.estimator.add_tissue_motion(float(t_acquired), target - np.asarray(self.config.supervisor.target))
            self.supervisor.target_at_rest = np.asarray(self.config.supervisor.target, float)
        else:       # moved, not by the tissue
            self.supervisor.target_at_rest = target

    def request(self, trigger: Trigger) -> None:
        self.supervisor.request(trigger)

    @property
    def mode(self) -> Mode:
        return self.supervisor.mode

    # ----------------------------------------------------------------- steps
    def plan(self, t: float) -> PlanStep:
        """Frame-rate step: estimate, supervise, plan (MPC), check the plan, re-target ruckig."""
        if len(self._latest) < len(AXES):
            missing = [a for a in AXES if a not in self._latest]
            raise DataError(f"control: no encoder sample yet for {', '.join(missing)}")
        measured = {a: self._latest[a].position for a in AXES}
        if not self._started:
            self.safety.reset(t, measured)
            self.trajectory.reset(measured)
            self._started = True
        estimate = self.estimator.estimate(t)
        faults = self.safety.check_inputs(t, self.mode, InputTimes(
            {a: self._latest[a].t for a in AXES}, self._frame_time, self._tracker_time))
        for fault in faults:
            self.supervisor.report_fault(fault)
        stages = StageState(measured, {a: self._latest[a].velocity for a in AXES}, self._homed)
        before = self.mode
        intent = self.supervisor.step(t, stages, estimate)
        if self.supervisor.blind_advance > self._blind_advance:
            # a stuck-tip check raised the budget: the estimator's progress check and the safety
            # layer's (itself capped at blind_advance_max) take it too
            self._blind_advance = self.supervisor.blind_advance
            self.estimator.allow_blind_advance(self._blind_advance)
            self.safety.allow_blind_advance(self._blind_advance)
        if (before is Mode.QUICK_STOP and self.mode is Mode.IDLE) or (before is Mode.HOMING and self.mode is not before):
            # after an operator reset, or after the drives homed themselves (they moved, we did
            # not command them), setpoints restart from where the stages really are
            self.safety.reset(t, measured)
            self.trajectory.reset(measured)
        located = self.supervisor.located(estimate)
        if self.mode is Mode.SEARCH:
            estimate = replace(estimate, status=TrackingStatus.SEARCHING)
        self._estimate = estimate

        intent = self._approach(intent, estimate)
        inp = self.trajectory.input
        start = {a: (inp.current_position[i], inp.current_velocity[i], inp.current_acceleration[i])
                 for i, a in enumerate(AXES)}
        target_depth = intent.needle_target_depth
        if intent.needle_speed_bounds == (0.0, 0.0):
            # holding: hold the setpoint, not the measured depth (which lags it by the following
            # error; chasing it would make the needle creep)
            target_depth = start["needle"][0]
        problem = MPCProblem(np.array(inp.current_position), np.array(inp.current_velocity),
                             np.array(inp.current_acceleration), estimate.tip_position,
                             target_depth, self._overshoot_sign(intent, start["needle"][0]),
                             intent.needle_speed_bounds, intent.probe_offsets, self.config.supervisor.probe_contact_z,
                             intent.probe_holds, intent.probe_hold_elevation)
        moving = self.mode in MOTION_MODES
        result = self.mpc.solve(t, problem) if moving else self.mpc.fallback(t, problem, status="hold")
        verdict = self.safety.check_plan(t + self.config.mpc.dt, self.mode, start, result.reference, estimate,
                                         self.config.mpc.dt)
        for fault in verdict.faults:
            self.supervisor.report_fault(fault)
        if moving and not result.success:
            self.supervisor.report_fault(self.safety.plan_failed(t, result.status))
        if moving and result.success and not verdict.faults and not self.safety.tripped:
            hold = {a for a in AXES if a not in intent.moving_axes}
            if intent.needle_speed_bounds == (0.0, 0.0):
                hold.add("needle")
            self.trajectory.set_target({a: (result.reference[a].position, result.reference[a].velocity,
                                            result.reference[a].acceleration) for a in AXES}, hold=hold)
        else:
            self.trajectory.stop()
        needle = self.supervisor.needle
        return PlanStep(t, self.mode, estimate, intent, result,
                        needle.along_path_distance(estimate.tip_position, self.supervisor.target, estimate.heading),
                        needle.lateral_miss(estimate.tip_position, self.supervisor.target, estimate.heading),
                        tuple(faults) + tuple(verdict.faults), problem, located)

    def cycle(self, t: float) -> tuple[StageCommand, ...]:
        """Drive-cycle step: next jerk-limited setpoints, checked by the safety layer."""
        if not self._started:
            raise RuntimeError("ControlLoop.plan(t) must run once before the first cycle")
        proposed = self.trajectory.update(t)
        verdict = self.safety.check_commands(t, self.mode, proposed, self._estimate, self.config.trajectory.cycle)
        for fault in verdict.faults:
            self.supervisor.report_fault(fault)
        if self.safety.tripped:
            # the safety layer owns the stop: keep the generator where the drives really are going
            self.trajectory.reset({c.axis: c.position for c in verdict.commands},
                                  {c.axis: c.velocity for c in verdict.commands})
            self.trajectory.stop()
        return verdict.commands

    # ------------------------------------------------------------- internals
    def _approach(self, intent: Intent, estimate: StateEstimate) -> Intent:
        """Near the target the needle slows down in proportion to the distance left (a slip or the
        estimate's last correction then costs less overshoot); past the target with the `back` rule
        it withdraws at the correction speed until the tip is back on the target."""
        cfg = self.config.supervisor
        low, high = intent.needle_speed_bounds
        if intent.mode is not Mode.INSERT or high <= 0.0:
            return intent
        remaining = self.supervisor.remaining(estimate)
        if cfg.overshoot_rule == "back" and remaining < -cfg.target_tolerance:
            return replace(intent, needle_speed_bounds=(-cfg.correction_speed, 0.0))
        if cfg.approach_distance > 0.0 and remaining < cfg.approach_distance:
            cap = max(cfg.approach_speed_min, high * max(remaining, 0.0) / cfg.approach_distance)
            return replace(intent, needle_speed_bounds=(low, min(high, cap)))
        return intent

    def _overshoot_sign(self, intent: Intent, depth: float) -> float:
        if intent.mode in (Mode.RETRACT, Mode.STUCK_CHECK):
            return -1.0
        if intent.mode is Mode.APPROACH:
            return 1.0 if intent.needle_target_depth >= depth else -1.0
        return 1.0

    def _emit(self, event: Event) -> None:
        self.events.append(event)
        if self.on_event is not None:
            self.on_event(event)

