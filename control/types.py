"""Values the control layer produces: state estimates and stage commands (DESIGN.md §4)."""
from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Optional

import numpy as np


# The stage axes, in the order every control array and command tuple uses.
AXES = ("needle", "probe_x", "probe_y", "probe_z")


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
