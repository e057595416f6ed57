"""Settings of the control layer: kinematics, limits, estimator, MPC, trajectory, supervisor, safety.

Every section is a StrictModel, so a scenario's `[control]` table is validated on load and an unknown
key or a bad value names itself. SI units throughout (m, s, m/s, m/s^2, m/s^3).
"""
from __future__ import annotations

import math
from typing import Literal, Optional

import numpy as np
from pydantic import Field, field_validator, model_validator

from needle.config import StrictModel
from needle.control.elevation import ElevationConfig
from needle.control.heading import HeadingConfig
from needle.control.tissue_motion import TissueMotionConfig

Vector3 = tuple[float, float, float]

# Insertion speeds the control layer accepts, m/s: the one source of the range (the scenario schema
# bounds `insertion.speed` with it too).
INSERTION_SPEED_MIN = 0.4e-3
INSERTION_SPEED_MAX = 5e-3


class NeedleKinematics(StrictModel):
    """The needle stage inserts along `direction` (a unit vector in W) from `entry_point`:
    kinematic tip = entry_point + s * direction, with insertion depth s >= 0 from the encoder."""

    entry_point: Vector3 = Field((-0.03, 0.0, 0.005), description="tip position at s = 0, in W, m")
    direction: Vector3 = Field((math.cos(math.radians(30)), 0.0, math.sin(math.radians(30))),
                               description="insertion direction in W (normalised on load)")

    axial_lag_time: float = Field(0.0, ge=0, le=10,
                                  description="tissue compression: the tip follows the stage through a first-order "
                                              "lag of this time constant, s (0: no lag); the needle stops early by "
                                              "the lag still to recover, so the settled tip lands on the target")

    @field_validator("direction")
    @classmethod
    def _unit(cls, value: Vector3) -> Vector3:
        norm = float(np.linalg.norm(value))
        if not norm > 1e-9:
            raise ValueError("must be a non-zero vector")
        return tuple(float(c) / norm for c in value)


class ProbeKinematics(StrictModel):
    """The probe stage translates P; P's origin in W = home + (probe_x, probe_y, probe_z) encoders."""

    home: Vector3 = Field((0.0, 0.0, 0.0), description="P's origin in W when the encoders read 0, m")
    slice_thickness: float = Field(2.0e-3, gt=0, description="elevation beam width: the tip is seen "
                                   "only within +-slice_thickness/2 of the imaging plane, m")


class AxisLimit(StrictModel):
    """Software limits of one axis (the safety layer and the planners enforce these, not the drive)."""

    position_min: float
    position_max: float
    max_velocity: float = Field(gt=0)
    max_acceleration: float = Field(gt=0)
    max_jerk: float = Field(gt=0)

    @model_validator(mode="after")
    def _ordered(self) -> "AxisLimit":
        if not self.position_min < self.position_max:
            raise ValueError(f"position_min ({self.position_min}) must be < position_max ({self.position_max})")
        return self


def _axis(lo: float, hi: float, v: float, a: float, j: float) -> AxisLimit:
    return AxisLimit(position_min=lo, position_max=hi, max_velocity=v, max_acceleration=a, max_jerk=j)


class StageLimits(StrictModel):
    needle: AxisLimit = _axis(0.0, 0.12, 0.01, 0.1, 2.0)
    probe_x: AxisLimit = _axis(-0.08, 0.08, 0.02, 0.2, 4.0)
    probe_y: AxisLimit = _axis(-0.03, 0.03, 0.02, 0.2, 4.0)
    probe_z: AxisLimit = _axis(-0.02, 0.02, 0.01, 0.1, 2.0)
    insertion_depth_limit: float = Field(0.10, gt=0, description="the needle never goes deeper, m")

    def axis(self, name: str) -> AxisLimit:
        return getattr(self, name)


# The blind-advance budget a measured stick-slip deficit asks for, as a multiple of it (a run's slips may
# be larger than those measured): the calibration insertion's largest (scenarios/run/control_setup.py)
# and a held tip's checked by a withdrawal (control/supervisor.py), each capped at
# supervisor.blind_advance_max.
STICK_SLIP_MARGIN = 1.5


