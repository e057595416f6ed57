"""Delay-and-sum beamforming of baseband channel data on a beam grid, with dynamic receive focusing.

A pixel at range r on the beam with foot a is focused for every element e: the echo it would have
made arrives at tau = t_tx(pixel) + |pixel - e| / c; the channel's IQ is read there (linear
interpolation of the baseband, which is smooth), turned back to the analytic RF phase by
exp(j 2 pi f_demod (tau - t0)), weighted by a Hann (or uniform) apodisation over the receive aperture
|a_e - a| < half_aperture(r) (dynamic F-number, channel count, acceptance angle) and summed.
Transmits are summed coherently (compounding). The envelope is the magnitude of the sum.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numba
import numpy as np

from needle.drivers.sim.physics.arrays import TransducerArray, Transmit
from needle.drivers.sim.physics.rf import ChannelData

_LUT_SIZE = 4096
_PHASE_LUT = np.exp(2j * np.pi * np.arange(_LUT_SIZE) / _LUT_SIZE).astype(np.complex64)
_APODISATION = {"hann": (0.5 + 0.5 * np.cos(np.pi * np.arange(_LUT_SIZE + 1) / _LUT_SIZE)).astype(np.float32),
                 "rect": np.ones(_LUT_SIZE + 1, np.float32)}
# -6 dB main-lobe width of the aperture's far field, in lambda z / D (D = full aperture width)
MAIN_LOBE_WIDTH = {"hann": 2.00, "rect": 1.207}


@dataclass(frozen=True)
class BeamGrid:
    """Beams (lines) at array coordinates `feet`, sampled at `ranges` below the face."""

    array: TransducerArray
    feet: np.ndarray       # (L,) m
    ranges: np.ndarray     # (K,) m

    @property
    def shape(self) -> tuple[int, int]:
        """(ranges, lines), the layout of a beamformed image (rows: depth)."""
        return len(self.ranges), len(self.feet)

    @cached_property
    def half_aperture(self) -> np.ndarray:
        return self.array.half_aperture(self.ranges)

    @cached_property
    def line_geometry(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(origin x, origin z, direction x, direction z) of each line: pixel = origin + range * direction."""
        ox, oz = self.array.beam_point(self.feet, np.zeros_like(self.feet))
        dx, dz = self.array.beam_direction(self.feet)
        return tuple(np.ascontiguousarray(v, np.float64) for v in (ox, oz, dx, dz))

    def points(self) -> tuple[np.ndarray, np.ndarray]:
        """P (x, z) of every grid sample, (K, L)."""
        return self.array.beam_point(self.feet[None, :], self.ranges[:, None])

    def transmit_delays(self, transmit: Transmit) -> np.ndarray:
        """(L, K) arrival time of the transmit at every grid sample."""
        x, z = self.points()
        return np.ascontiguousarray(transmit.delay(x, z).T, np.float64)


@numba.njit(parallel=True, fastmath=True, cache=True)
def _das(ox, oz, dx, dz, ranges, half_ap, inv_half, tx_delay, ex, ez, ea, feet, iq_re, iq_im, t0, fs, f_demod, inv_c,
         phase_re, phase_im, apod, out_re, out_im):  # pragma: no cover - numba
    n_lines, n_r = tx_delay.shape
    n_el, n_s = iq_re.shape
    mask = phase_re.shape[0] - 1          # the phase table's size is a power of two
    scale = phase_re.shape[0] * f_demod
    apod_scale = apod.shape[0] - 1
    max_half = half_ap.max()
    for l in numba.prange(n_lines):
        for e in range(n_el):
            off = abs(ea[e] - feet[l])
            if off >= max_half:
                continue
            x0, z0 = ex[e], ez[e]
            # the half-aperture grows with range: start where it first takes this element in
            for k in range(np.searchsorted(half_ap, off, side="right"), n_r):
                w = apod[int(off * inv_half[k] * apod_scale)]
                px = ox[l] + ranges[k] * dx[l] - x0
                pz = oz[l] + ranges[k] * dz[l] - z0
                tau = tx_delay[l, k] + math.sqrt(px * px + pz * pz) * inv_c - t0
                s = tau * fs
                i = int(s)
                if i < 0 or i + 1 >= n_s:
                    continue
                f = s - i
                re = iq_re[e, i] + (iq_re[e, i + 1] - iq_re[e, i]) * f
                im = iq_im[e, i] + (iq_im[e, i + 1] - iq_im[e, i]) * f
                j = int(tau * scale) & mask
                cr, ci = phase_re[j], phase_im[j]
                out_re[l, k] += w * (re * cr - im * ci)
                out_im[l, k] += w * (re * ci + im * cr)


class Beamformer:
    def __init__(self, grid: BeamGrid):
        self.grid = grid
        array = grid.array
        ex, ez, _, _ = array.elements
        self._ex, self._ez = np.ascontiguousarray(ex, np.float64), np.ascontiguousarray(ez, np.float64)
        self._ea = np.ascontiguousarray(array.element_coordinate, np.float64)
        self._ranges = np.ascontiguousarray(grid.ranges, np.float64)
        # non-decreasing with range (the DAS kernel relies on it)
        self._half = np.ascontiguousarray(np.maximum.accumulate(grid.half_aperture), np.float64)
        self._inv_half = 1.0 / self._half
        self._tx = {t: grid.transmit_delays(t) for t in array.transmits}

    def accumulate(self, data: ChannelData, transmit: Transmit, out: np.ndarray | None = None) -> np.ndarray:
        """Add one transmit's focused sum into `out` ((L, K) complex128 as two float64 planes) and return it."""
        if out is None:
            out = np.zeros((2,) + self._tx[transmit].shape, np.float64)
        ox, oz, dx, dz = self.grid.line_geometry
        iq_re = np.ascontiguousarray(data.iq.real, np.float32)
        iq_im = np.ascontiguousarray(data.iq.imag, np.float32)
        _das(ox, oz, dx, dz, self._ranges, self._half, self._inv_half, self._tx[transmit], self._ex, self._ez, self._ea,
             np.ascontiguousarray(self.grid.feet, np.float64), iq_re, iq_im, data.t0, data.fs, data.f_demod,
             1.0 / self.grid.array.c, _PHASE_LUT.real.copy(), _PHASE_LUT.imag.copy(),
             _APODISATION[self.grid.array.params.receive_apodisation], out[0], out[1])
        return out

    @staticmethod
    def envelope(summed: np.ndarray) -> np.ndarray:
        """(K, L) envelope (magnitude of the analytic sum), rows: range."""
        return np.hypot(summed[0], summed[1]).T
