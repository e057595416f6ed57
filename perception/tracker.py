"""Streaming tip tracker (DESIGN.md §4): `Tracker.init(frame, box)`, then `Tracker.track(frame)` per frame
-> TipObservation.

Frames are duck-typed: anything with `.image` (H x W uint8, or H x W x 3) and `.t_acquired` (s), such as
needle.drivers.types.Frame; a bare numpy image is accepted too (t_acquired = 0).

Cropping. The template is cut once at init around the initial box; every search crop is centred on the
last estimate. Both use ONE resampling scale, fixed at init: search region side =
clip(search_factor * sqrt(w * h), min_search_px, max_search_px) image px, resampled to search_size; the
template region is the same scale at template_size. A fixed scale keeps template and search pixels
commensurate for the cross-correlation, and an ultrasound needle tip does not change size the way
natural objects do. search_factor 4 (OSTrack's value) with the 64 px floor gives a tip box of ~20 px a
search region of ~3 boxes in each direction; at 30 frames/s even 20 mm/s insertion (~2 px/frame at
0.3 mm/px) stays well inside it, and the floor keeps context around tiny boxes.

Motion. The tracker keeps the MotionQueue of its own past outputs (top-left corners), zero-padded at
the start, and feeds the T x 2 descriptor to every forward pass, as in the paper.
"""
from __future__ import annotations

import math
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Optional

import cv2
import numpy as np
import torch
from pydantic import Field

from needle.config import StrictModel
from needle.errors import UserError
from needle.perception.model import MambaXCTrack, MotionQueue
from needle.perception.types import TipObservation


class TrackerConfig(StrictModel):
    search_factor: float = Field(4.0, gt=0)
    min_search_px: float = Field(64.0, gt=0)
    max_search_px: float = Field(1024.0, gt=0)
    device: str = "auto"                          # "auto": CUDA when present, else CPU (DESIGN.md §7)
    # torch intra-op threads during the tracker's own forward passes (restored afterwards; None = leave
    # torch's setting). 1 by default: on the shared 2-core machine, 2 OpenMP threads collapse when other
    # work competes for the cores (lite: ~4 frames/s vs ~43 frames/s at load average 4, measured by
    # `needle bench tracker`), and the closed loop runs estimator, MPC and simulator beside the tracker.
    # The numba scan keeps its own 2 worker threads either way.
    threads: Optional[int] = Field(1, ge=1)
    # Below this confidence the score map has no peak to trust (the tip is shadowed or out of the beam):
    # the search region then coasts on the recent motion of the tip instead of jumping to a noise peak it
    # could never come back from. The reported box is the coasted one, with the low confidence.
    coast_below_confidence: float = Field(0.25, ge=0, le=1)
    coast_history: int = Field(10, ge=1, description="frames of own motion averaged when coasting")
    # One dummy forward at the first init, so that JIT compilation / kernel-cache loading (numba,
    # CUDA) happens before the first real frame rather than as a ~1 s latency spike in the loop.
    warm_up: bool = True


def _image_of(frame) -> tuple[np.ndarray, float, int]:
    if isinstance(frame, np.ndarray):
        image, t, index = frame, 0.0, -1
    else:
        image, t, index = frame.image, float(frame.t_acquired), int(getattr(frame, "index", -1))
    image = np.asarray(image)
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY) if image.shape[2] == 3 else image[..., 0]
    if image.ndim != 2:
        raise UserError(f"tracker: expected an H x W (or H x W x 3) image, got shape {image.shape}")
    return image, t, index


def search_region_side(box, config: TrackerConfig) -> float:
    """Side (image px) of the square search region for an initial box; the template region is the same
    scale at template_size. Shared with the training samples so both see the same crops."""
    w, h = float(box[2]), float(box[3])
    return float(np.clip(config.search_factor * math.sqrt(w * h), config.min_search_px, config.max_search_px))


