"""Domain randomisation of the imaging: each sequence draws its scanner from documented ranges.

`ImagingRanges` holds the ranges (its defaults are the documented ones); `draw_imaging` draws one
sequence's `Imaging` from a seeded generator. The drawn record goes to meta.json ("imaging") and
sets the display geometry and probe (ImageConfig), the needle gauge (WorldConfig.needle_od) and the
renderer's system and needle-echo parameters (MediumParams), and the export's JPEG quality. The
tissue's own character (layers, fascia, mottle, attenuation) stays with the medium preset.

Why these ranges: clinical linear (5-15 MHz) and convex (2-6 MHz) probes image 30-150 mm deep and
scanners display 300-900 px per side at about 0.08-0.4 mm/px; speckle grain spans about 1-3 px
axially and 1-5 px laterally on such displays; dynamic range settings of 40-70 dB; needles of
18-22 gauge. The shaft/tip levels include a faint tip (down to 14 dB under the shaft) and, with a
wide specular lobe, a shaft that stays bright at steep angles while its tip does not.
"""
from __future__ import annotations

import math

import numpy as np
from pydantic import Field, model_validator

from needle.config import StrictModel
from needle.drivers.sim.scan import ProbeGeometry

Range = tuple[float, float]

# outer diameter by gauge, m (ISO 9626 regular wall)
GAUGE_OD = {18: 1.270e-3, 19: 1.067e-3, 20: 0.908e-3, 21: 0.819e-3, 22: 0.718e-3}


def _ordered(value: Range, name: str) -> None:
    if value[0] > value[1]:
        raise ValueError(f"{name}: lower bound {value[0]} above upper bound {value[1]}")


class ImagingRanges(StrictModel):
    """Ranges (lower, upper) each sequence's imaging is drawn from, uniformly unless noted."""

    convex_fraction: float = Field(0.5, ge=0, le=1, description="share of sequences with a convex probe")
    spacing_mm: Range = Field((0.08, 0.40), description="display pixel spacing (isotropic), mm/px")
    size_px: tuple[int, int] = Field((300, 900), description="frame width and height limits, px")
    linear_depth_mm: Range = Field((35.0, 100.0), description="linear probe imaging depth, mm")
    linear_width_mm: Range = Field((35.0, 130.0), description="linear probe field of view, mm")
    linear_aspect: Range = Field((0.7, 2.2), description="linear frame width / height (the width is clipped to it)")
    convex_depth_mm: Range = Field((60.0, 160.0), description="convex probe imaging depth below the face, mm")
    convex_radius_mm: Range = Field((20.0, 60.0), description="convex face radius, mm")
    convex_sector_deg: Range = Field((50.0, 80.0), description="convex opening angle, deg")
    psf_axial_px: Range = Field((0.7, 2.6), description="speckle grain: axial PSF sigma, display px")
    psf_lateral_px: Range = Field((1.1, 4.5), description="speckle grain: lateral PSF sigma, display px")
    dynamic_range_db: Range = (40.0, 70.0)
    gain_db: Range = (-6.0, 6.0)
    tgc_compensation: Range = Field((0.7, 1.0), description="fraction of the attenuation the TGC restores")
    noise_db: Range = Field((-45.0, -25.0), description="electronic noise before TGC")
    blur_px: Range = Field((0.0, 1.2), description="display smoothing sigma, px (0 on a third of sequences)")
    shaft_db: Range = Field((24.0, 38.0), description="specular shaft echo at normal incidence")
    tip_minus_shaft_db: Range = Field((-14.0, 6.0), description="tip echo relative to the shaft")
    specular_width_deg: Range = Field((12.0, 60.0), description="angle scale of the shaft's specular fall-off")
    specular_floor: Range = (0.005, 0.1)
    reverb_count: tuple[int, int] = (0, 6)
    reverb_decay: Range = (0.05, 0.35)
    gauge: tuple[int, int] = Field((18, 22), description="needle gauge (outer diameter from ISO 9626)")
    jpeg_quality: tuple[int, int] = (50, 95)

    @model_validator(mode="after")
    def _check_order(self) -> "ImagingRanges":
        for name, value in self:
            if isinstance(value, tuple):
                _ordered(value, name)
        if not set(range(self.gauge[0], self.gauge[1] + 1)) <= set(GAUGE_OD):
            raise ValueError(f"gauge {self.gauge}: allowed gauges {min(GAUGE_OD)}-{max(GAUGE_OD)}")
        return self


