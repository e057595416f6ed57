"""Jerk-limited setpoints at the drive cycle rate (ruckig), from the MPC's references.

Each MPC step gives, per axis, the state it plans one MPC step ahead; ruckig takes the drives
there along a jerk-limited profile (not sooner than one MPC step, so the setpoints follow the plan
rather than rush ahead of it), and is re-targeted at the next MPC step.

ruckig's community version has no position limits and computes intermediate waypoints in a cloud
service: we never set `intermediate_positions` (no waypoints ever leave the machine), we clamp the
targets into the software limits ourselves, and we check every setpoint it returns; a setpoint
outside the limits, or a ruckig error, becomes a full-deceleration brake and an Event.
"""
from __future__ import annotations

from typing import Callable, Iterable, Mapping, Optional

import numpy as np
from ruckig import (ControlInterface, InputParameter, OutputParameter, Result, Ruckig, RuckigError,
                    Synchronization)

from needle.events import Event, Severity

from needle.control.config import ControlConfig
from needle.control.kinematics import brake
from needle.types import AXES, StageCommand

SOURCE = "control.trajectory"
_OK = (Result.Working, Result.Finished)
TARGET_MARGIN = 0.02


class TrajectoryGenerator:
    def __init__(self, config: ControlConfig, on_event: Optional[Callable[[Event], None]] = None):
        self.config = config
        self.cycle = config.trajectory.cycle
        self.on_event = on_event
        limits = [config.limits.axis(a) for a in AXES]
        self.position_min = np.array([lim.position_min for lim in limits])
        self.position_max = np.array([lim.position_max for lim in limits])
        self.position_max[0] = min(self.position_max[0], config.limits.insertion_depth_limit)
        # the setpoints keep clear of the velocity limit by the drives' catch-up allowance; the safety
        # layer and the metrics check the stages' own velocities against the full limit
        self.max_velocity = np.array([config.planned_max_velocity(a) for a in AXES])
        # the needle never exceeds the scenario's insertion speed range (the safety layer checks it too)
        self.max_velocity[0] = min(self.max_velocity[0], config.supervisor.insertion_speed_range[1])
        self.max_acceleration = np.array([lim.max_acceleration for lim in limits])
        self.max_jerk = np.array([lim.max_jerk for lim in limits])
        self._otg = Ruckig(len(AXES), self.cycle)
        self._input = InputParameter(len(AXES))
        self._output = OutputParameter(len(AXES))
        inp = self._input
        inp.max_velocity = list(self.max_velocity)
        inp.max_acceleration = list(self.max_acceleration)
        inp.max_jerk = list(self.max_jerk)
        inp.synchronization = Synchronization.Time
        inp.minimum_duration = config.mpc.dt
        self.reset({a: 0.0 for a in AXES})

    @property
    def input(self) -> InputParameter:
        return self._input

    def reset(self, positions: Mapping[str, float], velocities: Mapping[str, float] | None = None) -> None:
        """Start from the measured state (at rest unless velocities are given); target = here."""
        velocities = velocities or {a: 0.0 for a in AXES}
        inp = self._input
        inp.current_position = [float(positions[a]) for a in AXES]
        inp.current_velocity = [float(velocities[a]) for a in AXES]
        inp.current_acceleration = [0.0] * len(AXES)
        inp.target_position = list(inp.current_position)
        inp.target_velocity = [0.0] * len(AXES)
        inp.target_acceleration = [0.0] * len(AXES)
        self.stop()  # at rest until the first target

    def set_target(self, targets: Mapping[str, tuple], hold: Iterable[str] = ()) -> None:
        """New reference (position, velocity[, acceleration]) per axis, clamped into the limits; at a
        clamped position the target velocity and acceleration are zero (arrive at the limit at rest).
        Axes in `hold` are brought to rest instead (velocity control, not synchronised): a position
        target with a minimum duration would make a standing axis wander."""
        p = np.array([targets[a][0] for a in AXES], float)
        v = np.clip(np.array([targets[a][1] for a in AXES], float), -self.max_velocity, self.max_velocity)
        acc = np.clip(np.array([targets[a][2] if len(targets[a]) > 2 else 0.0 for a in AXES], float),
                      -self.max_acceleration, self.max_acceleration)
        clamped = np.clip(p, self.position_min, self.position_max)
        v[clamped != p] = 0.0
        acc[clamped != p] = 0.0
        # a target accelerating at a velocity limit would have to pass it (ruckig refuses such a
        # target): keep v + a|a| / (2 j), where the velocity ends up, inside the limits
        # (targets stay TARGET_MARGIN inside the velocity limit, so that ruckig's own states on the
        # way keep a margin too and never start a cycle already committed to passing the limit)
        v_cap = self.max_velocity * (1.0 - TARGET_MARGIN)
        v = np.clip(v, -v_cap, v_cap)
        # a target moving towards a position limit must be able to stop before it: cap the speed so that
        # a jerk-limited stop from it, d(v) = v^2 / (2 a) + |v| a / (2 j), fits in the room left
        # (otherwise ruckig would have to leave the limits and the generator falls back to a hard brake)
        toward = np.where(v >= 0, self.position_max - clamped, clamped - self.position_min)
        room = np.maximum(toward, 0.0)
        c, b = 1.0 / (2.0 * self.max_acceleration), self.max_acceleration / (2.0 * self.max_jerk)
        v_room = (-b + np.sqrt(b * b + 4.0 * c * room)) / (2.0 * c) * (1.0 - TARGET_MARGIN)
        capped = np.abs(v) > v_room
        v = np.sign(v) * np.minimum(np.abs(v), v_room)
        acc[capped | (room <= 0.0)] = 0.0
        headroom = np.maximum(v_cap - np.sign(acc) * v, 0.0)
        acc = np.sign(acc) * np.minimum(np.abs(acc), np.sqrt(2.0 * self.max_jerk * headroom))
        held = np.array([a in hold for a in AXES])
        v[held] = 0.0
        acc[held] = 0.0
        inp = self._input
        inp.per_dof_control_interface = [ControlInterface.Velocity if h else ControlInterface.Position for h in held]
        inp.per_dof_synchronization = [Synchronization.No if h else Synchronization.Time for h in held]
        inp.minimum_duration = self.config.mpc.dt
        inp.target_position = list(clamped)
        inp.target_velocity = list(v)
        inp.target_acceleration = list(acc)
        self._stopping = False

    def stop(self) -> None:
        """Brake every axis to rest along a jerk-limited profile (no position target)."""
        inp = self._input
        inp.per_dof_control_interface = [ControlInterface.Velocity] * len(AXES)
        inp.per_dof_synchronization = [Synchronization.No] * len(AXES)
        inp.minimum_duration = None  # stop as soon as possible (a minimum duration would make it wander)
        inp.target_velocity = [0.0] * len(AXES)
        inp.target_acceleration = [0.0] * len(AXES)
        self._stopping = True

    def update(self, t: float) -> dict[str, StageCommand]:
        """Advance one drive cycle; returns the setpoint of each axis for time t."""
        inp, out = self._input, self._output
        problem = self._step()
        if problem and not self._stopping:
            self._emit(t, "TRAJECTORY_BRAKE", f"{problem}: braking", Severity.WARNING)
            self.stop()
            problem = self._step()
        if problem:
            self._emit(t, "TRAJECTORY_FALLBACK", f"{problem}: full-deceleration brake", Severity.FAULT)
            return self._brake_all(t)
        out.pass_to_input(inp)
        return {a: StageCommand(t, a, float(out.new_position[i]), float(out.new_velocity[i]),
                                float(out.new_acceleration[i])) for i, a in enumerate(AXES)}

    def _step(self) -> str:
        """One ruckig update; returns what is wrong with it ('' if nothing)."""
        try:
            result = self._otg.update(self._input, self._output)
        except RuckigError as exc:  # invalid input is raised, not returned
            return f"ruckig refused the input ({str(exc).strip()})"
        if result not in _OK:
            return f"ruckig returned {result.name}"
        p = np.array(self._output.new_position)
        outside = [a for a, lo, hi, x in zip(AXES, self.position_min, self.position_max, p)
                   if not lo - 1e-9 <= x <= hi + 1e-9]
        return f"setpoint outside the position limits for {outside}" if outside else ""

    def _brake_all(self, t: float) -> dict[str, StageCommand]:
        inp = self._input
        commands = {}
        for i, a in enumerate(AXES):
            p, v, acc = brake(inp.current_position[i], inp.current_velocity[i], self.max_acceleration[i], self.cycle)
            commands[a] = StageCommand(t, a, float(np.clip(p, self.position_min[i], self.position_max[i])), v, acc)
        inp.current_position = [commands[a].position for a in AXES]
        inp.current_velocity = [commands[a].velocity for a in AXES]
        inp.current_acceleration = [0.0] * len(AXES)
        return commands

    def _emit(self, t: float, code: str, message: str, severity: Severity) -> None:
        if self.on_event is not None:
            self.on_event(Event(t, SOURCE, code, message, severity))
