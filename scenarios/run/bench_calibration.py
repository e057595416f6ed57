"""The bench's needle calibration before a run: the registration (hand-eye) of the needle stage with
its stated errors, then a short calibration insertion imaged and tracked as in the run, fitted by
control.calibration.

In the simulator the registration is the hidden truth plus injected errors of the sizes the scenario's
`[calibration]` table states (World.registration), and the calibration insertion runs on a twin of the
bench (same needle and tissue model, another random stretch of it, the tissue held still as in a
breath-hold, no occluders) so the run's own timeline starts untouched. What comes out of here is all
the controller is given: `needle_calibration` returns a control.calibration.NeedleCalibration.
"""
from __future__ import annotations

import math

from needle.control.calibration import (CalibrationInsertion, NeedleCalibration, Registration, fit_insertion,
                                        from_registration)
from needle.control.kinematics import ImagingModel
from needle.drivers.sim.script import InsertionProgram, ScriptedInsertion
from needle.drivers.sim.world import World

TWIN_SEED_OFFSET = 0x7155    # the twin's slips and speckle differ from the run's


def registration(scenario, world: World) -> Registration:
    """The registration the bench reports (the simulator's truth plus the stated errors)."""
    section = scenario.calibration
    reg = world.registration(section.direction_error_deg, section.entry_error,
                             entry_offset=scenario.insertion.calibration_error, seed=scenario.seed)
    return Registration(reg.entry, reg.direction, reg.entry_sigma, reg.direction_sigma_deg)


def needle_calibration(scenario, world: World, imaging: ImagingModel, insert: bool = True) -> NeedleCalibration:
    """The calibration the controller gets: the registration, refined by the calibration insertion
    when the scenario asks for one (`calibration.method = "insertion"`, a simulated image source, and
    `insert`: `needle run --check` skips the insertion)."""
    section = scenario.calibration
    reg = registration(scenario, world)
    if section.method == "registration":
        return from_registration(reg, section.lag_prior)
    if not insert:
        return from_registration(reg, section.lag_prior, note="check only: the calibration insertion was not run")
    if scenario.source.kind != "sim":
        return from_registration(reg, section.lag_prior,
                                 note=f"source {scenario.source.kind}: no calibration insertion in the simulator")
    record = calibration_insertion(scenario, world, imaging, reg)
    return fit_insertion(record, reg, section.lag_prior)


def calibration_insertion(scenario, world: World, imaging: ImagingModel, reg: Registration) -> CalibrationInsertion:
    """Advance the twin's needle `calibration.stroke` at `calibration.speed`, then dwell
    `calibration.dwell`; the probe follows the registered direction as the case asks; every frame is
    tracked by the scenario's tracker (a fresh one) and kept where its confidence passes."""
    from needle.drivers.us_source.simulated import SimulatedScanner
    from needle.scenarios.run.tracker_choice import build_tracker

    section = scenario.calibration
    twin_config = world.config.model_copy(update={"occlusions": (), "tissue_motion_amplitude": (0.0, 0.0, 0.0)})
    twin = World(twin_config, seed=scenario.seed + TWIN_SEED_OFFSET)
    program = InsertionProgram(speed=section.speed, stroke=section.stroke, start_delay=section.settle)
    script = ScriptedInsertion(twin, program, direction=reg.direction)
    scanner = SimulatedScanner(twin, fps=scenario.source.fps, seed=scenario.seed + TWIN_SEED_OFFSET)
    tracker = build_tracker(scenario.tracker, twin, imaging, scenario.seed + TWIN_SEED_OFFSET)
    min_confidence = scenario.control.estimator.min_confidence
    frame_period, cycles = scenario.frame_period, scenario.clock.cycles_per_frame
    dt = frame_period / cycles
    frames = int(math.ceil((program.duration + section.dwell) / frame_period))
    encoder_t, encoder_depth, tip_t, tip_world = [twin.t], [twin.encoder_depth], [], []
    first = scanner.read()
    tracker.init(first, twin.ground_truth().box)      # the operator marks the tip once, as in the run
    for _ in range(frames):
        for _ in range(cycles):
            script.command(twin, lookahead=dt / 2.0)
            twin.step(dt)
            encoder_t.append(twin.t)
            encoder_depth.append(twin.encoder_depth)
        frame = scanner.read()
        observation = tracker.observe(frame)
        if not (observation.confidence >= min_confidence and all(map(math.isfinite, observation.tip))):
            continue
        axes = twin.axes
        pose = imaging.probe_pose(axes["probe_x"].position, axes["probe_y"].position, axes["probe_z"].position)
        tip_t.append(frame.t_acquired)
        tip_world.append(imaging.pixel_to_world(*observation.tip, pose))
    return CalibrationInsertion.from_lists(encoder_t, encoder_depth, tip_t, tip_world)
