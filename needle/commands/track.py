"""needle track: run one tracker on one sequence folder or one video, for a person to look at.

    needle track --data data/quick/seq_0001 --out results/track_seq1
    needle track --data clip.mp4 --init-box 400,120,24,24 --out results/track_clip
    needle track --data data/quick/seq_0001 --tracker ncc --out results/track_ncc

Writes to --out: track.csv (one row per frame: frame, box x,y,w,h, confidence, raw_confidence, status, and
the error against the ground truth when the sequence has one), boxes.txt (one x,y,w,h line per frame, the
first = the initialisation box, GOT-10k style), confidence.txt (one value per frame; 1 for the
initialisation frame), overlay.mp4 (every frame with the ground-truth box, the tracker's box coloured by
status, its confidence and status) and summary.json (frames, frames/s, settings, errors).
"""
from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from needle.commands.common import (add_checkpoint, add_json, add_out, bounded_int, check_device, emit_json,
                                    prepare_out)
from needle.errors import DataError, UserError
from needle.perception.evaluation.predictions import write_text_atomic

VIDEO_SUFFIXES = {".mp4", ".avi", ".mov", ".mkv", ".m4v", ".mpg", ".mpeg", ".wmv"}
TRACKERS = ("mambaxctrack", "ncc")
CONFIDENCE_HELP = (
    "The confidence column: for a MambaXCTrack checkpoint with a calibration, the estimated probability "
    "that the tip is within the calibration's radius (1 mm) of the box centre; for a checkpoint without one "
    "(the summary says which) the raw score-map peak, which ranks frames but is not a probability; for ncc "
    "the peak normalised cross-correlation. raw_confidence is the model's score before calibration (empty "
    "for ncc). status: tracking (confidence at or above the tracker's threshold), low (below it), coasting "
    "(below it, --coast: the box is the last trusted one moved by the recent motion), lost (low for too "
    "long), redetected (the box comes from a wider search); ncc always reports tracking.")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = (parser.description or "") + ". " + CONFIDENCE_HELP
    parser.add_argument("--data", type=Path, required=True, metavar="PATH",
                        help="one sequence folder, or a video (a sequence's groundtruth.txt gives the initial box "
                             "and the error printed at the end)")
    add_out(parser, required=True)
    parser.add_argument("--tracker", choices=TRACKERS, default="mambaxctrack",
                        help="mambaxctrack (the --checkpoint model, default) or ncc (template matching)")
    add_checkpoint(parser)
    add_json(parser)
    parser.add_argument("--init-box", metavar="X,Y,W,H", default=None,
                        help="initial tip box in px (required for a video; default for a sequence: its first "
                             "groundtruth.txt line)")
    parser.add_argument("--max-frames", type=bounded_int(1), default=None, metavar="N", help="stop after N frames")
    parser.add_argument("--coast", action="store_true",
                        help="let the learned tracker coast on its recent motion while confidence is low "
                             "(bounded, then 'lost'); off by default")
    parser.add_argument("--no-video", action="store_true", help="do not write overlay.mp4")
    parser.add_argument("--random-weights", choices=("lite", "paper"), default=None,
                        help="smoke test only: an untrained model of this preset instead of a checkpoint "
                             "(boxes are meaningless)")
    parser.add_argument("--device", default="auto", help="torch device: auto (CUDA when present, else CPU), cpu, cuda")


def _parse_box(text: str) -> tuple[float, float, float, float]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 4 or not all(math.isfinite(v) for v in values) or values[2] <= 0 or values[3] <= 0:
        raise UserError(f"--init-box {text!r}: expected four finite numbers X,Y,W,H with W, H > 0")
    return values


def _open_video(path: Path):
    import cv2
    from needle.perception.datasets.got10k import require_regular_file
    require_regular_file(path, "--data video")      # a FIFO would block the reader forever
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        raise DataError(f"--data {path}: cannot open as a video")
    fps = capture.get(cv2.CAP_PROP_FPS) or 30.0

    def frames():
        index = 0
        while True:
            ok, image = capture.read()
            if not ok:
                break
            yield SimpleNamespace(image=cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), t_acquired=index / fps, index=index)
            index += 1
        capture.release()
    return frames(), fps


