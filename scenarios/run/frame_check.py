"""What the runner accepts from the image source before the tracker sees a frame.

A frame the scanner geometry cannot describe (wrong size or type) or one with no echo at all (every
pixel the same: black, blank) is rejected: it is neither tracked nor counted as a fresh frame, so
a run of them ends, like stopped frames, in the safety layer's FRAME_STALE fault. Noise passes
(content cannot tell it from speckle); the tracker's confidence and the estimator's gate judge it.
Byte-identical repeats are not rejected: the simulator renders a still scene identically.
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from needle.events import Event, Severity

SOURCE = "scenarios.frame_check"


class FrameCheck:
    def __init__(self, geometry):
        self.shape = (geometry.height_px, geometry.width_px)
        self.rejecting: Optional[str] = None     # the reason of the stretch of rejections in progress

    def problem(self, frame) -> Optional[str]:
        image = frame.image
        if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 2:
            kind = type(image).__name__ if not isinstance(image, np.ndarray) else f"{image.dtype} {image.ndim}-D"
            return f"image is {kind}, expected 2-D uint8"
        if image.shape != self.shape:
            return f"image is {image.shape[0]} x {image.shape[1]} px, the scanner geometry is {self.shape[0]} x {self.shape[1]}"
        if not np.isfinite(frame.t_acquired):
            return f"acquisition time {frame.t_acquired} is not finite"
        if image.min() == image.max():
            return f"every pixel is {int(image.min())} (no echo: black or blank frame)"
        return None

    def accept(self, frame, t: float, emit) -> bool:
        """True if the frame may be used; an Event marks the start and the end of each rejected stretch."""
        problem = self.problem(frame)
        if problem is not None and self.rejecting is None:
            emit(Event(t, SOURCE, "FRAME_REJECTED", f"ultrasound frame {frame.index} rejected: {problem}",
                       Severity.WARNING, {"frame_index": frame.index, "problem": problem}))
        elif problem is None and self.rejecting is not None:
            emit(Event(t, SOURCE, "FRAMES_VALID_AGAIN", f"ultrasound frames valid again (frame {frame.index})"))
        self.rejecting = problem
        return problem is None
