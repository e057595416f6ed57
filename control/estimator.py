"""Kalman fusion of tracker tip observations with the needle- and probe-stage encoders.

State (9): tip position p (W, 3), tip velocity v (3), kinematic offset b (3) = true tip minus
encoder-kinematic tip (needle bending, entry-point error, lag beyond the calibrated lag model). Model: p' = p + v dt with
white-noise acceleration, b a random walk.

Measurements
- needle encoder at every filter step: p - b = entry + (s(t) - L(t)) d  and  v = (L(t) / tau) d, with
  L the compression lag of the calibrated time constant tau (L' = s_dot - L / tau; L = 0 and v = s_dot d
  without a lag); the velocity noise covers the bending rate. Between images the estimate therefore follows the stage and keeps
  the last learned offset; its uncertainty grows only with the offset's random walk.
- tip observation (pixel box centre): mapped pixel -> P -> W with the probe pose from the probe
  encoders *at the frame's acquisition time*; it measures the tip's lateral x and depth z in W.
- elevation: a 2D image does not show the tip's distance from the imaging plane, but the tip's echo
  falls with it. Every plausible observation adds its echo and the probe's elevation to a window of
  samples; once they locate the vertex of the echo's elevation profile (control/elevation.py: the
  probe's sweep while searching, its dither while inserting), the fix is the elevation measurement,
  with the fit's variance. Successive fixes share most of their samples, so the elevation variance
  is not allowed below one fix's. Without a fix, what an accepted (confident) observation tells us is
  that the tip lies inside the beam's slice: a pseudo-measurement p_y = probe_y with the variance
  of a uniform slice (thickness^2/12), floored the same way. A run of misses tells us the tip has
  probably left the slice, on which side we cannot know; the Gaussian cannot express "|y| > t/2",
  so on losing the tip we widen the elevation variance to the slice thickness instead, and the
  supervisor then holds the needle and searches.
- elevation drift: the fixes over the last few millimetres of insertion give the tip's elevation
  drift per metre of insertion (bending with a rolled bevel); the prediction moves the tip (and its
  offset) by it as the needle encoder advances.

Tissue motion: the filter works with the tissue at rest. Each observation is moved back by the part
of the tissue displacement the image shows (the tracked target's, given with each image) that the
embedded tip follows (the coupling, fitted from the fused observations: control/tissue_motion.py)
before anything judges or fuses it, and the estimate is moved forward by it again.

Trust: an observation is fused only if it can be the tip (control/plausibility.py: inside the region
the encoder depth, the calibrated axis and the bending bound allow, and not in a plane the predicted
tip is out of), passes the chi-square gate, and belongs to a confirmed track. After a loss (and at
the start) the tip counts as found only after `confirm_observations` consecutive observations that
agree with each other and with the needle's motion; until then nothing is fused and the status stays
LOST. Every confirmed observation says which needle depth it accounts for (`confirmed_depth`): its
encoder depth, less how far its along-path offset has fallen behind the track's (a detection stuck
on a fixed point falls behind one millimetre per millimetre of insertion). The supervisor lets the
needle advance at most `supervisor.blind_advance` past that depth; an observation that has fallen
behind by more is rejected (NO_PROGRESS). Rejections are events with their reason.

Measurement noise: the gate uses the configured pixel_sigma / confidence; the update weighs an
accepted observation by the smaller of that and the innovations' measured scatter (control/scatter.py).

Stick-slip: the offset's random walk follows a tip that jumps forward when the tissue gives only
slowly; a confirmed observation whose along-axis innovation steps forward (control/slip.py) first
widens the tip and its offset along the axis by it (TIP_SLIP), so it is followed at once.

Latency: each observation is applied at its acquisition time. Accepted, gated and missed
observations are kept (with the filter state after each) for `max_observation_age`; a late one is
inserted in time order and the ones after it are replayed from the state before it, so the result
equals what an on-time arrival would have produced. Older observations are dropped.
"""
from __future__ import annotations

import bisect
from collections import deque
from dataclasses import dataclass, replace
from enum import Enum
from typing import Callable, Optional

import numpy as np
from filterpy.kalman import predict as kf_predict, update as kf_update
from scipy.stats import chi2

from needle.errors import DataError
from needle.events import Event, Severity
from needle.geometry import ImageGeometry
from needle.types import StateEstimate, TipObservation, TrackingStatus

from needle.control.config import ControlConfig
from needle.control.tissue_motion import TissueMotion
from needle.control.heading import HeadingFit
from needle.control.elevation import (DriftFix, EchoSample, drift_rate, echo_locates_tip,
                                      fit_elevation, follow_curvature, keep_recent, prior_curvature)
from needle.control.encoder_history import EncoderHistory, EncoderSample
from needle.control.kinematics import AxialLag, ImagingModel, NeedleModel
from needle.control.scatter import InnovationScatter
from needle.control.slip import detect_slip
from needle.control.stick import deficit_posterior
from needle.control.plausibility import (IMAGE_FIXED_WINDOW, MIN_IN_IMAGE, ProgressReference, Rejection, Sighting,
                                         TipRegion, fixed_in_image, out_of_plane)

