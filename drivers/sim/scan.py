"""Probe geometry and scan conversion: where a point of the probe frame P lands in the displayed image.

Linear array: parallel beams along +z, one image column per lateral position; the display is the
beam grid itself. Convex (curvilinear) array: the face is an arc of radius R about a virtual apex at
P (0, 0, -R); beams fan out radially over the opening angle, so echoes are formed on a polar beam
grid (rows: range below the face, columns: beam angle) and scan-converted to a Cartesian display
that is black outside the fan, as a scanner shows it.

Display pixels (u, v) (continuous coordinates, pixel (i, j)'s centre at (i + 0.5, j + 0.5)):
    x = (u - width_px / 2) * spacing_x,   z = v * spacing_z + z_top
with z_top = 0 (linear) or -R (1 - cos(sector / 2)) (convex: the fan's upper corners fit in view).
The ground truth and both renderers use this one mapping.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Literal

import numpy as np
from pydantic import Field

from needle.config import StrictModel


class ProbeGeometry(StrictModel):
    kind: Literal["linear", "convex"] = "linear"
    radius_m: float = Field(0.05, gt=0, le=0.2, description="convex: radius of curvature of the face, m")
    sector_deg: float = Field(60.0, gt=1, le=150, description="convex: full opening angle of the fan, deg")


@dataclass(frozen=True)
class ScanGeometry:
    """Display geometry of one probe: the pixel <-> probe-frame mapping and the beam grid."""

    probe: ProbeGeometry
    width_px: int
    height_px: int
    spacing_x: float   # display m/px, lateral
    spacing_z: float   # display m/px, axial

    @property
    def linear(self) -> bool:
        return self.probe.kind == "linear"

    @property
    def half_angle(self) -> float:
        return math.radians(self.probe.sector_deg) / 2.0

    @property
    def z_top(self) -> float:
        """P z of the display's top edge (0 for linear; above the face centre for convex)."""
        if self.linear:
            return 0.0
        return -self.probe.radius_m * (1.0 - math.cos(self.half_angle))

    @property
    def range_max(self) -> float:
        """Deepest imaged range below the face, m (the display's bottom edge on the central beam)."""
        return self.height_px * self.spacing_z + self.z_top

    # ------------------------------------------------------------------ display <-> probe frame

    def pixel_to_probe(self, u: float, v: float) -> np.ndarray:
        return np.array([(u - self.width_px / 2.0) * self.spacing_x, 0.0, v * self.spacing_z + self.z_top])

    def probe_to_pixel(self, p_probe) -> tuple[float, float]:
        u, v = self.pixel_coordinates(p_probe[0], p_probe[2])
        return float(u), float(v)

    def pixel_coordinates(self, x, z):
        """Continuous display pixel coordinates (u, v) of P points (x, z) (arrays broadcast)."""
        return (np.asarray(x, float) / self.spacing_x + self.width_px / 2.0,
                (np.asarray(z, float) - self.z_top) / self.spacing_z)

    def in_fan(self, x, z):
        """Whether P points (x, z) lie inside the imaged region (arrays broadcast)."""
        x, z = np.asarray(x, float), np.asarray(z, float)
        if self.linear:
            return (np.abs(x) <= self.width_px * self.spacing_x / 2.0) & (z >= 0) & (z <= self.range_max)
        lateral, depth = self.beam_coordinates(x, z)
        return (np.abs(lateral) <= self.half_angle) & (depth >= 0) & (depth <= self.range_max)

    # -------------------------------------------------------------------------- beam coordinates

    def beam_coordinates(self, x, z):
        """(lateral, range) of P points: linear (x, z); convex (beam angle rad, range below the face)."""
        x, z = np.asarray(x, float), np.asarray(z, float)
        if self.linear:
            return x, z
        R = self.probe.radius_m
        return np.arctan2(x, z + R), np.hypot(x, z + R) - R

    def beam_direction(self, x, z) -> np.ndarray:
        """Unit beam direction (x, z components) through P points, shape (..., 2)."""
        x, z = np.asarray(x, float), np.asarray(z, float)
        if self.linear:
            return np.stack(np.broadcast_arrays(np.zeros_like(x), np.ones_like(z)), axis=-1)
        R = self.probe.radius_m
        norm = np.maximum(np.hypot(x, z + R), 1e-12)
        return np.stack([x / norm, (z + R) / norm], axis=-1)

    @cached_property
    def grid_shape(self) -> tuple[int, int]:
        """(rows, cols) of the beam grid the echoes are formed on (linear: the display itself).
        Convex: range samples at the display's axial spacing, beams spaced one display pixel apart
        at mid-range (closer near the face, wider at depth, as a real scan converter sees them)."""
        if self.linear:
            return self.height_px, self.width_px
        rows = int(math.ceil(self.range_max / self.spacing_z))
        mid = self.probe.radius_m + self.range_max / 2.0
        cols = int(math.ceil(2.0 * self.half_angle * mid / self.spacing_x))
        return rows, cols

    @property
    def range_step(self) -> float:
        return self.range_max / self.grid_shape[0] if not self.linear else self.spacing_z

    @property
    def angle_step(self) -> float:
        return 2.0 * self.half_angle / self.grid_shape[1]

    def probe_to_grid(self, x, z):
        """Continuous beam-grid coordinates (column, row) of P points (same convention as pixels)."""
        if self.linear:
            return np.asarray(x, float) / self.spacing_x + self.width_px / 2.0, \
                np.asarray(z, float) / self.spacing_z
        lateral, depth = self.beam_coordinates(x, z)
        return (lateral + self.half_angle) / self.angle_step, depth / self.range_step

    def grid_to_probe(self, col, row):
        """P (x, z) of continuous beam-grid coordinates."""
        col, row = np.asarray(col, float), np.asarray(row, float)
        if self.linear:
            return (col - self.width_px / 2.0) * self.spacing_x, row * self.spacing_z
        phi = col * self.angle_step - self.half_angle
        r = self.probe.radius_m + row * self.range_step
        return r * np.sin(phi), r * np.cos(phi) - self.probe.radius_m

    def grid_centres_probe(self) -> tuple[np.ndarray, np.ndarray]:
        """P (x, z) of every beam-grid sample's centre, each (rows, cols) float64."""
        rows, cols = self.grid_shape
        c, r = np.meshgrid(np.arange(cols) + 0.5, np.arange(rows) + 0.5)
        return self.grid_to_probe(c, r)

    def display_maps(self) -> tuple[np.ndarray, np.ndarray]:
        """cv2.remap maps (float32, display-shaped) from the beam grid to the display; pixels outside
        the fan point far outside the grid, so a constant border paints them black."""
        u, v = np.meshgrid(np.arange(self.width_px) + 0.5, np.arange(self.height_px) + 0.5)
        x = (u - self.width_px / 2.0) * self.spacing_x
        z = v * self.spacing_z + self.z_top
        col, row = self.probe_to_grid(x, z)
        outside = ~self.in_fan(x, z)
        col, row = col - 0.5, row - 0.5
        col[outside] = -10.0
        row[outside] = -10.0
        return col.astype(np.float32), row.astype(np.float32)

    def fan_mask(self) -> np.ndarray:
        """(H, W) bool: display pixels whose centre lies inside the imaged region."""
        u, v = np.meshgrid(np.arange(self.width_px) + 0.5, np.arange(self.height_px) + 0.5)
        return self.in_fan((u - self.width_px / 2.0) * self.spacing_x, v * self.spacing_z + self.z_top)
