"""Implicit low-level motion descriptor (paper Sec. III-D).

`MotionQueue` is the FIFO the tracker (and the training data pipeline) keeps: per frame the box's
top-left corner; `descriptor()` gives the T x 2 array the model reads, oldest first:
  "displacement": (dcx_t, dcy_t) = (cx_t - cx_{t-1}, cy_t - cy_{t-1}) px, zero-padded at the start,
  "absolute" (ablation v5): raw (cx_t, cy_t) px, padded with the oldest known corner,
  "none" (v4): an empty (0, 2) array.
No resampling in time: one entry per processed frame, as the paper keeps "the original motion step".
`MotionEmbedding` maps (B, T, 2) to T' = ceil(T / motion_token_stride) tokens of width C.
"""
from __future__ import annotations

from collections import deque

import numpy as np
import torch
from torch import nn

from needle.perception.model.config import ModelConfig


class MotionQueue:
    def __init__(self, length: int, kind: str = "displacement"):
        self.length = length
        self.kind = kind
        self._corners: deque[tuple[float, float]] = deque(maxlen=length + 1)

    def reset(self, box) -> None:
        self._corners.clear()
        self.push(box)

    def push(self, box) -> None:
        self._corners.append((float(box[0]), float(box[1])))

    def recent_displacement(self, frames: int) -> tuple[float, float]:
        """Mean per-frame top-left displacement over the last `frames` entries (0 without history),
        whatever the descriptor kind: the tracker coasts on it while it cannot see the tip."""
        corners = np.asarray(self._corners, dtype=np.float64).reshape(-1, 2)[-(frames + 1):]
        if len(corners) < 2:
            return 0.0, 0.0
        dx, dy = (corners[-1] - corners[0]) / (len(corners) - 1)
        return float(dx), float(dy)

    def descriptor(self) -> np.ndarray:
        if self.kind == "none":
            return np.zeros((0, 2), dtype=np.float32)
        corners = np.asarray(self._corners, dtype=np.float32).reshape(-1, 2)
        out = np.zeros((self.length, 2), dtype=np.float32)
        if self.kind == "absolute":
            values = corners[-self.length:]
            out[:] = values[0] if len(values) else 0.0
        else:
            values = np.diff(corners, axis=0)[-self.length:]
        if len(values):
            out[self.length - len(values):] = values
        return out


def descriptor_from_boxes(boxes: np.ndarray, length: int, kind: str = "displacement") -> np.ndarray:
    """The descriptor after a history of boxes (N, 4), the last one being the current estimate; the same
    function the tracker's queue computes, for building training samples."""
    queue = MotionQueue(length, kind)
    for box in np.asarray(boxes, dtype=np.float64)[-(length + 1):]:
        queue.push(box)
    return queue.descriptor()


class MotionEmbedding(nn.Module):
    """(B, T, 2) px -> (B, T', C): scaled, grouped by motion_token_stride, linear, + learned position."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.scale = config.absolute_scale_px if config.motion == "absolute" else config.motion_scale_px
        self.stride = config.motion_token_stride
        self.tokens = config.motion_tokens
        self.absolute = config.motion == "absolute"
        self.embed = nn.Linear(2 * self.stride, config.dim)
        self.position = nn.Parameter(torch.zeros(self.tokens, config.dim))
        nn.init.trunc_normal_(self.position, std=0.02)

    def forward(self, motion: torch.Tensor) -> torch.Tensor:
        batch = motion.shape[0]
        missing = self.tokens * self.stride - motion.shape[1]
        if missing:
            # pad the oldest end as the queue pads a short history: no motion, or the oldest corner
            oldest = motion[:, :1] if self.absolute else torch.zeros_like(motion[:, :1])
            motion = torch.cat([oldest.expand(-1, missing, -1), motion], dim=1)
        grouped = (motion / self.scale).reshape(batch, self.tokens, 2 * self.stride)
        return self.embed(grouped) + self.position
