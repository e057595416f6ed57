"""needle synth: export simulated ultrasound needle-insertion datasets in the GOT-10k layout."""
from __future__ import annotations

import argparse
import time

from needle.commands.common import add_json, add_out, add_seed, emit_json, prepare_out
from needle.errors import UserError

PRESET_HELP = ("quick: 6 short sequences (both media x 3 cases), seconds; "
               "paper: {phantom,tissue} x {in_plane_static,in_plane_moving,out_of_plane} x {0,30,60} deg x "
               "{0.4,1,2} mm/s x 2 repetitions = 108 videos of 120 mm insertions (518k frames at 30 fps), every "
               "10th frame's image stored with the full-rate trajectory (~52k JPEGs, ~4 GB, ~7 min on 2 cores); "
               "randomised: the paper's grid with each sequence's imaging drawn from the documented ranges "
               "(linear/convex probe, frame size, pixel spacing, speckle grain, dynamic range, gain/TGC, noise, "
               "blur, shaft/tip levels, gauge, JPEG quality) and a light mix of distractors (training data); "
               "hard-test: 18 whole insertions at full frame rate with randomised imaging, distractors, probe sway "
               "and tip-invisible stretches (a test set that separates trackers; every sequence in test.txt)")
RENDERER_HELP = ("fast: the precomputed-texture B-mode renderer (default); physics: per-element RF synthesis "
                 "and delay-and-sum (evaluation only: refused for the training presets paper and randomised)")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", default="quick", choices=("quick", "paper", "randomised", "hard-test"),
                        help=PRESET_HELP)
    parser.add_argument("--renderer", default="fast", choices=("fast", "physics"), help=RENDERER_HELP)
    add_out(parser, required=True)
    add_seed(parser)
    parser.add_argument("--preview", action="store_true", help="also write preview.png, a contact sheet of "
                                                                "sample frames with the ground-truth box")
    parser.add_argument("--workers", type=int, default=1, metavar="N",
                        help="parallel export processes (default 1)")
    parser.add_argument("--repetitions", type=int, default=None, metavar="N",
                        help="paper and randomised presets: repetitions per set-up (default 2)")
    parser.add_argument("--frame-step", type=int, default=None, metavar="K",
                        help="store every K-th frame's image (the full-rate trajectory is always kept)")
    parser.add_argument("--split", default=None, choices=("train", "val", "test"),
                        help="export only this split's sequences (the same split as the whole preset's)")
    parser.add_argument("--sequences", default=None, metavar="GLOB",
                        help="export only the sequences whose name matches this shell pattern, e.g. '*_50deg_*' "
                             "(splits stay those of the whole preset)")
    parser.add_argument("--max-frames", type=int, default=None, metavar="N",
                        help="only the first N raw frames of each sequence (e.g. a full-rate test window)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_json(parser)


def main(args: argparse.Namespace) -> int:
    from needle.drivers.sim.dataset_export import (PRESETS, check_renderer_for_preset, contact_sheet, export_dataset,
                                                   physics_renderer_class)

    if args.workers < 1:
        raise UserError(f"--workers {args.workers}: must be >= 1")
    if args.frame_step is not None and args.frame_step < 1:
        raise UserError(f"--frame-step {args.frame_step}: must be >= 1")
    if args.max_frames is not None and args.max_frames < 2:
        raise UserError(f"--max-frames {args.max_frames}: must be >= 2")
    if args.repetitions is not None and args.repetitions < 1:
        raise UserError(f"--repetitions {args.repetitions}: must be >= 1")
    if args.preset in ("paper", "randomised"):
        preset = PRESETS[args.preset](args.seed, repetitions=args.repetitions or 2)
    else:
        if args.repetitions is not None:
            raise UserError("--repetitions applies to --preset paper and randomised only")
        preset = PRESETS[args.preset](args.seed)
    check_renderer_for_preset(args.renderer, preset)
    if args.renderer == "physics":
        physics_renderer_class()   # refuse before the output folder is made
    if args.frame_step is not None:
        from dataclasses import replace
        preset = replace(preset, frame_step=args.frame_step)
    if args.sequences is not None:
        from fnmatch import fnmatchcase
        if not any(fnmatchcase(setup.name, args.sequences) for setup in preset.setups):
            raise UserError(f"--sequences {args.sequences!r} matches no sequence of preset {preset.name}; names "
                            f"look like {preset.setups[0].name}")
    out = prepare_out(args.out)
    started = time.perf_counter()
    summary = export_dataset(preset, out, seed=args.seed, workers=args.workers,
                             show_progress=not (args.no_progress or args.json), split=args.split,
                             max_frames=args.max_frames, renderer=args.renderer, sequences=args.sequences)
    summary["seconds"] = round(time.perf_counter() - started, 2)
    summary["out"] = str(out)
    if args.preview:
        summary["preview"] = str(contact_sheet([out / n for n in preview_names(out)], out / "preview.png"))
    if args.json:
        emit_json(summary)
    else:
        splits = ", ".join(f"{k} {v}" for k, v in summary["splits"].items())
        print(f"needle synth: {summary['sequences']} sequences, {summary['images']} images "
              f"({summary['raw_frames']} raw frames, {summary['absent_frames']} tip-absent = "
              f"{100 * summary['absent_fraction']:.1f} %) in {out} "
              f"[{splits}] in {summary['seconds']} s" + (f"; preview {summary['preview']}" if args.preview else ""))
    return 0


def preview_names(root) -> list[str]:
    """One sequence per medium x case (the middle one of each group), for the contact sheet."""
    from needle.drivers.sim.world import CASES, MEDIA

    names = sorted(line.strip() for line in (root / "list.txt").read_text().splitlines() if line.strip())
    picks = []
    for medium in MEDIA:
        for case in CASES:
            group = [n for n in names if n.startswith(f"{medium}_{case}_")]
            if group:
                picks.append(group[len(group) // 2])
    return picks or names[:6]
