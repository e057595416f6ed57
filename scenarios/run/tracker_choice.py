"""The tracker a scenario's `[tracker]` section names: the simulated tracker (the world's ground truth
plus the ways trackers fail), or an image tracker (MambaXCTrack, NCC)."""
from __future__ import annotations

from needle.control.kinematics import ImagingModel
from needle.drivers.sim.simulated_tracker import TruthTracker
from needle.perception.backends.image import build_image_tracker


def build_tracker(section, world, imaging: ImagingModel, seed: int):
    if section.kind == "simulated":
        return TruthTracker(section.simulated, imaging, world, seed)
    return build_image_tracker(section)
