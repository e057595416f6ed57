"""What the tracker produces (DESIGN.md §4). Light module: no torch import here."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

from needle.geometry import box_centre


@dataclass(frozen=True)
class TipObservation:
    """Tracker output for one frame. `box` = (x, y, w, h) in continuous pixel coordinates,
    `tip` = (u, v) = the box centre, `confidence` in [0, 1] (drops when the tip is not visible),
    `latency` = seconds of tracker compute (arrival = t_acquired + latency)."""

    t_acquired: float
    box: tuple[float, float, float, float]
    confidence: float
    latency: float = 0.0
    frame_index: int = -1

    @property
    def tip(self) -> tuple[float, float]:
        return box_centre(self.box)

    @property
    def t_arrival(self) -> float:
        return self.t_acquired + self.latency


class TipTracker(Protocol):
    """What every tracker offers (the learned one and the baselines): initialise on a frame with the
    ground-truth box, then one TipObservation per frame. Frames need `.image` (H x W uint8) and
    `.t_acquired`."""

    name: str

    def init(self, frame, box) -> None: ...

    def track(self, frame) -> TipObservation: ...