def crop(image: np.ndarray, centre: tuple[float, float], side: float, size: int) -> np.ndarray:
    """Square region of `side` image px centred on `centre` (continuous px), resampled to size x size.
    Outside the image is black (what a B-mode scanner shows outside its field of view)."""
    scale = size / side
    x0, y0 = centre[0] - side / 2, centre[1] - side / 2
    # continuous coords: dst = scale * (src - x0); pixel index = continuous - 0.5 on both sides
    matrix = np.array([[scale, 0.0, scale * (0.5 - x0) - 0.5], [0.0, scale, scale * (0.5 - y0) - 0.5]])
    return cv2.warpAffine(image, matrix, (size, size), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def box_to_crop(box, centre: tuple[float, float], side: float, size: int) -> tuple[float, float, float, float]:
    """Image-px box -> px of the size x size crop of `side` image px centred on `centre` (training targets)."""
    scale = size / side
    x0, y0 = centre[0] - side / 2, centre[1] - side / 2
    return ((box[0] - x0) * scale, (box[1] - y0) * scale, box[2] * scale, box[3] * scale)


def box_from_crop(box, centre: tuple[float, float], side: float, size: int) -> tuple[float, float, float, float]:
    """Inverse of `box_to_crop`: a box decoded in crop px -> image px."""
    scale = side / size
    x0, y0 = centre[0] - side / 2, centre[1] - side / 2
    return (x0 + box[0] * scale, y0 + box[1] * scale, box[2] * scale, box[3] * scale)


class Tracker:
    def __init__(self, model: MambaXCTrack, config: TrackerConfig | None = None):
        self.config = config or TrackerConfig()
        device = self.config.device
        if device == "auto":
            device = "cuda" if torch.cuda.is_available() else "cpu"
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.model_config = model.config
        self.name = f"mambaxctrack-{model.config.name}"      # TipTracker protocol (perception/types.py)
        self.queue = MotionQueue(model.config.motion_length, model.config.motion)
        self._template_state = None
        self._warm = not self.config.warm_up
        self._box: tuple[float, float, float, float] | None = None
        self._side = 0.0

    @classmethod
    def from_checkpoint(cls, path: str | Path, config: TrackerConfig | None = None) -> "Tracker":
        from needle.perception.checkpoint import load_model
        model, _ = load_model(path)
        return cls(model, config)

    @contextmanager
    def _torch_threads(self):
        wanted = self.config.threads
        previous = torch.get_num_threads()
        if wanted is None or wanted == previous:
            yield
            return
        torch.set_num_threads(wanted)
        try:
            yield
        finally:
            torch.set_num_threads(previous)

    @property
    def box(self):
        return self._box

    def _to_tensor(self, patch: np.ndarray) -> torch.Tensor:
        tensor = torch.from_numpy(patch).to(self.device, dtype=torch.float32).div_(255.0)
        tensor = tensor.view(1, 1, *patch.shape)
        channels = self.model_config.in_channels
        return tensor.expand(1, channels, *patch.shape) if channels > 1 else tensor

    def init(self, frame, box) -> None:
        """Start a sequence on `frame` with the tip box (x, y, w, h) px."""
        image, _, _ = _image_of(frame)
        x, y, w, h = (float(v) for v in box)
        if not (w > 0 and h > 0 and all(math.isfinite(v) for v in (x, y, w, h))):
            raise UserError(f"tracker init: box {tuple(box)} must have finite values and w, h > 0")
        cfg, mcfg = self.config, self.model_config
        self._side = search_region_side((x, y, w, h), cfg)
        template_side = self._side * mcfg.template_size / mcfg.search_size
        patch = crop(image, (x + w / 2, y + h / 2), template_side, mcfg.template_size)
        with torch.inference_mode(), self._torch_threads():
            self._template_state = self.model.prepare_template(self._to_tensor(patch))
            if not self._warm:
                search = torch.zeros(1, mcfg.in_channels, mcfg.search_size, mcfg.search_size, device=self.device)
                motion = torch.zeros(1, mcfg.motion_length, 2, device=self.device) if mcfg.motion_tokens else None
                self.model.track_maps(self._template_state, search, motion)
                self._warm = True
        self._box = (x, y, w, h)
        self.queue.reset(self._box)

    @staticmethod
    def _keep_in_image(box, shape):
        """The next search is centred on the estimate, but never off the image: a tracker that has
        wandered outside (on noise, with the tip invisible) must still see the image to re-acquire."""
        x, y, w, h = box
        cx = min(max(x + w / 2, 0.0), float(shape[1]))
        cy = min(max(y + h / 2, 0.0), float(shape[0]))
        return (cx - w / 2, cy - h / 2, w, h)

    def recentre(self, box) -> None:
        """Search around `box` (x, y, w, h) from the next frame on, e.g. where a state estimator predicts
        a lost tip. The template, the crop scale and the motion history stay as they are."""
        x, y, w, h = (float(v) for v in box)
        if not all(math.isfinite(v) for v in (x, y, w, h)):
            raise UserError(f"tracker recentre: box {tuple(box)} must be finite")
        if self._box is None:
            raise UserError("tracker: call init(frame, box) before recentre(box)")
        width, height = self._box[2], self._box[3]
        self._box = (x + w / 2 - width / 2, y + h / 2 - height / 2, width, height)

    def track(self, frame) -> TipObservation:
        if self._template_state is None:
            raise UserError("tracker: call init(frame, box) before track(frame)")
        start = time.perf_counter()
        image, t_acquired, index = _image_of(frame)
        mcfg = self.model_config
        x, y, w, h = self._box
        centre = (x + w / 2, y + h / 2)
        patch = crop(image, centre, self._side, mcfg.search_size)
        motion = None
        if mcfg.motion_tokens:
            motion = torch.from_numpy(self.queue.descriptor()).to(self.device).unsqueeze(0)
        with torch.inference_mode(), self._torch_threads():
            maps = self.model.track_maps(self._template_state, self._to_tensor(patch), motion)
            boxes, confidence = self.model.decode(maps)
        bx, by, bw, bh = box_from_crop(boxes[0].tolist(), centre, self._side, mcfg.search_size)
        box = (bx, by, max(bw, 1e-3), max(bh, 1e-3))
        if float(confidence[0]) < self.config.coast_below_confidence:
            dx, dy = self.queue.recent_displacement(self.config.coast_history)
            box = (x + dx, y + dy, w, h)
        self._box = self._keep_in_image(box, image.shape)
        self.queue.push(box)
        return TipObservation(t_acquired=t_acquired, box=box, confidence=float(confidence[0]),
                              latency=time.perf_counter() - start, frame_index=index)
