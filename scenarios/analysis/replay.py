"""`needle replay RUN`: feed a logged run's control inputs, in their logged order, to a fresh control
layer built from the run's own configuration, and check that it makes the same decisions (mode at
every plan step, every drive-cycle command). Works on a log cut short by a crash, up to its end."""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from needle.config import validate
from needle.control.config import ControlConfig
from needle.control.controller import ControlLoop
from needle.control.supervisor import Trigger
from needle.drivers.sim.world import WorldConfig
from needle.types import AxisStatus, EncoderSample, TipObservation
from needle.errors import DataError
from needle.events import Fault, Severity
from needle.scenarios.record.recorder import SCENARIO
from needle.scenarios.schema import ComparisonSection
from needle.scenarios.record.runlog import LOG_NAME, LogDamagedError, read_run_log

COMMAND_TOLERANCE = 1e-9   # m, m/s: a replay on the same build reproduces the commands exactly


@dataclass
class ReplayResult:
    plans: int = 0
    cycles: int = 0
    mode_mismatches: list = field(default_factory=list)
    command_mismatches: list = field(default_factory=list)
    max_command_difference: float = 0.0
    truncated: bool = False

    @property
    def reproduced(self) -> bool:
        return not self.mode_mismatches and not self.command_mismatches

    def summary(self) -> dict:
        return {"reproduced": self.reproduced, "plan_steps": self.plans, "drive_cycles": self.cycles,
                "mode_mismatches": len(self.mode_mismatches), "command_mismatches": len(self.command_mismatches),
                "max_command_difference": self.max_command_difference, "log_complete": not self.truncated,
                "first_mismatches": (self.mode_mismatches + self.command_mismatches)[:5]}


def _status(value) -> AxisStatus:
    status = AxisStatus.NONE
    for name in str(value or "").split("|"):
        if name and name in AxisStatus.__members__:
            status |= AxisStatus[name]
    return status


def load_run_config(run: Path) -> tuple[ControlConfig, WorldConfig, str]:
    path = Path(run) / SCENARIO
    if not path.is_file():
        raise DataError(f"{run}: not a run folder (no {SCENARIO} as a regular file; give the folder `needle run` "
                        "wrote)")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        control = validate(ControlConfig, data["control"], source=f"{path} [control]")
        world = validate(WorldConfig, data["scenario"]["world"], source=f"{path} [world]")
        compare = validate(ComparisonSection, data["scenario"]["compare"], source=f"{path} [compare]")
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataError(f"{path}: not valid JSON ({exc}); the run's settings are damaged") from None
    except (KeyError, TypeError) as exc:
        raise DataError(f"{path}: not a run's settings (missing or malformed {exc}); the file is damaged") from None
    return control, world, compare.estimator


def replay(run: Path) -> ReplayResult:
    run = Path(run)
    control, world, estimator = load_run_config(run)
    loop = ControlLoop(control, world.image.geometry(), estimator=estimator)
    loop.set_homed(True)
    result = ReplayResult()
    ended = False
    records = read_run_log(run / LOG_NAME)
    try:
        for index, record in enumerate(records):
            ended = _replay_record(loop, result, record, index) or ended
    except LogDamagedError as exc:
        raise LogDamagedError(f"{exc}: the log is damaged, not cut short by a crash; replay checked "
                              f"{result.plans} plan steps and {result.cycles} drive cycles before the damage, "
                              "so nothing after it can be said to reproduce (use an intact copy)") from None
    if result.plans == 0 and result.cycles == 0:
        raise DataError(f"{run / LOG_NAME}: nothing to check: the log holds no plan steps and no drive cycles "
                        "(the run stopped before its control loop ran)")
    result.truncated = not ended
    return result


def _replay_record(loop: ControlLoop, result: ReplayResult, record, index: int) -> bool:
    """Feed one logged record to `loop`; True for the run's end record."""
    try:
        return _apply(loop, result, record)
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise LogDamagedError(f"log record {index} ({record.topic}) is malformed or not one this build replays "
                              f"({type(exc).__name__}: {exc})") from None


def _apply(loop: ControlLoop, result: ReplayResult, record) -> bool:
    topic, t, p = record
    if not topic.startswith("control/"):
        return topic == "run/end"
    kind = topic.split("/", 1)[1]
    t, p = p["at"], p["value"]
    if kind == "encoder":
        loop.add_encoder(EncoderSample(p["t"], p["axis"], p["position"], p["velocity"], _status(p.get("status"))))
    elif kind == "frame":
        loop.add_frame(t)
    elif kind == "observation":
        box = tuple(np.nan if v is None else v for v in p["box"])
        confidence = np.nan if p["confidence"] is None else p["confidence"]
        echo = p.get("echo")
        loop.add_observation(TipObservation(p["t_acquired"], box, confidence, p["latency"], p["frame_index"],
                                            echo=np.nan if echo is None else echo), now=t)
    elif kind == "request":
        loop.request(Trigger(p["trigger"]))
    elif kind == "target":
        loop.set_target(p["point"], t)
    elif kind == "fault":
        loop.supervisor.report_fault(Fault(p["t"], p["source"], p["code"], p["message"], Severity(p["severity"]),
                                           p.get("data") or {}, p.get("reaction", "")))
    elif kind == "plan":
        step = loop.plan(t)
        result.plans += 1
        if step.mode.value != p["mode"]:
            result.mode_mismatches.append({"t": t, "logged": p["mode"], "replayed": step.mode.value})
    elif kind == "cycle":
        commands = loop.cycle(t)
        result.cycles += 1
        logged = p["commands"]
        if len(logged) != len(commands):
            result.command_mismatches.append({"t": t, "logged": len(logged), "replayed": len(commands)})
            return False
        for mine, theirs in zip(commands, logged):
            difference = max(abs(mine.position - theirs["position"]), abs(mine.velocity - theirs["velocity"]))
            result.max_command_difference = max(result.max_command_difference, difference)
            if mine.axis != theirs["axis"] or difference > COMMAND_TOLERANCE:
                result.command_mismatches.append({"t": t, "axis": theirs["axis"], "difference": difference})
    return False