class EstimatorConfig(StrictModel):
    tip_acceleration_psd: float = Field(1e-5, gt=0, description="white-noise tip acceleration, m^2/s^3")
    offset_drift: float = Field(5e-4, gt=0, description="random walk of the kinematic offset, m/sqrt(s)")
    encoder_position_sigma: float = Field(2e-5, gt=0, description="encoder + kinematic model noise, m")
    encoder_velocity_sigma: float = Field(2e-3, gt=0,
                                          description="tip velocity vs stage velocity (bending rate), m/s")
    pixel_sigma: float = Field(2.0, gt=0, description="tip localisation noise at confidence 1, px")
    min_confidence: float = Field(0.3, ge=0, le=1, description="below this an observation is a miss")
    gate_probability: float = Field(0.999, gt=0.5, lt=1, description="chi-square gate (2 dof)")
    max_observation_age: float = Field(0.3, gt=0, description="older observations are dropped, s")
    encoder_history: float = Field(1.0, gt=0, description="encoder samples kept for interpolation, s")
    lost_after_rejections: int = Field(5, ge=1, description="consecutive gated observations -> lost")
    lost_after_misses: int = Field(5, ge=1, description="consecutive low-confidence frames -> lost")
    lost_after_silence: float = Field(0.5, gt=0, description="no accepted observation for this long -> lost, s")
    initial_offset_sigma: Vector3 = Field((3e-3, 1.0e-3, 3e-3), description="prior offset sigma per axis, m")
    initial_velocity_sigma: float = Field(5e-3, gt=0, description="m/s")
    slip_window: int = Field(3, ge=0, le=30,
                             description="observations a forward stick-slip step is tested over "
                                         "(control/slip.py); 0: no slip detection")

    @model_validator(mode="after")
    def _history(self) -> "EstimatorConfig":
        if self.encoder_history < self.max_observation_age:
            raise ValueError("encoder_history must cover max_observation_age")
        return self


class MPCWeights(StrictModel):
    depth: float = Field(4e4, ge=0, description="along-path distance to the target, 1/m^2")
    overshoot: float = Field(1e5, gt=0, description="soft no-overshoot slack, quadratic")
    overshoot_linear: float = Field(1e4, gt=0, description="soft no-overshoot slack, linear (exact penalty)")
    speed_bound: float = Field(1e5, gt=0, description="slack on the mode's needle speed bounds, quadratic")
    speed_bound_linear: float = Field(1e7, gt=0, description="slack on the mode's needle speed bounds, linear")
    elevation: float = Field(4e5, ge=0, description="tip elevation offset from the imaging plane")
    lateral: float = Field(1e4, ge=0, description="tip lateral offset from the image centre")
    contact: float = Field(1e5, ge=0, description="probe depth from the contact depth")
    acceleration: float = Field(1.0, ge=0, description="control effort, 1/(m/s^2)^2")
    jerk: float = Field(1e-3, ge=0, description="smoothness, 1/(m/s^3)^2")


class MPCConfig(StrictModel):
    horizon: int = Field(10, ge=2, le=100, description="steps (10 x 33 ms covers every braking manoeuvre with margin)")
    dt: float = Field(1.0 / 30.0, gt=0, description="step = the frame period, s")
    solver: Literal["daqp", "qpoases", "osqp", "proxqp", "highs", "qrqp"] = Field(
        "daqp", description="casadi conic plugin (daqp, a dense active-set solver, is the fastest here)")
    tolerance: float = Field(1e-7, gt=0, description="solver tolerances (abs and rel), set tight on purpose")
    max_iterations: int = Field(4000, ge=10)
    constraint_tolerance: float = Field(1e-6, gt=0,
                                        description="our own check of the solution's constraints, m or m/s")
    weights: MPCWeights = MPCWeights()


class TrajectoryConfig(StrictModel):
    cycle: float = Field(0.004, gt=0, description="drive cycle (cyclic synchronous position), s")
    velocity_allowance: float = Field(
        0.15, ge=0, lt=1,
        description="fraction of each axis's velocity limit the setpoints leave free for the drive: a "
                    "CSP drive that gets a SYNC early starts the next segment before the last is done and "
                    "catches up faster than the setpoints move (15 % covers a SYNC 5 ms early at 30 Hz); "
                    "the safety layer checks the full limit")


