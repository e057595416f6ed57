"""The overlay video: each frame with the ground-truth tip, the tracker's box, the estimate with its
uncertainty, and the supervisor's mode, so a person can see what the loop saw and decided."""
from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

GREEN, YELLOW, MAGENTA, WHITE, RED = (60, 220, 60), (0, 220, 255), (255, 60, 255), (235, 235, 235), (40, 40, 255)
MODE_COLOURS = {"INSERT": (60, 220, 60), "TARGET_REACHED": (255, 200, 60), "TRACKING_LOST": (0, 160, 255),
                "SEARCH": (0, 200, 255), "FAULT": RED, "QUICK_STOP": RED}


class OverlayVideo:
    def __init__(self, path: Path, shape: tuple[int, int], fps: float):
        self.path = Path(path)
        h, w = shape
        self.size = (w, h)
        self.writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"), fps, self.size)
        if not self.writer.isOpened():
            raise OSError(f"{path}: cannot open a video writer")

    def add(self, frame, observation, step, truth, est_px, sigma) -> None:
        image = cv2.cvtColor(frame.image, cv2.COLOR_GRAY2BGR)
        geometry = frame.geometry
        if observation is not None and all(math.isfinite(v) for v in observation.box):
            x, y, w, h = observation.box
            cv2.rectangle(image, (int(round(x)), int(round(y))), (int(round(x + w)), int(round(y + h))), YELLOW, 1)
        u, v = truth.tip_px
        if math.isfinite(u) and math.isfinite(v):
            c = (int(round(u)), int(round(v)))
            cv2.drawMarker(image, c, GREEN, cv2.MARKER_CROSS, 14, 1)
        eu, ev = est_px
        if math.isfinite(eu) and math.isfinite(ev):
            # 3-sigma ellipse of the lateral (x) and depth (z) uncertainty, in pixels
            axes = (max(1, int(round(3 * sigma[0] / geometry.spacing_x))), max(1, int(round(3 * sigma[2] / geometry.spacing_z))))
            cv2.ellipse(image, (int(round(eu)), int(round(ev))), axes, 0, 0, 360, MAGENTA, 1)
        mode = step.mode.value
        status = step.estimate.status.value if step.estimate is not None else "-"
        colour = MODE_COLOURS.get(mode, WHITE)
        cv2.rectangle(image, (0, 0), (image.shape[1], 22), (20, 20, 20), -1)
        text = (f"t {step.t:6.2f} s  {mode:<14s} {status:<9s} conf "
                f"{observation.confidence if observation is not None else float('nan'):.2f}  "
                f"to target {1e3 * step.remaining:6.1f} mm  elev {1e3 * truth.elevation_offset:+5.2f} mm")
        cv2.putText(image, text, (6, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.42, colour, 1, cv2.LINE_AA)
        legend = "green +: truth   yellow: tracker   magenta: estimate (3 sigma)"
        cv2.putText(image, legend, (6, image.shape[0] - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.38, WHITE, 1, cv2.LINE_AA)
        self.writer.write(image)

    def close(self) -> None:
        self.writer.release()
