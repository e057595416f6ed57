"""Ground-truth tip sources, for evaluation only: the controller never reads these.

In the paper's set-up an electromagnetic sensor in the needle gives the true tip; here a
`GroundTruthSource` returns `TipTruth` samples. `SimulatedGroundTruth` reads the simulated world
(drivers.sim.world.World.ground_truth); `ReplayGroundTruth` serves the boxes of a GOT-10k sequence
(per frame index, as the recorded EM ground truth).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Protocol, runtime_checkable

from needle.geometry import box_centre


@dataclass(frozen=True)
class TipTruth:
    """The true tip at time t: in W (m) when known, in image pixels (u, v) and as a box when known."""

    t: float
    tip_world: Optional[tuple[float, float, float]]
    tip_px: Optional[tuple[float, float]]
    box: Optional[tuple[float, float, float, float]]
    absent: bool = False            # not visible in the image (the truth still exists)
    source_id: str = ""


@runtime_checkable
class GroundTruthSource(Protocol):
    def sample(self) -> TipTruth: ...


class SimulatedGroundTruth:
    """The simulated world's true tip, now (world time)."""

    def __init__(self, world, source_id: str = "sim-truth"):
        self.world = world
        self.source_id = source_id

    def sample(self) -> TipTruth:
        gt = self.world.ground_truth()
        return TipTruth(t=gt.t, tip_world=tuple(gt.tip_world), tip_px=tuple(gt.tip_px), box=tuple(gt.box),
                        absent=bool(gt.absent), source_id=self.source_id)


class ReplayGroundTruth:
    """Ground truth of a replayed GOT-10k sequence: `at(index, t)` for the frame of that index."""

    def __init__(self, sequence, source_id: Optional[str] = None):
        self.sequence = sequence
        self.source_id = source_id or f"truth:{sequence.name}"
        self._index = 0

    def at(self, index: int, t: float) -> TipTruth:
        box = tuple(float(v) for v in self.sequence.boxes[index])
        return TipTruth(t=t, tip_world=None, tip_px=box_centre(box), box=box,
                        absent=bool(self.sequence.absent[index]), source_id=self.source_id)

    def sample(self) -> TipTruth:
        """The next frame's truth, in order (t = frame index / fps, as ReplaySource stamps it)."""
        fps = self.sequence.fps or 30.0
        raw = int(self.sequence.raw_index[self._index]) if self.sequence.raw_index is not None else self._index
        truth = self.at(self._index, raw / fps)
        self._index += 1
        return truth
