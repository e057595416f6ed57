"""The values that cross the loop's boundaries (docs/ARCHITECTURE.md, "Boundary types"): what the
drivers produce (ultrasound frames, stage encoder samples), what the tracker produces (tip
observations), what the control layer produces (state estimates, stage commands). Frozen dataclasses in
SI units; every sample carries its acquisition time. Light module: no torch here."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum, Flag, auto
from typing import Literal, Optional, Protocol

import numpy as np

from needle.geometry import ImageGeometry, ProbePose, box_centre

# The stage axes, in the order every control array and command tuple uses.
AXES = ("needle", "probe_x", "probe_y", "probe_z")
PROBE_AXES = AXES[1:]


# ---------------------------------------------------------------- drivers: images and encoders

@dataclass(frozen=True)
class Frame:
    """One B-mode image. `image` is H x W uint8 (treat as read-only); `t_acquired` is the
    acquisition time in seconds on the run's clock (sim or monotonic wall clock)."""

    image: np.ndarray
    t_acquired: float
    geometry: ImageGeometry
    probe_pose: Optional[ProbePose] = None
    source_id: str = ""
    index: int = -1
    # where a live source says the image and the probe are (4x4, metres, in its reference frame):
    # pixel (column, row, 0, 1) -> reference, and the full probe pose (ProbePose keeps its translation)
    image_to_reference: Optional[np.ndarray] = None
    probe_to_reference: Optional[np.ndarray] = None

    @property
    def pixel_spacing(self) -> tuple[float, float]:
        return (self.geometry.spacing_x, self.geometry.spacing_z)


class AxisStatus(Flag):
    NONE = 0
    ENABLED = auto()        # CiA 402 OPERATION ENABLED
    HOMED = auto()
    MOVING = auto()
    TARGET_REACHED = auto()
    LIMIT_MIN = auto()      # limit switch / software limit at the low end
    LIMIT_MAX = auto()
    FAULT = auto()
    QUICK_STOP = auto()
    STALE = auto()          # value not refreshed within its deadline


@dataclass(frozen=True)
class EncoderSample:
    """Position (m) and velocity (m/s) actual values of one stage axis at time t (s)."""

    t: float
    axis: str               # "needle", "probe_x", "probe_y", "probe_z"
    position: float
    velocity: float
    status: AxisStatus = field(default=AxisStatus.NONE)




# ---------------------------------------------------------------- perception: the tracker's output

# What the tracker believes about a frame (perception/tracker.py documents each one):
# tracking - the calibrated confidence is at or above the tracker's threshold; the box is the model's;
# low - below it; the box is still the model's output;
# coasting - below it, coasting is on: the box is the last trusted one moved by the recent motion;
# lost - below it for too long (coasting, if on, has stopped; the box is no longer followed);
# redetected - the box comes from a wider search made because confidence stayed low.
TrackStatus = Literal["tracking", "low", "coasting", "lost", "redetected"]
TRACK_STATUSES: tuple[str, ...] = ("tracking", "low", "coasting", "lost", "redetected")


@dataclass(frozen=True)
class TipObservation:
    """Tracker output for one frame. `box` = (x, y, w, h) in continuous pixel coordinates,
    `tip` = (u, v) = the box centre, `confidence` in [0, 1] (drops when the tip is not visible; for the
    learned tracker the calibrated probability that the tip is within its checkpoint's correctness radius),
    `raw_confidence` = the uncalibrated score (NaN where a tracker has none), `status` one of
    TRACK_STATUSES, `latency` = seconds of tracker compute (arrival = t_acquired + latency), `echo` =
    the tip's echo contrast around `tip`, grey levels above the local tissue level (perception/echo.py; NaN
    where not measured): it falls with the tip's distance from the imaging plane."""

    t_acquired: float
    box: tuple[float, float, float, float]
    confidence: float
    latency: float = 0.0
    frame_index: int = -1
    raw_confidence: float = math.nan
    status: TrackStatus = "tracking"
    echo: float = math.nan

    @property
    def tip(self) -> tuple[float, float]:
        return box_centre(self.box)

    @property
    def t_arrival(self) -> float:
        return self.t_acquired + self.latency


@dataclass(frozen=True)
class NeedleAxis:
    """The needle's expected line in the image, px: from `start` (entry side) towards `end` (beyond the
    tip). The direction start -> end is distal: the tip is the far end of the bright line along it."""

    start: tuple[float, float]
    end: tuple[float, float]

    def __post_init__(self):
        values = (*self.start, *self.end)
        if len(values) != 4 or not all(math.isfinite(float(v)) for v in values):
            raise ValueError(f"needle axis {self.start} -> {self.end}: need two finite (u, v) points")
        if math.dist(self.start, self.end) < 1.0:
            raise ValueError(f"needle axis {self.start} -> {self.end}: the points must be at least 1 px apart")


class TipTracker(Protocol):
    """What every tracker offers (the learned one and the baselines): initialise on a frame with the
    ground-truth box, then one TipObservation per frame. Frames need `.image` (H x W uint8) and
    `.t_acquired`."""

    name: str

    def init(self, frame, box) -> None: ...

    def track(self, frame) -> TipObservation: ...


# ---------------------------------------------------------------- control: estimates and commands



class TrackingStatus(str, Enum):
    TRACKING = "tracking"
    SEARCHING = "searching"
    LOST = "lost"


@dataclass(frozen=True)
class StateEstimate:
    """Fused tip estimate at time t: position (m, in W), velocity (m/s), 3x3 position covariance."""

    t: float
    tip_position: np.ndarray
    tip_velocity: np.ndarray
    covariance: np.ndarray
    status: TrackingStatus
    # true tip minus encoder-kinematic tip (bending, axial lag), m in W; None if not estimated
    kinematic_offset: Optional[np.ndarray] = None
    # needle depth the last confirmed tip observation accounts for, m; None: no confirmed tip yet.
    # The needle may advance at most supervisor.blind_advance beyond it.
    confirmed_depth: Optional[float] = None
    # the tip's elevation drift per metre of insertion (bending with a rolled bevel), m/m; 0: none seen
    elevation_drift: float = 0.0
    # unit direction the tip heads in as the needle advances (control/heading.py); None: the
    # calibrated insertion axis
    heading: Optional[np.ndarray] = None
    # the tip with the tissue at rest (tip_position less the tissue motion the tip was carried by);
    # None: tip_position (an estimator that does not follow tissue motion)
    tip_at_rest: Optional[np.ndarray] = None
    # where the image shows a tip held behind the needle (the latest observation refused for not moving
    # with it, within the last lost_after_silence), m in W; None: none, or one was fused since
    held_tip: Optional[np.ndarray] = None
    # where the image showed the tip last (fused or held), within lost_after_silence, m in W, tissue at
    # rest; None: not lately. The stuck-tip check reads it (control/supervisor.py)
    seen_tip: Optional[np.ndarray] = None

    @property
    def sigma(self) -> np.ndarray:
        """1-sigma position uncertainty per axis (m)."""
        return np.sqrt(np.clip(np.diag(self.covariance), 0.0, None))


@dataclass(frozen=True)
class StageCommand:
    """Setpoint for one axis at time t: position (m) with velocity/acceleration feed-forward."""

    t: float
    axis: str
    position: float
    velocity: float = 0.0
    acceleration: float = 0.0
