"""Closed loop against the simulated bench of drivers.sim.world (bevel bending, compression lag,
stick-slip) with the simulated tracker standing in for perception."""
from __future__ import annotations

import numpy as np
import pytest

world_module = pytest.importorskip("needle.drivers.sim.world")

from needle.types import TipObservation

from needle.control.config import (AxisLimit, ControlConfig, NeedleKinematics, ProbeKinematics,
                                   StageLimits, SupervisorConfig, TrajectoryConfig)
from needle.control.controller import ControlLoop
from needle.drivers.sim.simulated_tracker import SimulatedTracker, SimulatedTrackerConfig
from needle.control.supervisor import Mode, Trigger

CYCLE = 1.0 / 240.0


def control_config_for(world, insertion=0.03) -> ControlConfig:
    c = world.config
    start = c.initial_depth
    target = world.entry + (start + insertion) * world.direction
    visible_half = c.beam_half_width * np.sqrt(1.0 - c.absent_below)  # where the tip counts as present
    return ControlConfig(
        needle=NeedleKinematics(entry_point=tuple(world.entry), direction=tuple(world.direction),
                                axial_lag_time=c.lag_time),
        probe=ProbeKinematics(slice_thickness=2 * visible_half),
        limits=StageLimits(needle=AxisLimit(position_min=0.0, position_max=0.15, max_velocity=0.01,
                                            max_acceleration=0.1, max_jerk=2.0),
                           probe_x=AxisLimit(position_min=-0.1, position_max=0.1, max_velocity=0.02,
                                             max_acceleration=0.2, max_jerk=4.0),
                           insertion_depth_limit=0.12),
        trajectory=TrajectoryConfig(cycle=CYCLE),
        supervisor=SupervisorConfig(target=tuple(target), probe_contact_z=0.0))


def test_insertion_into_the_simulated_world_lands_on_the_target():
    world = world_module.World(world_module.WorldConfig(slip_step=0.0), seed=3)
    config = control_config_for(world)
    loop = ControlLoop(config, geometry=world.geometry)
    loop.set_homed(True)
    tracker = SimulatedTracker(SimulatedTrackerConfig(latency=0.03, dropout_probability=0.05),
                               loop.estimator.imaging, seed=3)

    class Sample:  # what needle.types.EncoderSample carries
        def __init__(self, t, axis, position, velocity):
            self.t, self.axis, self.position, self.velocity = t, axis, position, velocity

    in_flight: list[TipObservation] = []
    loop.request(Trigger.START)
    k, settled_at = 0, None
    while k * CYCLE < 25.0:
        t = k * CYCLE
        for name, axis in world.axes.items():
            loop.add_encoder(Sample(t, name, axis.position, axis.velocity))
        if k % 8 == 0:
            loop.add_frame(t)
            in_flight.append(tracker.observe(t, world.needle_tip(), world.probe_pose(), k).observation)
        for obs in [o for o in in_flight if o.t_arrival <= t + 1e-12]:
            in_flight.remove(obs)
            loop.add_observation(obs, now=t)
        if k % 8 == 0:
            loop.plan(t)
        for c in loop.cycle(t + CYCLE):
            world.axes[c.axis].command(c.position, c.velocity)
        world.step(CYCLE)
        k += 1
        if loop.mode is Mode.TARGET_REACHED and settled_at is None:
            settled_at = t
        if settled_at is not None and t - settled_at > 3 * config.needle.axial_lag_time + 0.5:
            break  # the compression lag has relaxed
    changes = [e.data["to"] for e in loop.events if e.code == "MODE_CHANGE"]
    assert changes == ["HOMING", "APPROACH", "INSERT", "TARGET_REACHED"], changes
    assert not [e for e in loop.events if e.severity.value == "fault"]
    sup = loop.supervisor
    remaining = sup.needle.along_path_distance(world.needle_tip(), sup.target)
    assert abs(remaining) < 0.5e-3, f"settled tip {remaining * 1e3:.2f} mm from the target along the path"
    gt = world.ground_truth()
    assert not gt.absent and abs(gt.elevation_offset) < config.probe.slice_thickness / 2
