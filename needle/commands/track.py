"""needle track: run the streaming tip tracker on a GOT-10k sequence folder or a video file.

    needle track --data data/quick/seq_0001 --out results/track_seq1
    needle track --data clip.mp4 --init-box 400,120,24,24 --out results/track_clip

Writes to --out: boxes.txt (one x,y,w,h line per frame, the first = the initialisation box, GOT-10k
style), confidence.txt (one value per frame; 1 for the initialisation frame) and summary.json
(frames, frames/s, mean tracker latency, checkpoint, model preset).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from types import SimpleNamespace

from needle.commands.common import add_checkpoint, add_data, add_json, add_out, emit_json, prepare_out
from needle.errors import DataError, UserError

VIDEO_SUFFIXES = {".mp4", ".avi", ".mov", ".mkv", ".m4v", ".mpg", ".mpeg", ".wmv"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_data(parser, required=True)
    add_out(parser, required=True)
    add_checkpoint(parser)
    add_json(parser)
    parser.add_argument("--init-box", metavar="X,Y,W,H", default=None,
                        help="initial tip box in px (required for a video; default for a sequence: its first "
                             "groundtruth.txt line)")
    parser.add_argument("--max-frames", type=int, default=None, metavar="N", help="stop after N frames")
    parser.add_argument("--random-weights", choices=("lite", "paper"), default=None,
                        help="smoke test only: an untrained model of this preset instead of a checkpoint "
                             "(boxes are meaningless)")
    parser.add_argument("--device", default="auto", help="torch device: auto (CUDA when present, else CPU), cpu, cuda")


def _parse_box(text: str) -> tuple[float, float, float, float]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 4 or values[2] <= 0 or values[3] <= 0:
        raise UserError(f"--init-box {text!r}: expected four numbers X,Y,W,H with W, H > 0")
    return values


def _frames_from_sequence(path: Path):
    from needle.perception.datasets.got10k import load_sequence
    sequence = load_sequence(path)
    if len(sequence) == 0:
        raise DataError(f"--data {path}: sequence has no frames")
    fps = sequence.fps or 30.0
    frames = (SimpleNamespace(image=sequence.load_image(i), t_acquired=i / fps, index=i) for i in range(len(sequence)))
    return frames, tuple(float(v) for v in sequence.boxes[0])


def _frames_from_video(path: Path):
    import cv2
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
    return frames(), None


def build_tracker(checkpoint: Path | None, random_weights: str | None, device: str):
    from needle.perception.tracker import Tracker, TrackerConfig
    config = TrackerConfig(device=device)
    if random_weights:
        from needle.perception.model import build_model, preset
        return Tracker(build_model(preset(random_weights)), config), f"random:{random_weights}"
    from needle.perception.shipped import default_checkpoint
    path = checkpoint if checkpoint is not None else default_checkpoint()
    if not path.is_file():
        hint = ("the shipped model is produced by `needle train` (not trained in this build yet); "
                "pass --checkpoint FILE") if checkpoint is None else "check the path"
        raise DataError(f"checkpoint {path}: file not found ({hint})")
    return Tracker.from_checkpoint(path, config), str(path)


def main(args: argparse.Namespace) -> int:
    data: Path = args.data
    if not data.exists():
        raise UserError(f"--data {data}: not found")
    if data.is_dir():
        frames, first_box = _frames_from_sequence(data)
    elif data.suffix.lower() in VIDEO_SUFFIXES:
        frames, first_box = _frames_from_video(data)
    else:
        raise UserError(f"--data {data}: expected a GOT-10k sequence folder or a video file "
                        f"({', '.join(sorted(VIDEO_SUFFIXES))})")
    init_box = _parse_box(args.init_box) if args.init_box else first_box
    if init_box is None:
        raise UserError(f"--data {data}: a video has no ground truth; pass --init-box X,Y,W,H")
    tracker, source = build_tracker(args.checkpoint, args.random_weights, args.device)
    out = prepare_out(args.out)
    boxes, confidences, latencies = [], [], []
    start = time.perf_counter()
    for count, frame in enumerate(frames):
        if args.max_frames is not None and count >= args.max_frames:
            break
        if count == 0:
            tracker.init(frame, init_box)
            boxes.append(init_box)
            confidences.append(1.0)
            continue
        observation = tracker.track(frame)
        boxes.append(observation.box)
        confidences.append(observation.confidence)
        latencies.append(observation.latency)
    elapsed = time.perf_counter() - start
    (out / "boxes.txt").write_text("".join(",".join(f"{v:.3f}" for v in box) + "\n" for box in boxes))
    (out / "confidence.txt").write_text("".join(f"{c:.4f}\n" for c in confidences))
    summary = {"data": str(data), "frames": len(boxes), "checkpoint": source,
               "model": tracker.model_config.name,
               "frames_per_s": (len(latencies) / sum(latencies)) if latencies else None,
               "mean_latency_s": (sum(latencies) / len(latencies)) if latencies else None,
               "wall_s": elapsed, "out": str(out)}
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    if args.json:
        emit_json(summary)
    else:
        fps = summary["frames_per_s"]
        print(f"tracked {len(boxes)} frames of {data} with {source}"
              + (f" at {fps:.1f} frames/s" if fps else "") + f"; results in {out}")
    return 0
