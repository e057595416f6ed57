"""What the tracker produces (DESIGN.md §4). Light module: no torch import here."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Protocol

from needle.geometry import box_centre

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
