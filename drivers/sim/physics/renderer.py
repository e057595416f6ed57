"""`PhysicsRenderer`: B-mode images of a world scene formed from first principles (evaluation only).

Per frame: the tissue's scatterers near the imaging plane (weighted by the elevation beam profile),
the scene's structures and the needle become point scatterers in the probe frame; shadows and
attenuation scale them; for every transmit their echoes are synthesised on every element, the
channels are delay-and-sum beamformed on the beam grid and summed coherently; the envelope is
normalised by the calibrated speckle level (an ideal TGC plus the medium's TGC and gain), channel
noise comes through the same path, and the result is log-compressed and scan-converted.

The interface mirrors the fast renderer (render.Renderer): `for_world`, `render(scene) -> uint8 HxW`,
`frame(scene, index, source_id)`, the same display mapping (scan.ScanGeometry), so the ground truth
the world computes holds for these images too.
"""
from __future__ import annotations

import math

import numpy as np

from needle.drivers.sim.media import MediumParams, preset
from needle.drivers.sim.physics.arrays import ScannerParams, TransducerArray
from needle.drivers.sim.physics.beamform import Beamformer, BeamGrid
from needle.drivers.sim.physics.calibration import (Levels, analytic_widths, measure_noise_response,
                                                    measure_point_response)
from needle.drivers.sim.physics.rf import RFSynthesizer
from needle.drivers.sim.physics.scan_convert import ScanConverter
from needle.drivers.sim.physics.scatterers import (ELEVATION_CUT, NeedleLook, Points, TissueLook, TissueScatterers,
                                                   elevation_amplitude, needle_points, polyline_at)
from needle.drivers.sim.physics.shadows import BeamShadows
from needle.drivers.sim.scan import ScanGeometry
from needle.drivers.sim.world import Scene, beam_profile
from needle.types import Frame
from needle.geometry import ImageGeometry

_ELEVATION_POWER_INTEGRAL = math.sqrt(math.pi / (4.0 * math.log(10.0)))  # int beam_profile dy / half-width
_MARGIN = 3e-3          # m of scatterers kept beyond the beam grid (their PSF tails reach in)
_EDGE_DB = 16.0         # occluder's bright upper surface
# scatterers per resolution cell (axial x lateral -6 dB widths x effective slice thickness) at the
# medium's scatterer_density of 1: phantom (0.5) 5, tissue (0.25) 2.5, sparse enough to leave the
# tissue's speckle somewhat granular, dense enough for the phantom's to be fully developed
_SCATTERERS_PER_CELL = 10.0


