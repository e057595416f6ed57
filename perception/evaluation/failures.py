"""Failure cases of one tracker, drawn: the frames of an evaluation with the largest tip errors, with
the ground truth (green) and the prediction (red), for a person to look at.

    python -m needle.perception.evaluation.failures --data data/hard_test_physics \
        --results results/physics --tracker mambaxctrack --out docs/failures_physics.png

Reads `needle eval`'s per-frame prediction files (predictions.py's layout) and the dataset, so it
re-draws any evaluation without running a tracker. The frames are picked spread out: the worst frame
of each sequence first, then the next worst at least `spacing` frames from those already picked, so
one long failure does not fill the sheet. Each panel says the sequence, frame, tip error (mm),
whether the tip was visible, and the tracker's status and confidence when it reported them.
"""
from __future__ import annotations

import argparse
import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from needle.errors import UserError
from needle.perception.datasets.got10k import Sequence, load_dataset
from needle.perception.evaluation.metrics import centre_error_px, tip_error_mm
from needle.perception.evaluation.predictions import REPETITION, sequence_folder, write_bytes_atomic

GREEN, RED, WHITE = (60, 220, 60), (40, 40, 255), (255, 255, 255)   # BGR


@dataclass(frozen=True)
class Failure:
    sequence: Sequence
    frame: int
    error_mm: float
    box: tuple[float, float, float, float]
    status: str
    confidence: float


def _read_lines(path: Path) -> list[str]:
    return path.read_text(encoding="utf-8").splitlines() if path.exists() else []


def tip_errors_mm(sequence: Sequence, boxes: np.ndarray) -> np.ndarray:
    """Box-centre distance to the ground-truth centre per frame, mm (px where the sequence has no
    spacing), as the evaluation scores it (inf for a non-finite box)."""
    if sequence.mm_per_px is None:
        return centre_error_px(boxes, sequence.boxes)
    return tip_error_mm(boxes, sequence.boxes, sequence.mm_per_px)


def load_run(results: Path, tracker: str, sequence: Sequence):
    """(boxes (N, 4), statuses, confidences) of one tracker on one sequence from the prediction files."""
    folder = sequence_folder(results, tracker, sequence.name)
    box_file = folder / f"{sequence.name}_{REPETITION}.txt"
    if not box_file.exists():
        raise UserError(f"{box_file}: no predictions of tracker {tracker!r} for {sequence.name}; "
                        "run needle eval --out on this dataset first")
    boxes = np.array([[float(v) for v in line.split(",")] for line in _read_lines(box_file)])
    if boxes.shape != (len(sequence), 4):
        raise UserError(f"{box_file}: {len(boxes)} boxes for a sequence of {len(sequence)} frames")
    statuses = _read_lines(folder / f"{sequence.name}_{REPETITION}_status.value")
    confidences = [float(v) if v else math.nan
                   for v in _read_lines(folder / f"{sequence.name}_{REPETITION}_confidence.value")]
    return boxes, statuses, confidences


def evaluated(results: Path, tracker: str, sequences: list[Sequence]) -> list[Sequence]:
    """The sequences of `sequences` that the evaluation in `results` ran `tracker` on (needle eval
    takes a dataset's test split where it has one)."""
    found = [s for s in sequences if sequence_folder(results, tracker, s.name).is_dir()]
    if not found:
        raise UserError(f"{results}: no predictions of tracker {tracker!r} for any sequence of this dataset; "
                        "check --tracker and --data, or run needle eval --out on this dataset first")
    return found


def pick_failures(results: Path, tracker: str, sequences: list[Sequence], count: int = 12,
                  spacing: int = 60) -> list[Failure]:
    """The `count` largest-error frames, spread over sequences and time (see the module docstring)."""
    candidates = []
    for sequence in sequences:
        boxes, statuses, confidences = load_run(results, tracker, sequence)
        errors = tip_errors_mm(sequence, boxes)
        errors[0] = -1.0    # the initialisation frame is given, not predicted
        for frame in np.argsort(-errors):
            if errors[frame] < 0:
                break
            candidates.append(Failure(sequence, int(frame), float(errors[frame]), tuple(boxes[frame]),
                                      statuses[frame] if frame < len(statuses) else "",
                                      confidences[frame] if frame < len(confidences) else math.nan))
    picked: list[Failure] = []
    for round_ in ("one per sequence", "spread"):
        for failure in sorted(candidates, key=lambda f: -f.error_mm):
            if len(picked) >= count:
                break
            same = [p for p in picked if p.sequence.name == failure.sequence.name]
            if round_ == "one per sequence" and same:
                continue
            if any(abs(p.frame - failure.frame) < spacing for p in same):
                continue
            picked.append(failure)
    return sorted(picked, key=lambda f: -f.error_mm)


