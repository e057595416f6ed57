"""Fault and visibility injections of a scenario, at their times (scenario `[[injections]]`).

Each kind acts where the real failure would: the world (an occluder hides the tip), the image
stream (frames stop, freeze or arrive corrupted), the tracker's output (no tip, NaN, off-image,
confidently wrong), the mock drives (heartbeat loss, over-current EMCY, following error, frozen
encoder, lost frames), or the operator (stop request). The controller learns of them only through
its normal inputs.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np

from needle.drivers.types import Frame

WORLD_KINDS = {"tip_invisible"}
FRAME_KINDS = {"frames_stopped", "frames_frozen", "frames_corrupt"}
TRACKER_KINDS = {"tracker_failure", "tracker_nan", "tracker_off_image", "tracker_wrong"}
DRIVE_KINDS = {"heartbeat_loss": "heartbeat_stop", "emcy_overcurrent": "over_current",
               "following_error": "following_error", "frozen_encoder": "frozen_encoder",
               "can_frame_loss": "drop_tpdo"}
OPERATOR_KINDS = {"operator_stop"}
SUPPORTED = WORLD_KINDS | FRAME_KINDS | TRACKER_KINDS | set(DRIVE_KINDS) | OPERATOR_KINDS


class InjectionPlan:
    def __init__(self, injections):
        unsupported = sorted({i.kind for i in injections} - SUPPORTED)
        if unsupported:
            from needle.errors import ConfigError
            raise ConfigError(f"injections: kind(s) {', '.join(unsupported)} not supported by this runner "
                              f"(supported: {', '.join(sorted(SUPPORTED))})")
        self.injections = tuple(injections)
        self._fired: set[int] = set()
        self._last_frame: Frame | None = None
        self._rng = np.random.default_rng(12345)

    def _active(self, kinds, t: float):
        return [i for i in self.injections if i.kind in kinds and i.t <= t < i.t + max(i.duration, 1e-9)]

    def apply_to_world(self, world_config):
        """tip_invisible: an occluder shadows the tip for the interval (physics, not a label)."""
        extra = tuple((i.t, i.t + i.duration) for i in self.injections if i.kind == "tip_invisible")
        if not extra:
            return world_config
        return world_config.model_copy(update={"occlusions": tuple(world_config.occlusions) + extra})

    def each_cycle(self, run) -> None:
        t = run.clock.now()
        for index, injection in enumerate(self.injections):
            if injection.kind in DRIVE_KINDS and index not in self._fired and t >= injection.t:
                self._fired.add(index)
                run.stages.inject(DRIVE_KINDS[injection.kind], injection.axis)

    def operator_stop_due(self, t: float) -> bool:
        for index, injection in enumerate(self.injections):
            if injection.kind == "operator_stop" and index not in self._fired and t >= injection.t:
                self._fired.add(index)
                return True
        return False

    def filter_frame(self, run, frame: Frame) -> Frame | None:
        t = frame.t_acquired
        active = {i.kind for i in self._active(FRAME_KINDS, t)}
        if "frames_stopped" in active:
            return None
        if "frames_frozen" in active and self._last_frame is not None:
            return self._last_frame          # the same image and timestamp again
        if "frames_corrupt" in active:
            noise = self._rng.integers(0, 256, frame.image.shape, dtype=np.uint8)
            frame = replace(frame, image=noise)
        self._last_frame = frame
        return frame

    def filter_observation(self, run, observation, frame):
        active = {i.kind for i in self._active(TRACKER_KINDS, frame.t_acquired)}
        if not active:
            return observation
        x, y, w, h = observation.box
        if "tracker_nan" in active:
            return replace(observation, box=(float("nan"), float("nan"), w, h), confidence=float("nan"))
        if "tracker_off_image" in active:
            return replace(observation, box=(-500.0, -500.0, w, h), confidence=0.9)
        if "tracker_wrong" in active:
            return replace(observation, box=(x + 80.0, y + 40.0, w, h), confidence=0.95)
        return replace(observation, confidence=0.0)   # tracker_failure: no tip found
