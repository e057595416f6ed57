"""What a scenario resolves to before anything runs, checked without running and without touching any
folder: the injections, the control settings the runner derives from what the bench knows, and
whether the target can be reached and followed."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

from needle.control.calibration import NeedleCalibration
from needle.control.config import ControlConfig
from needle.control.kinematics import ImagingModel
from needle.control.reachability import Workspace, check_reachable
from needle.drivers.sim.world import World
from needle.scenarios.run.bench_calibration import needle_calibration
from needle.scenarios.run.control_setup import BenchKnowledge, control_config_for
from needle.scenarios.run.injections import InjectionPlan
from needle.scenarios.schema import Scenario


def bench_knowledge(scenario: Scenario, world: World, imaging: ImagingModel, insert: bool = True) -> BenchKnowledge:
    """What the simulated bench tells the controller: the needle calibration (registration with the
    scenario's stated errors, refined by a tracked calibration insertion on a twin of the bench), the
    probe's beam width and contact depth, and the target point as marked in the first image (the
    scenario places it on the nominal path; it is a point of the tissue)."""
    target = world.entry + scenario.insertion.target_depth * world.direction + np.asarray(scenario.insertion.target_offset)
    return BenchKnowledge(calibration=needle_calibration(scenario, world, imaging, insert=insert),
                          slice_thickness=2.0 * scenario.world.beam_half_width,
                          probe_contact_z=float(scenario.world.probe_start[2]),
                          target=tuple(float(v) for v in target),
                          static_probe=scenario.world.case == "in_plane_static")


@dataclass(frozen=True)
class CheckedScenario:
    """What a scenario resolves to before anything runs: its world and control settings."""

    scenario: Scenario
    world_config: object
    control_config: ControlConfig
    calibration: Optional[NeedleCalibration] = None

    def summary(self) -> str:
        workspace = Workspace(self.control_config)
        return (f"{self.scenario.name}: OK: the target needs {workspace.target_depth() * 1e3:.1f} mm of insertion "
                f"(depth limit {workspace.depth_limit() * 1e3:.1f} mm), its path stays in the probe's workspace, "
                f"insertion {self.scenario.insertion.speed * 1e3:g} mm/s, {len(self.scenario.injections)} injection(s) "
                f"inside the run's {self.scenario.clock.duration:g} s")


def check_scenario(scenario: Scenario, calibrate: bool = False) -> CheckedScenario:
    """Everything that can be known before a run, checked without running (and without touching any
    folder): injections (kinds, transport, inside the run), the control settings the runner derives,
    and whether the target can be reached and followed. Each problem is one ConfigError line.
    `calibrate`: run the calibration insertion (a run does; a check uses the registration alone)."""
    plan = InjectionPlan(scenario.injections)
    plan.check_transport(scenario.drives.transport)
    plan.check_times(scenario.clock.duration)
    world_config = plan.apply_to_world(scenario.world)
    world = World(world_config, seed=scenario.seed)
    imaging = ImagingModel.from_config(scenario.control.probe, world.geometry)
    bench = bench_knowledge(scenario, world, imaging, insert=calibrate)
    config = control_config_for(scenario, bench)
    target_key = ("insertion.target_depth / insertion.target_offset" if scenario.control_defaults
                  else "control.supervisor.target")
    check_reachable(config, world.geometry, scenario.world.initial_depth, f"scenario {scenario.name}", target_key,
                    prefix="control.")
    return CheckedScenario(scenario, world_config, config, bench.calibration)
