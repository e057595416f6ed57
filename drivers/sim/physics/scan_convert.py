"""Log compression of the beamformed power and scan conversion to the display.

The beam grid is sampled at half the resolution (lines every half lateral width, samples every half
axial width). Where the display's pixels are coarser than that, the power is low-passed to the
pixel size first (as a scanner's display filter does), so the speckle is not aliased; then it is
log-compressed to the dynamic range and interpolated to the display pixels. For a convex array the
grid is polar (range x beam angle) and the display is black outside the fan.
"""
from __future__ import annotations

import math

import cv2
import numpy as np

from needle.drivers.sim.physics.beamform import BeamGrid
from needle.drivers.sim.scan import ScanGeometry

_LN10 = math.log(10.0)


class ScanConverter:
    def __init__(self, scan: ScanGeometry, grid: BeamGrid):
        self.scan, self.grid = scan, grid
        array = grid.array
        u, v = np.meshgrid(np.arange(scan.width_px) + 0.5, np.arange(scan.height_px) + 0.5)
        x = (u - scan.width_px / 2.0) * scan.spacing_x          # the display mapping of scan.py
        z = v * scan.spacing_z + scan.z_top
        foot, rng = array.foot_and_range(x, z)
        col = (foot - grid.feet[0]) / (grid.feet[1] - grid.feet[0])
        row = (rng - grid.ranges[0]) / (grid.ranges[1] - grid.ranges[0])
        self.fan = scan.fan_mask() if not scan.linear else np.ones((scan.height_px, scan.width_px), bool)
        col[~self.fan] = -10.0
        row[~self.fan] = -10.0
        self._maps = cv2.convertMaps(col.astype(np.float32), row.astype(np.float32), cv2.CV_16SC2)
        # display pixel size in grid samples (lateral: at mid-range for a fan)
        lateral_pitch = grid.feet[1] - grid.feet[0]
        if not array.linear:
            lateral_pitch *= (array.radius + 0.5 * grid.ranges[-1]) / array.radius
        self._smooth = (0.35 * scan.spacing_x / lateral_pitch, 0.35 * scan.spacing_z / (grid.ranges[1] - grid.ranges[0]))

    def antialias(self, power: np.ndarray) -> np.ndarray:
        sx, sy = (s if s > 0.5 else 0.0 for s in self._smooth)
        if sx == 0.0 and sy == 0.0:
            return power
        return cv2.GaussianBlur(power, (0, 0), sigmaX=max(sx, 1e-3), sigmaY=max(sy, 1e-3))

    @staticmethod
    def log_compress(power: np.ndarray, dynamic_range_db: float, tissue_grey: float) -> np.ndarray:
        """Grey levels: unit power (mean unit-echogenicity speckle) at `tissue_grey`, 255 grey per
        `dynamic_range_db`."""
        alpha = 255.0 / dynamic_range_db * 10.0 / _LN10
        return (tissue_grey + alpha * np.log(np.maximum(power, 1e-30))).astype(np.float32)

    def to_display(self, grey: np.ndarray, blur_px: float = 0.0) -> np.ndarray:
        image = cv2.remap(np.clip(grey, 0.0, 255.0), self._maps[0], self._maps[1], cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
        if blur_px > 0:
            image = cv2.GaussianBlur(image, (0, 0), blur_px)
        image[~self.fan] = 0.0
        return np.clip(image + 0.5, 0, 255).astype(np.uint8)
