"""The image trackers in the loop (the learned MambaXCTrack, the NCC baseline) behind the loop's tracker
interface; the simulated tracker (drivers/sim/simulated_tracker.py) offers the same calls.

All give `init(frame, box)`, `observe(frame) -> TipObservation` and `recentre(box)`: when the
estimator has lost the tip, the runner moves the tracker's search region to where the estimate
predicts the tip (the template and the motion history stay). Every observation carries the tip's
echo measured in its frame around the tracked tip (perception/echo.py), which the estimator uses to
locate the tip in elevation."""
from __future__ import annotations

from dataclasses import replace

from needle.errors import UserError
from needle.perception.echo import tip_echo
from needle.types import TipObservation


def with_echo(observation: TipObservation, frame) -> TipObservation:
    """The observation with the tip's echo measured in its frame around the tracked tip."""
    image = getattr(frame, "image", None)
    if image is None:
        return observation
    return replace(observation, echo=tip_echo(image, *observation.tip))


class ImageTracker:
    """Adapter for trackers that look at images (MambaXCTrack, NCC)."""

    def __init__(self, tracker, name: str):
        self.tracker = tracker
        self.name = name

    def init(self, frame, box) -> None:
        self.tracker.init(frame, box)

    def observe(self, frame) -> TipObservation:
        return with_echo(self.tracker.track(frame), frame)

    def recentre(self, box) -> None:
        recentre = getattr(self.tracker, "recentre", None)
        if recentre is not None:
            recentre(box)


def image_tracker_checkpoint(section):
    """The learned tracker's checkpoint (the shipped model unless the scenario names one); a missing
    file is the user's error, found before anything starts."""
    from needle.perception.shipped import default_checkpoint

    path = section.checkpoint or default_checkpoint()
    if not path.is_file():
        raise UserError(f"tracker checkpoint {path} not found (train one with 'needle train', or set "
                        "[tracker] checkpoint in the scenario)")
    return path


def build_image_tracker(section) -> ImageTracker:
    """A tracker that needs only the images (no world): what a tracker process can build on its own."""
    if section.kind == "ncc":
        from needle.perception.baselines.ncc import NCCTracker
        return ImageTracker(NCCTracker(), "ncc")
    from needle.perception.tracker import Tracker, TrackerConfig

    # one thread unless the scenario says otherwise: the loop's other work shares the cores with the tracker
    config = TrackerConfig(threads=section.threads or 1)
    return ImageTracker(Tracker.from_checkpoint(image_tracker_checkpoint(section), config), "mambaxctrack")