class PhysicsRenderer:
    """Renders 8-bit B-mode images of one medium with a linear or convex array."""

    name = "physics"

    def __init__(self, scan: ScanGeometry, medium: MediumParams, seed: int = 0, beam_half_width: float = 1.5e-3,
                 scanner: ScannerParams | None = None, scatterers_per_cell: float | None = None,
                 geometry: ImageGeometry | None = None, oversample: float = 1.0):
        self.scan, self.medium, self.seed = scan, medium, int(seed)
        self.geometry = geometry or ImageGeometry(scan.width_px, scan.height_px, scan.spacing_x, scan.spacing_z)
        self.array = array = TransducerArray.for_scan(scan, scanner)
        self.grid = grid = self._beam_grid(array, scan.range_max, oversample)
        x, z = grid.points()
        max_time = max(float(t.delay(x, z).max()) for t in array.transmits) \
            + (grid.ranges[-1] + _MARGIN) / array.cos_acceptance / array.c + 6.0 * array.pulse.sigma_t
        self.synth = RFSynthesizer(array, max_time)
        self.beamformer = Beamformer(grid)
        self.converter = ScanConverter(scan, grid)
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, 0xF1E1D]))
        self.response = measure_point_response(self.synth, grid)
        self.design_half_width = float(beam_half_width)
        # the medium's nominal density sets what "unit echogenicity" means (levels are relative to it);
        # `scatterers_per_cell` only changes how many scatterers there are (0: an anechoic medium)
        nominal = _SCATTERERS_PER_CELL * medium.scatterer_density
        per_cell = nominal if scatterers_per_cell is None else float(scatterers_per_cell)
        thickness = _ELEVATION_POWER_INTEGRAL * self.design_half_width
        cell = float(np.median(self.response.axial_fwhm) * np.median(self.response.lateral_fwhm)) * thickness
        self.density = per_cell / cell                                   # scatterers per m^3
        self.levels = Levels(self.response, nominal / cell * thickness, array.foot_and_range)
        m = medium
        ranges = grid.ranges
        depth_cm = ranges * 100.0
        speckle = self.levels.speckle_power(ranges)
        tgc_db = m.gain_db + m.tgc_compensation * m.attenuation_db_cm * depth_cm
        self._row_scale = (np.power(10.0, tgc_db / 10.0) / speckle)[:, None].astype(np.float64)
        noise_unit = measure_noise_response(self.synth, self.beamformer, rng)
        mid = len(ranges) // 2
        self._noise_sigma = math.sqrt(10.0 ** (m.noise_db / 10.0) * speckle[mid] / noise_unit[mid])
        z_deepest = float(np.max(z)) + _MARGIN
        self.tissue = TissueScatterers(TissueLook(m, rng, z_deepest), self.density, self.seed,
                                       tile=8e-3 if z_deepest < 0.08 else 16e-3)
        self.needle_look = NeedleLook.draw(m, rng)
        self._line_spacing = array.wavelength / 8.0
        self._occluder_half_width = float(rng.uniform(0.010, 0.018))  # m, as the fast renderer draws them
        self._occluder_depth = float(rng.uniform(0.2, 0.6))            # fraction of the tip's range
        self._box_p = (float(np.min(x)) - _MARGIN, float(np.max(x)) + _MARGIN, min(0.0, float(np.min(z))), z_deepest)

    @staticmethod
    def _beam_grid(array: TransducerArray, range_max: float, oversample: float = 1.0) -> BeamGrid:
        """Samples every half axial width; lines every half lateral width (the analytic -6 dB widths)
        at the range where that is tightest; `oversample` times denser (for measuring the speckle,
        not needed for display)."""
        if not oversample >= 1.0:
            raise ValueError(f"oversample {oversample}: must be >= 1")
        r = np.linspace(max(0.1 * range_max, 3e-3), range_max, 64)
        axial, lateral = analytic_widths(array, r)
        range_step = axial / 2.0 / oversample
        ranges = np.arange(0.0, range_max + 2.0 * range_step, range_step)
        if array.linear:
            step = float(np.min(lateral)) / 2.0 / oversample
        else:
            step = array.radius * float(np.min(lateral / (2.0 * (array.radius + r)))) / oversample
        count = int(math.ceil(2.0 * array.half_span / step)) + 1
        feet = np.linspace(-array.half_span, array.half_span, count)
        return BeamGrid(array, feet, ranges)

    @classmethod
    def for_world(cls, world, seed: int | None = None, medium: MediumParams | None = None, imaging=None,
                  scanner: ScannerParams | None = None, **options) -> "PhysicsRenderer":
        """A renderer for a world's display geometry, probe and beam width. `imaging` (a drawn
        Imaging record) sets the display levels (gain, TGC, noise, dynamic range, needle levels);
        the PSF and the specular behaviour come from the physics, not from it."""
        medium = medium or preset(world.config.medium)
        if imaging is not None:
            medium = medium.model_copy(update=imaging.medium_update())
        scan = getattr(world, "scan", None) or world.config.image.scan()
        return cls(scan, medium, world.seed if seed is None else seed, beam_half_width=world.config.beam_half_width,
                   scanner=scanner, geometry=world.geometry, **options)

    # ----------------------------------------------------------------------------------- scatterers

    def scatterers(self, scene: Scene) -> Points:
        """Every point scatterer of the scene in P, amplitudes with elevation, shadows and attenuation."""
        offset = np.asarray(scene.tissue_offset, float)
        probe = scene.probe.position
        to_probe = offset - probe                                     # p_P = p_T + to_probe
        half_width = scene.beam_half_width
        x0, x1, z0, z1 = self._box_p
        lo = np.array([x0, -ELEVATION_CUT * half_width, z0]) - to_probe
        hi = np.array([x1, ELEVATION_CUT * half_width, z1]) - to_probe
        tx, ty, tz, ta = self.tissue.in_box(lo, hi, scene.structures)
        x, y, z = tx + to_probe[0], ty + to_probe[1], tz + to_probe[2]
        keep = (np.abs(y) <= ELEVATION_CUT * half_width) & (x >= x0) & (x <= x1) & (z >= z0) & (z <= z1)
        x, y, z, ta = x[keep], y[keep], z[keep], ta[keep]
        if not self.array.linear:      # only what the fan sees (the box also holds its upper corners)
            foot, rng = self.array.foot_and_range(x, z)
            keep = (np.abs(foot) <= self.array.half_span + _MARGIN) & (rng >= -_MARGIN) \
                & (rng <= self.grid.ranges[-1] + _MARGIN)
            x, y, z, ta = x[keep], y[keep], z[keep], ta[keep]
        tissue = Points(x, z, ta * elevation_amplitude(y, half_width), y)
        shadows = BeamShadows(self.grid.feet[0] - _MARGIN, self.grid.feet[-1] + _MARGIN,
                              (self.grid.feet[1] - self.grid.feet[0]) / 4.0)
        parts = [tissue, self._structure_points(scene, to_probe, shadows), self._needle(scene, shadows)]
        if scene.occluded:
            self._occluder(scene, shadows, parts)
        points = Points.concat(parts)
        foot, rng = self.array.foot_and_range(points.x, points.z)
        loss_db = shadows.loss_db(foot, rng, points.y) + self.medium.attenuation_db_cm * np.maximum(rng, 0.0) * 100.0
        return points.scaled(np.power(10.0, -loss_db / 20.0))

    def _in_beam_weight(self, dy: float, half_extent: float, half_width: float) -> float:
        return float(elevation_amplitude(max(0.0, abs(dy) - half_extent), half_width))

    def _structure_points(self, scene: Scene, to_probe: np.ndarray, shadows: BeamShadows) -> Points:
        st, hw, levels = scene.structures, scene.beam_half_width, self.levels
        parts = []
        for reflector in st.reflectors:
            p = np.asarray(reflector.position) + to_probe
            w = float(elevation_amplitude(p[1], hw))
            if w > 1e-3:
                x, z = np.array([p[0]]), np.array([p[2]])
                parts.append(Points(x, z, levels.point_amplitude(reflector.level_db, x, z) * w, np.array([p[1]])))
        for cyst in st.cysts:
            c = np.asarray(cyst.centre) + to_probe
            if abs(c[1]) < cyst.radius and cyst.enhancement_db > 0:
                radius = math.sqrt(cyst.radius ** 2 - c[1] ** 2)
                foot, rng = self.array.foot_and_range(c[0], c[2])
                shadows.add(foot, rng, self._foot_half(radius, rng), -cyst.enhancement_db)
        for body in st.shadowers:
            c = np.asarray(body.centre) + to_probe
            w = self._in_beam_weight(c[1], body.half_thickness, hw)
            if w > 1e-3:
                parts.append(self._cap(c[0], c[2], body.half_width, body.edge_db, w, c[1]))
            foot, rng = self.array.foot_and_range(c[0], c[2])
            shadows.add(foot, rng, self._foot_half(body.half_width, rng), body.attenuation_db,
                        elevation=(float(c[1]), body.half_thickness))
        for index, track in enumerate(st.tracks):
            points = np.asarray(track.points, float) + to_probe
            if track.kind == "needle":
                look = NeedleLook(track.level_db, 0.0, self.needle_look.diffuse_db, self.needle_look.reverb_count,
                                  self.needle_look.reverb_decay, self.needle_look.diffuse_arc,
                                  self.needle_look.diffuse_amplitude)
                parts.append(needle_points(points, None, track.od, hw, look, levels, self.array_beam_direction,
                                           self._line_spacing))
                self._needle_shadow(points, track.od, hw, shadows)
            else:
                parts.append(self._trace(points, track.level_db, hw, index))
        return Points.concat(parts)

    def _foot_half(self, half_width: float, rng) -> float:
        """A lateral half-width at a range, in array coordinates (convex: the beams fan out)."""
        if self.array.linear:
            return half_width
        return half_width * self.array.radius / (self.array.radius + float(rng))

    def array_beam_direction(self, x, z):
        foot, _ = self.array.foot_and_range(x, z)
        return self.array.beam_direction(foot)

    def _cap(self, cx: float, cz: float, half_width: float, level_db: float, weight: float, y: float) -> Points:
        """The bright, convex upper surface of a shadowing body: a coherent line (specular where it faces
        the probe)."""
        count = max(2, int(2.0 * half_width / self._line_spacing))
        t = np.linspace(-1.0, 1.0, count)
        x = cx + half_width * t
        z = cz - 0.35 * half_width * (1.0 - t * t)
        amp = self.levels.line_amplitude(level_db, x, z) * (2.0 * half_width / count) * weight
        return Points(x, z, amp, np.full(count, y))

    def _trace(self, points: np.ndarray, level_db: float, hw: float, index: int) -> Points:
        """A retraction trace: diffuse scatterers along the track (damaged, air-filled tissue)."""
        _, length = polyline_at(points, np.zeros(1))
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, 0x7ACE, index]))
        count = max(1, int(length * 4000.0))
        spots, _ = polyline_at(points, np.sort(rng.uniform(0.0, length, count)))
        spots[:, :2] += rng.normal(0.0, 0.15e-3, (count, 2))
        w = elevation_amplitude(spots[:, 1], hw)
        per_cell = max(1.0, count * self.levels.resolution_length / max(length, 1e-6))
        amp = self.levels.point_amplitude(level_db, spots[:, 0], spots[:, 2]) * w * rng.standard_normal(count)
        return Points(spots[:, 0], spots[:, 2], amp / math.sqrt(per_cell), spots[:, 1])

    def _needle_shadow(self, shaft_p: np.ndarray, od: float, hw: float, shadows: BeamShadows) -> None:
        strength = self.medium.shadow_strength
        if strength <= 0 or len(shaft_p) < 2:
            return
        blocked = np.clip(strength * beam_profile(shaft_p[:, 1], hw), 0.0, 0.999)
        foot, rng = self.array.foot_and_range(shaft_p[:, 0], shaft_p[:, 2])
        half = od / 2.0 if self.array.linear else od / 2.0 * self.array.radius / (self.array.radius + rng)
        shadows.add(foot, rng + od, half, -10.0 * np.log10(1.0 - blocked))

    def _needle(self, scene: Scene, shadows: BeamShadows) -> Points:
        shaft_w = np.asarray(scene.shaft, float)
        if len(shaft_w) < 2:
            return Points.empty()
        shaft_w = shaft_w[shaft_w[:, 2] >= 0.0]        # only the part inside the tissue echoes
        if len(shaft_w) < 2:
            return Points.empty()
        probe = scene.probe.position
        shaft_p, tip_p = shaft_w - probe, np.asarray(scene.tip, float) - probe
        self._needle_shadow(shaft_p, scene.needle_od, scene.beam_half_width, shadows)
        return needle_points(shaft_p, tip_p, scene.needle_od, scene.beam_half_width, self.needle_look, self.levels,
                             self.array_beam_direction, self._line_spacing)

    def _occluder(self, scene: Scene, shadows: BeamShadows, parts: list) -> None:
        """An occluding body (air pocket / calcification) above the tip while the scene says so."""
        tip = np.asarray(scene.tip, float) - scene.probe.position
        foot, rng = self.array.foot_and_range(tip[0], tip[2])
        top = float(rng) * self._occluder_depth
        cx, cz = self.array.beam_point(foot, top)
        parts.append(self._cap(float(cx), float(cz), self._occluder_half_width, _EDGE_DB, 1.0, 0.0))
        shadows.add(foot, top, self._foot_half(self._occluder_half_width, top), self.medium.occluder_db)

    # ------------------------------------------------------------------------------------- imaging

    def beamformed(self, scene: Scene) -> np.ndarray:
        """(ranges, lines) complex beamformed sum of all transmits (before envelope), for analysis."""
        points = self.scatterers(scene)
        rng = np.random.default_rng([self.seed, int(round(scene.t * 1e4)) & 0xFFFFFFFF])
        summed = None
        for transmit in self.array.transmits:
            amplitude = points.amplitude * self.array.insonified(points.x, points.z, transmit)
            impulses = self.synth.impulses(points.x, points.z, amplitude, transmit.delay(points.x, points.z))
            data = self.synth.to_baseband(impulses, noise_sigma=self._noise_sigma, rng=rng)
            summed = self.beamformer.accumulate(data, transmit, summed)
        return (summed[0] + 1j * summed[1]).T

    def power(self, scene: Scene) -> np.ndarray:
        """(ranges, lines) displayed power: 1 = mean unit-echogenicity speckle at 0 dB gain."""
        iq = self.beamformed(scene)
        return (iq.real ** 2 + iq.imag ** 2) * self._row_scale

    def render(self, scene: Scene) -> np.ndarray:
        """One H x W uint8 B-mode image of the scene."""
        m = self.medium
        power = self.converter.antialias(self.power(scene).astype(np.float32))
        grey = self.converter.log_compress(power, m.dynamic_range_db, m.tissue_grey)
        return self.converter.to_display(grey, getattr(m, "blur_px", 0.0))

    def frame(self, scene: Scene, index: int = -1, source_id: str = "sim-physics") -> Frame:
        return Frame(image=self.render(scene), t_acquired=scene.t, geometry=self.geometry,
                     probe_pose=scene.probe, source_id=source_id, index=index)

    def describe(self) -> dict:
        """The scanner as written to meta.json: array, pulse, grid and measured PSF."""
        a, r = self.array, self.response
        return {"renderer": "physics", "probe": a.kind, "elements": a.element_count, "pitch_mm": a.pitch * 1e3,
                "centre_frequency_mhz": a.params.centre_frequency / 1e6,
                "fractional_bandwidth": a.params.fractional_bandwidth,
                "receive_f_number": a.params.receive_f_number,
                "transmits_deg": list(a.params.transmit_angles_deg),
                "beam_grid": list(self.grid.shape),
                "psf_axial_fwhm_mm": float(np.median(r.axial_fwhm) * 1e3),
                "psf_lateral_fwhm_mm": [float(v * 1e3) for v in r.lateral_fwhm],
                "psf_ranges_mm": [float(v * 1e3) for v in r.ranges],
                "scatterers_per_m3": self.density}
