"""Per-element RF synthesis and the Hilbert transform to baseband IQ.

For one transmit, every point scatterer's echo reaches every element after its two-way delay
tau = t_tx(point) + |point - element| / c. The echo of one scatterer on one element is the pulse,
scaled by the scatterer's amplitude and the element's obliquity factor (cos of the arrival angle),
delayed by tau. The channel signal is the sum of these echoes. It is computed exactly as a linear
system: an impulse per (scatterer, element) pair is deposited on a fine time grid (16 samples per
period, linear interpolation between the two nearest samples, so delays are not rounded), and each
channel is then filtered by the pulse in the Fourier domain. The same Fourier step keeps only the
positive frequencies (the analytic signal, i.e. the Hilbert transform) and shifts them to baseband,
which leaves complex IQ channel data at 4 samples per period for the beamformer.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
import scipy.fft

from needle.drivers.sim.physics.arrays import TransducerArray

FINE_SAMPLES_PER_PERIOD = 16
IQ_SAMPLES_PER_PERIOD = 4
APERTURE_MARGIN = 1.5e-3   # m: 2.5 lateral widths (linear), one (convex); the Hann weights there are < 4 %


@dataclass(frozen=True)
class ChannelData:
    """Baseband IQ of every element: the analytic RF signal a(t0 + n / fs) = iq[e, n] exp(j 2 pi f_demod n / fs)."""

    iq: np.ndarray       # (elements, samples) complex64
    t0: float            # s
    fs: float            # Hz
    f_demod: float       # Hz


@numba.njit(parallel=True, fastmath=True, cache=True)
def _deposit(px, pz, amp, tau_tx, first, last, ex, ez, enx, enz, cos_acc, inv_c, fs, blocks, out):  # pragma: no cover
    """Points (sorted by range) x their element ranges [first, last]; element blocks run in parallel
    (each writes only its own traces), and consecutive points write to nearby samples of the same
    traces, which keeps the writes in cache."""
    n_el, n_s = out.shape
    cos2 = cos_acc * cos_acc
    per_block = (n_el + blocks - 1) // blocks
    for b in numba.prange(blocks):
        e_begin = b * per_block
        e_end = min(n_el, e_begin + per_block)
        for i in range(px.shape[0]):
            lo = max(first[i], e_begin)
            hi = min(last[i] + 1, e_end)
            x, z, a, t = px[i], pz[i], amp[i], tau_tx[i]
            for e in range(lo, hi):
                dx = x - ex[e]
                dz = z - ez[e]
                along = dx * enx[e] + dz * enz[e]
                if along <= 0.0:
                    continue
                d2 = dx * dx + dz * dz
                if along * along < cos2 * d2:
                    continue                  # beyond the element's acceptance angle
                inv_d = 1.0 / math.sqrt(d2)
                s = (t + d2 * inv_d * inv_c) * fs
                k = int(s)
                if k < 0 or k + 1 >= n_s:
                    continue
                f = s - k
                w = a * along * inv_d         # obliquity: cos of the arrival angle
                out[e, k] += w * (1.0 - f)
                out[e, k + 1] += w * f


class RFSynthesizer:
    """Channel data of one array for echoes arriving up to `max_time` after the first element fires."""

    def __init__(self, array: TransducerArray, max_time: float, aperture_margin: float = APERTURE_MARGIN):
        self.array = array
        self.aperture_margin = float(aperture_margin)
        fc = array.params.centre_frequency
        self.fs_fine = FINE_SAMPLES_PER_PERIOD * fc
        decimation = FINE_SAMPLES_PER_PERIOD // IQ_SAMPLES_PER_PERIOD
        self.iq_length = scipy.fft.next_fast_len(int(math.ceil(max_time * self.fs_fine / decimation)) + 8)
        self.fine_length = self.iq_length * decimation
        self.fs_iq = self.fs_fine / decimation
        df = self.fs_fine / self.fine_length
        fc_bin = int(round(fc / df))
        self.f_demod = fc_bin * df
        f_lo, f_hi = array.pulse.band(3.5)
        bins = np.arange(max(1, int(math.floor(f_lo / df))), int(math.ceil(f_hi / df)) + 1)
        if bins[-1] - bins[0] >= self.iq_length:
            raise ValueError("pulse band wider than the IQ sample rate allows")
        self._bins = bins
        self._targets = (bins - fc_bin) % self.iq_length
        # analytic signal: twice the positive-frequency part; pulse filter; scale to baseband samples
        self._weights = (2.0 * array.pulse.spectrum(bins * df) * (self.iq_length / self.fine_length)).astype(np.complex64)
        ex, ez, nx, nz = array.elements
        self._elements = tuple(np.ascontiguousarray(v, dtype=np.float32)
                               for v in (ex, ez, nx, nz, array.element_coordinate))

    def impulses(self, x: np.ndarray, z: np.ndarray, amplitude: np.ndarray, tau_tx: np.ndarray) -> np.ndarray:
        """(elements, fine samples) float32: the un-filtered echo impulses of the points on every element.

        A (point, element) pair is synthesised when the element lies within the receive aperture of
        pixels up to `aperture_margin` from the point (the beamformer never sums it for pixels
        nearer the point) and within the element's acceptance angle; what is left out would only
        reach pixels further away, below the far sidelobes."""
        out = np.zeros((self.array.element_count, self.fine_length), np.float32)
        if len(x):
            array = self.array
            foot, rng = array.foot_and_range(x, z)
            reach = array.half_aperture(rng) + self.aperture_margin
            order = np.argsort(rng)           # nearby delays in turn: the trace writes stay in cache
            index = (np.stack([foot - reach, foot + reach]) + array.half_span) / array.pitch - 0.5
            first = np.clip(np.ceil(index[0]), 0, array.element_count).astype(np.int32)[order]
            last = np.clip(np.floor(index[1]), -1, array.element_count - 1).astype(np.int32)[order]
            f32 = [np.ascontiguousarray(np.asarray(v)[order], np.float32) for v in (x, z, amplitude, tau_tx)]
            ex, ez, nx, nz, _ = self._elements
            _deposit(*f32, first, last, ex, ez, nx, nz, np.float32(array.cos_acceptance), np.float32(1.0 / array.c),
                     np.float32(self.fs_fine), max(1, numba.get_num_threads()), out)
        return out

    def to_baseband(self, impulses: np.ndarray, noise_sigma: float = 0.0,
                    rng: np.random.Generator | None = None) -> ChannelData:
        """Pulse filter + Hilbert transform + demodulation, all as one selection of Fourier bins.
        `noise_sigma` adds electronic noise, white before the transducer's band-pass (so it is
        shaped by the same spectrum as the echoes)."""
        spectrum = scipy.fft.rfft(impulses, axis=1, workers=numba.get_num_threads())
        band = np.zeros((impulses.shape[0], self.iq_length), np.complex64)
        selected = spectrum[:, self._bins]
        if noise_sigma > 0:
            shape = selected.shape
            scale = noise_sigma * math.sqrt(self.fine_length / 2.0)
            selected = selected + (scale * (rng.standard_normal(shape, np.float32)
                                            + 1j * rng.standard_normal(shape, np.float32))).astype(np.complex64)
        band[:, self._targets] = selected * self._weights
        iq = scipy.fft.ifft(band, axis=1, overwrite_x=True, workers=numba.get_num_threads()).astype(np.complex64)
        return ChannelData(iq=iq, t0=0.0, fs=self.fs_iq, f_demod=self.f_demod)

    def synthesise(self, x, z, amplitude, tau_tx) -> ChannelData:
        return self.to_baseband(self.impulses(x, z, amplitude, tau_tx))
