"""The tip's echo strength in one B-mode frame, measured around where the tracker put the tip.

The echo of a point falls with its distance from the imaging plane (the elevation beam profile), so
a series of these measurements taken at known probe elevations locates the tip in elevation
(control/elevation.py). Measured from the image alone: the brightest 3x3 mean in a small window
around the tracked tip, less the median grey of the surrounding patch (the local tissue level), in
grey levels. A window partly outside the image is clipped; nothing left to measure gives NaN.
"""
from __future__ import annotations

import math

import numpy as np

PEAK_HALF_WIDTH = 5        # px: the window searched for the tip's peak (tracker error of a few px)
BACKGROUND_HALF_WIDTH = 20  # px: the patch whose median is the local tissue level


def tip_echo(image: np.ndarray, u: float, v: float) -> float:
    """Echo contrast of the tip at pixel (u, v) (continuous coordinates, u along the width), grey levels."""
    if not (math.isfinite(u) and math.isfinite(v)):
        return math.nan
    h, w = image.shape[:2]
    col, row = int(math.floor(u)), int(math.floor(v))
    peak = _window(image, row, col, PEAK_HALF_WIDTH + 1)
    patch = _window(image, row, col, BACKGROUND_HALF_WIDTH)
    if peak.shape[0] < 3 or peak.shape[1] < 3 or patch.size == 0:
        return math.nan
    p = peak.astype(np.float32)
    # 3x3 mean by summed shifts (no extra dependency; the windows are tiny)
    mean3 = (p[:-2, :-2] + p[:-2, 1:-1] + p[:-2, 2:] + p[1:-1, :-2] + p[1:-1, 1:-1] + p[1:-1, 2:]
             + p[2:, :-2] + p[2:, 1:-1] + p[2:, 2:]) / 9.0
    return float(mean3.max() - np.median(patch))


def _window(image: np.ndarray, row: int, col: int, half: int) -> np.ndarray:
    h, w = image.shape[:2]
    r0, r1 = max(0, row - half), min(h, row + half + 1)
    c0, c1 = max(0, col - half), min(w, col + half + 1)
    if r1 <= r0 or c1 <= c0:
        return np.zeros((0, 0), image.dtype)
    return image[r0:r1, c0:c1]