class Imaging(StrictModel):
    """One sequence's drawn imaging (written to meta.json as "imaging")."""

    probe: ProbeGeometry
    width_px: int
    height_px: int
    spacing_mm: float
    psf_axial_px: float
    psf_lateral_px: float
    dynamic_range_db: float
    gain_db: float
    tgc_compensation: float
    noise_db: float
    blur_px: float
    shaft_db: float
    tip_db: float
    specular_width_deg: float
    specular_floor: float
    reverb_count: int
    reverb_decay: float
    gauge: int
    needle_od: float
    jpeg_quality: int

    @property
    def psf_mm(self) -> tuple[float, float]:
        """(axial, lateral) PSF sigma in mm."""
        return (self.psf_axial_px * self.spacing_mm, self.psf_lateral_px * self.spacing_mm)

    def image_update(self) -> dict:
        """ImageConfig fields."""
        s = self.spacing_mm * 1e-3
        return {"width_px": self.width_px, "height_px": self.height_px, "width_m": self.width_px * s,
                "depth_m": self.height_px * s, "probe": self.probe}

    def medium_update(self) -> dict:
        """MediumParams fields."""
        return {"speckle_sigma_axial_px": self.psf_axial_px, "speckle_sigma_lateral_px": self.psf_lateral_px,
                "dynamic_range_db": self.dynamic_range_db, "gain_db": self.gain_db,
                "tgc_compensation": self.tgc_compensation, "noise_db": self.noise_db, "blur_px": self.blur_px,
                "shaft_db": self.shaft_db, "tip_db": self.tip_db, "specular_width_deg": self.specular_width_deg,
                "specular_floor": self.specular_floor, "reverb_count": self.reverb_count,
                "reverb_decay": self.reverb_decay}

    def record(self) -> dict:
        record = self.model_dump(mode="json")
        record["psf_axial_mm"], record["psf_lateral_mm"] = self.psf_mm
        return record


def _size_and_spacing(rng: np.random.Generator, ranges: ImagingRanges, width_m: float,
                      height_m: float) -> tuple[int, int, float]:
    """A spacing that keeps both sides within the size limits (the nearest one if none does)."""
    low_px, high_px = ranges.size_px
    s_low = max(ranges.spacing_mm[0] * 1e-3, width_m / high_px, height_m / high_px)
    s_high = min(ranges.spacing_mm[1] * 1e-3, width_m / low_px, height_m / low_px)
    s = float(rng.uniform(s_low, s_high)) if s_high > s_low else s_low
    width = int(np.clip(round(width_m / s), low_px, high_px))
    height = int(np.clip(round(height_m / s), low_px, high_px))
    return width, height, round(s * 1e3, 5)


def draw_imaging(rng: np.random.Generator, ranges: ImagingRanges | None = None) -> Imaging:
    r = ranges or ImagingRanges()
    def u(bounds: Range) -> float:
        return float(rng.uniform(*bounds))

    if rng.random() < r.convex_fraction:
        radius = u(r.convex_radius_mm) * 1e-3
        half = math.radians(u(r.convex_sector_deg)) / 2.0
        depth = u(r.convex_depth_mm) * 1e-3
        probe = ProbeGeometry(kind="convex", radius_m=round(radius, 5), sector_deg=round(math.degrees(2 * half), 3))
        height_m = depth + radius * (1.0 - math.cos(half))
        width_m = 2.0 * (radius + depth) * math.sin(half) * 1.04   # a small black margin beside the fan
    else:
        probe = ProbeGeometry(kind="linear")
        height_m, width_m = u(r.linear_depth_mm) * 1e-3, u(r.linear_width_mm) * 1e-3
        width_m = float(np.clip(width_m, r.linear_aspect[0] * height_m, r.linear_aspect[1] * height_m))
    width, height, spacing = _size_and_spacing(rng, r, width_m, height_m)
    gauge = int(rng.integers(r.gauge[0], r.gauge[1] + 1))
    shaft = u(r.shaft_db) + 10.0 * math.log10(GAUGE_OD[gauge] / GAUGE_OD[18])  # thinner: weaker echo
    blur = 0.0 if rng.random() < 1 / 3 else u(r.blur_px)
    return Imaging(
        probe=probe, width_px=width, height_px=height, spacing_mm=spacing,
        psf_axial_px=u(r.psf_axial_px), psf_lateral_px=u(r.psf_lateral_px),
        dynamic_range_db=u(r.dynamic_range_db), gain_db=u(r.gain_db), tgc_compensation=u(r.tgc_compensation),
        noise_db=u(r.noise_db), blur_px=blur, shaft_db=shaft, tip_db=shaft + u(r.tip_minus_shaft_db),
        specular_width_deg=u(r.specular_width_deg), specular_floor=u(r.specular_floor),
        reverb_count=int(rng.integers(r.reverb_count[0], r.reverb_count[1] + 1)), reverb_decay=u(r.reverb_decay),
        gauge=gauge, needle_od=GAUGE_OD[gauge],
        jpeg_quality=int(rng.integers(r.jpeg_quality[0], r.jpeg_quality[1] + 1)))
