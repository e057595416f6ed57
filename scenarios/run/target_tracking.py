"""The target as a point of the tissue: it moves with the tissue motion the image shows.

The target is marked in the first image. Its own neighbourhood fills with the needle as the tip
arrives, so the motion is read from speckle patches a few millimetres away from it, each tracked by
normalised cross-correlation in every image; a patch's displacement in W (pixels through the probe
encoders) is the tissue's there, and the target moves by the median of the patches'. One patch
alone is not enough (measured offline on the probe poses and needle depths of default runs): the
needle shadows the columns below its shaft, so a patch straight below the target darkens as the tip
arrives and its match settles 0.1-0.4 mm off; a patch beyond the target, clear of the shadow,
decorrelates as the probe follows the tip in elevation and lateral position and can slide to a
similar-looking spot ~4 mm away. A match that jumps further than tissue moves between two images
is not taken (the patch keeps its displacement and is searched for where it was), and a weak one
leaves the last displacement. The image measures the in-plane components (lateral, depth) only: the
target's elevation stays where it was marked.
"""
from __future__ import annotations

import math

import numpy as np

from needle.control.kinematics import ImagingModel
from needle.geometry import box_around

PATCH_DEPTHS = (8e-3, 14e-3)  # m below the target, one patch straight below and one beyond, at each
PATCH_BOX_PX = 16.0       # tracked box; the NCC template is twice that
PATCH_CLEARANCE = 1e-3    # m between a beyond-patch's template edge and the target's column
MIN_CORRELATION = 0.5     # a weaker match leaves the last displacement
MAX_STEP = 0.5e-3         # m per image: tissue moves far less between two images (breathing: ~0.1 mm);
                          # a longer jump is the template matching other speckle, and is not taken


def patch_offsets(imaging: ImagingModel, direction) -> list[np.ndarray]:
    """Where the speckle patches lie from the target (W, m): at each of PATCH_DEPTHS, one straight
    below and one laterally beyond the target on the side the needle travels to (`direction`, the
    calibrated insertion axis), far enough that its template stays clear of the shaft's shadow up to
    the target."""
    from needle.perception.baselines.ncc import NCCTracker

    side = 1.0 if float(np.asarray(direction, float)[0]) >= 0.0 else -1.0
    ncc = NCCTracker()
    half_width = 0.5 * max(ncc.min_template_px, ncc.context * PATCH_BOX_PX) * imaging.geometry.spacing_x
    beyond = side * (half_width + PATCH_CLEARANCE)
    return [np.array([lateral, 0.0, depth]) for depth in PATCH_DEPTHS for lateral in (0.0, beyond)]


class _Patch:
    """One speckle patch: its NCC tracker and displacement."""

    def __init__(self, imaging: ImagingModel, anchor: np.ndarray, frame, pose):
        from needle.perception.baselines.ncc import NCCTracker

        self.imaging = imaging
        self.ncc = NCCTracker()
        u, v = imaging.world_to_pixel(anchor, pose)
        self.ncc.init(frame, box_around(u, v, PATCH_BOX_PX, PATCH_BOX_PX))
        self.anchor0 = imaging.pixel_to_world(u, v, pose)
        self.displacement = np.zeros(3)
        self.correlation = float("nan")
        self._since_taken = 1      # images since the last match that moved it

    def update(self, frame, pose) -> None:
        observation = self.ncc.track(frame)
        u, v = observation.tip
        self.correlation = observation.confidence
        if observation.confidence >= MIN_CORRELATION and math.isfinite(u) and math.isfinite(v):
            moved = self.imaging.pixel_to_world(u, v, pose) - self.anchor0
            moved[1] = 0.0              # the image does not see elevation motion
            if np.linalg.norm(moved - self.displacement) <= MAX_STEP * self._since_taken:
                self.displacement = moved
                self._since_taken = 1
                return
        # not taken: the next search starts where the patch is now believed to be
        self._since_taken += 1
        u, v = self.imaging.world_to_pixel(self.anchor0 + self.displacement, pose)
        self.ncc.recentre(box_around(u, v, PATCH_BOX_PX, PATCH_BOX_PX))


class TissueTarget:
    def __init__(self, imaging: ImagingModel, target, direction):
        self.imaging = imaging
        self.target0 = np.asarray(target, dtype=float)
        self.anchor_offsets = patch_offsets(imaging, direction)
        self.patches: list[_Patch] = []
        self.displacement = np.zeros(3)

    @property
    def target(self) -> np.ndarray:
        return self.target0 + self.displacement

    @property
    def correlation(self) -> float:
        """The best match of the last image."""
        return max((p.correlation for p in self.patches), default=float("nan"))

    def init(self, frame, pose) -> None:
        """Mark the target in the first image (`pose`: the probe pose from the encoders)."""
        self.patches = [_Patch(self.imaging, self.target0 + offset, frame, pose) for offset in self.anchor_offsets]

    def update(self, frame, pose) -> np.ndarray:
        """The target now, from this image."""
        if not self.patches:
            self.init(frame, pose)
            return self.target
        for patch in self.patches:
            patch.update(frame, pose)
        self.displacement = np.median([p.displacement for p in self.patches], axis=0)
        return self.target
