"""The target as a point of the tissue: it moves with the tissue motion the image shows.

The target is marked in the first image. Its own neighbourhood fills with the needle as the tip
arrives, so the motion is read from a speckle patch a few millimetres deeper than the target (beyond
the tip's stop, on no needle's path), tracked by normalised cross-correlation in every image; the
patch's displacement in W (pixels through the probe encoders) moves the target. The image measures
the in-plane components (lateral, depth) only: the target's elevation stays where it was marked.
"""
from __future__ import annotations

import math

import numpy as np

from needle.control.model import ImagingModel
from needle.geometry import box_around

PATCH_DEPTH = 8e-3        # m below the target
PATCH_BOX_PX = 16.0       # tracked box; the NCC template is twice that
MIN_CORRELATION = 0.5     # a weaker match leaves the last displacement


class TissueTarget:
    def __init__(self, imaging: ImagingModel, target, patch_depth: float = PATCH_DEPTH):
        from needle.perception.baselines.ncc import NCCTracker

        self.imaging = imaging
        self.target0 = np.asarray(target, dtype=float)
        self.anchor_offset = np.array([0.0, 0.0, patch_depth])
        self.ncc = NCCTracker()
        self._anchor0: np.ndarray | None = None
        self.displacement = np.zeros(3)

    @property
    def target(self) -> np.ndarray:
        return self.target0 + self.displacement

    def init(self, frame, pose) -> None:
        """Mark the target in the first image (`pose`: the probe pose from the encoders)."""
        anchor = self.target0 + self.anchor_offset
        u, v = self.imaging.world_to_pixel(anchor, pose)
        self.ncc.init(frame, box_around(u, v, PATCH_BOX_PX, PATCH_BOX_PX))
        self._anchor0 = self.imaging.pixel_to_world(u, v, pose)

    def update(self, frame, pose) -> np.ndarray:
        """The target now, from this image."""
        if self._anchor0 is None:
            self.init(frame, pose)
            return self.target
        observation = self.ncc.track(frame)
        u, v = observation.tip
        if observation.confidence >= MIN_CORRELATION and math.isfinite(u) and math.isfinite(v):
            moved = self.imaging.pixel_to_world(u, v, pose) - self._anchor0
            moved[1] = 0.0              # the image does not see elevation motion
            self.displacement = moved
        return self.target
