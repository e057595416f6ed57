"""A simulated linear stage axis: the mechanics plus the drive's internal position loop.

This is what a real drive + stage does with a cyclic position setpoint: a servo loop with
feed-forward tracks it with a following error, saturated by the axis' velocity and acceleration
limits, and stopped by limit switches at the ends of travel. The world owns one of these per stage
axis; mock CANopen drives and direct simulation both command it. Everything is in SI units.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from needle.config import StrictModel
from pydantic import Field


class AxisLimits(StrictModel):
    """Physical limits of one axis (SI)."""

    travel_min: float = Field(-0.1, description="low limit switch position, m")
    travel_max: float = Field(0.2, description="high limit switch position, m")
    max_velocity: float = Field(0.02, gt=0, description="m/s")
    max_acceleration: float = Field(0.2, gt=0, description="m/s^2")


class ServoGains(StrictModel):
    """Drive position loop: v_cmd = v_ff + kp * (setpoint - position)."""

    kp: float = Field(40.0, gt=0, description="1/s; following error ~ v / kp without feed-forward")
    velocity_feedforward: float = Field(1.0, ge=0, le=1)


@dataclass
class AxisState:
    position: float = 0.0
    velocity: float = 0.0
    setpoint: float = 0.0
    setpoint_velocity: float = 0.0
    at_limit_min: bool = False
    at_limit_max: bool = False


@dataclass
class StageAxis:
    """One simulated axis. Call `command` with a setpoint, then `step(dt)` to advance time."""

    name: str
    limits: AxisLimits = field(default_factory=AxisLimits)
    gains: ServoGains = field(default_factory=ServoGains)
    state: AxisState = field(default_factory=AxisState)
    enabled: bool = True

    @property
    def position(self) -> float:
        return self.state.position

    @property
    def velocity(self) -> float:
        return self.state.velocity

    @property
    def following_error(self) -> float:
        return self.state.setpoint - self.state.position

    def reset(self, position: float = 0.0) -> None:
        self.state = AxisState(position=position, setpoint=position)

    def command(self, setpoint: float, velocity: float = 0.0) -> None:
        self.state.setpoint = float(setpoint)
        self.state.setpoint_velocity = float(velocity)

    def hold(self) -> None:
        """Stop tracking the old setpoint: the new setpoint is where the axis is now."""
        self.command(self.state.position, 0.0)

    def step(self, dt: float) -> None:
        s = self.state
        if not self.enabled:
            desired = 0.0  # a disabled drive brakes to standstill
        else:
            desired = (self.gains.velocity_feedforward * s.setpoint_velocity
                       + self.gains.kp * (s.setpoint - s.position))
        vmax, amax = self.limits.max_velocity, self.limits.max_acceleration
        desired = min(max(desired, -vmax), vmax)
        dv = min(max(desired - s.velocity, -amax * dt), amax * dt)
        velocity = s.velocity + dv
        position = s.position + 0.5 * (s.velocity + velocity) * dt
        s.at_limit_min = position <= self.limits.travel_min
        s.at_limit_max = position >= self.limits.travel_max
        if s.at_limit_min or s.at_limit_max:
            # a limit switch stops the axis at the end of travel
            position = min(max(position, self.limits.travel_min), self.limits.travel_max)
            velocity = 0.0
        s.position, s.velocity = position, velocity