SOURCE = "control.estimator"
_P, _V, _B = slice(0, 3), slice(3, 6), slice(6, 9)


class Outcome(str, Enum):
    ACCEPTED = "accepted"
    GATED = "gated"          # failed the chi-square gate
    IMPLAUSIBLE = "implausible"  # cannot be the tip (kinematics, elevation, no progress with the needle)
    CANDIDATE = "candidate"  # plausible, but the tip is not confirmed yet: not fused
    MISS = "miss"            # confidence below min_confidence: the tracker did not see the tip
    STALE = "stale"          # older than max_observation_age: dropped
    NO_ENCODER = "no_encoder"  # no probe/needle encoder yet to place it in W


@dataclass(frozen=True)
class ObservationResult:
    outcome: Outcome
    mahalanobis2: float = float("nan")
    replayed: int = 0        # how many later observations were replayed after this one
    rejection: Optional[Rejection] = None


@dataclass(frozen=True)
class _FilterState:
    t: float
    x: np.ndarray
    P: np.ndarray
    rejections: int = 0
    misses: int = 0
    last_accept: float = float("-inf")
    lost_widened: bool = False
    confirmed: bool = False              # the track is confirmed (observations are fused)
    streak: int = 0                      # consecutive consistent candidates while not confirmed
    candidate: Optional[tuple] = None    # (depth, lag, point in W) of the last candidate
    candidate_offset: Optional[float] = None  # mean along-path offset of the candidates in the streak, m
    offset: Optional[float] = None       # smoothed along-path offset of the confirmed track, m
    reference: ProgressReference = ProgressReference()   # the track's reference offset (follows in travel)
    confirmed_depth: Optional[float] = None  # needle depth the last confirmed observation accounts for, m
    echoes: tuple = ()                   # EchoSamples of the confirmed track within the elevation window
    pending_echoes: tuple = ()           # EchoSamples of the current candidate streak
    echo_peak: float = 0.0               # strongest echo of a fused observation, grey levels
    curvature: Optional[float] = None    # prior of the echo parabola's curvature, grey levels / m^2
    drift_fixes: tuple = ()              # DriftFixes over the last elevation.drift_travel of insertion
    drift: float = 0.0                   # elevation drift per metre of insertion, m/m
    elevation_fixed: bool = False        # the last fused observation had an elevation fix
    sightings: tuple = ()                # Sightings of the last IMAGE_FIXED_WINDOW s (plausibility.fixed_in_image)
    slip_innovations: tuple = ()         # last along-axis innovations of the confirmed track (control/slip.py)
    scatter: InnovationScatter = InnovationScatter()   # the fused innovations' measured scatter (control/scatter.py)
    held: Optional[tuple] = None         # (t, point in W, tissue at rest) of the latest observation refused
                                         # for not moving with the needle, until one is fused
    seen: Optional[tuple] = None         # (t, point) of the latest one fused, a candidate, or refused so


NOT_SIGHTINGS = ("coasting", "lost")   # tracker statuses whose box the model did not find in this frame
OFFSET_SMOOTHING = 0.2      # weight of a new observation in the smoothed along-path offset
# a slip's jump across the calibrated axis per unit along it: the path's tangent is within a few degrees
# of the axis (calibration, bending), 0.25 ~ 14 deg leaves room for the tracker's own error
ACROSS_SLIP = 0.25


def widen_along(P: np.ndarray, direction: np.ndarray, variance: float) -> None:
    """Add `variance` along `direction` (W) to the tip p and its offset b together, in place: p - b
    (what the encoder measures) stays tight and P stays positive semi-definite. A slip moves both; a
    lost tip's offset is as unknown as the tip."""
    u = np.zeros(P.shape[0])
    u[_P] = direction
    u[_B] = direction
    P += variance * np.outer(u, u)


@dataclass(frozen=True)
class _Logged:
    obs: TipObservation
    after: _FilterState      # filter state right after applying obs


