"""Frames and image geometry shared by every module (docs/ARCHITECTURE.md, "Frames, units and time").

World W: fixed to the bench. Probe P: origin at the centre of the probe face, x lateral (image left
to right), z axial (depth, into tissue), y elevation (out of the image plane). The probe stage only
translates, so P's axes stay parallel to W's and a probe pose is the position of P's origin in W.

Image: pixel (u, v) = (column, row), origin top-left, v grows with depth. Continuous pixel
coordinates put pixel (i, j)'s centre at (i + 0.5, j + 0.5); boxes (x, y, w, h) live in the same
continuous coordinates, so a box's centre (x + w/2, y + h/2) is the tip. The probe face's centre is
the top edge's midpoint: u = width/2, v = 0.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Paper set-up: 492 x 856 px covering 150 mm depth x 260 mm width.
DEFAULT_WIDTH_PX = 856
DEFAULT_HEIGHT_PX = 492
DEFAULT_WIDTH_M = 0.260
DEFAULT_DEPTH_M = 0.150


@dataclass(frozen=True)
class ImageGeometry:
    """Size of a B-mode image and the physical spacing of its pixels (metres per pixel)."""

    width_px: int = DEFAULT_WIDTH_PX
    height_px: int = DEFAULT_HEIGHT_PX
    spacing_x: float = DEFAULT_WIDTH_M / DEFAULT_WIDTH_PX    # lateral, m/px
    spacing_z: float = DEFAULT_DEPTH_M / DEFAULT_HEIGHT_PX   # axial, m/px

    @classmethod
    def from_extent(cls, width_px: int, height_px: int, width_m: float, depth_m: float) -> "ImageGeometry":
        return cls(width_px, height_px, width_m / width_px, depth_m / height_px)

    @property
    def width_m(self) -> float:
        return self.width_px * self.spacing_x

    @property
    def depth_m(self) -> float:
        return self.height_px * self.spacing_z

    @property
    def mm_per_px(self) -> tuple[float, float]:
        """(sx, sy) as written to meta.json: lateral then axial, in millimetres."""
        return (self.spacing_x * 1e3, self.spacing_z * 1e3)

    def pixel_to_probe(self, u: float, v: float) -> np.ndarray:
        """Continuous pixel coordinates -> point in the imaging plane of P (y = 0), metres."""
        return np.array([(u - self.width_px / 2.0) * self.spacing_x, 0.0, v * self.spacing_z])

    def probe_to_pixel(self, p_probe) -> tuple[float, float]:
        """Point in P -> continuous pixel coordinates of its projection onto the imaging plane."""
        return (float(p_probe[0]) / self.spacing_x + self.width_px / 2.0, float(p_probe[2]) / self.spacing_z)


@dataclass(frozen=True)
class ProbePose:
    """Position of the probe frame's origin in W (metres); orientation is fixed (axes parallel)."""

    x: float
    y: float
    z: float

    @property
    def position(self) -> np.ndarray:
        return np.array([self.x, self.y, self.z])

    def world_to_probe(self, p_world) -> np.ndarray:
        return np.asarray(p_world, dtype=float) - self.position

    def probe_to_world(self, p_probe) -> np.ndarray:
        return np.asarray(p_probe, dtype=float) + self.position


def box_around(u: float, v: float, w: float, h: float) -> tuple[float, float, float, float]:
    """Box (x, y, w, h) in continuous pixel coordinates centred on (u, v)."""
    return (u - w / 2.0, v - h / 2.0, w, h)


def box_centre(box) -> tuple[float, float]:
    x, y, w, h = box
    return (x + w / 2.0, y + h / 2.0)
