"""Image cues for finding a lost tip again: the valid-image mask, the needle's distal direction, the
distal end of the bright line, and wide-area candidates (template matching over the whole frame at
reduced scale, or along a caller's needle axis).

Everything works on a lightly smoothed copy of the frame and in units of the tip box (`scale` = the
box's side / 20 px, the box the simulator labels): the needle's bright line is sampled in a band
`RIDGE_HALF_WIDTH` wide and compared with the speckle `BACKGROUND_OFFSET` to either side.

The shaft-vs-tip cue: the tip is the distal END of the bright line. At a point on the shaft the line
continues on both sides; at the tip it continues only proximally. `endness` measures that asymmetry,
and `distal_end` walks along the line, distally, to where it stops.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from needle.types import NeedleAxis

REFERENCE_BOX_PX = 20.0        # the tip box the cue lengths below are written for
RIDGE_HALF_WIDTH = 1.5         # px at the reference box: the bright line's half width
BACKGROUND_OFFSET = 7.0        # px: speckle reference either side of the line
PROFILE_LENGTH = 24.0          # px: how far behind / ahead of a point the line is compared
WALK_STEP = 2.0                # px per step along the line
WALK_GAP = 8.0                 # px of missing line tolerated (speckle dropouts) before the line ends
WALK_MAX = 400.0               # px: the longest walk
LINE_CONTRAST = 12.0           # grey levels above the background that make a point "on the line"


def smooth(image: np.ndarray, scale: float) -> np.ndarray:
    """The frame as float32, smoothed at about the needle's width so speckle does not break the line."""
    return cv2.GaussianBlur(image.astype(np.float32), (0, 0), max(0.8, 1.2 * scale))


def smooth_window(image: np.ndarray, centre, radius: float, scale: float) -> tuple[np.ndarray, tuple[float, float]]:
    """`smooth` of the square window of half side `radius` around `centre` only (cheap enough for every
    few frames); -> (window, the centre in the window's continuous px)."""
    half = int(math.ceil(radius))
    size = 2 * half + 1
    window = cv2.getRectSubPix(image, (size, size), (float(centre[0]) - 0.5, float(centre[1]) - 0.5))
    return smooth(window, scale), (half + 0.5, half + 0.5)