def _choice(args):
    from needle.perception.evaluation.trackers import model_choice, ncc_choice, random_model_choice
    from needle.perception.tracker import TrackerConfig

    if args.tracker == "ncc":
        if args.checkpoint or args.random_weights:
            raise UserError("--tracker ncc takes no --checkpoint or --random-weights")
        return ncc_choice()
    config = TrackerConfig(device=check_device(args.device), coast=args.coast)
    if args.random_weights:
        return random_model_choice(args.random_weights, config)
    return model_choice("mambaxctrack", args.checkpoint, config)


def main(args: argparse.Namespace) -> int:
    from needle.perception.evaluation.trackers import check_frames

    data: Path = args.data
    if not data.exists():
        raise UserError(f"--data {data}: not found")
    sequence = None
    if data.is_dir():
        from needle.perception.datasets.got10k import audit_frames, load_sequence
        from needle.perception.evaluation.runner import frames_of
        sequence = load_sequence(data)
        audit_frames([sequence])
        frames, fps = frames_of(sequence), sequence.fps or 30.0
    elif data.suffix.lower() in VIDEO_SUFFIXES:
        frames, fps = _open_video(data)
    else:
        raise UserError(f"--data {data}: expected one sequence folder (with groundtruth.txt) or a video file "
                        f"({', '.join(sorted(VIDEO_SUFFIXES))})")
    init_box = _parse_box(args.init_box) if args.init_box else (
        tuple(float(v) for v in sequence.boxes[0]) if sequence is not None else None)
    if init_box is None:
        raise UserError(f"--data {data}: a video has no ground truth; pass --init-box X,Y,W,H")
    choice = _choice(args)
    if sequence is not None:
        check_frames(choice, [sequence])
    tracker = choice.factory()
    out = prepare_out(args.out)
    rows = _track(tracker, frames, init_box, args.max_frames, fps, None if args.no_video else out / "overlay.mp4",
                  sequence)
    errors = _errors(rows, sequence)
    _write(out, rows, errors, sequence)
    summary = _summary(args, choice, rows, errors, out)
    write_text_atomic(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    if args.json:
        emit_json(summary)
    else:
        print(_report(summary, errors))
    return 0


def _track(tracker, frames, init_box, max_frames, fps, video_path, sequence) -> list[dict]:
    overlay = None
    rows = []
    truth = sequence.boxes if sequence is not None else None
    # the video is written under a temporary name and renamed when complete (never a cut file)
    partial = None if video_path is None else video_path.with_name(f".{video_path.stem}.partial{video_path.suffix}")
    complete = False
    try:
        for count, frame in enumerate(frames):
            if max_frames is not None and count >= max_frames:
                break
            start = time.perf_counter()
            if count == 0:
                tracker.init(frame, init_box)
                row = {"box": tuple(init_box), "confidence": 1.0, "raw_confidence": math.nan, "status": "init"}
            else:
                observation = tracker.track(frame)
                row = {"box": tuple(observation.box), "confidence": float(observation.confidence),
                       "raw_confidence": float(observation.raw_confidence), "status": observation.status}
            row["seconds"] = time.perf_counter() - start
            rows.append(row)
            if video_path is not None:
                if overlay is None:
                    from needle.commands.track_overlay import TrackOverlay
                    try:
                        overlay = TrackOverlay(partial, frame.image.shape[:2], fps)
                    except OSError as exc:
                        raise UserError(f"{exc} (OpenCV has no mp4v encoder here); pass --no-video") from None
                overlay.add_track(frame.image, count, truth[count] if truth is not None else None, row)
        complete = True
    finally:
        if overlay is not None:
            overlay.close()
            if complete and partial.is_file():
                partial.replace(video_path)
            else:
                partial.unlink(missing_ok=True)
    return rows


def _errors(rows: list[dict], sequence) -> dict | None:
    """Error against the ground truth on the tracked frames after the first (not scored)."""
    if sequence is None or len(rows) < 2:
        return None
    from needle.perception.evaluation.metrics import centre_error_px, score
    boxes = np.array([r["box"] for r in rows], dtype=float)
    truth = sequence.boxes[: len(rows)]
    keep = np.arange(len(rows)) > 0
    scores = score(boxes, truth, sequence.mm_per_px, mask=keep)
    pixels = centre_error_px(boxes[keep], truth[keep])
    visible = keep & ~sequence.absent[: len(rows)]
    return {"frames": scores.frames, "auc": scores.auc, "precision": scores.precision,
            "tip_error_px_mean": float(np.mean(pixels)), "tip_error_px_sd": float(np.std(pixels)),
            "tip_error_mm_mean": scores.tip_error_mm_mean, "tip_error_mm_sd": scores.tip_error_mm_sd,
            "visible_frames": int(visible.sum()),
            "per_frame_px": [math.nan] + centre_error_px(boxes[1:], truth[1:]).tolist()}


def _write(out: Path, rows: list[dict], errors: dict | None, sequence) -> None:
    write_text_atomic(out / "boxes.txt", "".join(",".join(f"{v:.3f}" for v in r["box"]) + "\n" for r in rows))
    write_text_atomic(out / "confidence.txt", "".join(f"{r['confidence']:.4f}\n" for r in rows))
    spacing = sequence.mm_per_px if sequence is not None else None
    header = ["frame", "x", "y", "w", "h", "confidence", "raw_confidence", "status"]
    if errors is not None:
        header += ["error_px"] + (["error_mm"] if spacing else [])
    lines = [",".join(header)]
    for index, r in enumerate(rows):
        cells = [str(index + 1), *(f"{v:.3f}" for v in r["box"]), f"{r['confidence']:.4f}",
                 "" if math.isnan(r["raw_confidence"]) else f"{r['raw_confidence']:.4f}", r["status"]]
        if errors is not None:
            px = errors["per_frame_px"][index]
            cells.append("" if math.isnan(px) else f"{px:.2f}")
            if spacing:
                offset = _offset_mm(r["box"], sequence.boxes[index], spacing)
                cells.append("" if index == 0 else f"{offset:.3f}")
        lines.append(",".join(cells))
    write_text_atomic(out / "track.csv", "\n".join(lines) + "\n")


def _offset_mm(box, truth, spacing) -> float:
    dx = (box[0] + box[2] / 2 - truth[0] - truth[2] / 2) * spacing[0]
    dy = (box[1] + box[3] / 2 - truth[1] - truth[3] / 2) * spacing[1]
    return math.hypot(dx, dy)


def _summary(args, choice, rows, errors, out) -> dict:
    tracked = [r["seconds"] for r in rows[1:]]
    statuses = {}
    for r in rows[1:]:
        statuses[r["status"]] = statuses.get(r["status"], 0) + 1
    return {"data": str(args.data), "frames": len(rows), "tracker": choice.name, "settings": choice.settings,
            "checkpoint": choice.settings.get("checkpoint"), "model": choice.settings.get("model"),
            "frames_per_s": (len(tracked) / sum(tracked)) if tracked and sum(tracked) > 0 else None,
            "mean_latency_s": (sum(tracked) / len(tracked)) if tracked else None,
            "statuses": statuses,
            "error": None if errors is None else {k: v for k, v in errors.items() if k != "per_frame_px"},
            "confidence": CONFIDENCE_HELP, "out": str(out)}


def _report(summary: dict, errors: dict | None) -> str:
    fps = summary["frames_per_s"]
    lines = [f"tracked {summary['frames']} frames of {summary['data']} with {summary['tracker']}"
             + (f" ({summary['checkpoint']})" if summary.get("checkpoint") else "")
             + (f" at {fps:.1f} frames/s" if fps else "")]
    if errors is not None:
        mm = (f"{errors['tip_error_mm_mean']:.2f} ± {errors['tip_error_mm_sd']:.2f} mm, "
              if errors["tip_error_mm_mean"] is not None else "")
        lines.append(f"against the ground truth ({errors['frames']} frames, the initialisation frame not scored): "
                     f"tip error {mm}{errors['tip_error_px_mean']:.1f} ± {errors['tip_error_px_sd']:.1f} px, "
                     f"AUC {100 * errors['auc']:.1f} %, P {100 * errors['precision']:.1f} %")
    if summary["statuses"]:
        total = sum(summary["statuses"].values())
        lines.append("status: " + ", ".join(f"{s} {100 * n / total:.1f} %" for s, n in sorted(summary["statuses"].items())))
    lines.append(f"results in {summary['out']} (track.csv, boxes.txt, confidence.txt, summary.json"
                 + (", overlay.mp4)" if (Path(summary["out"]) / "overlay.mp4").is_file() else ")"))
    lines.append(CONFIDENCE_HELP)
    return "\n".join(lines)
