"""The two-way (transmit-receive) pulse: a Gaussian-modulated sinusoid p(t) = exp(-t^2 / 2 s^2) cos(2 pi fc t).

Its spectrum is a Gaussian about fc; `fractional_bandwidth` is the -6 dB full width of the spectrum
amplitude over fc. The envelope is centred on t = 0, so an echo's envelope peak sits exactly at the
echo's delay and a point images where it is.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

SOUND_SPEED = 1540.0  # m/s, soft tissue
_FWHM_PER_SIGMA = 2.0 * math.sqrt(2.0 * math.log(2.0))  # 2.3548


@dataclass(frozen=True)
class GaussianPulse:
    centre_frequency: float          # Hz
    fractional_bandwidth: float      # -6 dB spectrum width / fc (two-way)

    def __post_init__(self):
        if not (self.centre_frequency > 0 and 0 < self.fractional_bandwidth < 2):
            raise ValueError("pulse: centre frequency must be > 0 and fractional bandwidth in (0, 2)")

    @property
    def sigma_f(self) -> float:
        """Standard deviation of the spectrum amplitude, Hz."""
        return self.fractional_bandwidth * self.centre_frequency / _FWHM_PER_SIGMA

    @property
    def sigma_t(self) -> float:
        """Standard deviation of the envelope in time, s (Fourier pair of sigma_f)."""
        return 1.0 / (2.0 * math.pi * self.sigma_f)

    def wavelength(self, c: float = SOUND_SPEED) -> float:
        return c / self.centre_frequency

    def axial_fwhm(self, c: float = SOUND_SPEED) -> float:
        """-6 dB (half-amplitude) width of a point's envelope along depth, m: FWHM_t * c / 2."""
        return _FWHM_PER_SIGMA * self.sigma_t * c / 2.0

    def spectrum(self, f: np.ndarray) -> np.ndarray:
        """Amplitude spectrum at positive frequencies f (the analytic signal's band), peak 1."""
        return np.exp(-0.5 * ((np.asarray(f, float) - self.centre_frequency) / self.sigma_f) ** 2)

    def band(self, sigmas: float = 3.5) -> tuple[float, float]:
        """Frequencies outside which the spectrum is negligible (< exp(-sigmas^2 / 2))."""
        return (max(0.0, self.centre_frequency - sigmas * self.sigma_f), self.centre_frequency + sigmas * self.sigma_f)

    def waveform(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, float)
        return np.exp(-0.5 * (t / self.sigma_t) ** 2) * np.cos(2.0 * math.pi * self.centre_frequency * t)