def valid_image_mask(image: np.ndarray, black_level: int = 2, close_px: int = 15) -> np.ndarray:
    """Where the frame shows tissue: the non-black area, with the speckle's dark holes closed and the
    outline filled. A sector (convex probe) image is black outside its fan; a linear image is valid
    everywhere but for black borders. Bool H x W."""
    bright = (image > black_level).astype(np.uint8)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (close_px, close_px))
    closed = cv2.morphologyEx(bright, cv2.MORPH_CLOSE, kernel)
    contours, _ = cv2.findContours(closed, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    mask = np.zeros_like(closed)
    if contours:
        largest = max(contours, key=cv2.contourArea)
        cv2.drawContours(mask, [largest], -1, 1, thickness=cv2.FILLED)
    return mask.astype(bool)


def inside(mask: np.ndarray, point) -> bool:
    u, v = point
    if not (math.isfinite(u) and math.isfinite(v)):
        return False
    col, row = int(math.floor(u)), int(math.floor(v))
    return 0 <= row < mask.shape[0] and 0 <= col < mask.shape[1] and bool(mask[row, col])


def _sample(smoothed: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Bilinear samples at continuous (u, v) points (N, 2); outside the frame reads 0 (black)."""
    maps = (points[:, 0] - 0.5).astype(np.float32).reshape(1, -1), (points[:, 1] - 0.5).astype(np.float32).reshape(1, -1)
    return cv2.remap(smoothed, maps[0], maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0).ravel()


def line_contrast(smoothed: np.ndarray, points: np.ndarray, direction: np.ndarray, scale: float) -> np.ndarray:
    """Brightness of a thin band along `direction` at each point minus the speckle either side of it."""
    normal = np.array([-direction[1], direction[0]])
    half, offset = RIDGE_HALF_WIDTH * scale, BACKGROUND_OFFSET * scale
    ridge = np.mean([_sample(smoothed, points + t * normal) for t in (-half, 0.0, half)], axis=0)
    background = np.mean([_sample(smoothed, points + t * normal) for t in (-offset, offset)], axis=0)
    return ridge - background


def endness(smoothed: np.ndarray, point, direction: np.ndarray, scale: float) -> float:
    """Shaft-vs-tip cue in [0, 1]: 1 where the line is bright behind the point (proximal) and absent
    ahead of it (distal), 0 on speckle or mid-shaft (bright on both sides) or past the tip."""
    steps = np.arange(2.0, PROFILE_LENGTH * scale, WALK_STEP)
    base = np.asarray(point, dtype=np.float64)
    behind = line_contrast(smoothed, base - steps[:, None] * direction, direction, scale).mean()
    ahead = line_contrast(smoothed, base + steps[:, None] * direction, direction, scale).mean()
    if behind < LINE_CONTRAST:
        return 0.0
    return float(np.clip((behind - max(ahead, 0.0)) / behind, 0.0, 1.0))


def distal_end(smoothed: np.ndarray, point, direction: np.ndarray, scale: float, mask: np.ndarray,
               max_length: float = WALK_MAX) -> tuple[float, float]:
    """Walk from `point` along the bright line in `direction` (distal), following it a pixel or two
    sideways per step, to its last bright point. A point that is not on a line is returned unchanged."""
    normal = np.array([-direction[1], direction[0]])
    position = np.asarray(point, dtype=np.float64)
    lateral = np.arange(-2.0, 2.01, 1.0) * scale
    # snap onto the line near the start (the point may sit a few px beside it)
    options = position + lateral[:, None] * normal
    contrast = line_contrast(smoothed, options, direction, scale)
    if contrast.max() < LINE_CONTRAST:
        return float(position[0]), float(position[1])
    position = options[int(contrast.argmax())]
    last_on_line, missing = position.copy(), 0.0
    seen = [float(contrast.max())]          # the line's contrast so far: it ends where it falls to half
    step = WALK_STEP * max(scale, 0.5)
    travelled = 0.0
    while travelled < max_length and missing <= WALK_GAP * scale:
        ahead = position + step * direction
        options = ahead + lateral[:, None] * normal * 0.5
        if not inside(mask, ahead):
            break
        contrast = line_contrast(smoothed, options, direction, scale)
        best = int(contrast.argmax())
        travelled += step
        if contrast[best] >= max(LINE_CONTRAST, 0.5 * float(np.median(seen[-16:]))):
            position, last_on_line, missing = options[best], options[best].copy(), 0.0
            seen.append(float(contrast[best]))
        else:
            position, missing = ahead, missing + step
    return float(last_on_line[0]), float(last_on_line[1])


def distal_direction(smoothed: np.ndarray, centre, scale: float, angles: int = 72) -> np.ndarray | None:
    """The needle's distal direction at a tip: the shaft is the brightest ray leaving the tip, so the
    ray of highest line contrast over `angles` directions points proximally and the distal direction
    is its opposite. None where no ray reaches LINE_CONTRAST (no shaft to be seen)."""
    theta = np.arange(angles) * (2 * math.pi / angles)
    rays = np.stack([np.cos(theta), np.sin(theta)], axis=1)                    # (A, 2)
    steps = np.arange(3.0, 2 * PROFILE_LENGTH * scale, WALK_STEP)              # (S,)
    base = np.asarray(centre, dtype=np.float64)
    points = base + steps[None, :, None] * rays[:, None, :]                     # (A, S, 2)
    normals = np.stack([-rays[:, 1], rays[:, 0]], axis=1)[:, None, :]
    half, offset = RIDGE_HALF_WIDTH * scale, BACKGROUND_OFFSET * scale
    flat = lambda t: _sample(smoothed, (points + t * normals).reshape(-1, 2)).reshape(angles, -1)  # noqa: E731
    ridge = (flat(-half) + flat(0.0) + flat(half)) / 3
    background = (flat(-offset) + flat(offset)) / 2
    contrast = (ridge - background).mean(axis=1)
    best = int(contrast.argmax())
    if contrast[best] < LINE_CONTRAST:
        return None
    return -rays[best]


def axis_direction(axis: NeedleAxis) -> np.ndarray:
    d = np.subtract(axis.end, axis.start).astype(np.float64)
    return d / np.linalg.norm(d)


@dataclass(frozen=True)
class TemplateMatcher:
    """Normalised cross-correlation of the init frame's tip patch over a whole frame at reduced scale."""

    template: np.ndarray      # float32, already at `factor`
    factor: float

    @classmethod
    def from_frame(cls, image: np.ndarray, centre, side: float, factor: float) -> "TemplateMatcher":
        size = max(5, int(round(side * factor))) | 1
        full = max(5, int(round(side))) | 1      # crop at full resolution, then resize
        patch = cv2.getRectSubPix(image.astype(np.float32), (full, full), (float(centre[0]) - 0.5, float(centre[1]) - 0.5))
        patch = cv2.resize(patch, (size, size), interpolation=cv2.INTER_AREA)
        return cls(patch, factor)

    def response(self, image: np.ndarray) -> np.ndarray:
        """NCC map at full-frame coordinates' reduced scale: entry (r, c) = template centred at
        ((c + half + 0.5) / factor, (r + half + 0.5) / factor) image px."""
        small = cv2.resize(image.astype(np.float32), None, fx=self.factor, fy=self.factor, interpolation=cv2.INTER_AREA)
        if small.shape[0] < self.template.shape[0] or small.shape[1] < self.template.shape[1]:
            return np.zeros((0, 0), np.float32)
        return np.nan_to_num(cv2.matchTemplate(small, self.template, cv2.TM_CCOEFF_NORMED), nan=-1.0)

    def peaks(self, response: np.ndarray, count: int, separation_px: float, mask: np.ndarray | None = None,
              axis: NeedleAxis | None = None, band_px: float = 0.0) -> list[tuple[float, float, float]]:
        """Up to `count` local maxima (u, v, ncc) in image px, at least `separation_px` apart, inside the
        mask (and within `band_px` of the axis line when one is given)."""
        if response.size == 0:
            return []
        half = self.template.shape[0] // 2
        work = response.copy()
        if mask is not None or axis is not None:
            rows, cols = np.mgrid[0:work.shape[0], 0:work.shape[1]]
            u = (cols + half + 0.5) / self.factor
            v = (rows + half + 0.5) / self.factor
            allowed = np.ones(work.shape, bool)
            if mask is not None:
                r = np.clip(v.astype(int), 0, mask.shape[0] - 1)
                c = np.clip(u.astype(int), 0, mask.shape[1] - 1)
                allowed &= mask[r, c]
            if axis is not None:
                allowed &= distance_to_axis(axis, u, v) <= band_px
            work[~allowed] = -1.0
        radius = max(1, int(round(separation_px * self.factor)))
        found = []
        for _ in range(count):
            _, value, _, (c, r) = cv2.minMaxLoc(work)
            if value <= -1.0:
                break
            found.append(((c + half + 0.5) / self.factor, (r + half + 0.5) / self.factor, float(value)))
            cv2.circle(work, (c, r), radius, -1.0, thickness=-1)
        return found

    def value_at(self, response: np.ndarray, point) -> float:
        if response.size == 0:
            return 0.0
        half = self.template.shape[0] // 2
        c = int(round(point[0] * self.factor - 0.5 - half))
        r = int(round(point[1] * self.factor - 0.5 - half))
        if 0 <= r < response.shape[0] and 0 <= c < response.shape[1]:
            return float(response[r, c])
        return 0.0


def distance_to_axis(axis: NeedleAxis, u, v):
    """Perpendicular distance (px) of points from the axis' infinite line."""
    d = axis_direction(axis)
    du, dv = np.asarray(u) - axis.start[0], np.asarray(v) - axis.start[1]
    return np.abs(du * d[1] - dv * d[0])


def axis_line_end(smoothed: np.ndarray, axis: NeedleAxis, scale: float, mask: np.ndarray) -> tuple[float, float] | None:
    """The distal end of the bright run along the axis: the last point, going start -> end, where the
    line is bright (gaps shorter than WALK_GAP bridged). None if the axis shows no line at all."""
    direction = axis_direction(axis)
    length = float(np.linalg.norm(np.subtract(axis.end, axis.start)))
    steps = np.arange(0.0, length, WALK_STEP)
    points = np.asarray(axis.start, dtype=np.float64) + steps[:, None] * direction
    normal = np.array([-direction[1], direction[0]])
    # tolerate an axis a few px off the true line: best of a few parallel lines
    best = None
    for shift in np.arange(-4.0, 4.01, 2.0) * scale:
        shifted = points + shift * normal
        contrast = line_contrast(smoothed, shifted, direction, scale)
        valid = np.array([inside(mask, p) for p in shifted])
        on = np.flatnonzero((contrast >= LINE_CONTRAST) & valid)
        for run in _runs(on, int(WALK_GAP * scale / WALK_STEP) + 1):
            strength = float(contrast[run].sum())
            if len(run) >= 3 and (best is None or strength > best[0]):
                # the end: the last point of the run still at half the run's typical contrast
                strong = run[contrast[run] >= 0.5 * float(np.median(contrast[run]))]
                best = (strength, shifted[strong[-1]])
    if best is None:
        return None
    return float(best[1][0]), float(best[1][1])


def _runs(indices: np.ndarray, max_gap: int) -> list[np.ndarray]:
    """Split sorted indices into runs whose neighbours are at most `max_gap` apart."""
    if len(indices) == 0:
        return []
    breaks = np.flatnonzero(np.diff(indices) > max_gap) + 1
    return np.split(indices, breaks)
