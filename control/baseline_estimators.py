"""The two estimators the fused one is compared against, to show what closing the loop is worth
(`needle run --suite comparison` runs each scenario once per estimator).

- OpenLoopEstimator: encoder kinematics only. The tip is taken to be where `entry + s * direction`
  puts it; images are ignored, so bending and axial lag go uncorrected. It always reports
  TRACKING with the encoder's own small uncertainty, as such a system would believe itself.
- TrackerOnlyEstimator: raw tracker observations, no fusion. The tip is the last observation with
  enough confidence, placed in W with the probe pose at its acquisition time; no gate, no motion
  model, no encoder prediction. It reports LOST after `lost_after_misses` low-confidence frames.
  What it does not fake is the depth an observation accounts for (`confirmed_depth`, which the
  supervisor and the safety monitor hold the needle to): a confident detection that stays put while
  the needle advances (a false lock on the shaft or on tissue) accounts only for the depth at which
  it last moved with the needle, by the same progress rule as the fused estimator's
  (plausibility.ProgressReference), so the needle stops within the blind-advance budget instead of
  driving on towards its depth limit. That check discounts the tissue motion the image shows (at the
  prior coupling, control/tissue_motion.py), or breathing would read as the tip falling behind; the
  tip it reports is the raw observation, and its tip at rest (what the stop compares with the target
  at rest) discounts the same prior coupling. Both fit the tip's heading from their own tips
  (control/heading.py); open loop has the calibrated axis and no tissue motion.
Both offer what ControlLoop uses of TipEstimator: add_encoder, add_observation, estimate, status,
allow_blind_advance (tracker-only reports its tip as held behind the needle past the budget, so the
supervisor's stuck-tip check works for it as for the fused estimator).
"""
from __future__ import annotations

import math
from typing import Callable, Optional

import numpy as np

from needle.control.config import ControlConfig
from needle.control.encoder_history import EncoderHistory
from needle.control.estimator import ObservationResult, Outcome
from needle.control.kinematics import AxialLag, ImagingModel, NeedleModel
from needle.control.plausibility import ProgressReference, TipRegion
from needle.control.tissue_motion import TissueMotion
from needle.control.heading import HeadingFit
from needle.types import AXES, StateEstimate, TrackingStatus
from needle.errors import DataError
from needle.events import Event
from needle.geometry import ImageGeometry



