"""Point scatterers: the tissue's (fixed to the tissue, in 3-D) and the needle's.

Tissue: scatterers at uniformly random positions in the tissue frame T with Gaussian amplitudes, made
tile by tile (8-16 mm tiles, 1 mm thick in elevation) from seeds of the tile index, so the same
tissue is there whenever the probe comes back and nothing depends on the order of the frames. An
amplitude is scaled by the square root of the local echogenicity: smooth heterogeneity, mm-scale
mottle, layers with bright fascia between them, inclusions and sparse strong scatterers (the
medium's levels), and the scene's cysts and sheets. Each frame weights them by the elevation beam
profile at their distance from the imaging plane, so moving the probe in elevation decorrelates the
speckle, as a thin imaging slice does.

Needle: a coherent line of scatterers along the shaft, a fraction of a wavelength apart, which is how
a smooth reflector behaves: its echoes add in phase only near the mirror direction, so the shaft is
bright when it faces the probe and fades as it steepens (the specular fall-off comes from the
interference, not from a formula); diffuse scatterers fixed to the needle (surface finish); a strong
scatterer at the tip (bevel edge); and reverberation copies of the line behind it, one lumen apart.

Levels are dB relative to the mean echo power of unit-echogenicity speckle, as in the media
presets; `Levels` converts them to amplitudes with the calibrated point-spread function.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from needle.drivers.sim.media import MediumParams

# tissue scatterers beyond this many beam half-widths from the plane are left out: their echoes are
# below -22 dB each and carry 0.2 % of the speckle's power
ELEVATION_CUT = 0.75


@dataclass(frozen=True)
class Points:
    """Scatterers in the imaging plane of P: x, z (m) and signed amplitudes (elevation already applied)."""

    x: np.ndarray
    z: np.ndarray
    amplitude: np.ndarray
    y: np.ndarray          # elevation, m (for shadows cast by bodies of finite elevation extent)

    @staticmethod
    def empty() -> "Points":
        return Points(np.empty(0), np.empty(0), np.empty(0), np.empty(0))

    @staticmethod
    def concat(parts: list["Points"]) -> "Points":
        parts = [p for p in parts if len(p.x)]
        if not parts:
            return Points.empty()
        return Points(*(np.concatenate([getattr(p, k) for p in parts]) for k in ("x", "z", "amplitude", "y")))

    def scaled(self, factor) -> "Points":
        return Points(self.x, self.z, self.amplitude * factor, self.y)

    def __len__(self) -> int:
        return len(self.x)


def elevation_amplitude(y, half_width: float) -> np.ndarray:
    """Two-way echo amplitude of a point at elevation y: the square root of world.beam_profile."""
    r = np.asarray(y, float) / half_width
    return np.power(10.0, -2.0 * r * r)


class TissueLook:
    """Echogenicity (dB) of the tissue at T points, drawn once per renderer from the medium's levels."""

    def __init__(self, medium: MediumParams, rng: np.random.Generator, depth: float):
        self.medium = medium
        m = medium
        self._hetero = self._modes(rng, 10, (0.006, 0.03), m.heterogeneity_db)
        self._mottle = self._modes(rng, 16, (0.0012, 0.004), m.mottle_db)
        self._layers = []
        for z in np.sort(rng.uniform(0.04, 1.0, m.layer_count)) * depth:
            curve = [(rng.uniform(0.5e-3, 2.5e-3) / h, 2 * math.pi * h / rng.uniform(0.05, 0.12), rng.uniform(0, 2 * math.pi))
                     for h in (1, 2, 3)]
            self._layers.append((float(z), curve, float(rng.normal(0.0, m.layer_contrast_db)),
                                 float(m.fascia_db + rng.uniform(-3.0, 3.0)) if m.fascia_db > 0 else 0.0))
        self._top_level = float(rng.normal(0.0, m.layer_contrast_db)) if m.layer_count else 0.0
        self._inclusions = [(rng.uniform(-0.1, 0.1), rng.uniform(0.15, 0.9) * depth, rng.uniform(2.5e-3, 9e-3),
                             rng.uniform(2e-3, 6e-3), rng.choice([-1.0, 1.0]) * rng.uniform(3.0, 7.0))
                            for _ in range(m.inclusion_count)]

    @staticmethod
    def _modes(rng, count, wavelengths, std_db):
        if std_db <= 0:
            return None
        k = 2 * math.pi / rng.uniform(*wavelengths, count)
        theta = rng.uniform(0, 2 * math.pi, count)
        return (k * np.cos(theta), k * np.sin(theta), rng.uniform(0, 2 * math.pi, count), std_db * math.sqrt(2.0 / count))

    @staticmethod
    def _eval_modes(modes, x, z):
        if modes is None:
            return 0.0
        kx, kz, phase, amp = modes
        return amp * np.cos(np.multiply.outer(x, kx) + np.multiply.outer(z, kz) + phase).sum(axis=-1)

    def level_db(self, x: np.ndarray, z: np.ndarray) -> np.ndarray:
        level = self._eval_modes(self._hetero, x, z) + self._eval_modes(self._mottle, x, z) + np.zeros_like(x)
        below_previous = np.ones_like(x, bool)
        level_here = np.full_like(x, self._top_level)
        for z0, curve, contrast, fascia_db in self._layers:
            boundary = z0 + sum(a * np.sin(k * x + p) for a, k, p in curve)
            deeper = z >= boundary
            level_here = np.where(deeper & below_previous, contrast, level_here)
            if fascia_db:
                # a bright line of ~0.6 mm at the boundary (speckled, as it is made of scatterers)
                level = level + fascia_db * np.exp(-0.5 * ((z - boundary) / 0.3e-3) ** 2)
        level = level + level_here
        for cx, cz, ax, az, db in self._inclusions:
            level = level + db * np.exp(-0.5 * (((x - cx) / ax) ** 2 + ((z - cz) / az) ** 2) ** 2)
        return level


