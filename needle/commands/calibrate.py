"""needle calibrate: fit a checkpoint's confidence calibration on a dataset (--out: write the calibrated
copy), or measure the calibration it already has (no --out): the expected calibration error (ECE) of
the raw score and of the calibrated confidence, and the reliability table."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from needle.commands.common import add_checkpoint, add_json, add_seed, emit_json, prepare_out
from needle.errors import UserError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", type=Path, required=True, metavar="DIR",
                        help="dataset root or one sequence folder: the validation data to fit on, or any data "
                             "to measure on (never the data you report figures from, when fitting)")
    parser.add_argument("--split", default=None,
                        help="split list to use (train/val/test); default: val.txt when fitting and present, "
                             "else test.txt when measuring and present, else every sequence")
    add_checkpoint(parser)
    parser.add_argument("--out", type=Path, default=None, metavar="FILE",
                        help="write the calibrated checkpoint here (weights unchanged; may be --checkpoint itself "
                             "to update it in place); without --out nothing is fitted, only measured")
    parser.add_argument("--method", default="isotonic", choices=("isotonic", "platt"),
                        help="isotonic regression (default) or Platt scaling (temperature with a bias)")
    parser.add_argument("--probe-every", type=int, default=2, metavar="K",
                        help="one displaced-search probe every K frames (default 2)")
    parser.add_argument("--max-frames", type=int, default=None, metavar="N",
                        help="use the first N frames of each sequence only")
    parser.add_argument("--max-sequences", type=int, default=None, metavar="N", help="use the first N sequences")
    parser.add_argument("--report", type=Path, default=None, metavar="DIR",
                        help="also write calibration.json and reliability.png into DIR (a new folder)")
    add_seed(parser)
    add_json(parser)


def _sequences(args, fitting: bool):
    from needle.perception.datasets.got10k import is_sequence_folder, load_dataset

    split = args.split
    if split is None and not is_sequence_folder(args.data):
        preferred = "val" if fitting else "test"
        split = preferred if (Path(args.data) / f"{preferred}.txt").is_file() else None
    sequences = load_dataset(args.data, split)
    return sequences[: args.max_sequences] if args.max_sequences else sequences, split


def main(args: argparse.Namespace) -> int:
    from needle.perception.checkpoint import load_model, stored_calibration, write_calibration
    from needle.perception.calibration import plot_reliability
    from needle.perception.shipped import default_checkpoint
    from needle.perception.training.calibrate import calibration_figures, collect_samples, fit_calibration

    if args.probe_every < 1:
        raise UserError(f"--probe-every {args.probe_every}: must be >= 1")
    checkpoint = args.checkpoint or default_checkpoint()
    fitting = args.out is not None
    if fitting:
        _check_out(args.out, checkpoint)
    report = prepare_out(args.report) if args.report is not None else None
    model, meta = load_model(checkpoint)
    stored = stored_calibration(meta, checkpoint)
    sequences, split = _sequences(args, fitting)
    source = f"{args.data}" + (f" ({split} split)" if split else "")
    samples = collect_samples(model, sequences, probe_every=args.probe_every, seed=args.seed,
                              max_frames=args.max_frames)
    calibration = fit_calibration(samples, args.method, source) if fitting else stored
    figures = calibration_figures(samples, calibration)
    figures |= {"checkpoint": str(checkpoint), "data": source, "sequences": len(sequences),
                "calibration": calibration.method, "fitted_here": fitting,
                "correct_within_mm": calibration.correct_within_mm}
    if fitting:
        calibration = calibration.model_copy(update={"fitted_on": {**calibration.fitted_on,
                                                                    "ece_raw": figures["ece_raw"],
                                                                    "ece_calibrated": figures["ece_calibrated"]}})
        figures["out"] = str(write_calibration(checkpoint, args.out, calibration))
    if report is not None:
        (report / "calibration.json").write_text(json.dumps(figures, indent=2) + "\n")
        plot_reliability({"raw score": figures["reliability_raw"],
                          f"calibrated ({calibration.method})": figures["reliability_calibrated"]},
                         report / "reliability.png", title=f"Reliability on {Path(args.data).name}")
        figures["report"] = str(report)
    if args.json:
        emit_json(figures)
        return 0
    print(_summary(figures))
    return 0


def _check_out(out: Path, checkpoint: Path) -> None:
    """Before any work: --out is a file name, and an existing file is only replaced when it is the
    checkpoint being calibrated (updating it in place is asked for by naming it twice)."""
    if out.is_dir():
        raise UserError(f"--out {out}: is a folder; give the new checkpoint's file name")
    if out.exists() and out.resolve() != Path(checkpoint).resolve():
        raise UserError(f"--out {out}: file exists; choose a new name (or give --checkpoint {out} to update "
                        "that checkpoint in place)")


def _summary(figures: dict) -> str:
    what = "fitted on" if figures["fitted_here"] else "measured on"
    lines = [f"needle calibrate: {figures['calibration']} calibration {what} {figures['data']}: "
             f"{figures['frames']['all']} frames ({figures['frames']['streaming']} streaming, "
             f"{figures['frames']['probe']} displaced probes) of {figures['sequences']} sequences; "
             f"correct = tip within {figures['correct_within_mm']:g} mm"]
    for label in ("all", "streaming", "probe"):
        if label in figures["ece_raw"]:
            lines.append(f"  {label:9s} accuracy {figures['accuracy'][label]:.3f}  ECE raw {figures['ece_raw'][label]:.4f}"
                         f"  calibrated {figures['ece_calibrated'][label]:.4f}")
    if figures["fitted_here"]:
        lines.append("  (figures on the data it was fitted on; measure on other data without --out)")
        lines.append(f"  wrote {figures['out']}")
    if "report" in figures:
        lines.append(f"  report: {figures['report']}")
    return "\n".join(lines)
