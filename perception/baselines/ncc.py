"""Normalised cross-correlation template matching (OpenCV), the no-learning baseline.

The template is a patch around the initial box (with context, because the tip itself is a few
pixels); each frame is searched in a window around the last position with TM_CCOEFF_NORMED.
The peak correlation is the confidence. An optional slow template update follows appearance drift.
"""
from __future__ import annotations

import time

import cv2
import numpy as np

from needle.types import TipObservation


class NCCTracker:
    name = "ncc"

    def __init__(self, context: float = 2.0, min_template_px: int = 24, search_radius_px: int = 48,
                 template_update: float = 0.0):
        self.context = context
        self.min_template_px = min_template_px
        self.search_radius_px = search_radius_px
        self.template_update = template_update
        self._template: np.ndarray | None = None
        self._centre = np.zeros(2)
        self._size = np.zeros(2)

    def _template_shape(self) -> tuple[int, int]:
        w = max(self.min_template_px, int(round(self._size[0] * self.context)))
        h = max(self.min_template_px, int(round(self._size[1] * self.context)))
        return w | 1, h | 1   # odd, so the template has a centre pixel

    def _patch(self, image: np.ndarray, centre: np.ndarray, w: int, h: int) -> np.ndarray:
        # Sub-pixel crop with replicated borders, so a tip near the image edge still has a template.
        patch = cv2.getRectSubPix(image, (w, h), (float(centre[0]) - 0.5, float(centre[1]) - 0.5))
        return patch.astype(np.float32)

    def init(self, frame, box) -> None:
        x, y, w, h = (float(v) for v in box)
        self._size = np.array([w, h])
        self._centre = np.array([x + w / 2, y + h / 2])
        tw, th = self._template_shape()
        self._template = self._patch(frame.image, self._centre, tw, th)

    def recentre(self, box) -> None:
        """Search around `box` from the next frame on (the template stays)."""
        x, y, w, h = (float(v) for v in box)
        self._centre = np.array([x + w / 2, y + h / 2])

    def track(self, frame) -> TipObservation:
        if self._template is None:
            raise RuntimeError("NCCTracker.track called before init")
        start = time.perf_counter()
        tw, th = self._template_shape()
        r = self.search_radius_px
        window = self._patch(frame.image, self._centre, tw + 2 * r, th + 2 * r)
        response = cv2.matchTemplate(window, self._template, cv2.TM_CCOEFF_NORMED)
        response = np.nan_to_num(response, nan=-1.0)
        _, peak, _, (px, py) = cv2.minMaxLoc(response)
        dx, dy = _subpixel(response, px, py)
        self._centre = self._centre + np.array([px + dx - r, py + dy - r])
        if self.template_update > 0 and peak > 0.5:
            fresh = self._patch(frame.image, self._centre, tw, th)
            self._template = (1 - self.template_update) * self._template + self.template_update * fresh
        w, h = self._size
        box = (self._centre[0] - w / 2, self._centre[1] - h / 2, w, h)
        return TipObservation(t_acquired=frame.t_acquired, box=tuple(float(v) for v in box),
                              confidence=float(np.clip(peak, 0.0, 1.0)),
                              latency=time.perf_counter() - start, frame_index=getattr(frame, "index", -1))


def _subpixel(response: np.ndarray, px: int, py: int) -> tuple[float, float]:
    """Parabolic peak interpolation in x and y (0 at the border)."""
    def offset(left, centre, right):
        denominator = left - 2 * centre + right
        return 0.0 if abs(denominator) < 1e-9 else float(np.clip(0.5 * (left - right) / denominator, -0.5, 0.5))

    h, w = response.shape
    dx = offset(response[py, px - 1], response[py, px], response[py, px + 1]) if 0 < px < w - 1 else 0.0
    dy = offset(response[py - 1, px], response[py, px], response[py + 1, px]) if 0 < py < h - 1 else 0.0
    return dx, dy
