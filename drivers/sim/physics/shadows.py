"""Acoustic shadows and enhancement along the beams: what lies deeper than a body on the same beams
is attenuated by the body's two-way loss (the needle, calcifications, an occluder) or brightened
(behind a cyst, which attenuates less than tissue).

Bodies are binned on the array coordinate of the beams (the beam "foot"); a point is affected when
its beam passes through a body's lateral extent and it lies deeper than the body's start. This is the
rule the ground truth uses for tissue-fixed shadowers (structures.Structures.shadow_attenuation_db),
applied to every scatterer of a frame at once.
"""
from __future__ import annotations

import numpy as np


class BeamShadows:
    """Accumulates bodies, then gives the attenuation (dB, >0 darkens) at points."""

    def __init__(self, foot_lo: float, foot_hi: float, bin_width: float):
        self.lo, self.width = foot_lo, bin_width
        self.bins = int(np.ceil((foot_hi - foot_lo) / bin_width)) + 1
        self._bodies: list[tuple[np.ndarray, np.ndarray, tuple[float, float] | None]] = []

    def _bin(self, foot) -> np.ndarray:
        return np.clip(np.floor((np.asarray(foot, float) - self.lo) / self.width).astype(int), 0, self.bins - 1)

    def add(self, foot, start_range, half_foot, loss_db, elevation: tuple[float, float] | None = None) -> None:
        """One body made of caster points (arrays broadcast): beams within `half_foot` of `foot` are
        affected beyond `start_range` by `loss_db`; per bin the largest loss and the shallowest start
        count. `elevation` (centre, half-extent): only points within it are affected."""
        foot, start, half, loss = np.broadcast_arrays(*(np.atleast_1d(np.asarray(v, float))
                                                        for v in (foot, start_range, half_foot, loss_db)))
        keep = loss != 0
        if not keep.any():
            return
        first, last = self._bin(foot[keep] - half[keep]), self._bin(foot[keep] + half[keep])
        begin = np.full(self.bins, np.inf)
        level = np.zeros(self.bins)
        span = int((last - first).max()) + 1
        for offset in range(span):
            idx = np.minimum(first + offset, last)
            np.minimum.at(begin, idx, start[keep])
            np.maximum.at(level, idx, np.abs(loss[keep]))
        sign = 1.0 if loss[keep][0] > 0 else -1.0
        self._bodies.append((begin, sign * level, elevation))

    def loss_db(self, foot, rng, y) -> np.ndarray:
        total = np.zeros(np.shape(foot))
        if not self._bodies:
            return total
        idx = self._bin(foot)
        for begin, level, elevation in self._bodies:
            hit = rng > begin[idx]
            if elevation is not None:
                hit &= np.abs(np.asarray(y) - elevation[0]) <= elevation[1]
            total += np.where(hit, level[idx], 0.0)
        return total
