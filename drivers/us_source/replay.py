"""Replay a recorded sequence as a live source: a GOT-10k sequence folder or a video file.

Timestamps come from the recording's timeline, t_acquired = start_time + raw frame index / fps, so
a replay is reproducible; `rate="recorded"` additionally paces `read()` in wall-clock time at the
recorded frame rate (for hardware-in-the-loop runs), `rate="fast"` returns frames as fast as they
decode. Pixel spacing: meta.json `mm_per_px` for GOT-10k folders, else `spacing` (m/px), else the
paper's set-up (260 mm x 150 mm over 856 x 492 px).
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Literal, Optional

import cv2
import numpy as np

from needle.types import Frame
from needle.drivers.us_source.base import SourceBase
from needle.errors import DataError
from needle.geometry import DEFAULT_DEPTH_M, DEFAULT_HEIGHT_PX, DEFAULT_WIDTH_M, DEFAULT_WIDTH_PX, ImageGeometry
from needle.perception.datasets.got10k import load_sequence

DEFAULT_SPACING = (DEFAULT_WIDTH_M / DEFAULT_WIDTH_PX, DEFAULT_DEPTH_M / DEFAULT_HEIGHT_PX)
DEFAULT_FPS = 30.0
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".mpg", ".mpeg", ".wmv", ".m4v")


class ReplaySource(SourceBase):
    def __init__(self, path: str | Path, rate: Literal["recorded", "fast"] = "fast", fps: Optional[float] = None,
                 spacing: Optional[tuple[float, float]] = None, start_time: float = 0.0,
                 source_id: Optional[str] = None):
        self.path = Path(path)
        if rate not in ("recorded", "fast"):
            raise DataError(f"replay rate {rate!r}: allowed: 'recorded', 'fast'")
        self.rate = rate
        self.start_time = float(start_time)
        self.source_id = source_id or f"replay:{self.path.name}"
        self.sequence = None
        self._capture = None
        self._position = 0
        if self.path.is_dir():
            self.sequence = load_sequence(self.path)
            self.fps = float(fps or self.sequence.fps or DEFAULT_FPS)
            mm = self.sequence.mm_per_px
            self._spacing = (mm[0] * 1e-3, mm[1] * 1e-3) if mm else (spacing or DEFAULT_SPACING)
            self._raw_index = self.sequence.raw_index
            self.length: Optional[int] = len(self.sequence)
        elif self.path.is_file():
            if self.path.suffix.lower() not in VIDEO_SUFFIXES:
                raise DataError(f"{self.path}: not a sequence folder or a video file "
                                f"({', '.join(VIDEO_SUFFIXES)})")
            self._capture = cv2.VideoCapture(str(self.path))
            if not self._capture.isOpened():
                raise DataError(f"{self.path}: OpenCV cannot open this video")
            recorded = self._capture.get(cv2.CAP_PROP_FPS)
            self.fps = float(fps or (recorded if recorded and recorded > 0 else DEFAULT_FPS))
            self._spacing = spacing or DEFAULT_SPACING
            self._raw_index = None
            count = int(self._capture.get(cv2.CAP_PROP_FRAME_COUNT))
            self.length = count if count > 0 else None
        else:
            raise DataError(f"{self.path}: no such sequence folder or video file")
        self._wall_start: Optional[float] = None

    def _next_image(self) -> Optional[np.ndarray]:
        if self.sequence is not None:
            if self._position >= len(self.sequence):
                return None
            return self.sequence.load_image(self._position)
        ok, image = self._capture.read()
        if not ok:
            return None
        return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)

    def read(self) -> Optional[Frame]:
        image = self._next_image()
        if image is None:
            return None
        index = self._position
        raw = int(self._raw_index[index]) if self._raw_index is not None else index
        offset = raw / self.fps
        if self.rate == "recorded":
            if self._wall_start is None:
                self._wall_start = time.monotonic()
            delay = self._wall_start + offset - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        self._position += 1
        geometry = ImageGeometry(width_px=image.shape[1], height_px=image.shape[0],
                                 spacing_x=self._spacing[0], spacing_z=self._spacing[1])
        image.setflags(write=False)
        return Frame(image=image, t_acquired=self.start_time + offset, geometry=geometry,
                     probe_pose=None, source_id=self.source_id, index=index)

    def close(self) -> None:
        if self._capture is not None:
            self._capture.release()
            self._capture = None