def structure_level_db(structures, x, y, z) -> np.ndarray:
    """Echogenicity change (dB) the scene's cysts and sheets make at T points."""
    level = np.zeros_like(x)
    for cyst in structures.cysts:
        cx, cy, cz = cyst.centre
        inside = (x - cx) ** 2 + (y - cy) ** 2 + (z - cz) ** 2 < cyst.radius ** 2
        level = np.where(inside, level + cyst.echo_db, level)
    for sheet in structures.sheets:
        (x0, z0), (x1, z1) = sheet.start, sheet.end
        dx, dz = x1 - x0, z1 - z0
        length2 = max(dx * dx + dz * dz, 1e-12)
        t = np.clip(((x - x0) * dx + (z - z0) * dz) / length2, 0.0, 1.0)
        dist = np.hypot(x - (x0 + t * dx), z - (z0 + t * dz))
        near = (np.abs(y - sheet.y_centre) <= sheet.half_extent_y)
        level = level + np.where(near, sheet.level_db * np.exp(-0.5 * (dist / (sheet.thickness / 2.0)) ** 2), 0.0)
    return level


class TissueScatterers:
    """The tissue's scatterer field, generated lazily per tile and cached."""

    def __init__(self, look: TissueLook, density: float, seed: int, tile: float):
        self.look = look
        self.density = float(density)      # scatterers per m^3
        self.seed = int(seed)
        self.tile = (tile, 1e-3, tile)     # x, y, z extent of a tile, m
        self._cache: dict[tuple[int, int, int], tuple[np.ndarray, ...]] = {}
        self._structures = None

    def _tile(self, key: tuple[int, int, int]) -> tuple[np.ndarray, ...]:
        found = self._cache.pop(key, None)
        if found is not None:
            self._cache[key] = found           # most recently used last
            return found
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, 0x7155, key[0] & 0xFFFFFFFF,
                                                            key[1] & 0xFFFFFFFF, key[2] & 0xFFFFFFFF]))
        sx, sy, sz = self.tile
        count = rng.poisson(self.density * sx * sy * sz)
        x = (key[0] + rng.random(count)) * sx
        y = (key[1] + rng.random(count)) * sy
        z = (key[2] + rng.random(count)) * sz
        amplitude = rng.standard_normal(count)
        m = self.look.medium
        if m.clutter_density > 0:
            strong = rng.random(count) < m.clutter_density / max(m.scatterer_density, 1e-3)
            amplitude[strong] *= 10.0 ** (m.clutter_db / 20.0)
        level = self.look.level_db(x, z)
        if self._structures is not None and not self._structures.empty:
            level = level + structure_level_db(self._structures, x, y, z)
        amplitude *= np.power(10.0, level / 20.0)
        amplitude[z < 0] = 0.0             # coupling gel above the surface: no scatterers
        keep = amplitude != 0
        found = tuple(v[keep].astype(np.float32) for v in (x, y, z, amplitude))
        self._cache[key] = found
        return found

    def in_box(self, lo: np.ndarray, hi: np.ndarray, structures) -> tuple[np.ndarray, ...]:
        """(x, y, z, amplitude) of every scatterer in the T box [lo, hi] (whole tiles; the caller cuts)."""
        if structures is not self._structures and structures != self._structures:
            self._structures = structures
            self._cache.clear()
        size = np.array(self.tile)
        first = np.floor(np.asarray(lo) / size).astype(int)
        last = np.floor(np.asarray(hi) / size).astype(int)
        if last[2] < 0:
            return tuple(np.empty(0) for _ in range(4))
        first[2] = max(first[2], 0)
        parts = [self._tile((i, j, k)) for i in range(first[0], last[0] + 1)
                 for j in range(first[1], last[1] + 1) for k in range(first[2], last[2] + 1)]
        # keep about three frames' worth of tiles: the oldest made go first (a probe sweeping in
        # elevation leaves its old slabs behind)
        excess = len(self._cache) - 3 * len(parts)
        if excess > 0:
            for stale in list(self._cache)[:excess]:
                del self._cache[stale]
        return tuple(np.concatenate([p[n] for p in parts]).astype(np.float64) for n in range(4))


