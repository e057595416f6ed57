"""How far a tracker's confidence can be trusted on an evaluation set: expected calibration error (ECE)
and the reliability-diagram data, for the calibrated confidence and, where the tracker reports it, the
raw score. "Correct" is the calibration's own definition (perception/calibration.py, `correct_frames`):
the tip (box centre) within the calibration's radius (1 mm) of the ground truth, 4 px where a sequence
has no pixel spacing. Every scored frame counts (the initialisation frame does not), tip-invisible ones
included: there the confidence should be low."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from needle.perception.calibration import (CORRECT_WITHIN_MM, CORRECT_WITHIN_PX_WITHOUT_SPACING, ECE_BINS,
                                           correct_frames, expected_calibration_error_from_table,
                                           reliability_table)


@dataclass(frozen=True)
class Reliability:
    frames: int
    correct_within_mm: float
    fraction_correct: float
    ece: float
    table: list[dict]
    ece_raw: float | None = None        # None: the tracker reports no separate raw score
    table_raw: list[dict] | None = None
    uncalibrated: bool = False          # the confidence is the raw score on every frame (no calibration)

    def definition(self) -> str:
        return (f"correct = tip (box centre) within {self.correct_within_mm:g} mm of the ground truth "
                f"({CORRECT_WITHIN_PX_WITHOUT_SPACING:g} px where a sequence has no mm_per_px); "
                f"ECE over {ECE_BINS} equal-width confidence bins, weighted by frames; init frames not scored")

    def to_json(self) -> dict:
        return {"definition": self.definition(), "frames": self.frames, "correct_within_mm": self.correct_within_mm,
                "fraction_correct": self.fraction_correct, "ece": self.ece, "ece_raw": self.ece_raw,
                "bins": ECE_BINS, "confidence_is_raw": self.uncalibrated, "reliability": self.table,
                "reliability_raw": self.table_raw}


def reliability_of(runs, sequences: dict, within_mm: float = CORRECT_WITHIN_MM) -> Reliability:
    """Pool every scored frame of `runs` (runner.SequenceRun) against their sequences' ground truth."""
    confidence, raw, correct = [], [], []
    for run in runs:
        sequence = sequences[run.sequence]
        correct.append(correct_frames(run.boxes[1:], sequence.boxes[1:], sequence.mm_per_px, within_mm))
        confidence.append(np.asarray(run.confidences[1:], dtype=float))
        raw.append(np.full(len(run.boxes) - 1, np.nan) if run.raw_confidences is None
                   else np.asarray(run.raw_confidences[1:], dtype=float))
    correct = np.concatenate(correct) if correct else np.zeros(0, bool)
    confidence = np.concatenate(confidence) if confidence else np.zeros(0)
    raw = np.concatenate(raw) if raw else np.zeros(0)
    table = reliability_table(confidence, correct)
    has_raw = bool(raw.size > 0 and np.isfinite(raw).all())
    table_raw = reliability_table(raw, correct) if has_raw else None
    return Reliability(frames=int(correct.size), correct_within_mm=float(within_mm),
                       fraction_correct=float(correct.mean()) if correct.size else float("nan"),
                       ece=expected_calibration_error_from_table(table), table=table,
                       ece_raw=expected_calibration_error_from_table(table_raw) if has_raw else None,
                       table_raw=table_raw, uncalibrated=has_raw and bool(np.array_equal(raw, confidence)))
