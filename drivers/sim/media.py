"""Acoustic media presets for the B-mode renderer and their per-sequence parameter spread.

`phantom`: 3 % agar with silica powder: homogeneous fine speckle, few structures, low attenuation.
`tissue`: fresh pork: layers of different echogenicity with bright fascia lines between them,
heterogeneous (mottled) texture, sparse high-intensity scatterers (clutter), stronger attenuation.

Levels are in dB relative to the mean power of unit-echogenicity speckle; the display maps that
mean to `tissue_grey` and shows `dynamic_range_db` above and below it.
"""
from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field

from needle.config import StrictModel


class MediumParams(StrictModel):
    name: Literal["phantom", "tissue"] = "phantom"
    # speckle (3D scatterer field, sampled at the probe's elevation)
    speckle_sigma_axial_px: float = Field(1.0, gt=0, le=5)
    speckle_sigma_lateral_px: float = Field(1.9, gt=0, le=8)
    scatterer_density: float = Field(0.5, gt=0, le=1, description="fraction of cells holding a scatterer")
    clutter_density: float = Field(0.0, ge=0, le=0.05, description="fraction of cells with a strong scatterer")
    clutter_db: float = Field(12.0, ge=0, le=40, description="strong scatterer power above the speckle")
    elevation_correlation: float = Field(0.6e-3, gt=0, le=0.01,
                                         description="elevation distance over which speckle decorrelates, m")
    # structure (echogenicity map, fixed in the tissue)
    layer_count: int = Field(0, ge=0, le=12)
    layer_contrast_db: float = Field(0.0, ge=0, le=20)
    fascia_db: float = Field(0.0, ge=0, le=30, description="bright fascia line level at layer boundaries")
    heterogeneity_db: float = Field(0.8, ge=0, le=10, description="std of smooth echogenicity variation")
    mottle_db: float = Field(0.0, ge=0, le=10, description="std of mm-scale echogenicity variation")
    inclusion_count: int = Field(1, ge=0, le=10)
    # system
    attenuation_db_cm: float = Field(0.6, ge=0, le=10, description="round-trip attenuation, dB/cm")
    tgc_compensation: float = Field(0.8, ge=0, le=1, description="fraction of the attenuation the TGC restores")
    gain_db: float = Field(0.0, ge=-20, le=20)
    dynamic_range_db: float = Field(55.0, ge=20, le=100)
    tissue_grey: float = Field(46.0, ge=10, le=200, description="display grey of mean speckle at 0 dB gain")
    noise_db: float = Field(-36.0, ge=-60, le=10, description="electronic noise power before TGC")
    near_field_db: float = Field(6.0, ge=0, le=20, description="bright reverberation band under the probe face")
    blur_px: float = Field(0.0, ge=0, le=5, description="display smoothing (Gaussian sigma, px) after compression")
    # needle
    shaft_db: float = Field(32.0, ge=0, le=60, description="specular shaft level at 0 deg")
    tip_db: float = Field(37.0, ge=0, le=60)
    specular_width_deg: float = Field(22.0, gt=0, le=90, description="angle scale of the specular fall-off")
    specular_floor: float = Field(0.015, ge=0, le=1, description="diffuse shaft level left at steep angles")
    reverb_count: int = Field(3, ge=0, le=10)
    reverb_decay: float = Field(0.15, ge=0, le=1)
    comet_db: float = Field(-12.0, ge=-60, le=0, description="comet tail level relative to its source")
    comet_decay: float = Field(0.8, ge=0, le=0.99, description="per-pixel decay of the comet tail")
    shadow_strength: float = Field(0.4, ge=0, le=1, description="fraction of power the needle blocks below it")
    occluder_db: float = Field(60.0, ge=0, le=80, description="attenuation in an occluder's shadow, dB")


PRESETS: dict[str, MediumParams] = {
    "phantom": MediumParams(),
    "tissue": MediumParams(
        name="tissue", speckle_sigma_axial_px=1.1, speckle_sigma_lateral_px=2.1, scatterer_density=0.25,
        clutter_density=0.0015, clutter_db=13.0, elevation_correlation=0.5e-3, layer_count=6,
        layer_contrast_db=3.5, fascia_db=14.0, heterogeneity_db=2.0, mottle_db=3.0, inclusion_count=2,
        attenuation_db_cm=1.6, tgc_compensation=0.75, gain_db=0.0, dynamic_range_db=52.0, tissue_grey=46.0,
        noise_db=-33.0, near_field_db=7.0, shaft_db=31.0, tip_db=36.0, specular_floor=0.01,
        reverb_decay=0.12, shadow_strength=0.45,
    ),
}


def preset(name: str) -> MediumParams:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown medium {name!r}; allowed: {', '.join(PRESETS)}") from None


def draw_medium(name: str, rng: np.random.Generator) -> MediumParams:
    """The preset with per-sequence spread (gain, speckle density and size, needle visibility,
    attenuation), so that a model cannot memorise one look."""
    base = preset(name)
    jitter = {
        "gain_db": base.gain_db + rng.uniform(-4.0, 4.0),
        "scatterer_density": float(np.clip(base.scatterer_density * rng.uniform(0.5, 1.6), 0.02, 1.0)),
        "speckle_sigma_axial_px": base.speckle_sigma_axial_px * rng.uniform(0.85, 1.2),
        "speckle_sigma_lateral_px": base.speckle_sigma_lateral_px * rng.uniform(0.85, 1.25),
        "attenuation_db_cm": base.attenuation_db_cm * rng.uniform(0.75, 1.3),
        "tgc_compensation": float(np.clip(base.tgc_compensation + rng.uniform(-0.1, 0.1), 0.0, 1.0)),
        "dynamic_range_db": base.dynamic_range_db + rng.uniform(-6.0, 6.0),
        "shaft_db": base.shaft_db + rng.uniform(-6.0, 4.0),
        "tip_db": base.tip_db + rng.uniform(-5.0, 4.0),
        "shadow_strength": float(np.clip(base.shadow_strength * rng.uniform(0.6, 1.2), 0.0, 1.0)),
        "noise_db": base.noise_db + rng.uniform(-4.0, 4.0),
    }
    if base.layer_count:
        jitter["layer_count"] = int(rng.integers(max(1, base.layer_count - 2), base.layer_count + 3))
        jitter["fascia_db"] = base.fascia_db + rng.uniform(-3.0, 3.0)
        jitter["clutter_density"] = base.clutter_density * rng.uniform(0.5, 1.8)
    return base.model_copy(update=jitter)
