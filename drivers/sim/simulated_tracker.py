"""A stand-in for the learned tracker: ground truth plus the ways a real tracker goes wrong
(pixel noise, dropouts, latency, outliers, losing the tip when it leaves the beam's slice), and,
where `echo_peak` is set, the tip's echo contrast as an image would show it: falling from its peak
to the tissue level at the slice edge, parabolically in grey levels (a log-compressed image of a
Gaussian elevation beam).

Used by the control tests and by comparisons that must isolate the controller from perception;
`TruthTracker` puts it in the loop behind the same calls as the image trackers
(perception/backends/image.py), fed by the world's ground truth.
Deterministic for a given seed.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from pydantic import Field

from needle.config import StrictModel
from needle.geometry import ProbePose, box_around
from needle.control.kinematics import ImagingModel
from needle.perception.backends.image import with_echo
from needle.types import TipObservation


class SimulatedTrackerConfig(StrictModel):
    pixel_sigma: float = Field(1.5, ge=0, description="tip localisation noise, px")
    box_size: tuple[float, float] = Field((24.0, 24.0), description="box (w, h), px")
    latency: float = Field(0.03, ge=0, description="tracker compute time, s")
    latency_jitter: float = Field(0.0, ge=0, description="uniform extra latency in [0, jitter], s")
    dropout_probability: float = Field(0.0, ge=0, le=1, description="tip not found although visible")
    outlier_probability: float = Field(0.0, ge=0, le=1, description="confident box far from the tip")
    outlier_distance: float = Field(60.0, gt=0, description="px")
    confidence: float = Field(0.9, gt=0, le=1, description="confidence when the tip is seen")
    miss_confidence: float = Field(0.05, ge=0, le=1, description="confidence when it is not")
    echo_peak: float = Field(0.0, ge=0, description="tip echo contrast in the plane, grey levels (0: no echo "
                                                     "reported, NaN)")
    echo_noise: float = Field(3.0, ge=0, description="echo contrast noise, grey levels")


@dataclass(frozen=True)
class SimulatedObservation:
    observation: TipObservation
    kind: str                 # "seen", "dropout", "outlier", "out_of_slice", "out_of_image"
    true_tip_px: tuple[float, float]


class SimulatedTracker:
    def __init__(self, config: SimulatedTrackerConfig, imaging: ImagingModel, seed: int = 0):
        self.config = config
        self.imaging = imaging
        self.rng = np.random.default_rng(seed)

    def observe(self, t: float, tip_world: np.ndarray, pose: ProbePose, index: int = -1) -> SimulatedObservation:
        cfg, rng = self.config, self.rng
        u, v = self.imaging.world_to_pixel(tip_world, pose)
        latency = cfg.latency + (rng.uniform(0.0, cfg.latency_jitter) if cfg.latency_jitter else 0.0)
        noise = rng.normal(0.0, cfg.pixel_sigma, size=2)
        dropout, outlier = rng.uniform() < cfg.dropout_probability, rng.uniform() < cfg.outlier_probability
        angle = rng.uniform(0.0, 2 * np.pi)
        if not self.imaging.in_image(tip_world, pose):
            kind = "out_of_image"
        elif not self.imaging.in_slice(tip_world, pose):
            kind = "out_of_slice"
        elif dropout:
            kind = "dropout"
        elif outlier:
            kind = "outlier"
        else:
            kind = "seen"
        if kind == "seen":
            centre, confidence = (u + noise[0], v + noise[1]), cfg.confidence
        elif kind == "outlier":
            d = cfg.outlier_distance
            centre, confidence = (u + d * np.cos(angle), v + d * np.sin(angle)), cfg.confidence
        else:
            # a lost tracker still reports a box somewhere near its last belief
            centre, confidence = (u + 5 * noise[0], v + 5 * noise[1]), cfg.miss_confidence
        box = box_around(float(centre[0]), float(centre[1]), *cfg.box_size)
        obs = TipObservation(t_acquired=t, box=box, confidence=confidence, latency=latency, frame_index=index,
                             echo=self._echo(tip_world, pose, kind))
        return SimulatedObservation(obs, kind, (u, v))

    def _echo(self, tip_world: np.ndarray, pose: ProbePose, kind: str) -> float:
        cfg = self.config
        if cfg.echo_peak <= 0.0:
            return float("nan")
        noise = float(self.rng.normal(0.0, cfg.echo_noise))
        if kind != "seen":
            return abs(noise)          # the box is on tissue: no more than the speckle's own contrast
        elevation = self.imaging.plane_offsets(tip_world, pose)[1]
        r = elevation / (self.imaging.slice_thickness / 2.0)
        return max(0.0, cfg.echo_peak * (1.0 - r * r)) + noise


class TruthTracker:
    """SimulatedTracker driven by the world's ground truth (never by the estimate)."""

    name = "simulated"

    def __init__(self, config, imaging: ImagingModel, world, seed: int):
        self.world = world
        self.tracker = SimulatedTracker(config, imaging, seed=seed)

    def init(self, frame, box) -> None:
        pass

    def observe(self, frame) -> TipObservation:
        truth = self.world.ground_truth()
        result = self.tracker.observe(frame.t_acquired, np.asarray(truth.tip_world), self.world.probe_pose(),
                                      index=frame.index)
        observation = with_echo(result.observation, frame)
        if truth.absent and result.kind == "seen":
            # shadowed or occluded: the image shows no tip, so the tracker finds none
            return replace(observation, confidence=self.tracker.config.miss_confidence)
        return observation

    def recentre(self, box) -> None:
        pass
