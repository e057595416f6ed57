"""Values the drivers produce: ultrasound frames and stage encoder samples (DESIGN.md §4)."""
from __future__ import annotations

from dataclasses import dataclass, field
from enum import Flag, auto
from typing import Optional

import numpy as np

from needle.geometry import ImageGeometry, ProbePose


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


AXES = ("needle", "probe_x", "probe_y", "probe_z")