def _panel(failure: Failure, size: int) -> np.ndarray:
    sequence = failure.sequence
    image = sequence.load_image(failure.frame)
    picture = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image.copy()
    for box, colour in ((sequence.boxes[failure.frame], GREEN), (failure.box, RED)):
        if all(math.isfinite(v) for v in box):
            x, y, w, h = box
            cx, cy = int(round(x + w / 2)), int(round(y + h / 2))
            cv2.rectangle(picture, (int(round(x)), int(round(y))), (int(round(x + w)), int(round(y + h))), colour, 2)
            cv2.drawMarker(picture, (cx, cy), colour, cv2.MARKER_CROSS, 14, 1)
    scale = size / max(picture.shape[:2])
    picture = cv2.resize(picture, (int(picture.shape[1] * scale), int(picture.shape[0] * scale)),
                         interpolation=cv2.INTER_AREA)
    panel = np.zeros((size + 34, size, 3), np.uint8)
    panel[34:34 + picture.shape[0], :picture.shape[1]] = picture
    visible = "tip invisible" if sequence.absent[failure.frame] else "tip visible"
    lines = (f"{sequence.name}", f"frame {failure.frame + 1}  {failure.error_mm:.1f} mm  {visible}"
             + (f"  {failure.status}" if failure.status else "")
             + ("" if math.isnan(failure.confidence) else f"  conf {failure.confidence:.2f}"))
    for row, text in enumerate(lines):
        cv2.putText(panel, text, (4, 13 + 15 * row), cv2.FONT_HERSHEY_SIMPLEX, 0.38, WHITE, 1, cv2.LINE_AA)
    return panel


def contact_sheet(failures: list[Failure], columns: int = 4, size: int = 320) -> np.ndarray:
    if not failures:
        raise UserError("no scored frames to draw")
    panels = [_panel(f, size) for f in failures]
    rows = -(-len(panels) // columns)
    height, width = panels[0].shape[:2]
    sheet = np.full((rows * height + 20, columns * width, 3), 20, np.uint8)
    for index, panel in enumerate(panels):
        r, c = divmod(index, columns)
        sheet[r * height:(r + 1) * height, c * width:(c + 1) * width] = panel
    cv2.putText(sheet, "green: ground truth   red: prediction", (6, sheet.shape[0] - 6),
                cv2.FONT_HERSHEY_SIMPLEX, 0.45, WHITE, 1, cv2.LINE_AA)
    return sheet


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m needle.perception.evaluation.failures", description=__doc__.split("\n")[0])
    parser.add_argument("--data", required=True, type=Path, help="the dataset the evaluation ran on")
    parser.add_argument("--results", required=True, type=Path, help="needle eval's --out folder")
    parser.add_argument("--tracker", required=True, help="the tracker label in that evaluation")
    parser.add_argument("--out", required=True, type=Path, help="PNG to write")
    parser.add_argument("--count", type=int, default=12)
    args = parser.parse_args(argv)
    try:
        sequences = evaluated(args.results, args.tracker, load_dataset(args.data))
        failures = pick_failures(args.results, args.tracker, sequences, args.count)
        ok, encoded = cv2.imencode(".png", contact_sheet(failures))
        write_bytes_atomic(args.out, encoded.tobytes())
    except UserError as error:
        parser.exit(2, f"error: {error}\n")
    for failure in failures:
        print(f"{failure.sequence.name} frame {failure.frame + 1}: {failure.error_mm:.2f} mm, "
              f"{'invisible' if failure.sequence.absent[failure.frame] else 'visible'}, {failure.status or '-'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