class SupervisorConfig(StrictModel):
    insertion_speed: float = Field(0.003, gt=0, description="the scenario's insertion speed, m/s")
    insertion_speed_range: tuple[float, float] = Field((INSERTION_SPEED_MIN, INSERTION_SPEED_MAX),
                                                       description="allowed insertion speeds, m/s")
    approach_speed: float = Field(0.005, gt=0, description="m/s")
    approach_depth: Optional[float] = Field(None, ge=0,
                                            description="needle depth to reach before inserting, m; None: the "
                                                        "needle stays where it is while the probe approaches")
    retract_speed: float = Field(0.005, gt=0, description="m/s")
    target: Vector3 = Field((0.0133, 0.0, 0.030), description="target point in W, m (default: 50 mm along the path)")
    target_tolerance: float = Field(3e-4, gt=0, description="along-path distance counted as reached, m")
    settle_speed: float = Field(2e-4, gt=0, description="speed counted as settled at the target, m/s")
    stopped_speed: float = Field(1e-5, gt=0,
                                 description="speed counted as stopped (before searching, before a reset), m/s")
    probe_contact_z: float = Field(0.0, description="probe face depth in W that keeps contact, m")
    approach_tolerance: float = Field(5e-4, gt=0, description="probe position error counted as in place, m")
    max_tip_sigma: float = Field(1.5e-3, gt=0,
                                 description="the needle never advances while the tip's largest 1-sigma exceeds this, m")
    lost_timeout: float = Field(0.3, gt=0,
                                description="the needle never advances once tracking is lost this long, s")
    search_timeout: float = Field(10.0, gt=0, description="search this long, then fault, s")
    blind_advance: float = Field(1e-3, ge=0,
                                 description="the needle advances at most this far past the depth the last confirmed "
                                             "tip observation accounts for; then it stops and the probe searches, m "
                                             "(the runner raises it to the stick-slip the calibration insertion "
                                             "measured, up to blind_advance_max)")
    blind_advance_max: float = Field(3e-3, ge=0,
                                     description="the most a measured stick-slip may raise blind_advance and "
                                                 "plausibility.slip_allowance to: a tip that stays put over more "
                                                 "stage travel than this is read as a false lock, whatever the "
                                                 "tissue, m")
    stuck_check_distance: float = Field(5e-4, ge=0,
                                        description="a tip the image shows held behind the needle past the budget is "
                                                    "checked by withdrawing the needle, the probe held, by up to "
                                                    "blind_advance_max plus this: a tip that comes back with it by half "
                                                    "this is the needle's, held by friction, and the budget rises to "
                                                    "STICK_SLIP_MARGIN times the deficit the withdrawal showed (up to "
                                                    "blind_advance_max); one that does not is not the tip "
                                                    "(TIP_UNCONFIRMED). m (0: no check, the search times out)")
    follow_margin: float = Field(0.5, ge=0, lt=1,
                                 description="the tip counts as followable while the probe can bring it within this "
                                             "fraction of the slice half-width of the imaging plane (and inside the "
                                             "image); past that the insertion stops (TIP_UNREACHABLE)")
    search_amplitude: Vector3 = Field((4e-3, 4e-3, 0.0),
                                      description="largest sweep around the predicted tip (lateral, elevation, -), m")
    search_period: float = Field(2.0, gt=0, description="one elevation sweep, s")
    held_elevation_speed: float = Field(0.2e-3, ge=0,
                                        description="how fast the hidden tip of a held needle may move in elevation "
                                                    "against the probe (tissue and probe motion the image does not "
                                                    "show); a search for a tip lost well inside the slice widens at "
                                                    "this speed for half the search timeout, m/s")
    approach_distance: float = Field(2e-3, ge=0,
                                     description="within this along-path distance of the target the needle slows "
                                                 "down in proportion (0: no slow-down), m")
    approach_speed_min: float = Field(0.5e-3, gt=0, description="slowest approach speed near the target, m/s (at "
                                                             "least twice settle_speed)")
    overshoot_rule: Literal["forward", "back"] = Field(
        "forward", description="after a slip past the target: forward = hold where the tip is (only ever correct "
                               "forward); back = withdraw the needle until the tip is back on the target")
    correction_speed: float = Field(0.5e-3, gt=0, description="needle speed of a correction back, m/s")
    retarget_tolerance: float = Field(6e-4, gt=0,
                                      description="along-path error during the hold beyond which the needle corrects "
                                                  "again (a slip, tissue motion), m")
    hold_time: Optional[float] = Field(None, ge=0,
                                       description="retract automatically after holding at the target; None = wait")
    retracted_depth: float = Field(5e-4, ge=0, description="needle depth counted as retracted, m")

    @model_validator(mode="after")
    def _approach_above_settling(self) -> "SupervisorConfig":
        # a needle slowed to near settle_speed counts as settled (TARGET_REACHED) while still short of the
        # target by up to target_tolerance: the approach keeps it clearly faster until the MPC's own stop
        if self.approach_speed_min < 2.0 * self.settle_speed:
            raise ValueError(f"approach_speed_min {self.approach_speed_min} must be at least twice settle_speed "
                             f"{self.settle_speed}: a slower approach counts as settled short of the target")
        return self

    @model_validator(mode="after")
    def _speed_in_range(self) -> "SupervisorConfig":
        lo, hi = self.insertion_speed_range
        if not 0 < lo <= hi:
            raise ValueError(f"insertion_speed_range {self.insertion_speed_range} must be 0 < min <= max")
        if not lo <= self.insertion_speed <= hi:
            raise ValueError(f"insertion_speed {self.insertion_speed} is outside insertion_speed_range "
                             f"{self.insertion_speed_range}")
        return self


