"""Display geometries of the physics scanner: what its frames look like when nothing else is asked.

They differ from the fast renderer's defaults on purpose (another scanner): a 38 mm linear array
(L7-4-like) shown at 0.10 mm/px, and a C5-2-like convex array (R 49.6 mm, 70 deg fan, 135 mm deep)
shown at 0.30 mm/px.
"""
from __future__ import annotations

from needle.drivers.sim.scan import ProbeGeometry
from needle.drivers.sim.world import ImageConfig

PHYSICS_IMAGES: dict[str, ImageConfig] = {
    "linear": ImageConfig(width_px=381, height_px=500, width_m=0.0381, depth_m=0.050,
                          probe=ProbeGeometry(kind="linear")),
    "convex": ImageConfig(width_px=600, height_px=450, width_m=0.180, depth_m=0.135,
                          probe=ProbeGeometry(kind="convex", radius_m=0.0496, sector_deg=70.0)),
}


def physics_image(kind: str) -> ImageConfig:
    try:
        return PHYSICS_IMAGES[kind]
    except KeyError:
        raise ValueError(f"unknown physics probe {kind!r}; allowed: {', '.join(PHYSICS_IMAGES)}") from None
