"""B-mode image formation from a world `Scene` (no physics here, no files).

Tissue: a 3-D scatterer field fixed to the tissue. It is stored as `slab_count` independent complex
speckle slabs spaced `elevation_correlation` apart in elevation (periodic laterally and axially, made
by filtering complex noise with the point-spread function in the Fourier domain). The echo at the
probe's elevation is the blend cos(a) Z_k + sin(a) Z_k+1 of the two nearest slabs, so its power is
a quadratic form of |Z_k|^2, |Z_k+1|^2 and Re(Z_k conj Z_k+1): these, premultiplied with the
tissue's echogenicity map (layers, fascia, mottle), are precomputed float32 textures. One frame is
then an elevation blend of two of them (only when the elevation changed), one sub-pixel
`warpAffine` (lateral/axial probe and tissue motion), per-row gain (attenuation, TGC, near field),
the needle layer, noise and a log-compression. Moving the probe in x or z translates the speckle;
moving it in y decorrelates it, as with a real thin imaging plane.

Probe geometry (scan.py): echoes are formed on the probe's beam grid. For a linear array that is the
display itself; for a convex array it is a polar grid (range x beam angle): the tissue texture is
sampled onto it with one `remap`, gains, shadows and reverberations run along its beams, and a last
`remap` scan-converts the 8-bit image to the display, black outside the fan.

Tissue-fixed structures (structures.py, read from each scene): point reflectors (PSF stamps), cysts
(darker discs with posterior enhancement), bright sheets crossing the path, shadowing bodies (bright
upper surface, shadow along the beams below) and second needles / retraction traces (extra shaft
points of the needle layer).

Needle: the shaft points are weighted by the elevation beam profile (a thin imaging plane: ~0
beyond the half-width) and a specular factor that falls with the shaft's angle to the probe face;
the tip gets its own echo; reverberation copies at the wall spacing and a comet tail ring down
below; the needle shadows the tissue below it; an occluder shadows the tip's columns when active.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import scipy.fft

from needle.drivers.sim.media import MediumParams, preset
from needle.drivers.sim.scan import ProbeGeometry, ScanGeometry
from needle.drivers.sim.structures import Structures
from needle.drivers.sim.world import Scene, beam_profile
from needle.types import Frame
from needle.geometry import ImageGeometry

_LN10 = math.log(10.0)
BAKED_SHEET_EXTENT = 0.5   # m: sheets at least this wide in elevation are fixed in the tissue texture


def _db(value_db: float) -> float:
    return 10.0 ** (value_db / 10.0)


@dataclass(frozen=True)
class TextureLayout:
    """Where the tissue texture sits in the tissue frame (texture pixel = image pixel size)."""

    rows: int
    cols: int
    x0: float        # tissue x of texture column 0's left edge, m
    z0: float        # tissue z of texture row 0's top edge, m


class Renderer:
    """Renders 8-bit B-mode images of one medium. Construction precomputes the textures, which takes far
    longer than rendering a frame."""

    slab_count = 6
    top_margin = 0.012     # m of coupling gel / air above the tissue surface in the texture
    bottom_margin = 0.015  # m below the deepest imaged row, for axial probe motion
    texture_cols = 1152    # lateral period of the tissue texture, px (wider than the image)
    noise_margin = 256     # extra noise columns to draw per-frame offsets from

    def __init__(self, geometry: ImageGeometry, medium: MediumParams, seed: int = 0,
                 probe: ProbeGeometry | None = None):
        self.geometry = geometry
        self.medium = medium
        self.seed = int(seed)
        self.scan = ScanGeometry(probe or ProbeGeometry(), geometry.width_px, geometry.height_px,
                                 geometry.spacing_x, geometry.spacing_z)
        self.grid_shape = self.scan.grid_shape
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, 0xB0DE]))
        self._row_gain, self._noise_gain = self._row_profiles()
        g, scan = geometry, self.scan
        top = max(self.top_margin, 0.004 - scan.z_top)
        rows = scipy.fft.next_fast_len(int(math.ceil((top + scan.range_max + self.bottom_margin) / g.spacing_z)))
        cols = scipy.fft.next_fast_len(max(self.texture_cols, g.width_px + 64))
        self.layout = TextureLayout(rows=rows, cols=cols, x0=-cols * g.spacing_x / 2.0, z0=-top)
        if not scan.linear:
            # texture coordinates of every beam-grid sample for a probe at the tissue origin: a frame
            # adds its probe offset and samples the tissue onto the polar grid with one remap; the
            # 8-bit result is scan-converted with fixed maps (float maps: faster here than OpenCV's
            # fixed-point ones; remap reads pixel index = continuous coordinate - 0.5)
            x, z = scan.grid_centres_probe()
            self._grid_tex_col = ((x - self.layout.x0) / g.spacing_x - 0.5).astype(np.float32)
            self._grid_tex_row = ((z - self.layout.z0) / g.spacing_z - 0.5).astype(np.float32)
            self._display_maps = scan.display_maps()
        echo = self._echogenicity(rng)
        slabs = [self._speckle_slab(rng) for _ in range(self.slab_count)]
        # per slab k: echo-weighted |Z_k|^2 and 2 Re(Z_k conj Z_k+1) (cross term with the next slab)
        self.slab_power = [echo * (z.real ** 2 + z.imag ** 2) for z in slabs]
        self.slab_cross = [echo * 2.0 * (slabs[k].real * slabs[(k + 1) % self.slab_count].real
                                         + slabs[k].imag * slabs[(k + 1) % self.slab_count].imag)
                           for k in range(self.slab_count)]
        self._baked: tuple[Structures, np.ndarray | None] = (Structures(), None)  # sheets in the textures
        self._prepared = _PreparedStructures(self, Structures())
        self._blend_key: tuple[int, float] | None = None
        self._blended = np.empty((rows, cols), np.float32)
        # electronic noise: a precomputed field (already scaled by the noise's row gain) read at a
        # random lateral offset per frame, so that it changes from frame to frame at no cost
        noise = rng.exponential(1.0, size=(self.grid_shape[0], self.grid_shape[1] + self.noise_margin))
        noise = noise.astype(np.float32)
        self._noise = cv2.GaussianBlur(noise, (0, 0), 0.7) * self._noise_gain
        self._shaft_arc = np.arange(0.0, 0.4, 0.5e-3)
        profile = np.convolve(rng.standard_normal(len(self._shaft_arc) + 6), np.ones(4) / 2.0, mode="same")[3:-3]
        self._shaft_gain = np.power(10.0, 2.5 * profile / 10.0)
        trace_rng = np.random.default_rng(np.random.SeedSequence([self.seed, 0x7ACE]))
        self._trace_gain = np.where(trace_rng.random(len(self._shaft_arc)) < 0.3, 1.0, 0.15)
        self._occluder_half_width = float(rng.uniform(0.010, 0.018))  # m
        self._occluder_depth = float(rng.uniform(0.2, 0.6))            # fraction of the tip depth
        m = medium
        self._alpha = 255.0 / m.dynamic_range_db * 10.0 / _LN10          # grey per ln(power)
        self._beta = m.tissue_grey
        self._floor = float(math.exp(-self._beta / self._alpha))         # power that maps to grey 0
        self._stamp = _psf_stamp(m.speckle_sigma_lateral_px, 0.8 * m.speckle_sigma_axial_px)

    @classmethod
    def for_world(cls, world, seed: int | None = None, medium: MediumParams | None = None) -> "Renderer":
        """A renderer for a world's image geometry, probe and medium preset (no per-sequence spread)."""
        return cls(world.geometry, medium or preset(world.config.medium), world.seed if seed is None else seed,
                   probe=world.config.image.probe)

    # -------------------------------------------------------------------------------- precompute

    def _speckle_slab(self, rng: np.random.Generator) -> np.ndarray:
        """Complex baseband echo of one elevation slab: scatterers convolved with the PSF."""
        m, (rows, cols) = self.medium, (self.layout.rows, self.layout.cols)
        # sparse scatterers: a binomial count at random cells with complex Gaussian amplitudes
        cells = rows * cols
        count = int(rng.binomial(cells, m.scatterer_density))
        amplitude = np.zeros(cells, np.complex64)
        where = rng.integers(0, cells, count)
        amplitude[where] = (rng.standard_normal(count, np.float32)
                            + 1j * rng.standard_normal(count, np.float32)) / math.sqrt(m.scatterer_density)
        if m.clutter_density > 0:
            strong = rng.integers(0, cells, int(rng.binomial(cells, m.clutter_density)))
            amplitude[strong] *= math.sqrt(_db(m.clutter_db))
        amplitude = amplitude.reshape(rows, cols)
        fy = np.fft.fftfreq(rows).astype(np.float32)[:, None]
        fx = np.fft.fftfreq(cols).astype(np.float32)[None, :]
        psf = np.exp(-2.0 * math.pi ** 2 * ((fy * m.speckle_sigma_axial_px) ** 2
                                            + (fx * m.speckle_sigma_lateral_px) ** 2))
        field = scipy.fft.ifft2(scipy.fft.fft2(amplitude, workers=2) * psf, workers=2, overwrite_x=True)
        power = float(np.mean(field.real ** 2 + field.imag ** 2))
        return field / math.sqrt(max(power, 1e-12))

    def _periodic_curve(self, rng: np.random.Generator, amplitude_px: float, harmonics: int = 5) -> np.ndarray:
        cols = self.layout.cols
        x = np.arange(cols) / cols
        curve = np.zeros(cols)
        for h in range(1, harmonics + 1):
            curve += amplitude_px / h * math.sin(rng.uniform(0, 2 * math.pi)) * np.sin(
                2 * math.pi * h * x + rng.uniform(0, 2 * math.pi))
        return curve

    def _smooth_field(self, rng: np.random.Generator, sigma_px: float) -> np.ndarray:
        rows, cols = self.layout.rows, self.layout.cols
        noise = rng.standard_normal((rows, cols)).astype(np.float32)
        fy = np.fft.fftfreq(rows)[:, None]
        fx = scipy.fft.rfftfreq(cols)[None, :]
        kernel = np.exp(-2 * math.pi ** 2 * sigma_px ** 2 * (fx ** 2 + fy ** 2)).astype(np.float32)
        field = scipy.fft.irfft2(scipy.fft.rfft2(noise, workers=2) * kernel, s=(rows, cols), workers=2)
        return (field / max(field.std(), 1e-9)).astype(np.float32)

    def _echogenicity(self, rng: np.random.Generator) -> np.ndarray:
        """Echogenicity (power factor) map in the tissue frame, periodic laterally."""
        m, lay, g = self.medium, self.layout, self.geometry
        rows_idx = np.arange(lay.rows, dtype=np.float32)[:, None]
        surface_row = -lay.z0 / g.spacing_z
        level_db = m.heterogeneity_db * self._smooth_field(rng, 25.0)
        if m.mottle_db > 0:
            level_db += m.mottle_db * self._smooth_field(rng, 3.0)
        if m.layer_count:
            depth_rows = g.depth_m / g.spacing_z
            boundaries = np.sort(rng.uniform(0.04, 1.0, m.layer_count)) * depth_rows + surface_row
            previous = np.full(lay.cols, surface_row, dtype=np.float32)
            for boundary in boundaries:
                curve = (boundary + self._periodic_curve(rng, 22.0, 6)).astype(np.float32)
                curve = np.maximum(curve, previous + 4.0)
                layer = (rows_idx >= previous[None, :]) & (rows_idx < curve[None, :])
                level_db += np.where(layer, rng.normal(0.0, m.layer_contrast_db), 0.0).astype(np.float32)
                if m.fascia_db > 0:
                    strength = np.clip(0.75 + 0.5 * self._periodic_curve(rng, 1.0, 4), 0.1, 1.0)
                    width = rng.uniform(0.9, 1.8)
                    line = np.exp(-0.5 * ((rows_idx - curve[None, :]) / width) ** 2) * strength[None, :]
                    level_db += (m.fascia_db * line).astype(np.float32)
                previous = curve
            below = rows_idx >= previous[None, :]
            level_db += np.where(below, rng.normal(0.0, m.layer_contrast_db), 0.0).astype(np.float32)
        for _ in range(m.inclusion_count):
            cx, cy = rng.uniform(0, lay.cols), surface_row + rng.uniform(0.15, 0.9) * g.depth_m / g.spacing_z
            ax, ay = rng.uniform(8, 30), rng.uniform(6, 20)
            cols_idx = np.arange(lay.cols, dtype=np.float32)[None, :]
            dx = (cols_idx - cx + lay.cols / 2) % lay.cols - lay.cols / 2
            inside = np.exp(-0.5 * ((dx / ax) ** 2 + ((rows_idx - cy) / ay) ** 2) ** 2)
            level_db += (rng.choice([-1.0, 1.0]) * rng.uniform(3.0, 7.0) * inside).astype(np.float32)
        echo = np.power(10.0, level_db / 10.0).astype(np.float32)
        # above the surface: coupling gel (nearly anechoic)
        gel = np.clip((surface_row - rows_idx) / 2.0 + 0.5, 0.0, 1.0)
        echo = echo * (1.0 - gel) + 0.003 * gel
        return echo.astype(np.float32)

    def _row_profiles(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-row power gain of the echoes (attenuation, TGC, near field, gain) and of the noise."""
        m, scan = self.medium, self.scan
        depth_cm = (np.arange(self.grid_shape[0]) + 0.5) * scan.range_step * 100.0
        tgc_db = m.tgc_compensation * m.attenuation_db_cm * depth_cm
        echo_db = m.gain_db - m.attenuation_db_cm * depth_cm + tgc_db + m.near_field_db * np.exp(-depth_cm / 0.35)
        noise_db = m.gain_db + m.noise_db + tgc_db
        return (np.power(10.0, echo_db / 10.0).astype(np.float32)[:, None],
                np.power(10.0, noise_db / 10.0).astype(np.float32)[:, None])

    # ------------------------------------------------------------------------------------ render

    def render(self, scene: Scene) -> np.ndarray:
        """One H x W uint8 B-mode image of the scene."""
        g, m, lay = self.geometry, self.medium, self.layout
        rng = np.random.default_rng([self.seed, int(round(scene.t * 1e4)) & 0xFFFFFFFF])
        ox, oy, oz = scene.tissue_offset
        probe = scene.probe
        if scene.structures is not self._baked[0]:
            self._bake_sheets(scene.structures)
            self._prepared = _PreparedStructures(self, scene.structures)
        tissue = self._tissue_at_elevation(probe.y - oy)
        # tissue-frame offset of the probe, in texture pixels
        dx, dz = (probe.x - ox) / g.spacing_x, (probe.z - oz) / g.spacing_z
        cols = self.grid_shape[1]
        if self.scan.linear:
            shift = np.float32([[1.0, 0.0, dx - lay.x0 / g.spacing_x - g.width_px / 2.0],
                                [0.0, 1.0, dz - lay.z0 / g.spacing_z]])
            power = cv2.warpAffine(tissue, shift, (g.width_px, g.height_px),
                                   flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_WRAP)
        else:
            power = cv2.remap(tissue, cv2.add(self._grid_tex_col, dx), cv2.add(self._grid_tex_row, dz),
                              cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        structures = _StructureLayer(self, scene)
        structures.apply_to_tissue(power)
        needle = _NeedleLayer(self, scene)
        needle.shadow(power)
        needle.add_to(power)
        structures.add_reflectors(power)
        power *= self._row_gain
        structures.shadow(power)
        if scene.occluded:
            needle.occlude(power)
        nx = int(rng.integers(0, self.noise_margin))
        cv2.add(power, self._noise[:, nx:nx + cols], dst=power)
        np.maximum(power, self._floor, out=power)
        cv2.log(power, power)
        image = cv2.convertScaleAbs(power, alpha=self._alpha, beta=self._beta)
        if m.blur_px > 0:
            image = cv2.GaussianBlur(image, (0, 0), m.blur_px)
        if not self.scan.linear:
            image = cv2.remap(image, *self._display_maps, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                              borderValue=0)
        return image

    def _bake_sheets(self, structures: Structures) -> None:
        """Sheets that extend through the whole elevation range are fixed in the tissue texture (once
        per set of structures), so they cost nothing per frame; finite ones are drawn per frame."""
        old_structures, old = self._baked
        new = None
        g, lay = self.geometry, self.layout
        for sheet in structures.sheets:
            if sheet.half_extent_y < BAKED_SHEET_EXTENT:
                continue
            (xa, za), (xb, zb) = sheet.start, sheet.end
            n = max(2, int(math.hypot((xb - xa) / g.spacing_x, (zb - za) / g.spacing_z) * 2))
            t = np.linspace(0.0, 1.0, n)
            cols = np.floor((xa + t * (xb - xa) - lay.x0) / g.spacing_x).astype(int) % lay.cols
            rows = np.floor((za + t * (zb - za) - lay.z0) / g.spacing_z).astype(int)
            keep = (rows >= 0) & (rows < lay.rows)
            mask = np.zeros((lay.rows, lay.cols), np.float32)
            mask[rows[keep], cols[keep]] = 1.0
            sigma = max(0.6, 0.5 * sheet.thickness / g.spacing_z)
            mask = cv2.GaussianBlur(mask, (0, 0), sigmaX=0.8, sigmaY=sigma)
            mask /= max(float(mask.max()), 1e-6)
            factor = 1.0 + (_db(sheet.level_db) - 1.0) * mask
            new = factor if new is None else new * factor
        if old is not None or new is not None:
            change = (new if new is not None else 1.0) / (old if old is not None else 1.0)
            for texture in self.slab_power + self.slab_cross:
                texture *= change
            self._blend_key = None
        self._baked = (structures, new)

    def _tissue_at_elevation(self, y: float) -> np.ndarray:
        """Echo power texture of the tissue plane at elevation y (tissue frame): the two nearest slabs
        blended as |cos(a) Z_k + sin(a) Z_k+1|^2. Cached: it changes only when the elevation does."""
        slab = y / self.medium.elevation_correlation
        k = math.floor(slab)
        a = (slab - k) * math.pi / 2.0
        key = (k, round(a, 6))
        if key != self._blend_key:
            ca, cb = math.cos(a), math.sin(a)
            i, j = k % self.slab_count, (k + 1) % self.slab_count
            cv2.addWeighted(self.slab_power[i], ca * ca, self.slab_power[j], cb * cb, 0.0, dst=self._blended)
            cv2.scaleAdd(self.slab_cross[i], ca * cb, self._blended, dst=self._blended)
            self._blend_key = key
        return self._blended

    def scan_lateral_step(self, row: float) -> float:
        """Width of one beam-grid column at a grid row, m (linear: the pixel spacing)."""
        scan = self.scan
        if scan.linear:
            return scan.spacing_x
        return scan.angle_step * (scan.probe.radius_m + max(row, 0.0) * scan.range_step)

    def trace_texture(self, arc: np.ndarray) -> np.ndarray:
        """A retraction trace is dotted (gas and blood in the track): sparse bright spots along it."""
        return np.interp(arc, self._shaft_arc, self._trace_gain)

    def shaft_texture(self, arc: np.ndarray) -> np.ndarray:
        """Echo strength along the shaft (fixed to the needle): surface finish and coupling vary."""
        return np.interp(arc, self._shaft_arc, self._shaft_gain)

    def frame(self, scene: Scene, index: int = -1, source_id: str = "sim") -> Frame:
        return Frame(image=self.render(scene), t_acquired=scene.t, geometry=self.geometry,
                     probe_pose=scene.probe, source_id=source_id, index=index)


def cast_shadow(power: np.ndarray, row_gain: np.ndarray, centre_col: float, top_row: float, half_cols: float,
                curve_rows: float, attenuation_db: float, edge_db: float, weight: float = 1.0) -> None:
    """A body above (centre_col, top_row) of the beam grid: a bright curved upper surface and a shadow
    along the beams below it, with soft edges (diffraction). `weight` in [0, 1] scales both (elevation
    overlap with the beam)."""
    height, width = power.shape
    c0, c1 = int(max(0, centre_col - half_cols)), int(min(width, centre_col + half_cols + 1))
    if c1 <= c0 or half_cols <= 0 or weight <= 0:
        return
    cols = np.arange(c0, c1, dtype=np.float32) + 0.5
    x = (cols - centre_col) / half_cols                         # -1..1 across the body
    top = top_row + curve_rows * (x * x)                        # convex upper surface
    rows = np.arange(height, dtype=np.float32)[:, None] + 0.5
    edge_in = np.clip((1.0 - np.abs(x)) / 0.6, 0.0, 1.0)
    taper = edge_in * edge_in * (3.0 - 2.0 * edge_in)           # smooth penumbra
    below = np.clip((rows - top[None, :]) / 3.0, 0.0, 1.0)
    blocked = weight * (1.0 - 10.0 ** (-0.1 * attenuation_db))
    power[:, c0:c1] *= 1.0 - blocked * (taper[None, :] * below)
    edge = np.exp(-0.5 * ((rows - top[None, :]) / 1.2) ** 2) * (taper ** 2)[None, :]
    power[:, c0:c1] += (weight * _db(edge_db) * edge) * row_gain


def _psf_stamp(sigma_x: float, sigma_y: float) -> np.ndarray:
    """A point echo's power on the grid: the PSF squared (peak 1), out to 3.5 sigma."""
    hx, hy = int(math.ceil(3.5 * sigma_x)), int(math.ceil(3.5 * sigma_y))
    x = np.arange(-hx, hx + 1, dtype=np.float32)[None, :]
    y = np.arange(-hy, hy + 1, dtype=np.float32)[:, None]
    return np.exp(-0.5 * ((x / sigma_x) ** 2 + (y / sigma_y) ** 2)).astype(np.float32)


def _resample(points: np.ndarray, spacing: float) -> np.ndarray:
    """A polyline resampled at about `spacing` along its length."""
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(steps)])
    where = np.linspace(0.0, arc[-1], max(2, int(math.ceil(arc[-1] / spacing)) + 1))
    return np.stack([np.interp(where, arc, points[:, k]) for k in range(3)], axis=1)