class PlausibilityConfig(StrictModel):
    """Where the tip can be, from the encoder and the needle's calibration alone: a tube around the
    calibrated insertion axis between the depth the tip may trail the stage by and the encoder depth.
    An observation outside it is not the tip, whatever the tracker's confidence."""

    max_curvature: float = Field(1.5, ge=0, description="largest bevel-bending curvature of the needle, 1/m "
                                                        "(tip deflection <= curvature * depth^2 / 2)")
    calibration_tolerance: float = Field(3e-3, ge=0,
                                         description="error of the needle-base registration (entry point), m")
    axial_shortfall: float = Field(0.08, ge=0, lt=1,
                                   description="fraction of the insertion depth the tip may trail the stage by "
                                               "(tissue compression, shaft friction), beyond the modelled lag")
    slip_allowance: float = Field(5e-4, ge=0, description="largest stick-slip deficit of the tip, m")
    confirm_observations: int = Field(4, ge=1, le=100,
                                      description="consecutive consistent observations that confirm a tip after a "
                                                  "loss (or at the start); only a confirmed tip is fused and lets "
                                                  "the needle advance")
    consistency_tolerance: float = Field(5e-4, gt=0,
                                         description="two observations of the tip may differ from the needle's "
                                                     "own motion by this much (tracker noise), m")
    progress_drift: float = Field(0.04, ge=0, lt=1,
                                  description="fraction of the travel by which the tip's along-path offset may "
                                              "fall behind during tracking (axial loss) before it counts as blind")


class SafetyConfig(StrictModel):
    encoder_timeout: float = Field(0.05, gt=0, description="encoder older than this -> fault, s")
    frame_timeout: float = Field(0.2, gt=0, description="no frame for this long while imaging is needed -> fault, s")
    tracker_timeout: float = Field(0.3, gt=0, description="no tracker output this long while tracking is needed -> fault, s")
    position_tolerance: float = Field(1e-7, ge=0, description="numerical slack on the limit checks, m")
    rate_tolerance: float = Field(1e-3, ge=0, description="relative slack on velocity/acceleration checks")


class ControlConfig(StrictModel):
    needle: NeedleKinematics = NeedleKinematics()
    probe: ProbeKinematics = ProbeKinematics()
    limits: StageLimits = StageLimits()
    estimator: EstimatorConfig = EstimatorConfig()
    mpc: MPCConfig = MPCConfig()
    trajectory: TrajectoryConfig = TrajectoryConfig()
    supervisor: SupervisorConfig = SupervisorConfig()
    plausibility: PlausibilityConfig = PlausibilityConfig()
    safety: SafetyConfig = SafetyConfig()
    elevation: ElevationConfig = ElevationConfig()
    tissue: TissueMotionConfig = TissueMotionConfig()
    heading: HeadingConfig = HeadingConfig()

    @model_validator(mode="after")
    def _consistent(self) -> "ControlConfig":
        # the echo fit models the beam's core (control/elevation.py); a dither reaching the slice's
        # edge would put the tip into the speckle on every swing
        dither, most = self.elevation.dither_amplitude, self.probe.slice_thickness / 4.0
        if dither >= most:
            raise ValueError(f"elevation.dither_amplitude {dither * 1e3:g} mm must be below half the slice's "
                             f"half-width (probe.slice_thickness / 4 = {most * 1e3:g} mm), or the tip leaves the "
                             f"beam's core on every swing")
        needle = self.limits.needle
        if self.supervisor.insertion_speed > needle.max_velocity:
            raise ValueError(f"supervisor.insertion_speed {self.supervisor.insertion_speed} exceeds "
                             f"limits.needle.max_velocity {needle.max_velocity}")
        if self.limits.insertion_depth_limit > needle.position_max:
            raise ValueError("limits.insertion_depth_limit must be within limits.needle.position_max")
        return self

    def planned_max_velocity(self, axis: str) -> float:
        """The velocity the MPC and the setpoints plan with on `axis`: its limit less the drives' catch-up
        allowance (trajectory.velocity_allowance). The safety layer checks the full limit."""
        return self.limits.axis(axis).max_velocity * (1.0 - self.trajectory.velocity_allowance)
