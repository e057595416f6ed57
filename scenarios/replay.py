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
from needle.drivers.types import AxisStatus, EncoderSample
from needle.errors import DataError
from needle.events import Fault, Severity
from needle.perception.types import TipObservation
from needle.scenarios.recorder import SCENARIO
from needle.scenarios.runlog import LOG_NAME, read_run_log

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
        raise DataError(f"{run}: not a run folder (no {SCENARIO}; give the folder `needle run` wrote)")
    data = json.loads(path.read_text())
    control = validate(ControlConfig, data["control"], source=f"{path} [control]")
    world = validate(WorldConfig, data["scenario"]["world"], source=f"{path} [world]")
    return control, world, data["scenario"]["compare"]["estimator"]


def replay(run: Path) -> ReplayResult:
    run = Path(run)
    control, world, estimator = load_run_config(run)
    loop = ControlLoop(control, world.image.geometry(), estimator=estimator)
    loop.set_homed(True)
    result = ReplayResult()
    ended = False
    for record in read_run_log(run / LOG_NAME):
        topic, t, p = record
        if topic == "run/end":
            ended = True
        if not topic.startswith("control/"):
            continue
        kind = topic.split("/", 1)[1]
        t, p = p["at"], p["value"]
        if kind == "encoder":
            loop.add_encoder(EncoderSample(p["t"], p["axis"], p["position"], p["velocity"], _status(p.get("status"))))
        elif kind == "frame":
            loop.add_frame(t)
        elif kind == "observation":
            box = tuple(np.nan if v is None else v for v in p["box"])
            confidence = np.nan if p["confidence"] is None else p["confidence"]
            loop.add_observation(TipObservation(p["t_acquired"], box, confidence, p["latency"], p["frame_index"]),
                                 now=t)
        elif kind == "request":
            loop.request(Trigger(p["trigger"]))
        elif kind == "target":
            loop.set_target(p["point"])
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
                continue
            for mine, theirs in zip(commands, logged):
                difference = max(abs(mine.position - theirs["position"]), abs(mine.velocity - theirs["velocity"]))
                result.max_command_difference = max(result.max_command_difference, difference)
                if mine.axis != theirs["axis"] or difference > COMMAND_TOLERANCE:
                    result.command_mismatches.append({"t": t, "axis": theirs["axis"], "difference": difference})
    result.truncated = not ended
    return result