class _PreparedStructures:
    """What the renderer keeps of one set of structures between frames: reflector positions and
    levels as arrays, the tracks resampled along their length with their echo texture."""

    def __init__(self, renderer: Renderer, structures: Structures):
        self.structures = structures
        self.reflector_positions = np.array([r.position for r in structures.reflectors], float).reshape(-1, 3)
        self.reflector_levels = np.array([_db(r.level_db) for r in structures.reflectors], float)
        self.tracks = []
        for track in structures.tracks:
            points = _resample(np.asarray(track.points, float), 2e-4)
            arc = _NeedleLayer._arc(points)
            texture = renderer.shaft_texture(arc) if track.kind == "needle" else renderer.trace_texture(arc)
            self.tracks.append((track, points, texture))


def smooth_columns(block: np.ndarray) -> np.ndarray:
    """[1/4, 1/2, 1/4] smoothing across columns with zero padding, same length as `block` even for a
    needle crossing fewer than 3 columns (np.convolve's 'same' returns max(n, 3) values there)."""
    return np.convolve(np.pad(block, 1), [0.25, 0.5, 0.25], mode="valid")


class _StructureLayer:
    """The tissue-fixed structures of one scene on the beam grid."""

    def __init__(self, renderer: Renderer, scene: Scene):
        self.r, self.s = renderer, scene.structures
        self.to_probe = np.asarray(scene.tissue_offset) - scene.probe.position
        self.half_width = scene.beam_half_width

    def _grid(self, p_tissue) -> tuple[np.ndarray, float, float]:
        p = np.asarray(p_tissue, float) + self.to_probe
        col, row = self.r.scan.probe_to_grid(p[0], p[2])
        return p, float(col), float(row)

    def apply_to_tissue(self, power: np.ndarray) -> None:
        """Cysts (darker discs, brighter below) and sheets (bright lines) change the echogenicity."""
        if self.s.empty:
            return
        height, width = power.shape
        scan = self.r.scan
        for cyst in self.s.cysts:
            p, col, row = self._grid(cyst.centre)
            if abs(p[1]) >= cyst.radius:
                continue
            a = math.sqrt(cyst.radius ** 2 - p[1] ** 2)
            ac, ar = a / self.r.scan_lateral_step(row), a / scan.range_step
            c0, c1 = int(max(0, col - ac - 2)), int(min(width, col + ac + 3))
            r0 = int(max(0, row - ar - 2))
            r1 = int(min(height, row + ar + 3 + 4 * ar))
            if c1 <= c0 or r1 <= r0:
                continue
            cc = (np.arange(c0, c1, dtype=np.float32) + 0.5 - col) / ac
            rr = (np.arange(r0, r1, dtype=np.float32) + 0.5 - row) / ar
            dist = np.sqrt(cc[None, :] ** 2 + rr[:, None] ** 2)
            inside = np.clip((1.0 - dist) * ar / 1.5 + 0.5, 0.0, 1.0)      # ~1.5 px soft edge
            below = np.clip(1.0 - np.abs(cc), 0.0, 1.0)[None, :] ** 0.5 * (rr[:, None] > 0) \
                * np.exp(-np.maximum(rr[:, None] - 1.0, 0.0) / 3.0) * (1.0 - inside)
            level_db = cyst.echo_db * inside + cyst.enhancement_db * below
            power[r0:r1, c0:c1] *= np.power(10.0, level_db / 10.0).astype(np.float32)
        for sheet in self.s.sheets:
            if sheet.half_extent_y >= BAKED_SHEET_EXTENT:
                continue                      # already in the tissue texture
            dy = abs(sheet.y_centre + self.to_probe[1])
            if dy > sheet.half_extent_y + self.half_width:
                continue
            fade = float(np.clip((sheet.half_extent_y + self.half_width - dy) / self.half_width, 0.0, 1.0))
            (xa, za), (xb, zb) = sheet.start, sheet.end
            length = math.hypot(xb - xa, zb - za)
            n = max(2, int(length / (0.5 * min(scan.spacing_x, scan.spacing_z))))
            t = np.linspace(0.0, 1.0, n)
            x = xa + t * (xb - xa) + self.to_probe[0]
            z = za + t * (zb - za) + self.to_probe[2]
            col, row = scan.probe_to_grid(x, z)
            inside = (col > -5) & (col < width + 5) & (row > -5) & (row < height + 5)
            if not inside.any():
                continue
            col, row = col[inside], row[inside]
            pad = int(math.ceil(sheet.thickness / scan.range_step * 2 + 4))
            c0, c1 = int(max(0, col.min() - pad)), int(min(width, col.max() + pad + 1))
            r0, r1 = int(max(0, row.min() - pad)), int(min(height, row.max() + pad + 1))
            if c1 <= c0 or r1 <= r0:
                continue
            mask = np.zeros((r1 - r0, c1 - c0), np.float32)
            cc = np.clip(np.floor(col).astype(int) - c0, 0, c1 - c0 - 1)
            rr = np.clip(np.floor(row).astype(int) - r0, 0, r1 - r0 - 1)
            mask[rr, cc] = 1.0
            sigma = max(0.6, 0.5 * sheet.thickness / scan.range_step)
            mask = cv2.GaussianBlur(mask, (0, 0), sigmaX=0.8, sigmaY=sigma)
            mask /= max(float(mask.max()), 1e-6)
            power[r0:r1, c0:c1] *= 1.0 + (fade * (_db(sheet.level_db) - 1.0)) * mask

    def add_reflectors(self, power: np.ndarray) -> None:
        """Bright point reflectors: PSF-shaped echoes weighted by the elevation beam profile."""
        prepared = self.r._prepared
        if not len(prepared.reflector_levels):
            return
        stamp = self.r._stamp
        hy, hx = stamp.shape[0] // 2, stamp.shape[1] // 2
        height, width = power.shape
        p = prepared.reflector_positions + self.to_probe
        cols, rows = self.r.scan.probe_to_grid(p[:, 0], p[:, 2])
        levels = prepared.reflector_levels * beam_profile(p[:, 1], self.half_width)
        for col, row, level, depth in zip(cols, rows, levels, p[:, 2]):
            if level < 1e-2 or depth < 0:
                continue
            c, r = int(math.floor(col)), int(math.floor(row))
            c0, c1, r0, r1 = c - hx, c + hx + 1, r - hy, r + hy + 1
            if c1 <= 0 or r1 <= 0 or c0 >= width or r0 >= height:
                continue
            sc0, sr0 = max(0, -c0), max(0, -r0)
            sc1, sr1 = stamp.shape[1] - max(0, c1 - width), stamp.shape[0] - max(0, r1 - height)
            power[max(0, r0):min(height, r1), max(0, c0):min(width, c1)] += level * stamp[sr0:sr1, sc0:sc1]

    def shadow(self, power: np.ndarray) -> None:
        """Shadowing bodies: bright upper surface and a shadow along the beams below."""
        for body in self.s.shadowers:
            p, col, row = self._grid(body.centre)
            overlap = (body.half_thickness + self.half_width - abs(p[1])) / self.half_width
            weight = float(np.clip(overlap, 0.0, 1.0))
            if weight <= 0:
                continue
            half_cols = body.half_width / self.r.scan_lateral_step(row)
            half_rows = 0.5 * body.half_width / self.r.scan.range_step
            cast_shadow(power, self.r._row_gain, col, row - half_rows, half_cols, half_rows,
                        body.attenuation_db, body.edge_db, weight)


