"""needle eval: run trackers over a dataset split and write metrics.json, tables and plots."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from needle.commands.common import add_checkpoint, add_data, add_json, add_out, emit_json, prepare_out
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
    parser.add_argument("--max-sequences", type=int, default=None, metavar="N", help="evaluate the first N only")
    add_checkpoint(parser)
    add_out(parser, required=True)
    add_json(parser)


def _model_factory(checkpoint: Path | None):
    from needle.perception.shipped import default_checkpoint
    from needle.perception.tracker import Tracker

    path = checkpoint or default_checkpoint()
    if not Path(path).is_file():
        raise UserError(f"checkpoint {path} not found (train one with 'needle train' or pass --checkpoint FILE)")
    Tracker.from_checkpoint(path)   # fail early on a bad file, before any sequence runs
    return lambda: Tracker.from_checkpoint(path)


def tracker_factories(specs: list[str] | None, checkpoint: Path | None, ablation: Path | None) -> dict:
    from needle.perception.baselines.ncc import NCCTracker

    factories = {}
    if ablation is not None:
        files = sorted(Path(ablation).glob("*.pt"))
        if not files:
            raise UserError(f"--ablation {ablation}: no *.pt checkpoints in that folder")
        for path in files:
            factories[path.stem] = _model_factory(path)
        return factories
    explicit = specs is not None
    for spec in specs or DEFAULT_TRACKERS:
        name, _, file = spec.partition("=")
        if file:
            factories[name] = _model_factory(Path(file))
        elif name == "ncc":
            factories[name] = NCCTracker
        elif name == "mambaxctrack":
            factories[name] = _model_factory(checkpoint)
        else:
            raise UserError(f"--tracker {spec}: unknown tracker (use ncc, mambaxctrack or LABEL=CHECKPOINT)")
    if not explicit:
        from needle.perception.shipped import shipped_baselines

        for label, path in shipped_baselines().items():
            factories[label] = _model_factory(path)
    return factories


def main(args: argparse.Namespace) -> int:
    from needle.perception.datasets.got10k import load_dataset
    from needle.perception.evaluation.report import all_tables, plot_curves, to_json, write_json
    from needle.perception.evaluation.grouping import resolve_groups
    from needle.perception.evaluation.predictions import write_predictions
    from needle.perception.evaluation.runner import evaluate

    split = args.split
    if split is None and (Path(args.data) / "test.txt").is_file():
        split = "test"
    sequences = load_dataset(args.data, split)
    if args.max_sequences:
        sequences = sequences[: args.max_sequences]
    factories = tracker_factories(args.tracker, args.checkpoint, args.ablation)
    out = prepare_out(args.out)
    grouping = resolve_groups(sequences)
    if grouping.note():
        print(f"needle eval: {grouping.note()}", file=sys.stderr)

    from tqdm import tqdm
    bar = tqdm(total=len(sequences) * len(factories), unit="seq", disable=args.json, dynamic_ncols=True)

    def progress(tracker: str, sequence: str) -> None:
        bar.set_description(f"{tracker} {sequence}")
        bar.update(1)

    results = evaluate(factories, sequences, progress, grouping)
    bar.close()
    predictions = write_predictions(out, results)
    payload = to_json(results, {"data": str(args.data), "split": split or "all", "sequences": len(sequences),
                                "grouping": grouping.to_json(),
                                "predictions": str(predictions.relative_to(out))})
    write_json(out / "metrics.json", payload)
    plot_curves(results, out)
    tables = all_tables(results, ablation=args.ablation is not None)
    (out / "tables.txt").write_text(tables + "\n")
    if args.json:
        emit_json({name: t["overall"] | {"fps": t["fps"]} for name, t in payload["trackers"].items()})
    else:
        print(tables)
        print(f"\nwrote {out / 'metrics.json'}, tables.txt, success.png, precision.png and the per-frame "
              f"predictions under {predictions} (GOT-10k results layout)")
    return 0
