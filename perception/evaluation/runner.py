"""Run trackers over dataset sequences and score them: overall, per sequence, per category
(medium x case, as the paper's Table I), per medium (Table II) and on tip-invisible frames."""
from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Callable, Iterable

import numpy as np

from needle.types import Frame, TipTracker
from needle.geometry import ImageGeometry
from needle.perception.datasets.got10k import Sequence
from needle.perception.calibration import CORRECT_WITHIN_MM
from needle.perception.evaluation.grouping import Grouping, resolve_groups
from needle.perception.evaluation.reliability import Reliability, reliability_of
from needle.perception.evaluation.metrics import Scores, mean_scores, score

TrackerFactory = Callable[[], TipTracker]
INIT_STATUS = "init"


@dataclass(frozen=True)
class SequenceRun:
    """One tracker's boxes on one sequence. Index 0 is the initialisation frame (given, not scored).
    `frame_seconds[0]` is the initialisation's time; `track_seconds` sums the tracked frames only.
    `raw_confidences` and `statuses` are there when the tracker reports them."""

    sequence: str
    categories: dict
    boxes: np.ndarray
    confidences: np.ndarray
    track_seconds: float
    frame_seconds: np.ndarray | None = None
    raw_confidences: np.ndarray | None = None
    statuses: tuple[str, ...] | None = None


@dataclass
class TrackerResult:
    name: str
    runs: list[SequenceRun] = field(default_factory=list)
    overall: Scores | None = None            # AUC / P / P_norm: mean over sequences
    overall_pooled: Scores | None = None     # the same, pooled over frames
    per_sequence: dict[str, Scores] = field(default_factory=dict)
    per_category: dict[str, Scores] = field(default_factory=dict)
    per_medium: dict[str, Scores] = field(default_factory=dict)
    invisible: Scores | None = None
    reacquisition: Scores | None = None      # visible frames just after an invisible stretch
    reliability: Reliability | None = None
    statuses: dict[str, int] = field(default_factory=dict)   # scored frames per status, when reported

    @property
    def fps(self) -> float:
        frames = sum(len(r.boxes) - 1 for r in self.runs)
        seconds = sum(r.track_seconds for r in self.runs)
        return frames / seconds if seconds > 0 else float("nan")


def frames_of(sequence: Sequence) -> Iterable[Frame]:
    """The sequence's stored images as Frames on the recorded clock (fps from meta, else 30)."""
    fps = sequence.fps or 30.0
    spacing = sequence.mm_per_px
    geometry = None
    for index in range(len(sequence)):
        image = sequence.load_image(index)   # checks that every frame has the first one's size
        if geometry is None:
            h, w = image.shape
            geometry = (ImageGeometry(w, h, spacing[0] * 1e-3, spacing[1] * 1e-3) if spacing
                        else ImageGeometry(w, h))
        raw = int(sequence.raw_index[index])
        yield Frame(image=image, t_acquired=raw / fps, geometry=geometry, source_id=sequence.name, index=raw)


def run_sequence(tracker: TipTracker, sequence: Sequence) -> SequenceRun:
    n = len(sequence)
    boxes = np.zeros((n, 4))
    confidences = np.ones(n)
    raw = np.full(n, np.nan)
    statuses = [INIT_STATUS] + [""] * (n - 1)
    frame_seconds = np.zeros(n)
    for index, frame in enumerate(frames_of(sequence)):
        start = time.perf_counter()
        if index == 0:
            tracker.init(frame, tuple(sequence.boxes[0]))
            frame_seconds[0] = time.perf_counter() - start
            boxes[0] = sequence.boxes[0]
            continue
        observation = tracker.track(frame)
        frame_seconds[index] = time.perf_counter() - start
        boxes[index] = observation.box
        confidences[index] = observation.confidence
        raw[index] = _optional_float(getattr(observation, "raw_confidence", None))
        status = getattr(observation, "status", None)
        statuses[index] = "" if status is None else str(getattr(status, "value", status))
    return SequenceRun(sequence.name, sequence.categories, boxes, confidences, float(frame_seconds[1:].sum()),
                       frame_seconds=frame_seconds,
                       raw_confidences=raw if np.isfinite(raw[1:]).any() else None,
                       statuses=tuple(statuses) if all(statuses[1:]) and n > 1 else None)


