"""Kalman fusion of tracker tip observations with the needle- and probe-stage encoders.

State (9): tip position p (W, 3), tip velocity v (3), kinematic offset b (3) = true tip minus
encoder-kinematic tip (needle bending, axial lag, entry-point error). Model: p' = p + v dt with
white-noise acceleration, b a random walk.

Measurements
- needle encoder at every filter step: p - b = entry + s(t) d  and  v = s_dot(t) d (the velocity
  noise covers the bending rate). Between images the estimate therefore follows the stage and keeps
  the last learned offset; its uncertainty grows only with the offset's random walk.
- tip observation (pixel box centre): mapped pixel -> P -> W with the probe pose from the probe
  encoders *at the frame's acquisition time*; it measures the tip's lateral x and depth z in W.
- elevation: a 2D image does not measure the tip's distance from the imaging plane. What an
  accepted (confident) observation does tell us is that the tip lies inside the beam's slice, so we
  add a pseudo-measurement p_y = probe_y with the variance of a uniform slice (thickness^2/12).
  A run of misses tells us the tip has probably left the slice, on which side we cannot know; the
  Gaussian cannot express "|y| > t/2", so on losing the tip we widen the elevation variance to the
  slice thickness instead, which honestly reports that the estimator does not know y, and the
  supervisor then holds the needle and searches.

Latency: each observation is applied at its acquisition time. Accepted, gated and missed
observations are kept (with the filter state after each) for `max_observation_age`; a late one is
inserted in time order and the ones after it are replayed from the state before it, so the result
equals what an on-time arrival would have produced. Older observations are dropped.
"""
from __future__ import annotations

import bisect
from dataclasses import dataclass, replace
from enum import Enum
from typing import Callable, Optional

import numpy as np
from filterpy.kalman import predict as kf_predict, update as kf_update
from scipy.stats import chi2

from needle.errors import DataError
from needle.events import Event, Severity
from needle.geometry import ImageGeometry
from needle.perception.types import TipObservation

from needle.control.config import ControlConfig
from needle.control.encoder_history import EncoderHistory, EncoderSample
from needle.control.model import ImagingModel, NeedleModel
from needle.control.types import StateEstimate, TrackingStatus

SOURCE = "control.estimator"
_P, _V, _B = slice(0, 3), slice(3, 6), slice(6, 9)


class Outcome(str, Enum):
    ACCEPTED = "accepted"
    GATED = "gated"          # failed the chi-square gate
    MISS = "miss"            # confidence below min_confidence: the tracker did not see the tip
    STALE = "stale"          # older than max_observation_age: dropped
    NO_ENCODER = "no_encoder"  # no probe/needle encoder yet to place it in W


@dataclass(frozen=True)
class ObservationResult:
    outcome: Outcome
    mahalanobis2: float = float("nan")
    replayed: int = 0        # how many later observations were replayed after this one


@dataclass(frozen=True)
class _FilterState:
    t: float
    x: np.ndarray
    P: np.ndarray
    rejections: int = 0
    misses: int = 0
    last_accept: float = float("-inf")
    lost_widened: bool = False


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
        self.needle = NeedleModel.from_config(config.needle)
        self.imaging = ImagingModel.from_config(config.probe, geometry)
        self.encoders = EncoderHistory(self.cfg.encoder_history)
        self.on_event = on_event
        self.gate = float(chi2.ppf(self.cfg.gate_probability, df=2))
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

    # ----------------------------------------------------------------- inputs
    def add_encoder(self, sample: EncoderSample) -> None:
        self.encoders.add(sample)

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
        return ObservationResult(outcome, d2, len(later))

    # ---------------------------------------------------------------- outputs
    def estimate(self, t: float) -> StateEstimate:
        """The fused tip at time t (predicted from the newest observation and the encoders at t)."""
        if not self._encoders_ready():
            raise DataError("estimator: no sample yet from every stage encoder "
                            "(needle, probe_x, probe_y, probe_z)")
        state = self._latest_state(t)
        state = self._step(state, t)
        status = self._status(state, t)
        return StateEstimate(t=t, tip_position=state.x[_P].copy(), tip_velocity=state.x[_V].copy(),
                             covariance=state.P[_P, _P].copy(), status=status,
                             kinematic_offset=state.x[_B].copy())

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
            x = np.concatenate([self.needle.kinematic_tip(s), self.needle.kinematic_velocity(s_dot), np.zeros(3)])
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
        state = self._predict(state, t)
        s, s_dot = self.encoders.at("needle", t)
        z = np.concatenate([self.needle.kinematic_tip(s), self.needle.kinematic_velocity(s_dot)])
        x, P = kf_update(state.x, state.P, z, self._R_enc, self._H_enc)
        return replace(state, x=x, P=P)

    def _apply(self, state: _FilterState, obs: TipObservation) -> tuple[_FilterState, float, Outcome]:
        state = self._step(state, obs.t_acquired)
        if obs.confidence < self.cfg.min_confidence:
            state = replace(state, misses=state.misses + 1)
            return self._widen_if_lost(state, obs.t_acquired), float("nan"), Outcome.MISS
        pose = self.imaging.probe_pose(*(self.encoders.at(a, obs.t_acquired)[0]
                                         for a in ("probe_x", "probe_y", "probe_z")))
        u, v = obs.tip
        z_world = self.imaging.pixel_to_world(u, v, pose)
        g = self.imaging.geometry
        scale = (self.cfg.pixel_sigma / max(obs.confidence, 1e-3)) ** 2
        probe_var = self.cfg.encoder_position_sigma ** 2
        R = np.diag([scale * g.spacing_x ** 2 + probe_var, self._var_slice + probe_var,
                     scale * g.spacing_z ** 2 + probe_var])
        # gate on the two coordinates the image measures (x, z), before any update
        rows = [0, 2]
        innovation = z_world[rows] - state.x[rows]
        S = state.P[np.ix_(rows, rows)] + R[np.ix_(rows, rows)]
        d2 = float(innovation @ np.linalg.solve(S, innovation))
        if not d2 <= self.gate:
            state = replace(state, rejections=state.rejections + 1)
            return self._widen_if_lost(state, obs.t_acquired), d2, Outcome.GATED
        x, P = kf_update(state.x, state.P, z_world, R, self._H_img)
        # Successive "inside the slice" pseudo-measurements are not independent (the tip sits at one
        # elevation inside the slice for many frames), so averaging them must not shrink the
        # elevation variance below that of one uniform slice.
        self._widen_axis(P, 1, self._var_slice)
        return (_FilterState(state.t, x, P, rejections=0, misses=0,
                             last_accept=obs.t_acquired, lost_widened=False), d2, Outcome.ACCEPTED)

    def _widen_if_lost(self, state: _FilterState, t: float) -> _FilterState:
        """On losing the tip, stop pretending to know the offset: the elevation widens to the slice
        thickness (misses: the tip left the slice) and, after repeated gating, x/z widen to the prior
        too (we may be locked on a wrong offset), so the tracker can be re-acquired."""
        if state.lost_widened or self._status(state, t) is not TrackingStatus.LOST:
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
            for i in (k, k + 6):
                for j in (k, k + 6):
                    P[i, j] += extra

    def _status(self, state: _FilterState, t: float) -> TrackingStatus:
        cfg = self.cfg
        if (state.rejections >= cfg.lost_after_rejections or state.misses >= cfg.lost_after_misses
                or t - state.last_accept > cfg.lost_after_silence):
            return TrackingStatus.LOST
        return TrackingStatus.TRACKING

