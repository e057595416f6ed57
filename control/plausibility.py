"""Where the tip can be, from the needle's own kinematics, and whether an observation can be the tip.

The encoder depth s, the calibrated insertion axis (entry point e, direction d) and the bending
bound give a region: the tip has cut a length l of at most s (plus the registration error) and at
least s minus the compression lag, the axial shortfall and the stick-slip deficit, and lies within
curvature * l^2 / 2 (plus the registration error) of the axis point e + l d. A 2D image places an
observation at (x, z) in W; its elevation is only known to lie inside the beam's slice around the
imaging plane. The observation can be the tip only if that slice segment comes within the region's
radius (plus the tracker's noise) of the axis between the two depths. Everything here comes from the
controller's configuration and the encoders, never from the simulated world.

The same geometry says what a rejected observation most likely is: a point of the shaft (the plane
cuts the needle behind where the tip can be: out-of-plane imaging, or a tracker stuck on the shaft),
or something off the needle's path altogether.

The along-path offset `along_path_offset` is how far the observed tip is ahead (+) of where the lag
model puts it on the axis, as the image sees it; a tip that moves with the needle keeps it nearly
constant, a detection stuck on a fixed point loses one millimetre per millimetre of insertion.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from needle.control.config import ControlConfig
from needle.control.kinematics import NeedleModel

# The image sees the along-path motion only where the axis has a component in the image plane's
# x-z directions; below this squared fraction (a needle nearly perpendicular to the plane) it cannot.
MIN_IN_IMAGE = 0.1
ELEVATION_SAMPLES = 21      # points across the slice at which an observation's possible elevations are checked


@dataclass(frozen=True)
class Rejection:
    """Why an observation is not the tip: `code` ON_SHAFT, OFF_PATH, OUT_OF_PLANE, NO_PROGRESS or IMAGE_FIXED,
    a one-line `reason`, and the distance (m) by which it misses what the check allows."""

    code: str
    reason: str
    distance: float


@dataclass(frozen=True)
class TipBand:
    """The tip's possible cut length [shortest, longest] along the axis and the region's radius, m."""

    shortest: float
    longest: float
    radius: float


class TipRegion:
    def __init__(self, config: ControlConfig):
        self.cfg = config.plausibility
        self.needle = NeedleModel.from_config(config.needle)

    def band(self, depth: float, lag: float) -> TipBand:
        cfg = self.cfg
        depth = max(0.0, depth)
        longest = depth + cfg.calibration_tolerance
        shortest = max(0.0, depth - max(lag, 0.0) - cfg.axial_shortfall * depth - cfg.slip_allowance
                       - cfg.calibration_tolerance)
        radius = 0.5 * cfg.max_curvature * longest ** 2 + cfg.calibration_tolerance
        return TipBand(shortest, longest, radius)

    def check(self, point: np.ndarray, half_slice: float, depth: float, lag: float,
              noise: float) -> Optional[Rejection]:
        """`point`: the observation in W (its y = the imaging plane's elevation); the tip may be
        anywhere within +-half_slice of it in y. `noise`: the tracker's localisation allowance, m.
        Along the axis and across it are checked separately (a tube with flat ends, not a capsule):
        a point of the shaft behind the shortest cut is not inside just because it is near the axis."""
        band = self.band(depth, lag)
        e, d = self.needle.entry_point, self.needle.direction
        elevations = np.linspace(-half_slice, half_slice, ELEVATION_SAMPLES)
        points = np.asarray(point, float)[None, :] + np.outer(elevations, [0.0, 1.0, 0.0])
        rel = points - e
        along = rel @ d
        across = np.linalg.norm(rel - np.outer(along, d), axis=1)
        reach = band.radius + noise
        near_axis = across <= reach
        inside = near_axis & (along >= band.shortest - noise) & (along <= band.longest + noise)
        if inside.any():
            return None
        if near_axis.any() and (along[near_axis] < band.shortest - noise).all():
            behind = float(np.min(band.shortest - along[near_axis]))
            return Rejection("ON_SHAFT", f"on the needle's shaft {behind * 1e3:.1f} mm behind the shortest cut the "
                             f"tip can have ({band.shortest * 1e3:.1f} mm at encoder depth {depth * 1e3:.1f} mm)",
                             behind - noise)
        miss = float(np.min(np.maximum(across - reach, 0.0) + np.maximum(band.shortest - noise - along, 0.0)
                            + np.maximum(along - band.longest - noise, 0.0)))
        return Rejection("OFF_PATH", f"{miss * 1e3:.1f} mm outside where the tip can be (cut length "
                         f"{band.shortest * 1e3:.1f} to {band.longest * 1e3:.1f} mm, within {reach * 1e3:.1f} mm of the "
                         f"axis: bending, registration, tracker noise)", miss)

    def offset_drift(self, depth: float) -> float:
        """How fast (m per m of travel) a true tip's along-path offset, as the image sees it, may fall:
        the axial loss (progress_drift) plus, where the axis leaves the image plane, the part of the
        bending the image cannot tell from along-path motion (at most curvature * l * |d_y| / |d_xz|)."""
        d = self.needle.direction
        in_image = float(np.hypot(d[0], d[2]))
        alias = abs(float(d[1])) / in_image if in_image > 0 else 0.0
        return self.cfg.progress_drift + self.cfg.max_curvature * self.band(depth, 0.0).longest * alias

    def along_path_offset(self, point: np.ndarray, depth: float, lag: float) -> Optional[float]:
        """How far along the axis the observed tip is ahead of the lag model's tip (m), from the
        image's x and z only; None where the image does not see along-path motion."""
        d = self.needle.direction
        d_image = d[[0, 2]]
        weight = float(d_image @ d_image)
        if weight < MIN_IN_IMAGE:
            return None
        residual = (point - self.needle.kinematic_tip(depth - lag))[[0, 2]]
        return float(residual @ d_image) / weight


REFERENCE_TRAVEL = 3e-3     # m of needle travel over which a track's reference offset follows its offset


@dataclass(frozen=True)
class ProgressReference:
    """The along-path offset a tip that moves with the needle keeps (`along_path_offset`), as a track's
    reference: it follows the track's offset over REFERENCE_TRAVEL of needle travel (not in time: a held
    needle keeps it) and falls by at most `drift` (TipRegion.offset_drift) per metre of travel, so a
    detection stuck on a fixed point falls behind it by nearly all of the travel. `offset` None: the
    image cannot see along-path motion, nothing is known or changed."""

    offset: Optional[float] = None
    depth: float = 0.0          # needle depth at which it was last updated, m

    def behind(self, offset: Optional[float], depth: float, drift: float, slack: float = 0.0) -> float:
        """How far (m) `offset` at needle depth `depth` has fallen behind the reference; 0 where unknown."""
        if offset is None or self.offset is None:
            return 0.0
        return max(0.0, self.offset - drift * abs(depth - self.depth) - offset - slack)

    def follow(self, offset: Optional[float], depth: float, drift: float) -> "ProgressReference":
        if offset is None:
            return self
        if self.offset is None:
            return ProgressReference(offset, depth)
        travel = abs(depth - self.depth)
        step = (offset - self.offset) * min(1.0, travel / REFERENCE_TRAVEL)
        return ProgressReference(self.offset + max(step, -drift * travel), depth)


IMAGE_FIXED_WINDOW = 1.0   # s of recent sightings the image-fixed test looks at


@dataclass(frozen=True)
class Sighting:
    """One plausible observation for the image-fixed test: its time, its x-z residual from where the
    lag model puts the tip (W, m), its x-z position in the probe's frame (m) and the probe's x-z
    position in W then (m)."""

    t: float
    residual: np.ndarray
    in_probe: np.ndarray
    probe: np.ndarray


def fixed_in_image(sightings: tuple, noise: float) -> Optional[Rejection]:
    """A detection that moves with the probe, not with the needle, is fixed in the image (an artefact,
    a stuck box), not the tip. The tip's residual from the lag model's tip stays put whatever the probe
    does; an image-fixed box keeps its position in the probe's frame. Judged only where the probe moved
    by more than twice the standard error of the sightings' mean (tracker noise `noise`, m, one sigma,
    over sqrt(n)): the box is image-fixed where "constant in the probe's frame" leaves at most a quarter
    of the scatter that "constant residual" does (for a true tip the reverse holds, since the probe's
    motion adds to its scatter in the probe's frame; a ratio of 4 keeps chance out at ~30 sightings)."""
    if len(sightings) < 4:
        return None
    residual = np.array([s.residual for s in sightings])
    probe = np.array([s.probe for s in sightings])
    spread = float(np.sqrt(np.mean(np.sum((probe - probe.mean(axis=0)) ** 2, axis=1))))
    if spread <= 2.0 * noise / np.sqrt(len(sightings)):    # too little probe motion to tell them apart
        return None
    with_needle = float(np.sum((residual - residual.mean(axis=0)) ** 2))
    in_probe = np.array([s.in_probe for s in sightings])
    with_probe = float(np.sum((in_probe - in_probe.mean(axis=0)) ** 2))
    if with_probe * 4.0 > with_needle:
        return None
    return Rejection("IMAGE_FIXED", f"moves with the probe, not with the needle, over the last {len(sightings)} "
                     f"sightings (probe spread {spread * 1e3:.2f} mm): fixed in the image, not the tip", spread)


def out_of_plane(tip_elevation: float, elevation_sigma: float, plane: float, half_slice: float) -> Optional[Rejection]:
    """The predicted tip lies outside the beam's slice (by more than twice its elevation sigma): an echo
    in this plane is the shaft crossing it, not the tip."""
    offset = abs(tip_elevation - plane) - 2.0 * elevation_sigma - half_slice
    if offset <= 0.0:
        return None
    return Rejection("OUT_OF_PLANE", f"the tip is predicted {abs(tip_elevation - plane) * 1e3:.1f} mm from the "
                     f"imaging plane (slice half-width {half_slice * 1e3:.1f} mm, elevation sigma "
                     f"{elevation_sigma * 1e3:.1f} mm): an echo in the plane is where the shaft crosses it", offset)
