"""A small truth model for the control tests: four simulated stage axes (drivers.sim.axis) and a
needle that bends and lags, so the kinematic tip and the true tip differ the way they do in tissue."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from needle.drivers.sim.axis import AxisLimits, StageAxis
from needle.types import AXES, EncoderSample

from needle.control.config import ControlConfig
from needle.control.kinematics import ImagingModel, NeedleModel



@dataclass
class Plant:
    config: ControlConfig
    bending: float = 5.0          # lateral deflection = bending * s^2 (1/m), in the x-z plane
    entry_error: tuple = (1.5e-3, 0.0, -0.8e-3)  # calibration error of the entry point, m
    elevation_drift: float = 0.01  # out-of-plane deflection = drift * s
    axial_lag: float = 0.02       # s: tip lags the stage by lag * s_dot along the path
    t: float = 0.0
    axes: dict = field(default_factory=dict)

    def __post_init__(self):
        limits = self.config.limits
        for name in AXES:
            lim = limits.axis(name)
            # the physical travel is wider than the software limits, as on a real stage
            self.axes[name] = StageAxis(name, AxisLimits(travel_min=lim.position_min - 0.01,
                                                         travel_max=lim.position_max + 0.01,
                                                         max_velocity=lim.max_velocity * 1.2,
                                                         max_acceleration=lim.max_acceleration * 1.2))
        self.needle = NeedleModel.from_config(self.config.needle)
        self.imaging = ImagingModel.from_config(self.config.probe)
        d = self.needle.direction
        normal = np.cross(d, [0.0, 1.0, 0.0])
        self.normal = normal / np.linalg.norm(normal)

    def step(self, dt: float) -> None:
        for axis in self.axes.values():
            axis.step(dt)
        self.t += dt

    def offset(self) -> np.ndarray:
        s, s_dot = self.axes["needle"].position, self.axes["needle"].velocity
        d = self.needle.direction
        return (np.asarray(self.entry_error) + self.bending * s ** 2 * self.normal + np.array([0.0, self.elevation_drift * s, 0.0])
                - self.axial_lag * s_dot * d)

    def true_tip(self) -> np.ndarray:
        return self.needle.kinematic_tip(self.axes["needle"].position) + self.offset()

    def probe_pose(self):
        return self.imaging.probe_pose(*(self.axes[a].position for a in AXES[1:]))

    def encoder_samples(self) -> list[EncoderSample]:
        return [EncoderSample(self.t, name, axis.position, axis.velocity) for name, axis in self.axes.items()]


import pytest


@pytest.fixture
def plant_cls():
    """The Plant class (pytest runs with --import-mode=importlib, so tests cannot import this file)."""
    return Plant