class _EncoderBased:
    def __init__(self, config: ControlConfig, geometry: ImageGeometry | None = None,
                 on_event: Optional[Callable[[Event], None]] = None):
        self.config = config
        self.cfg = config.estimator
        self.needle = NeedleModel.from_config(config.needle)
        self.imaging = ImagingModel.from_config(config.probe, geometry)
        self.encoders = EncoderHistory(self.cfg.encoder_history)
        self.on_event = on_event
        self.blind_advance = config.supervisor.blind_advance

    def allow_blind_advance(self, budget: float) -> None:
        self.blind_advance = max(self.blind_advance, float(budget))

    def add_encoder(self, sample) -> None:
        self.encoders.add(sample)

    def add_tissue_motion(self, t: float, displacement) -> None:
        """The baselines compare against the fused estimator as they are: neither follows tissue motion."""

    def _ready(self) -> None:
        if not all(self.encoders.has(a) for a in AXES):
            raise DataError("estimator: no sample yet from every stage encoder (needle, probe_x, probe_y, probe_z)")

    def _kinematic(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        depth, rate = self.encoders.at("needle", t)
        return self.needle.kinematic_tip(depth), self.needle.kinematic_velocity(rate)

    def _pose(self, t: float):
        return self.imaging.probe_pose(*(self.encoders.at(a, t)[0] for a in AXES[1:]))


class OpenLoopEstimator(_EncoderBased):
    def add_observation(self, obs, now: float | None = None) -> ObservationResult:
        return ObservationResult(Outcome.MISS)   # images are not used

    def estimate(self, t: float) -> StateEstimate:
        self._ready()
        tip, velocity = self._kinematic(t)
        sigma = self.cfg.encoder_position_sigma
        # it believes itself: every depth counts as confirmed
        return StateEstimate(t, tip, velocity, np.eye(3) * sigma ** 2, TrackingStatus.TRACKING,
                             confirmed_depth=self.encoders.at("needle", t)[0])

    def status(self, t: float) -> TrackingStatus:
        return TrackingStatus.TRACKING


class TrackerOnlyEstimator(_EncoderBased):
    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._tip: np.ndarray | None = None
        self._tip_at_rest: np.ndarray | None = None   # the tip with the image's tissue motion taken out
        self._held = False             # the tip is behind the needle by more than the budget
        self._velocity = np.zeros(3)
        self._t_seen = -math.inf
        self._misses = 0
        self._depth_seen: float | None = None
        self._region = TipRegion(self.config)
        self._reference = ProgressReference()
        self._lag = AxialLag(self.config.needle.axial_lag_time)
        self._tissue = TissueMotion(self.config.tissue)
        self._heading = HeadingFit(self.config.heading)

    def add_tissue_motion(self, t: float, displacement) -> None:
        self._tissue.add(t, displacement)

    def add_observation(self, obs, now: float | None = None) -> ObservationResult:
        self._ready()
        u, v = obs.tip
        if not (math.isfinite(u) and math.isfinite(v) and math.isfinite(obs.confidence)) \
                or obs.confidence < self.cfg.min_confidence:
            self._misses += 1
            return ObservationResult(Outcome.MISS)
        tip = self.imaging.pixel_to_world(u, v, self._pose(obs.t_acquired))
        if self._tip is not None and obs.t_acquired > self._t_seen:
            self._velocity = (tip - self._tip) / (obs.t_acquired - self._t_seen)
        self._tip, self._t_seen, self._misses = tip, obs.t_acquired, 0
        depth, rate = self.encoders.at("needle", obs.t_acquired)
        lag = self._lag.update(obs.t_acquired, rate)
        self._tip_at_rest = tip - self._tissue.tip_shift(obs.t_acquired)
        self._heading.add(depth, self._tip_at_rest)
        offset = self._region.along_path_offset(self._tip_at_rest, depth, lag)
        drift = self._region.offset_drift(depth)
        behind = self._reference.behind(offset, depth, drift)
        self._reference = self._reference.follow(offset, depth, drift)
        self._depth_seen = depth - behind
        self._held = behind > self.blind_advance
        return ObservationResult(Outcome.ACCEPTED)

    def estimate(self, t: float) -> StateEstimate:
        self._ready()
        if self._tip is None:   # nothing seen yet: the kinematic guess, flagged as not tracking
            tip, velocity = self._kinematic(t)
            return StateEstimate(t, tip, velocity, np.eye(3) * (3e-3) ** 2, TrackingStatus.LOST)
        pixel = self.cfg.pixel_sigma * max(self.imaging.geometry.spacing_x, self.imaging.geometry.spacing_z)
        slice_sigma = self.imaging.slice_thickness / math.sqrt(12.0)
        covariance = np.diag([pixel ** 2, slice_sigma ** 2, pixel ** 2])
        tracking = self.status(t) is TrackingStatus.TRACKING
        return StateEstimate(t, self._tip.copy(), self._velocity.copy(), covariance, self.status(t),
                             confirmed_depth=self._depth_seen, heading=self._heading.heading(self.needle.axis),
                             tip_at_rest=self._tip_at_rest.copy(),
                             held_tip=self._tip_at_rest.copy() if self._held and tracking else None,
                             seen_tip=self._tip_at_rest.copy() if tracking else None)

    def status(self, t: float) -> TrackingStatus:
        if self._tip is None or self._misses >= self.cfg.lost_after_misses:
            return TrackingStatus.LOST
        return TrackingStatus.TRACKING


ESTIMATORS = {"open_loop": OpenLoopEstimator, "tracker_only": TrackerOnlyEstimator}