class _NeedleLayer:
    """The needle's echoes in one image, computed in a region of interest around the shaft."""

    pad = 6

    def __init__(self, renderer: Renderer, scene: Scene):
        self.r, self.scene = renderer, scene
        m, scan = renderer.medium, renderer.scan
        self.height, self.width = renderer.grid_shape
        # room for the PSF's tails: a needle echo 40 dB above the speckle still shows 4 sigma out
        self.pad = int(math.ceil(4.5 * max(m.speckle_sigma_lateral_px, m.speckle_sigma_axial_px))) + 3
        probe = scene.probe.position
        pts = np.asarray(scene.shaft) - probe
        weight, in_beam = self._shaft_weights(pts, scene.direction, _db(m.shaft_db), m.specular_width_deg,
                                              m.specular_floor, renderer.shaft_texture(self._arc(pts)))
        # tissue-fixed second needles and retraction traces join the shaft's points (a trace is a
        # weak, diffuse, dotted echo and casts no shadow)
        casts = [np.ones(len(pts), bool)]
        to_probe = np.asarray(scene.tissue_offset) - probe
        for track, tissue_points, texture in renderer._prepared.tracks:
            points = tissue_points + to_probe
            if track.kind == "needle":
                w, b = self._shaft_weights(points, points[-1] - points[0], _db(track.level_db), m.specular_width_deg,
                                           m.specular_floor, texture)
            else:
                w, b = self._shaft_weights(points, points[-1] - points[0], _db(track.level_db), 90.0, 0.3, texture)
            pts = np.concatenate([pts, points])
            weight, in_beam = np.concatenate([weight, w]), np.concatenate([in_beam, b])
            casts.append(np.full(len(points), track.kind == "needle"))
        casts = np.concatenate(casts)
        u, v = scan.probe_to_grid(pts[:, 0], pts[:, 2])
        tip = np.asarray(scene.tip) - probe
        self.tip_uv = tuple(float(c) for c in scan.probe_to_grid(tip[0], tip[2]))
        self.tip_level = _db(m.tip_db) * float(beam_profile(tip[1], scene.beam_half_width))
        keep = (weight > 1e-3) & (u > -self.pad) & (u < self.width + self.pad) & (v > -self.pad) & (v < self.height + self.pad)
        self.u, self.v, self.weight, self.in_beam = u[keep], v[keep], weight[keep], in_beam[keep]
        self.casts = casts[keep]
        tip_visible = self.tip_level > 1e-3 and -self.pad < self.tip_uv[0] < self.width + self.pad \
            and -self.pad < self.tip_uv[1] < self.height + self.pad
        self.tip_visible = tip_visible
        self.empty = len(self.u) == 0 and not tip_visible
        # an out-of-plane needle meets the thin beam over a short stretch only
        self.cross_section = abs(float(np.asarray(scene.direction)[1])) > 0.5
        od_px = scene.needle_od / scan.range_step
        self.wall_px = max(2, int(round(od_px)))
        if not self.empty:
            us = np.append(self.u, self.tip_uv[0]) if tip_visible else self.u
            vs = np.append(self.v, self.tip_uv[1]) if tip_visible else self.v
            ring = self.wall_px * m.reverb_count + 30  # room for reverberations and comet tail
            self.c0 = int(max(0, math.floor(us.min()) - self.pad))
            self.c1 = int(min(self.width, math.ceil(us.max()) + self.pad + 1))
            self.r0 = int(max(0, math.floor(vs.min()) - self.pad))
            self.r1 = int(min(self.height, math.ceil(vs.max()) + self.pad + ring))
            if self.c1 <= self.c0 or self.r1 <= self.r0:
                self.empty = True

    def _shaft_weights(self, pts: np.ndarray, direction, level: float, width_deg: float, floor: float,
                       texture: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Echo weight of shaft points (P) and their elevation beam factor: specular, so it falls with
        the angle between the shaft and the plane normal to the beam through each point."""
        scan = self.r.scan
        in_beam = beam_profile(pts[:, 1], self.scene.beam_half_width)
        tangent = np.gradient(pts, axis=0) if len(pts) > 1 else np.array([direction], float)
        tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
        beam = scan.beam_direction(pts[:, 0], pts[:, 2])
        facing = np.abs(tangent[:, 0] * beam[:, 0] + tangent[:, 2] * beam[:, 1])
        incline = np.degrees(np.arcsin(np.clip(facing, 0.0, 1.0)))
        specular = floor + (1.0 - floor) * np.exp(-(incline / width_deg) ** 2)
        weight = level * specular * in_beam * texture
        weight[pts[:, 2] < 0] = 0.0  # above the tissue surface nothing echoes
        return weight, in_beam

    @staticmethod
    def _arc(points: np.ndarray) -> np.ndarray:
        steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
        return np.concatenate([[0.0], np.cumsum(steps)])

    def _layer(self) -> np.ndarray:
        m = self.r.medium
        h, w = self.r1 - self.r0, self.c1 - self.c0
        splat = np.zeros((h, w), np.float32)
        cols = np.clip(np.floor(self.u).astype(int) - self.c0, 0, w - 1)
        rows = np.clip(np.floor(self.v).astype(int) - self.r0, 0, h - 1)
        np.maximum.at(splat, (rows, cols), self.weight.astype(np.float32))
        # the comet tail rings down below the tip (and below a cross-sectioned shaft, which is
        # where an out-of-plane needle meets the beam); the in-plane shaft shows discrete
        # reverberations at the wall spacing instead
        comet = np.zeros_like(splat)
        if self.tip_visible:
            # the bevel's echo: a small flat-topped blob centred on the tip to sub-pixel accuracy
            cu, cv = self.tip_uv[0] - 0.5 - self.c0, self.tip_uv[1] - 0.5 - self.r0   # pixel-index coordinates
            u0, u1 = max(0, int(math.floor(cu)) - 3), min(w, int(math.floor(cu)) + 5)
            v0, v1 = max(0, int(math.floor(cv)) - 2), min(h, int(math.floor(cv)) + 4)
            if u1 > u0 and v1 > v0:
                du = (np.arange(u0, u1, dtype=np.float32) - cu)[None, :] / 2.0
                dv = (np.arange(v0, v1, dtype=np.float32) - cv)[:, None] / 1.2
                blob = np.clip(1.6 - (du * du + dv * dv), 0.0, 1.0)
                comet[v0:v1, u0:u1] = np.maximum(comet[v0:v1, u0:u1], float(self.tip_level) * blob)
        if self.cross_section:
            comet += splat
        splat = np.maximum(splat, comet)
        # (on the comet's own bounding rows and columns: it is usually just the tip)
        rows_lit, cols_lit = np.flatnonzero(comet.any(axis=1)), np.flatnonzero(comet.any(axis=0))
        if len(rows_lit):
            r0, c0, c1 = rows_lit[0], cols_lit[0], cols_lit[-1] + 1
            source, target = comet[r0:, c0:c1], splat[r0:, c0:c1]
            level = _db(m.comet_db)
            for shift in range(1, min(h, 20)):
                level *= m.comet_decay
                if shift < len(source):
                    target[shift:] += level * source[:-shift]
        source = splat.copy()
        for copy in range(1, m.reverb_count + 1):
            shift = copy * self.wall_px
            if shift >= h:
                break
            splat[shift:] += (m.reverb_decay ** copy) * source[:-shift]
        # a specular echo is as short as the transmitted pulse: sharper axially than the speckle grain
        sigma_x, sigma_y = m.speckle_sigma_lateral_px, 0.6 * m.speckle_sigma_axial_px
        return cv2.GaussianBlur(splat, (0, 0), sigmaX=sigma_x, sigmaY=sigma_y) \
            * float(2.0 * math.pi * sigma_x * sigma_y) ** 0.5

    def add_to(self, power: np.ndarray) -> None:
        """Add the needle's echoes; they carry the local speckle's graininess (interference with
        the surrounding scatterers), so the shaft looks broken up rather than drawn."""
        if self.empty:
            return
        region = power[self.r0:self.r1, self.c0:self.c1]
        grain = np.sqrt(np.clip(region, 0.05, 6.0)) * 0.6 + 0.4
        region += self._layer() * grain

    def shadow(self, power: np.ndarray) -> None:
        """The needle blocks part of the beam: tissue below it (same column) is darker."""
        strength = self.r.medium.shadow_strength
        if self.empty or strength <= 0 or not self.casts.any():
            return
        ncols = self.c1 - self.c0
        u, v, in_beam = self.u[self.casts], self.v[self.casts], self.in_beam[self.casts]
        cols = np.clip(np.floor(u).astype(int) - self.c0, 0, ncols - 1)
        start = np.full(ncols, self.height, dtype=np.float64)
        block = np.zeros(ncols)
        np.minimum.at(start, cols, v + self.wall_px)
        np.maximum.at(block, cols, strength * in_beam)
        block = smooth_columns(block)
        if not block.any():
            return
        rows = np.arange(self.r0, self.height, dtype=np.float32)[:, None]
        ramp = np.clip((rows - start[None, :].astype(np.float32)) / 3.0, 0.0, 1.0)
        power[self.r0:, self.c0:self.c1] *= 1.0 - ramp * block[None, :].astype(np.float32)

    def occlude(self, power: np.ndarray) -> None:
        """A superficial occluder (air pocket / calcification) above the tip: a bright curved upper
        edge and a shadow below it that hides the tip, with soft edges (diffraction)."""
        r = self.r
        u_tip, v_tip = self.tip_uv
        half = r._occluder_half_width / r.scan_lateral_step(v_tip)
        cast_shadow(power, r._row_gain, u_tip, v_tip * r._occluder_depth, half, 0.35 * half,
                    r.medium.occluder_db, 16.0)