def _optional_float(value) -> float:
    return float("nan") if value is None else float(value)


REACQUISITION_FRAMES = 30


def reacquisition_mask(absent: np.ndarray, frames: int = REACQUISITION_FRAMES) -> np.ndarray:
    """The first `frames` frames after each tip-invisible stretch ends (visible frames only): where a
    tracker must find the tip again."""
    absent = np.asarray(absent, dtype=bool)
    mask = np.zeros(len(absent), dtype=bool)
    ends = np.flatnonzero(absent[:-1] & ~absent[1:]) + 1    # first visible frame after a stretch
    for end in ends:
        mask[end:end + frames] = True
    return mask & ~absent


def score_runs(name: str, runs: list[SequenceRun], sequences: dict[str, Sequence],
               grouping: Grouping | None = None, correct_within_mm: float = CORRECT_WITHIN_MM) -> TrackerResult:
    grouping = grouping or resolve_groups(list(sequences.values()))
    result = TrackerResult(name=name, runs=runs)
    result.reliability = reliability_of(runs, sequences, correct_within_mm)
    if runs and all(run.statuses is not None for run in runs):
        result.statuses = dict(Counter(status for run in runs for status in run.statuses[1:]))
    by_category: dict[str, list[Scores]] = {}
    by_medium: dict[str, list[Scores]] = {}
    invisible, reacquisition = [], []
    for run in runs:
        sequence = sequences[run.sequence]
        scored = np.ones(len(sequence), dtype=bool)
        scored[0] = False   # the initialisation frame is not scored
        scores = score(run.boxes, sequence.boxes, sequence.mm_per_px, mask=scored)
        result.per_sequence[run.sequence] = scores
        medium, case = grouping.of(run.sequence)
        by_category.setdefault(f"{medium}/{case}", []).append(scores)
        by_medium.setdefault(medium, []).append(scores)
        invisible.append(score(run.boxes, sequence.boxes, sequence.mm_per_px, mask=scored & sequence.absent))
        reacquisition.append(score(run.boxes, sequence.boxes, sequence.mm_per_px,
                                   mask=scored & reacquisition_mask(sequence.absent)))
    result.overall = mean_scores(list(result.per_sequence.values()))
    result.overall_pooled = mean_scores(list(result.per_sequence.values()), by_frames=True)
    result.per_category = {k: mean_scores(v) for k, v in sorted(by_category.items())}
    result.per_medium = {k: mean_scores(v) for k, v in sorted(by_medium.items())}
    # Few sequences have invisible frames, so that subset pools frames rather than averaging videos.
    result.invisible = mean_scores(invisible, by_frames=True)
    result.reacquisition = mean_scores(reacquisition, by_frames=True)
    return result


def evaluate(trackers: dict[str, TrackerFactory], sequences: list[Sequence],
             progress: Callable[[str, str], None] | None = None,
             grouping: Grouping | None = None) -> dict[str, TrackerResult]:
    """Run every tracker on every sequence (same frames for all) and score them, grouped by medium and
    case as `grouping` says (default: read from the sequences' meta.json)."""
    by_name = {s.name: s for s in sequences}
    if len(by_name) != len(sequences):
        raise ValueError("sequence names must be unique")
    grouping = grouping or resolve_groups(sequences)
    results = {}
    for name, factory in trackers.items():
        runs = []
        within_mm = CORRECT_WITHIN_MM
        for sequence in sequences:
            if progress:
                progress(name, sequence.name)
            tracker = factory()
            # "correct" is what the tracker's own calibration estimates the probability of
            within_mm = getattr(getattr(tracker, "calibration", None), "correct_within_mm", within_mm)
            runs.append(run_sequence(tracker, sequence))
        results[name] = score_runs(name, runs, by_name, grouping, within_mm)
    return results