class TipEstimator:
    """Feed encoder samples and tip observations as they arrive; ask for `estimate(t)`."""

    def __init__(self, config: ControlConfig, geometry: ImageGeometry | None = None,
                 on_event: Optional[Callable[[Event], None]] = None):
        self.config = config
        self.cfg = config.estimator
        self.elevation = config.elevation
        self.needle = NeedleModel.from_config(config.needle)
        # the echo locates the tip only for a needle near the imaging plane
        self._echo_elevation = echo_locates_tip(self.needle.direction, self.elevation)
        self.imaging = ImagingModel.from_config(config.probe, geometry)
        self.encoders = EncoderHistory(self.cfg.encoder_history)
        self.on_event = on_event
        self.gate = float(chi2.ppf(self.cfg.gate_probability, df=2))
        self.pcfg = config.plausibility
        self.region = TipRegion(config)
        self.blind_advance = config.supervisor.blind_advance
        self._lag = AxialLag(config.needle.axial_lag_time)
        self._lag_t: deque = deque()
        self._lag_v: deque = deque()
        self._base: Optional[_FilterState] = None
        self._log: list[_Logged] = []
        self._log_times: list[float] = []
        self._H_enc = np.zeros((6, 9))
        self._H_enc[0:3, _P] = np.eye(3)
        self._H_enc[0:3, _B] = -np.eye(3)
        self._H_enc[3:6, _V] = np.eye(3)
        self._R_enc = np.diag([self.cfg.encoder_position_sigma ** 2] * 3 + [self.cfg.encoder_velocity_sigma ** 2] * 3)
        self._H_img = np.zeros((3, 9))
        self._H_img[0, 0] = self._H_img[1, 1] = self._H_img[2, 2] = 1.0
        self._var_slice = self.imaging.slice_thickness ** 2 / 12.0
        self._transitions: dict[float, tuple[np.ndarray, np.ndarray]] = {}
        self._rejections: dict[int, Rejection] = {}   # why _apply rejected an observation (for its event)
        self.tissue = TissueMotion(config.tissue)
        self.heading = HeadingFit(config.heading)     # where the tip heads as the needle advances
        self._residuals: dict[int, tuple] = {}         # (t, depth, residual) of a fused observation, for the coupling
        self._was_confirmed = False
        # forward stick-slip test (control/slip.py): along the axis as the image shows it
        axis_in_image = self.needle.direction[[0, 2]]
        self._axis_in_image_norm = float(np.linalg.norm(axis_in_image))
        self._axis_in_image = axis_in_image / max(self._axis_in_image_norm, 1e-9)
        self._slip_threshold = float(chi2.ppf(self.cfg.gate_probability, df=1))
        # half a pixel: no tracker is trusted finer, and one that repeats its box must not make every
        # sub-pixel change a slip
        self._scatter_floor = (0.5 * max(self.imaging.geometry.spacing_x, self.imaging.geometry.spacing_z)) ** 2
        self._slips: dict[int, float] = {}            # forward step the slip test found at an observation, m

    # ----------------------------------------------------------------- inputs
    def add_encoder(self, sample: EncoderSample) -> None:
        self.encoders.add(sample)
        if sample.axis == "needle" and (not self._lag_t or sample.t > self._lag_t[-1]):
            self._lag_t.append(float(sample.t))
            self._lag_v.append(self._lag.update(float(sample.t), float(sample.velocity)))
            while len(self._lag_t) > 2 and self._lag_t[1] < sample.t - self.cfg.encoder_history:
                self._lag_t.popleft()
                self._lag_v.popleft()

    def add_tissue_motion(self, t: float, displacement) -> None:
        """The tissue's in-plane displacement the image of time t shows (W, m; control/tissue_motion.py)."""
        self.tissue.add(t, displacement)

    def lag_at(self, t: float) -> float:
        """The modelled compression lag at time t (from the needle encoder's velocity), m."""
        if not self._lag_t:
            return 0.0
        return float(np.interp(t, self._lag_t, self._lag_v))

    def add_observation(self, obs: TipObservation, now: float | None = None) -> ObservationResult:
        """Apply `obs` at its acquisition time. `now` is the arrival time (default t_acquired + latency)."""
        now = obs.t_arrival if now is None else float(now)
        if now - obs.t_acquired > self.cfg.max_observation_age:
            self._emit(Event(now, SOURCE, "OBSERVATION_STALE",
                             f"tip observation acquired at {obs.t_acquired:.3f} s arrived {now - obs.t_acquired:.3f} s "
                             f"late (> {self.cfg.max_observation_age} s): dropped", Severity.WARNING))
            return ObservationResult(Outcome.STALE)
        if not self._encoders_ready():
            return ObservationResult(Outcome.NO_ENCODER)
        self._forget_before(now - self.cfg.max_observation_age)
        base = self._ensure_base(obs.t_acquired)
        if obs.t_acquired < base.t:
            # older than the oldest state we can roll back to
            return ObservationResult(Outcome.STALE)
        i = bisect.bisect_right(self._log_times, obs.t_acquired)
        start = self._log[i - 1].after if i > 0 else base
        state, d2, outcome = self._apply(start, obs)
        later = self._log[i:]
        self._log[i:] = [_Logged(obs, state)]
        self._log_times[i:] = [obs.t_acquired]
        for entry in later:  # replay what came after, now that the late one is in place
            state, _, _ = self._apply(state, entry.obs)
            self._log.append(_Logged(entry.obs, state))
            self._log_times.append(entry.obs.t_acquired)
        if outcome is Outcome.GATED:
            self._emit(Event(now, SOURCE, "OBSERVATION_GATED",
                             f"tip observation at {obs.t_acquired:.3f} s rejected (Mahalanobis^2 {d2:.1f} > "
                             f"gate {self.gate:.1f})", Severity.WARNING, {"mahalanobis2": d2}))
        rejection = self._rejections.pop(id(obs), None)
        residual = self._residuals.pop(id(obs), None)
        if outcome is Outcome.ACCEPTED and residual is not None:
            self.tissue.add_residual(*residual)
        newest = self._log[-1].after
        if outcome is Outcome.ACCEPTED and newest.confirmed:
            # the tip with the tissue at rest, against the needle's depth then
            self.heading.add(self.encoders.at("needle", newest.t)[0], newest.x[_P])
        if outcome is Outcome.IMPLAUSIBLE and rejection is not None:
            self._emit(Event(now, SOURCE, "OBSERVATION_IMPLAUSIBLE",
                             f"tip observation at {obs.t_acquired:.3f} s (confidence {obs.confidence:.2f}) rejected: "
                             f"{rejection.reason}", Severity.WARNING,
                             {"check": rejection.code, "excess_m": rejection.distance, "confidence": obs.confidence}))
        if state.confirmed and not self._was_confirmed:
            self._emit(Event(now, SOURCE, "TIP_CONFIRMED",
                             f"tip confirmed by {self.pcfg.confirm_observations} consistent observations "
                             f"(at {obs.t_acquired:.3f} s)", Severity.INFO))
        step = self._slips.pop(id(obs), None)
        if outcome is Outcome.ACCEPTED and step is not None:
            self._emit(Event(now, SOURCE, "TIP_SLIP",
                             f"the tip slipped forward (at {obs.t_acquired:.3f} s): the estimate follows the "
                             f"observation {step * 1e3:.2f} mm ahead of it", Severity.INFO, {"step_m": step}))
        self._was_confirmed = state.confirmed
        self._slips.clear()
        self._rejections.clear()
        self._residuals.clear()
        return ObservationResult(outcome, d2, len(later), rejection)

    # ---------------------------------------------------------------- outputs
    def estimate(self, t: float) -> StateEstimate:
        """The fused tip at time t (predicted from the newest observation and the encoders at t)."""
        if not self._encoders_ready():
            raise DataError("estimator: no sample yet from every stage encoder "
                            "(needle, probe_x, probe_y, probe_z)")
        state = self._latest_state(t)
        state = self._step(state, t)
        status = self._status(state, t)
        # the filter works with the tissue at rest; the tip is where the tissue has carried it
        shift = self.tissue.tip_shift(t)
        carried = self.tissue.coupling * self.tissue.velocity(t)
        return StateEstimate(t=t, tip_position=state.x[_P] + shift, tip_velocity=state.x[_V] + carried,
                             covariance=state.P[_P, _P].copy(), status=status,
                             kinematic_offset=state.x[_B].copy(),
                             confirmed_depth=state.confirmed_depth, elevation_drift=state.drift,
                             heading=self.heading.heading(self.needle.axis, state.drift), tip_at_rest=state.x[_P].copy(),
                             held_tip=self._lately(state.held, t), seen_tip=self._lately(state.seen, t))

    def _lately(self, sighting: Optional[tuple], t: float) -> Optional[np.ndarray]:
        """The point of a (t, point) sighting no older than lost_after_silence at t."""
        if sighting is None or t - sighting[0] > self.cfg.lost_after_silence:
            return None
        return sighting[1].copy()

    def allow_blind_advance(self, budget: float) -> None:
        """Raise the blind-advance budget (never lower it): the supervisor checked that a tip held
        behind the needle is the needle's (control/supervisor.py, STUCK_CHECK)."""
        self.blind_advance = max(self.blind_advance, float(budget))

    def status(self, t: float) -> TrackingStatus:
        return self._status(self._latest_state(t), t)

    # -------------------------------------------------------------- internals
    def _encoders_ready(self) -> bool:
        return all(self.encoders.has(a) for a in ("needle", "probe_x", "probe_y", "probe_z"))

    def _emit(self, event: Event) -> None:
        if self.on_event is not None:
            self.on_event(event)

    def _latest_state(self, t: float) -> _FilterState:
        if self._log:
            return self._log[-1].after
        return self._ensure_base(t)

    def _ensure_base(self, t: float) -> _FilterState:
        if self._base is None:
            t = t - self.cfg.max_observation_age  # so an observation still in flight can be applied
            s, s_dot = self.encoders.at("needle", t)
            x = np.concatenate([*self._lagged_kinematics(t, s, s_dot), np.zeros(3)])
            sb = np.asarray(self.cfg.initial_offset_sigma)
            P = np.zeros((9, 9))
            P[_B, _B] = np.diag(sb ** 2)
            P[_P, _P] = np.diag(sb ** 2 + self.cfg.encoder_position_sigma ** 2)
            P[_P, _B] = P[_B, _P] = np.diag(sb ** 2)  # p = kinematic + b: fully correlated at the start
            P[_V, _V] = np.eye(3) * self.cfg.initial_velocity_sigma ** 2
            self._base = _FilterState(t, x, P)
        return self._base

    def _forget_before(self, t_oldest: float) -> None:
        """Move the roll-back base forward past observations too old to be re-ordered any more."""
        n = bisect.bisect_left(self._log_times, t_oldest)
        if n > 0:
            self._base = self._log[n - 1].after
            del self._log[:n]
            del self._log_times[:n]

    def _predict(self, state: _FilterState, t: float) -> _FilterState:
        dt = t - state.t
        if dt <= 0.0:
            return state
        F, Q = self._transition(dt)
        x, P = kf_predict(state.x, state.P, F=F, Q=Q)
        return replace(state, t=t, x=x, P=P)

    def _transition(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """F and Q for a step of dt (cached: frame and cycle periods repeat)."""
        key = round(dt, 12)
        cached = self._transitions.get(key)
        if cached is not None:
            return cached
        F = np.eye(9)
        F[0, 3] = F[1, 4] = F[2, 5] = dt
        q = self.cfg.tip_acceleration_psd
        Q = np.zeros((9, 9))
        for k in range(3):
            Q[k, k] = q * dt ** 3 / 3.0
            Q[k, k + 3] = Q[k + 3, k] = q * dt ** 2 / 2.0
            Q[k + 3, k + 3] = q * dt
            Q[k + 6, k + 6] = self.cfg.offset_drift ** 2 * dt
        if len(self._transitions) > 256:
            self._transitions.clear()
        self._transitions[key] = (F, Q)
        return F, Q

    def _step(self, state: _FilterState, t: float) -> _FilterState:
        """Predict to t and fuse the needle encoder at t. A state already at t has fused the encoder
        there (or was built from it), and fusing the same sample twice would be overconfident."""
        if t <= state.t:
            return state
        s, s_dot = self.encoders.at("needle", t)
        if state.drift != 0.0:
            # the tip (and so its offset from the kinematic tip) drifts in elevation as the needle advances
            x = state.x.copy()
            shift = state.drift * (s - self.encoders.at("needle", state.t)[0])
            x[1] += shift
            x[7] += shift
            state = replace(state, x=x)
        state = self._predict(state, t)
        z = np.concatenate(self._lagged_kinematics(t, s, s_dot))
        x, P = kf_update(state.x, state.P, z, self._R_enc, self._H_enc)
        return replace(state, x=x, P=P)

    def _lagged_kinematics(self, t: float, s: float, s_dot: float) -> tuple[np.ndarray, np.ndarray]:
        """Where the encoder puts the tip and how fast it cuts, with the calibrated compression lag L:
        the tip has cut s - L, at the rate L / tau the lag recovers (L' = s_dot - L / tau). With the
        lag in the measurement the offset b holds only what the lag model does not explain, and a
        needle that stops with the tip out of sight still moves the estimate on by the lag the tissue
        gives back (before, b kept the lag of the moving needle and the estimate stayed behind by it)."""
        tau = self.config.needle.axial_lag_time
        if tau <= 0.0:
            return self.needle.kinematic_tip(s), self.needle.kinematic_velocity(s_dot)
        lag = self.lag_at(t)
        return self.needle.kinematic_tip(s - lag), self.needle.kinematic_velocity(lag / tau)

    def _apply(self, state: _FilterState, obs: TipObservation) -> tuple[_FilterState, float, Outcome]:
        state = self._step(state, obs.t_acquired)
        if state.confirmed and obs.t_acquired - state.last_accept > self.cfg.lost_after_silence:
            state = replace(state, confirmed=False, streak=0, candidate=None)
        # a coasting or lost tracker's box is its own extrapolation, not a sighting
        if not (obs.confidence >= self.cfg.min_confidence and np.isfinite(obs.confidence)
                and np.isfinite(obs.tip).all()) or getattr(obs, "status", "tracking") in NOT_SIGHTINGS:
            state = replace(state, misses=state.misses + 1)
            return self._widen_if_lost(state, obs.t_acquired), float("nan"), Outcome.MISS
        pose = self.imaging.probe_pose(*(self.encoders.at(a, obs.t_acquired)[0]
                                         for a in ("probe_x", "probe_y", "probe_z")))
        u, v = obs.tip
        seen = self.imaging.pixel_to_world(u, v, pose)
        # where the tip would be with the tissue at rest (its elevation, the probe's, is not moved)
        z_rest = seen - self.tissue.tip_shift(obs.t_acquired)
        g = self.imaging.geometry
        depth = self.encoders.at("needle", obs.t_acquired)[0]
        lag = self.lag_at(obs.t_acquired)
        lagged_tip = self.needle.kinematic_tip(depth - lag)
        self._residuals[id(obs)] = (obs.t_acquired, depth, seen - lagged_tip)
        half_slice = self.imaging.slice_thickness / 2.0
        noise = 3.0 * self.cfg.pixel_sigma * max(g.spacing_x, g.spacing_z)
        rejection = (self.region.check(z_rest, half_slice, depth, lag, noise)
                     or out_of_plane(float(state.x[1]), float(np.sqrt(max(state.P[1, 1], 0.0))), pose.y, half_slice))
        if rejection is not None:
            return self._reject(state, obs, rejection)
        probe_xz = pose.position[[0, 2]]
        sighting_now = Sighting(obs.t_acquired, (z_rest - lagged_tip)[[0, 2]], z_rest[[0, 2]] - probe_xz, probe_xz)
        recent = tuple(s for s in state.sightings if obs.t_acquired - s.t <= IMAGE_FIXED_WINDOW)
        state = replace(state, sightings=recent + (sighting_now,))
        scale = (self.cfg.pixel_sigma / max(obs.confidence, 1e-3)) ** 2
        probe_var = self.cfg.encoder_position_sigma ** 2
        R = np.diag([scale * g.spacing_x ** 2 + probe_var, self._var_slice + probe_var,
                     scale * g.spacing_z ** 2 + probe_var])
        # gate on the two coordinates the image measures (x, z), before any update
        rows = [0, 2]
        innovation = z_rest[rows] - state.x[rows]
        state = self._follow_slip(state, obs, innovation, R)
        S = state.P[np.ix_(rows, rows)] + R[np.ix_(rows, rows)]
        d2 = float(innovation @ np.linalg.solve(S, innovation))
        if not d2 <= self.gate:
            state = replace(state, rejections=state.rejections + 1)
            return self._widen_if_lost(state, obs.t_acquired), d2, Outcome.GATED
        offset = self.region.along_path_offset(z_rest, depth, lag)
        sighting = (depth, lag, z_rest)
        echo = self._echo_sample(obs, state, z_rest, R, depth, lag, offset)
        if not state.confirmed:
            behind = state.reference.behind(offset, depth, self.region.offset_drift(depth),
                                            slack=self.pcfg.consistency_tolerance)
            if behind > self.blind_advance:
                return self._reject(state, obs, self._no_progress(behind), held=z_rest)
            consistent = state.candidate is not None and self._consistent(state.candidate, sighting, obs.confidence)
            streak = state.streak + 1 if consistent else 1
            mean = offset if offset is None or streak == 1 or state.candidate_offset is None else \
                state.candidate_offset + (offset - state.candidate_offset) / streak
            pending = (state.pending_echoes if streak > 1 else ()) + echo
            if streak < self.pcfg.confirm_observations:
                return replace(state, streak=streak, candidate=sighting, candidate_offset=mean, rejections=0,
                               misses=0, pending_echoes=pending, seen=(obs.t_acquired, z_rest.copy())), d2, Outcome.CANDIDATE
            # a new track must not be a box stuck in the image that the searching probe drags along
            image_fixed = fixed_in_image(state.sightings, self.cfg.pixel_sigma * max(g.spacing_x, g.spacing_z))
            if image_fixed is not None:
                return self._reject(state, obs, image_fixed)
            state = replace(state, pending_echoes=pending)
            smoothed = mean       # confirmed: the smoothed offset starts from the streak's mean
        else:
            smoothed = offset if offset is None or state.offset is None else \
                state.offset + OFFSET_SMOOTHING * (offset - state.offset)
        behind = state.reference.behind(smoothed, depth, self.region.offset_drift(depth))
        if behind > self.blind_advance:
            return self._reject(state, obs, self._no_progress(behind), held=z_rest)
        reference = state.reference.follow(smoothed, depth, self.region.offset_drift(depth))
        if state.confirmed:
            echoes = state.echoes + echo
        else:
            echoes = state.echoes + state.pending_echoes
        echoes = tuple(e for e in echoes if obs.t_acquired - e.t <= self.elevation.window)
        elevation = self._elevation(state, echoes, depth)
        z = z_rest.copy()
        # Successive elevation measurements are not independent (the same samples make many fixes; the
        # tip sits at one elevation inside the slice for many frames), so averaging them must not shrink
        # the elevation variance below that of one of them: one fix's variance, or the slice's (unless
        # earlier fixes already know better; the offset's random walk then widens it as time passes).
        # A fix vaguer than the slice (too little spread of probe elevations) is not used.
        floor = min(self._var_slice, float(state.P[1, 1]))
        fix = elevation["fix"]
        fixed = fix is not None and fix.variance < self._var_slice
        if fixed:
            z[1] = fix.y
            R[1, 1] = fix.variance
            floor = min(floor, fix.variance) if state.elevation_fixed else fix.variance
        x, P = kf_update(state.x, state.P, z, self._weighed(R, state.scatter, obs.confidence), self._H_img)
        self._widen_axis(P, 1, floor)
        del elevation["fix"]
        # a slip's jump is not the tracker's noise
        scatter = state.scatter.restart() if id(obs) in self._slips else state.scatter.add(innovation)
        return (replace(state, x=x, P=P, rejections=0, misses=0, last_accept=obs.t_acquired, lost_widened=False, held=None,
                        seen=(obs.t_acquired, z_rest.copy()),
                        scatter=scatter,
                        confirmed=True, streak=0, candidate=sighting, candidate_offset=None, offset=smoothed,
                        reference=reference, confirmed_depth=depth - max(0.0, behind), echoes=echoes,
                        pending_echoes=(), elevation_fixed=fixed, **elevation),
                d2, Outcome.ACCEPTED)

    def _weighed(self, R: np.ndarray, scatter: InnovationScatter, confidence: float) -> np.ndarray:
        """The noise an accepted observation is fused with: in x and z the smaller of the configured
        one and the innovations' measured scatter (control/scatter.py), floored at half a pixel and
        scaled by 1 / confidence^2 like the configured one. The gate keeps the configured noise."""
        measured = scatter.matrix()
        if measured is None:
            return R
        R = R.copy()
        for k, i in ((0, 0), (2, 1)):
            R[k, k] = min(R[k, k], max(float(measured[i, i]), self._scatter_floor) / max(confidence, 1e-3) ** 2)
        return R

    def _follow_slip(self, state: _FilterState, obs: TipObservation, innovation: np.ndarray,
                     R: np.ndarray) -> _FilterState:
        """Test the confirmed track's along-axis innovation for a forward stick-slip (control/slip.py); on
        one, widen the tip and its offset along the axis by the innovation, capped at the calibrated slip
        allowance, so this observation is followed at once instead of over half a second."""
        if not state.confirmed:     # a new track starts a new test
            return replace(state, slip_innovations=(), scatter=state.scatter.restart())
        if self.cfg.slip_window == 0 or self._axis_in_image_norm ** 2 < MIN_IN_IMAGE:
            return state            # off, or a needle across the plane shows too little of its axis
        rows = [0, 2]
        u = self._axis_in_image
        across = np.array([-u[1], u[0]])
        along = float(u @ innovation)
        model = float(u @ (state.P[np.ix_(rows, rows)] + R[np.ix_(rows, rows)]) @ u)
        measured = state.scatter.along(u)
        variance = min(model, max(model if measured is None else measured, self._scatter_floor))
        detection = detect_slip(state.slip_innovations, along, variance, self._slip_threshold, self.cfg.slip_window)
        state = replace(state, slip_innovations=detection.innovations)
        if detection.rise is None or along <= 0.0:
            return state
        # a slip moves the tip along its path: a jump more than a quarter as far across it as along
        # (beyond the noise), or further than slips go, is something else (a bent needle, a detection
        # elsewhere) and meets the gate as it is
        noise = 3.0 * np.sqrt(2.0 * variance)
        if (abs(float(across @ innovation)) > ACROSS_SLIP * along + noise
                or along / self._axis_in_image_norm > self.pcfg.slip_allowance + noise):
            return state
        # the estimate was ahead of the sticking tip by some of the rise: widen by what is left of it
        step = min(along / self._axis_in_image_norm, self.pcfg.slip_allowance)
        P = state.P.copy()
        widen_along(P, self.needle.direction, step ** 2)
        self._slips[id(obs)] = step
        return replace(state, P=P)

    def _echo_sample(self, obs: TipObservation, state: _FilterState, z_rest: np.ndarray, R: np.ndarray,
                     depth: float, lag: float, offset: Optional[float]) -> tuple:
        """The observation's echo at the probe's elevation, with the lag model's travel of the tip and
        the travel the box shows (that plus its along-path offset), with the box's noise along the
        axis: the measured scatter (unfloored: the shipped tracker is sub-pixel), or the configured R
        before any is measured, seen across the axis's in-plane share (it grows by 1 / |d_xz|).
        control/stick.py turns the two into the tip's own travel over the window before a fit."""
        echo = float(getattr(obs, "echo", float("nan")))
        if not np.isfinite(echo):
            return ()
        kinematic = float(depth - lag)
        if offset is None:
            return (EchoSample(obs.t_acquired, float(z_rest[1]), kinematic, echo),)
        rows = [0, 2]
        u = self._axis_in_image
        measured = state.scatter.along(u)
        in_image = float(u @ R[np.ix_(rows, rows)] @ u) if measured is None else \
            measured / max(obs.confidence, 1e-3) ** 2
        sigma = float(np.sqrt(in_image)) / self._axis_in_image_norm
        return (EchoSample(obs.t_acquired, float(z_rest[1]), kinematic, echo, seen=kinematic + float(offset),
                           seen_sigma=sigma),)

    def _stick_travel(self, echoes: tuple) -> tuple:
        """The window's samples with the tip's own travel: the lag model's less the stick-slip deficit
        the boxes show (control/stick.py). A tip that sticks while the needle advances stays at one
        elevation, and moving its samples by the lag model's travel would put the fix ahead of it by
        the axis's elevation share of what the tissue held back."""
        seen = np.array([e.seen for e in echoes], float)
        if len(echoes) < 2 or not np.isfinite(seen).all():
            return echoes
        kinematic = np.array([e.travel for e in echoes], float)
        deficit, variance = deficit_posterior(kinematic, seen, np.array([e.seen_sigma for e in echoes]),
                                              self.pcfg.slip_allowance)
        return tuple(replace(e, travel=float(k - d), travel_variance=float(v))
                     for e, k, d, v in zip(echoes, kinematic, deficit, variance))

    def _elevation(self, state: _FilterState, echoes: tuple, depth: float) -> dict:
        """The elevation fix of the window (or None) and what follows from it: the curvature prior, the
        strongest echo, the drift fixes and the drift rate."""
        cfg = self.elevation
        peak = max([state.echo_peak] + [e.echo for e in echoes])
        curvature = state.curvature
        if not self._echo_elevation:
            return {"fix": None, "echo_peak": peak, "curvature": curvature, "drift_fixes": (), "drift": 0.0}
        if curvature is None and peak > cfg.echo_floor:
            curvature = prior_curvature(peak, self.imaging.slice_thickness / 2.0)
        # the tip's elevation moves with the insertion along the calibrated axis and with the drift
        rate = float(self.needle.direction[1]) + state.drift
        fix = None if curvature is None else fit_elevation(self._stick_travel(echoes), curvature, rate, cfg)
        fixes, drift = keep_recent(state.drift_fixes, depth, cfg), state.drift
        if fix is not None:
            curvature = follow_curvature(curvature, fix, cfg)
            # the drift is that of the elevation offset from the kinematic tip
            offset = fix.y - float(self.needle.kinematic_tip(depth)[1])
            fixes = fixes + (DriftFix(depth, offset, fix.variance),)
            drift = drift_rate(fixes, cfg)
        return {"fix": fix, "echo_peak": peak, "curvature": curvature, "drift_fixes": fixes, "drift": drift}

    def _reject(self, state: _FilterState, obs: TipObservation, rejection: Rejection,
                held: Optional[np.ndarray] = None):
        """Refuse `obs`; `held`: where it put the tip, for one refused for not moving with the needle."""
        self._rejections[id(obs)] = rejection
        state = replace(state, rejections=state.rejections + 1, streak=0, candidate=None)
        if held is not None:
            state = replace(state, held=(obs.t_acquired, held.copy()), seen=(obs.t_acquired, held.copy()))
        return self._widen_if_lost(state, obs.t_acquired), float("nan"), Outcome.IMPLAUSIBLE

    def _no_progress(self, behind: float) -> Rejection:
        return Rejection("NO_PROGRESS", f"does not move with the needle: {behind * 1e3:.2f} mm behind where the "
                         f"confirmed track and the encoder put the tip (blind-advance budget "
                         f"{self.blind_advance * 1e3:.2f} mm)", behind - self.blind_advance)

    def _consistent(self, previous: tuple, current: tuple, confidence: float) -> bool:
        """Two sightings agree with each other and with the needle's motion between them (within twice
        the difference's tracker noise)."""
        (s0, lag0, p0), (s1, lag1, p1) = previous, current
        travel = (s1 - lag1) - (s0 - lag0)
        cfg = self.pcfg
        residual = (p1 - p0) - self.needle.direction * travel
        band = self.region.band(max(s0, s1), 0.0)
        g = self.imaging.geometry
        noise = self.cfg.pixel_sigma * max(g.spacing_x, g.spacing_z) / max(confidence, self.cfg.min_confidence)
        tolerance = (cfg.consistency_tolerance + 2.0 * np.sqrt(2.0) * noise
                     + (cfg.axial_shortfall + cfg.max_curvature * band.longest) * abs(travel)
                     + min(cfg.slip_allowance, abs(travel)))
        in_image = float(np.hypot(residual[0], residual[2]))
        elevation = abs(float(residual[1]))
        return in_image <= tolerance and elevation <= self.imaging.slice_thickness + tolerance

    def _widen_if_lost(self, state: _FilterState, t: float) -> _FilterState:
        if self._lost_counts(state, t):
            state = replace(state, confirmed=False)
        return self._widen(state, t)

    def _widen(self, state: _FilterState, t: float) -> _FilterState:
        """On losing the tip, stop pretending to know the offset: the elevation widens to the slice
        thickness (misses: the tip left the slice) and, after repeated gating, x/z widen to the prior
        too (we may be locked on a wrong offset), so the tracker can be re-acquired."""
        if state.lost_widened or not self._lost_counts(state, t):
            return state
        P = state.P.copy()
        widen = np.zeros(3)
        widen[1] = self.imaging.slice_thickness ** 2
        if state.rejections >= self.cfg.lost_after_rejections:
            sb = np.asarray(self.cfg.initial_offset_sigma)
            widen[0], widen[2] = sb[0] ** 2, sb[2] ** 2
        for k in range(3):
            self._widen_axis(P, k, widen[k])
        return replace(state, P=P, lost_widened=True)

    @staticmethod
    def _widen_axis(P: np.ndarray, k: int, variance: float) -> None:
        """Raise the tip's variance along axis k to at least `variance`, in place. Adds
        extra * (e_p + e_b)(e_p + e_b)^T: p and b widen together, so p - b (what the encoder
        measures) stays tight, and P stays positive semi-definite."""
        extra = max(0.0, variance - P[k, k])
        if extra > 0.0:
            widen_along(P, np.eye(3)[k], extra)

    def _lost_counts(self, state: _FilterState, t: float) -> bool:
        cfg = self.cfg
        return (state.rejections >= cfg.lost_after_rejections or state.misses >= cfg.lost_after_misses
                or t - state.last_accept > cfg.lost_after_silence)

    def _status(self, state: _FilterState, t: float) -> TrackingStatus:
        if not state.confirmed or self._lost_counts(state, t):
            return TrackingStatus.LOST
        return TrackingStatus.TRACKING