def polyline_at(points: np.ndarray, arc: np.ndarray) -> np.ndarray:
    """Points at arc lengths `arc` along a polyline (N, 3) (clipped to its ends)."""
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(steps)])
    return np.stack([np.interp(arc, cum, points[:, i]) for i in range(3)], axis=-1), cum[-1]


@dataclass(frozen=True)
class NeedleLook:
    """Echo levels of a needle (dB, as the media presets) and its fixed diffuse-scatterer pattern."""

    shaft_db: float
    tip_db: float
    diffuse_db: float            # diffuse shaft scatterers relative to the shaft's specular level
    reverb_count: int
    reverb_decay: float
    diffuse_arc: np.ndarray      # arc lengths from the tip, m
    diffuse_amplitude: np.ndarray

    @classmethod
    def draw(cls, medium: MediumParams, rng: np.random.Generator, diffuse_db: float = -10.0,
             per_metre: float = 8000.0) -> "NeedleLook":
        count = int(0.4 * per_metre)
        return cls(shaft_db=medium.shaft_db, tip_db=medium.tip_db, diffuse_db=diffuse_db,
                   reverb_count=medium.reverb_count, reverb_decay=medium.reverb_decay,
                   diffuse_arc=np.sort(rng.uniform(0.0, 0.4, count)), diffuse_amplitude=rng.standard_normal(count))


def needle_points(shaft_p: np.ndarray, tip_p: np.ndarray | None, od: float, half_width: float, look: NeedleLook,
                  levels: "Levels", beam_direction, line_spacing: float) -> Points:
    """Scatterers of one needle given in P: shaft (N, 3) from entry to tip, tip (3,) or None (a static
    track has no separate tip echo). `beam_direction(x, z)` gives the unit beam direction at points,
    along which the reverberations are displaced."""
    if len(shaft_p) < 2:
        return Points.empty()
    _, length = polyline_at(shaft_p, np.zeros(1))
    parts = []
    # coherent line, sampled from the tip backwards so it moves with the needle
    from_tip = np.arange(0.0, length, line_spacing)
    line, _ = polyline_at(shaft_p, length - from_tip)
    weight = elevation_amplitude(line[:, 1], half_width)
    keep = weight > 1e-3
    line, weight = line[keep], weight[keep]
    if len(line):
        amp = levels.line_amplitude(look.shaft_db, line[:, 0], line[:, 2]) * line_spacing * weight
        parts.append(Points(line[:, 0], line[:, 2], amp, line[:, 1]))
        bx, bz = beam_direction(line[:, 0], line[:, 2])
        for copy in range(1, look.reverb_count + 1):
            shift = copy * od
            parts.append(Points(line[:, 0] + shift * bx, line[:, 2] + shift * bz, amp * look.reverb_decay ** copy,
                                line[:, 1]))
    # diffuse scatterers fixed to the needle
    sel = look.diffuse_arc < length
    if sel.any():
        spots, _ = polyline_at(shaft_p, length - look.diffuse_arc[sel])
        w = elevation_amplitude(spots[:, 1], half_width)
        amp = levels.point_amplitude(look.shaft_db + look.diffuse_db, spots[:, 0], spots[:, 2]) * w \
            * look.diffuse_amplitude[sel] / math.sqrt(max(1.0, sel.sum() * levels.resolution_length / max(length, 1e-6)))
        parts.append(Points(spots[:, 0], spots[:, 2], amp, spots[:, 1]))
    if tip_p is not None:
        w = float(elevation_amplitude(tip_p[1], half_width))
        if w > 1e-3:
            x, z = np.array([tip_p[0]]), np.array([tip_p[2]])
            parts.append(Points(x, z, levels.point_amplitude(look.tip_db, x, z) * w, np.array([tip_p[1]])))
    return Points.concat(parts)
