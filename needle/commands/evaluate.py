"""needle eval: run trackers over a dataset split and write metrics.json, tables, plots and the per-frame
predictions (GOT-10k results layout)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from needle.commands.common import add_checkpoint, add_data, add_json, add_out, bounded_int, emit_json, prepare_out
from needle.errors import UserError

DEFAULT_TRACKERS = ("mambaxctrack", "ncc")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_data(parser, required=True)
    parser.add_argument("--split", default=None,
                        help="split list to evaluate (train/val/test); default: test.txt if present, else all")
    parser.add_argument("--tracker", action="append", default=None, metavar="NAME[=CHECKPOINT]",
                        help="tracker to run (repeatable): 'ncc', 'mambaxctrack' (the --checkpoint model), "
                             "or LABEL=FILE for any checkpoint; default: mambaxctrack, ncc and the shipped "
                             "v3/v4 baselines when present")
    parser.add_argument("--ablation", type=Path, default=None, metavar="DIR",
                        help="evaluate every checkpoint *.pt in DIR (the Table III ablation set)")
    parser.add_argument("--coast", action="store_true",
                        help="let the learned trackers coast on their recent motion while confidence is low "
                             "(bounded, then 'lost'); off by default so the figures are the model's own. "
                             "metrics.json and the tables record the setting")
    parser.add_argument("--no-redetect", dest="redetect", action="store_false",
                        help="turn the learned trackers' wide re-detection off (on by default, as in the loop); "
                             "metrics.json and the tables record the setting")
    parser.add_argument("--tracker-config", type=Path, default=None, metavar="FILE",
                        help="TOML of tracker settings (perception/tracker.py TrackerConfig fields, e.g. "
                             "redetect_reach_boxes = 2.0) for the learned trackers; --coast / --no-redetect "
                             "apply on top. Every setting is recorded in metrics.json")
    parser.add_argument("--max-sequences", type=bounded_int(1), default=None, metavar="N", help="evaluate the first N only")
    add_checkpoint(parser)
    add_out(parser, required=True)
    add_json(parser)


def tracker_config(path: Path | None, coast: bool = False, redetect: bool = True):
    """The learned trackers' settings: the --tracker-config file (if any), then --coast / --no-redetect."""
    from needle.config import read_toml, validate
    from needle.perception.tracker import TrackerConfig

    data = read_toml(path) if path is not None else {}
    data = data | {"coast": coast or data.get("coast", False), "redetect": redetect and data.get("redetect", True)}
    return validate(TrackerConfig, data, source=str(path or "--coast / --no-redetect"))


def tracker_choices(specs: list[str] | None, checkpoint: Path | None, ablation: Path | None,
                    config=None) -> dict:
    """name -> TrackerChoice for the --tracker / --ablation arguments (learned trackers under `config`)."""
    from needle.perception.evaluation.predictions import check_tracker_label
    from needle.perception.evaluation.trackers import model_choice, ncc_choice

    choices = {}
    if ablation is not None:
        files = sorted(Path(ablation).glob("*.pt"))
        if not files:
            raise UserError(f"--ablation {ablation}: no *.pt checkpoints in that folder")
        for path in files:
            choices[path.stem] = model_choice(check_tracker_label(path.stem), path, config)
        return choices
    explicit = specs is not None
    for spec in specs or DEFAULT_TRACKERS:
        name, _, file = spec.partition("=")
        check_tracker_label(name)
        if file:
            choices[name] = model_choice(name, Path(file), config)
        elif name == "ncc":
            choices[name] = ncc_choice(name)
        elif name == "mambaxctrack":
            choices[name] = model_choice(name, checkpoint, config)
        else:
            raise UserError(f"--tracker {spec}: unknown tracker (use ncc, mambaxctrack or LABEL=CHECKPOINT)")
    if not explicit:
        from needle.perception.shipped import shipped_baselines

        for label, path in shipped_baselines().items():
            choices[label] = model_choice(label, path, config)
    return choices


def main(args: argparse.Namespace) -> int:
    from needle.perception.datasets.got10k import audit_frames, load_dataset
    from needle.perception.evaluation.grouping import resolve_groups
    from needle.perception.evaluation.predictions import write_predictions, write_text_atomic
    from needle.perception.evaluation.report import (all_tables, plot_curves, plot_reliability_diagram, to_json,
                                                     write_json)
    from needle.perception.evaluation.runner import evaluate
    from needle.perception.evaluation.trackers import check_frames

    split = args.split
    if split is None and (Path(args.data) / "test.txt").is_file():
        split = "test"
    config = tracker_config(args.tracker_config, args.coast, args.redetect)   # a bad file fails first
    sequences = load_dataset(args.data, split)
    if args.max_sequences:
        sequences = sequences[: args.max_sequences]
    audit_frames(sequences)           # every frame file complete, before hours of tracking
    choices = tracker_choices(args.tracker, args.checkpoint, args.ablation, config)
    for choice in choices.values():
        check_frames(choice, sequences)
    out = prepare_out(args.out)
    grouping = resolve_groups(sequences)
    if grouping.note():
        print(f"needle eval: {grouping.note()}", file=sys.stderr)

    from tqdm import tqdm
    bar = tqdm(total=len(sequences) * len(choices), unit="seq", disable=args.json, dynamic_ncols=True)

    def progress(tracker: str, sequence: str) -> None:
        bar.set_description(f"{tracker} {sequence}")
        bar.update(1)

    results = evaluate({name: c.factory for name, c in choices.items()}, sequences, progress, grouping)
    bar.close()
    settings = {name: c.settings for name, c in choices.items()}
    predictions = write_predictions(out, results)
    payload = to_json(results, {"data": str(args.data), "split": split or "all", "sequences": len(sequences),
                                "coast": config.coast, "redetect": config.redetect,
                                "tracker_config": config.model_dump(mode="json"), "grouping": grouping.to_json(),
                                "predictions": str(predictions.relative_to(out))}, settings)
    write_json(out / "metrics.json", payload)
    plot_curves(results, out)
    plot_reliability_diagram(results, out)
    tables = all_tables(results, ablation=args.ablation is not None, settings=settings)
    write_text_atomic(out / "tables.txt", tables + "\n")
    if args.json:
        emit_json({name: t["overall"] | {"fps": t["fps"], "coast": t["settings"].get("coast"),
                                         "ece": (t["confidence"] or {}).get("ece")}
                   for name, t in payload["trackers"].items()})
    else:
        print(tables)
        print(f"\nwrote {out / 'metrics.json'}, tables.txt, success.png, precision.png, reliability.png and the "
              f"per-frame predictions under {predictions} (GOT-10k results layout)")
    return 0
