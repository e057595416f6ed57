"""Simulator demo (open loop): the default set-up rendered to a run folder.

Tissue, in-plane with the probe following, 30 deg, 1 mm/s, bevel bending and lag/slip, one 2 s
stretch in which an occluder hides the tip. Writes the B-mode video, an overlay video with the
ground-truth box, and the ground truth as CSV and JSON. This was `needle run` before the closed
loop existed; it stays as a quick look at the simulated bench:

    python -m needle.drivers.sim.demo --out runs/sim-demo [--seed N] [--duration S]
"""
from __future__ import annotations

import argparse
import csv
import json
import sys
import time
from datetime import datetime
from pathlib import Path

import cv2

from needle.drivers.sim.render import Renderer
from needle.drivers.sim.sequences import SequenceSetup, frames, plan
from needle.errors import UserError

DEMO_OCCLUSION = (3.0, 5.0)   # s: the tip-invisible stretch


def _video_writer(folder: Path, stem: str, fps: float, size: tuple[int, int], colour: bool):
    for suffix, codec in ((".mp4", "mp4v"), (".avi", "MJPG")):
        path = folder / f"{stem}{suffix}"
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*codec), fps, size, colour)
        if writer.isOpened():
            return writer, path
        writer.release()
        path.unlink(missing_ok=True)
    raise UserError(f"{folder}: cannot open a video writer (neither mp4v nor MJPG is available in OpenCV)")


def run_demo(out: Path, seed: int = 0, duration: float = 8.0) -> dict:
    """Simulate and render the demo into the (existing, empty) folder `out`; returns the summary."""
    if not (0.5 <= duration <= 120):
        raise UserError(f"duration {duration}: allowed 0.5 to 120 s")
    setup = SequenceSetup(medium="tissue", case="in_plane_moving", angle_deg=30.0, speed=1e-3,
                          stroke=duration * 1e-3, seed=seed, occlusions=(DEMO_OCCLUSION,))
    sequence = plan(setup)
    geometry = sequence.world.image.geometry()
    fps = sequence.world.image.fps
    renderer = Renderer(geometry, sequence.medium, seed=sequence.render_seed)
    size = (geometry.width_px, geometry.height_px)
    raw_video, raw_path = _video_writer(out, "frames", fps, size, colour=False)
    overlay_video, overlay_path = _video_writer(out, "overlay", fps, size, colour=True)
    rows = []
    started = time.perf_counter()
    try:
        for world, index in frames(sequence):
            truth = world.ground_truth()
            image = renderer.render(world.snapshot())
            raw_video.write(image)
            overlay = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
            x, y, w, h = truth.box
            colour = (0, 0, 255) if truth.absent else (0, 255, 0)
            cv2.rectangle(overlay, (int(round(x)), int(round(y))), (int(round(x + w)), int(round(y + h))), colour, 1)
            text = (f"t {truth.t:5.2f} s  s {truth.encoder_depth * 1e3:6.2f} mm  lag "
                    f"{(truth.encoder_depth - truth.tip_arc_length) * 1e3:4.2f} mm  vis {truth.visibility:4.2f}")
            cv2.putText(overlay, text, (8, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
            overlay_video.write(overlay)
            probe = world.probe_pose()
            kinematic = world.kinematic_tip()
            rows.append({"frame": index, "t": truth.t, "encoder_depth_m": truth.encoder_depth,
                         "tip_arc_length_m": truth.tip_arc_length,
                         "tip_x_m": truth.tip_world[0], "tip_y_m": truth.tip_world[1], "tip_z_m": truth.tip_world[2],
                         "kinematic_tip_x_m": float(kinematic[0]), "kinematic_tip_z_m": float(kinematic[2]),
                         "probe_x_m": probe.x, "probe_y_m": probe.y, "probe_z_m": probe.z,
                         "u_px": truth.tip_px[0], "v_px": truth.tip_px[1],
                         "box_x": truth.box[0], "box_y": truth.box[1], "box_w": truth.box[2], "box_h": truth.box[3],
                         "elevation_offset_m": truth.elevation_offset, "visibility": truth.visibility,
                         "absent": int(truth.absent)})
    finally:
        raw_video.release()
        overlay_video.release()
    elapsed = time.perf_counter() - started
    with (out / "ground_truth.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    lags = [r["encoder_depth_m"] - r["tip_arc_length_m"] for r in rows]
    summary = {
        "mode": "simulator demo (open loop)",
        "setup": {"preset": "demo", **setup.categories}, "seed": seed, "frames": len(rows), "fps": fps,
        "sim_seconds": rows[-1]["t"], "wall_seconds": round(elapsed, 2),
        "absent_frames": sum(r["absent"] for r in rows), "occlusions_s": [list(DEMO_OCCLUSION)],
        "max_lag_mm": max(lags) * 1e3,
        "probe_travel_x_mm": (rows[-1]["probe_x_m"] - rows[0]["probe_x_m"]) * 1e3,
        "files": {"video": raw_path.name, "overlay": overlay_path.name, "ground_truth_csv": "ground_truth.csv",
                  "ground_truth_json": "ground_truth.json"},
        "mm_per_px": list(geometry.mm_per_px),
        "world": sequence.world.model_dump(mode="json"),
    }
    (out / "ground_truth.json").write_text(json.dumps({"summary": summary, "frames": rows}, indent=1) + "\n")
    return summary


def summary_line(summary: dict, out: Path) -> str:
    s = summary["setup"]
    return (f"simulator demo ({s['medium']}, {s['case']}, {s['angle_deg']:g} deg, {s['speed_mm_s']:g} mm/s): "
            f"{summary['frames']} frames / {summary['sim_seconds']:.1f} s sim in {summary['wall_seconds']} s, "
            f"tip absent in {summary['absent_frames']} frames, max lag {summary['max_lag_mm']:.2f} mm, "
            f"probe moved {summary['probe_travel_x_mm']:.1f} mm -> {out}")


def main(argv: list[str] | None = None) -> int:
    from needle.commands.common import add_out, add_seed, prepare_out

    parser = argparse.ArgumentParser(prog="python -m needle.drivers.sim.demo", description=__doc__.splitlines()[0])
    add_out(parser, help_text="run folder (default runs/sim-demo-<timestamp>)")
    add_seed(parser)
    parser.add_argument("--duration", type=float, default=8.0, metavar="S", help="simulated seconds (default 8)")
    args = parser.parse_args(argv)
    try:
        default = Path("runs") / f"sim-demo-{datetime.now().strftime('%Y%m%d-%H%M%S')}"
        out = prepare_out(args.out, default=default)
        print(summary_line(run_demo(out, args.seed, args.duration), out))
    except UserError as exc:
        print(f"sim demo: error: {exc}", file=sys.stderr)
        return exc.exit_code
    return 0


if __name__ == "__main__":
    sys.exit(main())
