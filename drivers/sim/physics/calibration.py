"""System calibration: the beamformed response of a unit point scatterer along depth.

Measured once per renderer by running a column of isolated unit scatterers on the central beam
through the same synthesis and beamforming as a frame (all transmits, no attenuation). From it:
the mean power of unit-echogenicity speckle at each range (density x peak^2 x PSF area: the
normalisation an ideal TGC applies, so speckle shows at the medium's grey at every depth), and the
amplitudes that give a point or a line a level in dB over that speckle. The channel-noise response
is measured the same way on one frame of pure noise.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from needle.drivers.sim.physics.beamform import MAIN_LOBE_WIDTH, Beamformer, BeamGrid
from needle.drivers.sim.physics.rf import RFSynthesizer


@dataclass(frozen=True)
class PointResponse:
    ranges: np.ndarray       # m, calibration ranges
    peak: np.ndarray         # envelope peak of a unit point
    area: np.ndarray         # integral of |h|^2 / peak^2 over the image plane, m^2
    line_width: np.ndarray   # integral of |h| / peak along the lateral line through the peak, m
    lateral_fwhm: np.ndarray  # m (perpendicular to the beam)
    axial_fwhm: np.ndarray    # m

    def at(self, name: str, ranges) -> np.ndarray:
        values = getattr(self, name)
        return np.exp(np.interp(np.asarray(ranges, float), self.ranges, np.log(values)))


def fwhm(profile: np.ndarray, step: float) -> float:
    """-6 dB (half-amplitude) full width of a single-peaked envelope profile, linear interpolation."""
    p = np.asarray(profile, float)
    i = int(np.argmax(p))
    half = 0.5 * p[i]
    left = i
    while left > 0 and p[left - 1] >= half:
        left -= 1
    right = i
    while right < len(p) - 1 and p[right + 1] >= half:
        right += 1
    lo = left - (p[left] - half) / (p[left] - p[left - 1]) if left > 0 else float(left)
    hi = right + (p[right] - half) / (p[right] - p[right + 1]) if right < len(p) - 1 else float(right)
    return float((hi - lo) * step)


def _autocorrelation(block: np.ndarray) -> np.ndarray:
    """Linear (zero-padded) 2-D autocorrelation, per lag divided by the number of overlapping
    samples, centred at (rows, cols)."""
    rows, cols = block.shape
    shape = (2 * rows, 2 * cols)
    auto = np.fft.ifft2(np.abs(np.fft.fft2(block, shape)) ** 2)
    ones = np.real(np.fft.ifft2(np.abs(np.fft.fft2(np.ones(block.shape), shape)) ** 2))
    return np.fft.fftshift(auto / np.maximum(ones, 1.0))


def _widths_at_centre(surface: np.ndarray) -> tuple[float, float]:
    rows, cols = surface.shape[0] // 2, surface.shape[1] // 2
    return fwhm(surface[:, cols], 1.0), fwhm(surface[rows, :], 1.0)


def speckle_grain(power: np.ndarray) -> tuple[float, float]:
    """(axial, lateral) full width at half maximum of the intensity autocovariance of a (ranges,
    lines) power block, in grid samples."""
    return _widths_at_centre(np.real(_autocorrelation(power - power.mean())))


def psf_grain(field: np.ndarray) -> tuple[float, float]:
    """The speckle grain a point-spread function implies, in grid samples: for fully developed
    speckle the intensity autocovariance is |autocorrelation of the complex PSF|^2 (over the whole
    image plane: the plane-wave PSF is not separable in depth and width)."""
    rows, cols = field.shape
    auto = np.fft.ifft2(np.abs(np.fft.fft2(field, (2 * rows, 2 * cols))) ** 2)
    return _widths_at_centre(np.abs(np.fft.fftshift(auto)) ** 2)


def point_field(synth: RFSynthesizer, grid: BeamGrid, foot: float, rng: float, half_lines: int = 24,
                half_samples: int = 40) -> np.ndarray:
    """Complex beamformed field (ranges, lines) of a unit point on the beam grid's own sampling,
    centred on the point (all transmits summed)."""
    array = grid.array
    step_f, step_r = grid.feet[1] - grid.feet[0], grid.ranges[1] - grid.ranges[0]
    feet = foot + np.arange(-half_lines, half_lines + 1) * step_f
    ranges = rng + np.arange(-half_samples, half_samples + 1) * step_r
    x, z = array.beam_point(np.array([foot]), np.array([rng]))
    former = Beamformer(BeamGrid(array, feet, ranges))
    summed = None
    for transmit in array.transmits:
        data = synth.synthesise(x, z, np.ones(1), transmit.delay(x, z))
        summed = former.accumulate(data, transmit, summed)
    return (summed[0] + 1j * summed[1]).T


def measure_point_response(synth: RFSynthesizer, grid: BeamGrid, count: int = 10) -> PointResponse:
    array = grid.array
    r_max = float(grid.ranges[-1])
    ranges = np.linspace(max(3e-3, 0.04 * r_max), 0.95 * r_max, count)
    centre = 0.5 * (grid.feet[0] + grid.feet[-1])
    x, z = array.beam_point(np.full(count, centre), ranges)
    feet_step = grid.feet[1] - grid.feet[0]
    widest = float(np.max(array.wavelength * ranges / array.half_aperture(ranges)))
    scale = (array.radius + r_max) / array.radius if not array.linear else 1.0
    half_lines = int(math.ceil(6.0 * widest / scale / feet_step)) + 2
    fine_feet = centre + np.arange(-4 * half_lines, 4 * half_lines + 1) * feet_step / 4.0
    range_step = grid.ranges[1] - grid.ranges[0]
    fine_ranges = np.arange(0.0, r_max, range_step / 4.0)
    fine = BeamGrid(array, fine_feet, fine_ranges)
    former = Beamformer(fine)
    summed = None
    for transmit in array.transmits:
        data = synth.synthesise(x, z, np.ones(count), transmit.delay(x, z))
        summed = former.accumulate(data, transmit, summed)
    env = former.envelope(summed)                       # (K, L)
    dr, df = range_step / 4.0, feet_step / 4.0
    peak, area, line_width, lat, ax = (np.zeros(count) for _ in range(5))
    spacing = ranges[1] - ranges[0]
    for n, r in enumerate(ranges):
        rows = np.abs(fine_ranges - r) < spacing / 2.0
        window = env[rows]
        k, l = np.unravel_index(np.argmax(window), window.shape)
        lateral_scale = 1.0 if array.linear else (array.radius + r) / array.radius
        peak[n] = window[k, l]
        area[n] = float(np.sum((window / peak[n]) ** 2)) * dr * df * lateral_scale
        line_width[n] = float(np.sum(window[k] / peak[n])) * df * lateral_scale
        lat[n] = fwhm(window[k], df * lateral_scale)
        ax[n] = fwhm(window[:, l], dr)
    return PointResponse(ranges=ranges, peak=peak, area=area, line_width=line_width, lateral_fwhm=lat, axial_fwhm=ax)


def measure_noise_response(synth: RFSynthesizer, former: Beamformer, rng: np.random.Generator) -> np.ndarray:
    """Mean beamformed power per grid range of unit channel noise (all transmits), smoothed."""
    summed = None
    for transmit in synth.array.transmits:
        data = synth.to_baseband(np.zeros((synth.array.element_count, synth.fine_length), np.float32),
                                 noise_sigma=1.0, rng=rng)
        summed = former.accumulate(data, transmit, summed)
    power = (former.envelope(summed) ** 2).mean(axis=1)
    width = max(3, len(power) // 20)
    kernel = np.ones(width) / width
    padded = np.pad(power, width, mode="edge")
    return np.maximum(np.convolve(padded, kernel, mode="same")[width:-width], 1e-30)


def analytic_widths(array, ranges) -> tuple[float, np.ndarray]:
    """(axial, lateral at each range) -6 dB widths of a point, m, from first principles: the pulse
    envelope's FWHM times c/2, and the receive aperture's main lobe, 2.00 (Hann) or 1.21 (uniform)
    lambda z / D with D = 2 x half-aperture (unfocused transmit: the receive alone focuses laterally)."""
    r = np.asarray(ranges, float)
    lobe = MAIN_LOBE_WIDTH[array.params.receive_apodisation]
    return array.pulse.axial_fwhm(array.c), lobe * array.wavelength * r / (2.0 * array.half_aperture(r))


@dataclass(frozen=True)
class Levels:
    """dB levels over unit speckle -> scatterer amplitudes, and the speckle normalisation per range."""

    response: PointResponse
    density_2d: float         # elevation-weighted scatterers per m^2 in the image plane (E[a^2] = 1)
    foot_and_range: object    # TransducerArray.foot_and_range

    @property
    def resolution_length(self) -> float:
        return float(np.median(self.response.lateral_fwhm))

    def _range(self, x, z):
        return self.foot_and_range(x, z)[1]

    def speckle_power(self, ranges) -> np.ndarray:
        r = self.response
        return self.density_2d * r.at("peak", ranges) ** 2 * r.at("area", ranges)

    def point_amplitude(self, level_db: float, x, z) -> np.ndarray:
        """A point whose envelope peak shows `level_db` over the mean speckle at its range."""
        return np.sqrt(10.0 ** (level_db / 10.0) * self.density_2d * self.response.at("area", self._range(x, z)))

    def line_amplitude(self, level_db: float, x, z) -> np.ndarray:
        """Amplitude per metre of a coherent line that shows `level_db` at normal incidence."""
        rng = self._range(x, z)
        return self.point_amplitude(level_db, x, z) / self.response.at("line_width", rng)
