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

Speckle decorrelates as the probe moves in elevation (it follows the tip's drift, 0.3-0.5 mm in a
default run): a template from the first image matched at 0.95 early and at 0.35-0.55 after 25 s of a
run with tissue motion, below MIN_CORRELATION, so the patches froze for seconds and the target with
them (1-2.4 mm off for 3-13 s of each tissue-motion run). So each patch keeps a renewed template
beside the first one (`_Patch`): taken where the patch matched whenever its match weakens, used only
while the first does not match (a template renewed at every weak match drifts: sub-pixel errors add
up, 0.7 mm over 30 s in a development run). The target moves by the median of the patches taken in
this image (a patch not taken has no news); a patch not taken for RESEED_AFTER images, or one that
disagrees with the others by more than MAX_DISAGREEMENT, is put back at the consensus with a renewed
template there (from two taken patches on).

The patches see the tissue's speckle only near the elevation where the target was marked: the
speckle is that of the slice the plane cuts, and it changes as the plane moves in elevation. Out of
plane the probe travels with the tip (about 0.7 mm per mm of insertion at 45 deg) and sweeps +-1 mm
in a search; there every template decorrelated within a few images, matches weakened below
MIN_CORRELATION for 30 images, and a patch left searching so long accepted a 17 mm jump onto other
speckle (MAX_STEP per image not taken): the target moved 10 mm and the needle stopped 1.3 mm short
(a development run). Renewing templates as the plane moves does not help: each renewal adds its
match error, 0.5 mm over a 4 s search. So the target follows the image only while the plane is
within half the slice thickness of the marking plane (`reach`); beyond it the target holds where it
was last followed, and the patches pick up again when the plane comes back. A limitation, stated:
out of plane, tissue motion is not followed once the probe has left the marking plane.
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
REFRESH_CORRELATION = 0.8  # a taken match weaker than this renews its template (decorrelation, above)
RESEED_AFTER = 5           # images without a taken match before a patch is put back at the consensus
MAX_DISAGREEMENT = 0.5e-3  # m from the median of the others: the patch is matching other speckle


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


class _Template:
    """An NCC template of a patch, and the tissue displacement the patch had when it was taken."""

    def __init__(self, imaging: ImagingModel, point: np.ndarray, frame, pose, carried: np.ndarray):
        from needle.perception.baselines.ncc import NCCTracker

        self.imaging = imaging
        self.ncc = NCCTracker()
        u, v = imaging.world_to_pixel(point, pose)
        self.ncc.init(frame, box_around(u, v, PATCH_BOX_PX, PATCH_BOX_PX))
        self.origin = imaging.pixel_to_world(u, v, pose)
        self.carried = np.asarray(carried, float).copy()

    def match(self, frame, pose):
        """(displacement, matched point in W, correlation); the first two None for a weak match."""
        observation = self.ncc.track(frame)
        u, v = observation.tip
        if observation.confidence < MIN_CORRELATION or not (math.isfinite(u) and math.isfinite(v)):
            return None, None, observation.confidence
        matched = self.imaging.pixel_to_world(u, v, pose)
        moved = self.carried + matched - self.origin
        moved[1] = 0.0              # the image does not see elevation motion
        return moved, matched, observation.confidence

    def recentre(self, displacement: np.ndarray, pose) -> None:
        u, v = self.imaging.world_to_pixel(self.origin + displacement - self.carried, pose)
        self.ncc.recentre(box_around(u, v, PATCH_BOX_PX, PATCH_BOX_PX))


class _Patch:
    """One speckle patch: the template of the first image, and a renewed one for when that no longer
    matches. The first never drifts, so it measures while it can; a renewed template is taken where
    the patch matched whenever the match weakens below REFRESH_CORRELATION (from the first template's
    match while it holds, so no error accumulates then), and measures only when the first does not."""

    def __init__(self, imaging: ImagingModel, anchor: np.ndarray, frame, pose):
        self.imaging = imaging
        self.first = _Template(imaging, anchor, frame, pose, np.zeros(3))
        self.renewed: _Template | None = None
        self.displacement = np.zeros(3)
        self.correlation = float("nan")
        self.taken = True          # the last image's match moved it
        self.refreshes = 0
        self._since_taken = 1      # images since the last match that moved it

    @property
    def lost(self) -> bool:
        return self._since_taken > RESEED_AFTER

    def _take(self, moved) -> bool:
        return moved is not None and np.linalg.norm(moved - self.displacement) <= MAX_STEP * self._since_taken

    def update(self, frame, pose) -> None:
        moved, matched, self.correlation = self.first.match(frame, pose)
        self.taken = self._take(moved)
        if not self.taken and self.renewed is not None:
            moved, matched, self.correlation = self.renewed.match(frame, pose)
            self.taken = self._take(moved)
        if self.taken:
            self.displacement = moved
            self._since_taken = 1
            if self.correlation < REFRESH_CORRELATION:
                self.refreshes += 1
                self.renewed = _Template(self.imaging, matched, frame, pose, moved)
            return
        # not taken: the next search starts where the patch is now believed to be
        self._since_taken += 1
        for template in (self.first, self.renewed):
            if template is not None:
                template.recentre(self.displacement, pose)

    def reseed(self, anchor: np.ndarray, displacement: np.ndarray, frame, pose) -> None:
        """Put the patch where the consensus has its speckle, with a renewed template from this image."""
        self.refreshes += 1
        self.displacement = np.asarray(displacement, float).copy()
        self.renewed = _Template(self.imaging, anchor + self.displacement, frame, pose, self.displacement)
        self.first.recentre(self.displacement, pose)
        self._since_taken = 1


class TissueTarget:
    def __init__(self, imaging: ImagingModel, target, direction):
        self.imaging = imaging
        self.target0 = np.asarray(target, dtype=float)
        self.anchor_offsets = patch_offsets(imaging, direction)
        self.patches: list[_Patch] = []
        self.displacement = np.zeros(3)
        self.reach = imaging.slice_thickness / 2.0     # m of elevation from the marking plane (above)
        self.marking_elevation: float | None = None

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
        self.marking_elevation = float(pose.y)

    def in_reach(self, pose) -> bool:
        """Whether the plane is near enough the marking plane in elevation for the patches' speckle."""
        return self.marking_elevation is not None and abs(float(pose.y) - self.marking_elevation) <= self.reach

    def update(self, frame, pose) -> np.ndarray:
        """The target now, from this image."""
        if not self.patches:
            self.init(frame, pose)
            return self.target
        if not self.in_reach(pose):
            return self.target
        for patch in self.patches:
            patch.update(frame, pose)
        taken = [p for p in self.patches if p.taken]
        if taken:
            self.displacement = np.median([p.displacement for p in taken], axis=0)
        if len(taken) >= 2:
            for patch, offset in zip(self.patches, self.anchor_offsets):
                others = [p.displacement for p in taken if p is not patch]
                astray = np.linalg.norm(patch.displacement - np.median(others, axis=0)) > MAX_DISAGREEMENT
                if patch.lost or (patch.taken and astray):
                    patch.reseed(self.target0 + offset, self.displacement, frame, pose)
        return self.target
