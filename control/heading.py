"""The way the tip heads, from where it went while the needle advanced.

A needle that bends (a bevel in tissue) does not move its tip along the stage's axis: the tip
follows the cut path, whose tangent turns with depth (3 /m turns it 8.6 deg over 50 mm). The
calibration fits the axis once, over the calibration insertion; deeper the tip heads elsewhere.
The distance still to go to a target beside the path is the distance along that heading: measured
along the calibrated axis instead, a target 3.7 mm beside the path of a needle that has turned 5 deg
from its calibration is passed by 0.3 mm before the loop thinks it is there.

`HeadingFit` keeps (needle depth, estimated tip) pairs of a tracked tip, with the tissue at rest,
and fits the tip's motion per metre of insertion over the last `travel` of it: a straight line by
least squares, its direction the heading. Only the image's own components (lateral x and depth z)
are fitted: the tip's elevation comes from the echo fit and from where the probe was, so its slope
is noise and lag (out of plane at 45 deg with bending it turned a fitted heading 12 deg from the
true tangent where the calibrated axis was 3 deg off). The elevation slope is the calibrated axis's
plus the elevation drift the estimator measured, the same rate its prediction moves the tip by.
The fit stands only when the samples span `min_travel` and the tip moved at least `min_rate` of the
needle's advance (a tip that stays put while the needle advances is not heading anywhere: the
progress check deals with that), and within `max_turn_deg` of the calibrated axis; otherwise the
calibrated axis is the heading.
Nothing here reads the simulated world.
"""
from __future__ import annotations

import math
from collections import deque

import numpy as np
from pydantic import Field

from needle.config import StrictModel


class HeadingConfig(StrictModel):
    travel: float = Field(8e-3, ge=0, description="insertion over which the tip's heading is fitted, m (0: the "
                                                  "calibrated axis throughout)")
    min_travel: float = Field(4e-3, gt=0, description="least insertion the samples of a fit must span, m")
    min_rate: float = Field(0.5, gt=0, le=1, description="least tip motion per unit of needle advance for a fit "
                                                         "to stand")
    max_turn_deg: float = Field(15.0, gt=0, lt=90, description="a fitted heading further than this from the "
                                                                "calibrated axis is not used, deg")


class HeadingFit:
    """Feed `add(depth, tip)` with each tracked tip (tissue at rest); read `heading(axis, drift)`."""

    def __init__(self, cfg: HeadingConfig | None = None):
        self.cfg = cfg or HeadingConfig()
        self._samples: deque[tuple[float, np.ndarray]] = deque()

    def add(self, depth: float, tip) -> None:
        depth = float(depth)
        # a withdrawal leaves the path ahead: what was seen deeper is not where the tip heads now
        while self._samples and self._samples[-1][0] > depth:
            self._samples.pop()
        self._samples.append((depth, np.asarray(tip, float).copy()))
        while self._samples and self._samples[0][0] < depth - self.cfg.travel:
            self._samples.popleft()

    def heading(self, axis: np.ndarray, elevation_drift: float = 0.0) -> np.ndarray:
        """The fitted heading, or `axis` (the calibrated one, unit) where no fit stands.
        `elevation_drift`: the tip's elevation drift per metre of insertion beside the axis's own."""
        axis = np.asarray(axis, float)
        if self.cfg.travel <= 0 or len(self._samples) < 3:
            return axis
        s = np.array([d for d, _ in self._samples])
        if s[-1] - s[0] < self.cfg.min_travel:
            return axis
        p = np.array([tip for _, tip in self._samples])
        ds = s - s.mean()
        slope = (ds @ (p - p.mean(axis=0))) / float(ds @ ds)
        slope[1] = axis[1] + elevation_drift
        rate = float(np.linalg.norm(slope))
        if rate < self.cfg.min_rate:
            return axis
        heading = slope / rate
        if float(heading @ axis) < math.cos(math.radians(self.cfg.max_turn_deg)):
            return axis
        return heading
