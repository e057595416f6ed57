"""Open-loop insertion programs that command the world's stage axes (the paper's protocol).

The paper's three cases come from how the axes move, not from labels:
  in_plane_static: only the needle moves;
  in_plane_moving: probe x moves at the needle's horizontal (x) speed;
  out_of_plane:    the needle runs in the y-z plane and probe y moves at its horizontal (y) speed.
The probe follows the *commanded* needle motion (the stage kinematics), not the true tip, so
bending and lag make the tip wander relative to the imaging plane as in a real experiment.
Later the closed loop replaces this program; it commands the same axes.
"""
from __future__ import annotations

import math
from typing import Literal

from pydantic import Field

from needle.config import StrictModel
from needle.drivers.sim.world import World

Follow = Literal["auto", "none", "lateral", "elevation"]


class InsertionProgram(StrictModel):
    speed: float = Field(1e-3, gt=0, le=0.02, description="needle insertion speed, m/s (paper: 0.4-2 mm/s)")
    stroke: float = Field(0.12, ge=0, le=0.3, description="insertion length after the initial depth, m")
    start_delay: float = Field(0.0, ge=0, description="s at rest before the needle starts")
    follow: Follow = Field("auto", description="probe motion; auto: from the world's case")
    follow_lag: float = Field(0.0, ge=0, le=10,
                              description="s; the probe follows the commanded needle motion through a first-order "
                                          "lag, as an operator would who keeps a lagging tip in the plane")

    @property
    def duration(self) -> float:
        return self.start_delay + self.stroke / self.speed


class ScriptedInsertion:
    """Call `command(world)` before each `world.step(dt)`; it sets axis setpoints for the next step."""

    def __init__(self, world: World, program: InsertionProgram | None = None, direction=None):
        """`direction`: the needle direction the probe follows (default the world's true one; a bench
        program passes its calibrated one, which is all a real bench has)."""
        self.program = program or InsertionProgram()
        self.direction = world.direction if direction is None else direction
        self.s0 = world.encoder_depth
        self.probe0 = {name: world.axes[name].position for name in ("probe_x", "probe_y", "probe_z")}
        follow = self.program.follow
        if follow == "auto":
            follow = {"in_plane_static": "none", "in_plane_moving": "lateral",
                      "out_of_plane": "elevation"}[world.config.case]
        self.follow = follow
        self._followed = 0.0        # lag-filtered progress the probe follows
        self._followed_t = world.t

    def progress(self, t: float) -> tuple[float, float]:
        """Commanded insertion beyond the initial depth, and its rate, at time t."""
        p = self.program
        moving = t - p.start_delay
        if moving <= 0:
            return 0.0, 0.0
        travelled = p.speed * moving
        if travelled >= p.stroke:
            return p.stroke, 0.0
        return travelled, p.speed

    def done(self, t: float) -> bool:
        return t >= self.program.duration

    def command(self, world: World, lookahead: float = 0.0) -> None:
        """Set setpoints for time world.t + lookahead (use half the coming step to centre the hold)."""
        t = world.t + lookahead
        travelled, rate = self.progress(t)
        world.axes["needle"].command(self.s0 + travelled, rate)
        d = self.direction
        axis = {"lateral": ("probe_x", 0), "elevation": ("probe_y", 1)}.get(self.follow)
        if axis is None:
            return
        lag = self.program.follow_lag
        if lag > 0:
            dt = max(0.0, t - self._followed_t)
            previous = self._followed
            self._followed += (travelled - self._followed) * (1.0 - math.exp(-dt / lag))
            self._followed_t = t
            followed, followed_rate = self._followed, (self._followed - previous) / dt if dt > 0 else 0.0
        else:
            followed, followed_rate = travelled, rate
        name, component = axis
        world.axes[name].command(self.probe0[name] + followed * d[component], followed_rate * d[component])
