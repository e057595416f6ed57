"""Tissue-fixed structures that both renderers draw and the ground truth respects.

Positions are in the tissue frame T (= W minus the tissue displacement; the tissue only translates),
metres. Levels are dB relative to the mean echo power of unit-echogenicity speckle, as in the media
presets. These are the distractors a tracker has to ignore: bright points, dark cysts, bright lines
crossing the needle's path, bodies that cast acoustic shadows, and a second needle or the trace a
withdrawn needle left.
"""
from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field

from needle.config import StrictModel

Point3 = tuple[float, float, float]


class PointReflector(StrictModel):
    position: Point3
    level_db: float = Field(25.0, ge=0, le=50)


class Cyst(StrictModel):
    centre: Point3
    radius: float = Field(gt=0, le=0.03, description="sphere radius, m")
    echo_db: float = Field(-25.0, ge=-40, le=0, description="interior echogenicity change")
    enhancement_db: float = Field(3.0, ge=0, le=10, description="posterior acoustic enhancement")


class Sheet(StrictModel):
    """A bright line in the image plane (fascia, vessel wall) extended in elevation."""

    start: tuple[float, float]            # (x, z) in T, m
    end: tuple[float, float]
    y_centre: float = 0.0
    half_extent_y: float = Field(1.0, gt=0, description="elevation half-extent, m (large: infinite sheet)")
    thickness: float = Field(0.4e-3, gt=0, le=0.005, description="m")
    level_db: float = Field(12.0, ge=0, le=40, description="echogenicity added on the line")


class Shadower(StrictModel):
    """A calcification- or bone-like body: bright upper surface, shadow below it along the beam."""

    centre: Point3
    half_width: float = Field(gt=0, le=0.03, description="in the image plane, m")
    half_thickness: float = Field(0.004, gt=0, le=0.05, description="in elevation, m")
    edge_db: float = Field(18.0, ge=0, le=40)
    attenuation_db: float = Field(30.0, ge=0, le=80)


class Track(StrictModel):
    """A second, static needle (`needle`) or a retraction trace (`trace`): a polyline in T."""

    kind: Literal["needle", "trace"]
    points: tuple[Point3, ...] = Field(min_length=2)
    od: float = Field(1.0e-3, gt=0, le=5e-3, description="m")
    level_db: float = Field(20.0, ge=0, le=60, description="echo level at normal incidence")


class Structures(StrictModel):
    reflectors: tuple[PointReflector, ...] = ()
    cysts: tuple[Cyst, ...] = ()
    sheets: tuple[Sheet, ...] = ()
    shadowers: tuple[Shadower, ...] = ()
    tracks: tuple[Track, ...] = ()

    @property
    def empty(self) -> bool:
        return not (self.reflectors or self.cysts or self.sheets or self.shadowers or self.tracks)

    def counts(self) -> dict[str, int]:
        return {"reflectors": len(self.reflectors), "cysts": len(self.cysts), "sheets": len(self.sheets),
                "shadowers": len(self.shadowers), "needle_tracks": sum(t.kind == "needle" for t in self.tracks),
                "retraction_traces": sum(t.kind == "trace" for t in self.tracks)}

    def shadow_attenuation_db(self, point_probe: np.ndarray, shadower_probe: list[np.ndarray], scan) -> float:
        """Attenuation (dB) the shadowers cast on a point, both given in P; `scan` a ScanGeometry.
        A point is shadowed when it lies deeper along the beam than a shadower it shares beams with
        and within the shadower's elevation extent."""
        lateral, depth = scan.beam_coordinates(point_probe[0], point_probe[2])
        total = 0.0
        for body, centre in zip(self.shadowers, shadower_probe):
            if abs(point_probe[1] - centre[1]) > body.half_thickness:
                continue
            c_lat, c_depth = scan.beam_coordinates(centre[0], centre[2])
            half = body.half_width if scan.linear else body.half_width / (scan.probe.radius_m + float(c_depth))
            if abs(float(lateral) - float(c_lat)) < half and float(depth) > float(c_depth):
                total += body.attenuation_db
        return total
