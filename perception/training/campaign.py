"""A training campaign: the runs one comparison needs (recipes x variants x seeds), trained a few at a
time in the background and picked up where they stopped, then evaluated together.

    python -m needle.perception.training.campaign perception/training/campaigns/comparison.toml
    python -m needle.perception.training.campaign FILE --status      # what is done, running, to do
    python -m needle.perception.training.campaign FILE --eval        # needle eval of every finished run

The campaign file (TOML) names the training data, the run folder root, how many runs train at once,
every run (name, recipe file relative to the campaign file, seed, optional variant) and the test sets
to evaluate on. A run is finished when its history has every epoch of its recipe and, where the recipe
calibrates, its calibration.json exists; a run with a last.pt continues from it (`needle train
--resume`); a run without one starts afresh. So the command can be stopped at any time (Ctrl-C, the
end of a session) and started again with nothing lost but the epoch in progress.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from pydantic import Field

from needle.child_process import SPAWN
from needle.config import StrictModel, read_toml, validate
from needle.errors import UserError
from needle.perception.training.config import train_config


class CampaignRun(StrictModel):
    name: str = Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
    recipe: str
    seed: int = Field(0, ge=0)
    variant: str | None = None


class TestSet(StrictModel):
    name: str = Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
    data: str
    max_sequences: int | None = Field(None, ge=1)


class Campaign(StrictModel):
    data: str
    out: str
    parallel: int = Field(2, ge=1, le=16)
    results: str = "results/campaign"
    baselines: list[str] = ["ncc"]           # extra `needle eval --tracker` entries
    # `needle eval --tracker-config` for the learned trackers (relative to the campaign file); the
    # settings must be chosen on data the campaign does not test on
    tracker_config: str | None = None
    # Table III: the runs are named baseline, v1 .. v7 and evaluated with `needle eval --ablation` (a
    # folder of links <run name>.pt to their model.pt), which adds the table of changes to the baseline.
    ablation: bool = False
    run: list[CampaignRun]
    test: list[TestSet] = []


@dataclass(frozen=True)
class RunState:
    run: CampaignRun
    folder: Path
    epochs_done: int
    epochs: int
    finished: bool
    resumable: bool


def load_campaign(path: Path) -> Campaign:
    campaign = validate(Campaign, read_toml(path), source=str(path))
    names = [r.name for r in campaign.run]
    if len(set(names)) != len(names):
        raise UserError(f"{path}: run names must be unique (got {names})")
    return campaign


def _resolve(base: Path, value: str) -> Path:
    path = Path(value)
    return path if path.is_absolute() or path.exists() else base / path


def run_state(campaign_file: Path, campaign: Campaign, run: CampaignRun) -> RunState:
    recipe = train_config(str(_resolve(campaign_file.parent, run.recipe)), variant=run.variant)
    folder = Path(campaign.out) / run.name
    history = folder / "history.json"
    done = len(json.loads(history.read_text())) if history.is_file() else 0
    calibrated = not recipe.calibrate or (folder / "calibration.json").is_file()
    return RunState(run, folder, done, recipe.epochs, done >= recipe.epochs and calibrated,
                    (folder / "last.pt").is_file())


def train_command(campaign_file: Path, campaign: Campaign, state: RunState) -> list[str]:
    """`needle train` arguments for a run (resuming where it has a last.pt)."""
    run = state.run
    command = ["train", "--data", campaign.data, "--out", str(state.folder),
               "--config", str(_resolve(campaign_file.parent, run.recipe)), "--seed", str(run.seed), "--quiet"]
    if run.variant:
        command += ["--variant", run.variant]
    if state.resumable:
        command += ["--resume", str(state.folder / "last.pt")]
    elif state.folder.exists() and any(state.folder.iterdir()):
        raise UserError(f"{state.folder}: has files but no last.pt to resume from; move it away to start afresh")
    return command


def _needle_in_child(argv: list[str], log: str) -> None:
    """A spawned child: `needle <argv>` with its output appended to `log`."""
    handle = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    os.dup2(handle, 1)
    os.dup2(handle, 2)
    from needle.cli import main as needle

    sys.exit(needle(argv))


def train_all(campaign_file: Path, campaign: Campaign, poll_s: float = 10.0) -> int:
    """Train every unfinished run, `parallel` at a time; returns the number that failed."""
    pending = [s for s in (run_state(campaign_file, campaign, r) for r in campaign.run) if not s.finished]
    running: list[tuple[RunState, object]] = []
    failed = 0
    try:
        while pending or running:
            while pending and len(running) < campaign.parallel:
                state = pending.pop(0)
                state.folder.parent.mkdir(parents=True, exist_ok=True)
                log = state.folder.parent / f"{state.run.name}.log"
                start = f"resume at epoch {state.epochs_done + 1}" if state.resumable else "start"
                print(f"train {state.run.name}: {start}", flush=True)
                process = SPAWN.Process(target=_needle_in_child, args=(train_command(campaign_file, campaign, state), str(log)),
                                        name=f"train {state.run.name}")
                process.start()
                running.append((state, process))
            time.sleep(poll_s)
            for item in list(running):
                state, process = item
                if not process.is_alive():
                    process.join()
                    running.remove(item)
                    ok = process.exitcode == 0
                    failed += not ok
                    log = state.folder.parent / f"{state.run.name}.log"
                    outcome = "finished" if ok else f"failed (exit {process.exitcode}), see {log}"
                    print(f"train {state.run.name}: {outcome}", flush=True)
    except KeyboardInterrupt:
        for _, process in running:       # they saw the Ctrl-C too; make sure they end
            process.join(30)
            if process.is_alive():
                process.terminate()
                process.join()
        print("stopped; run the same command again to continue", flush=True)
        return 130
    return failed


def status_lines(campaign_file: Path, campaign: Campaign) -> list[str]:
    lines = []
    for run in campaign.run:
        state = run_state(campaign_file, campaign, run)
        word = "finished" if state.finished else ("resumable" if state.resumable else "to do")
        lines.append(f"{run.name:<24} {word:<10} epochs {state.epochs_done}/{state.epochs}  ({state.folder})")
    return lines


def eval_commands(campaign_file: Path, campaign: Campaign) -> list[list[str]]:
    finished = [s for s in (run_state(campaign_file, campaign, r) for r in campaign.run) if s.finished]
    if not finished:
        raise UserError(f"{campaign_file}: no finished run to evaluate")
    if campaign.ablation:
        links = Path(campaign.results) / "checkpoints"
        links.mkdir(parents=True, exist_ok=True)
        for state in finished:
            link = links / f"{state.run.name}.pt"
            link.unlink(missing_ok=True)
            link.symlink_to((state.folder / "model.pt").resolve())
        trackers = ["--ablation", str(links)]
    else:
        trackers = [arg for s in finished for arg in ("--tracker", f"{s.run.name}={s.folder / 'model.pt'}")]
        trackers += [arg for name in campaign.baselines for arg in ("--tracker", name)]
    commands = []
    for test in campaign.test:
        command = ["eval", "--data", test.data, *trackers,
                   "--out", str(Path(campaign.results) / test.name)]
        if campaign.tracker_config:
            command += ["--tracker-config", str(_resolve(campaign_file.parent, campaign.tracker_config))]
        if test.max_sequences:
            command += ["--max-sequences", str(test.max_sequences)]
        commands.append(command)
    return commands


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m needle.perception.training.campaign",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("campaign", type=Path, help="campaign TOML file")
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument("--status", action="store_true", help="list the runs and their state, train nothing")
    mode.add_argument("--eval", action="store_true", help="evaluate every finished run on the test sets")
    mode.add_argument("--dry-run", action="store_true", help="print the commands instead of running them")
    args = parser.parse_args(argv)
    try:
        campaign = load_campaign(args.campaign)
        if args.status:
            print("\n".join(status_lines(args.campaign, campaign)))
            return 0
        if args.eval or args.dry_run:
            commands = eval_commands(args.campaign, campaign) if args.eval else [
                train_command(args.campaign, campaign, s) for s in
                (run_state(args.campaign, campaign, r) for r in campaign.run) if not s.finished]
            from needle.cli import main as needle
            for command in commands:
                print("needle " + " ".join(command), flush=True)
                if not args.dry_run and needle(command) != 0:
                    return 1
            return 0
        return 1 if train_all(args.campaign, campaign) else 0
    except UserError as error:
        parser.exit(2, f"error: {error}\n")


if __name__ == "__main__":
    raise SystemExit(main())
