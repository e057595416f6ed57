"""Kinematics of the loop: needle-stage depth -> kinematic tip, probe encoders -> probe pose,
image pixel -> probe frame -> world, and the tip's position relative to the imaging plane.

The probe stage only translates (docs/ARCHITECTURE.md, "Frames, units and time"), so P stays
parallel to W and every map here is affine: that keeps the estimator linear and the MPC a QP.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from needle.control.config import NeedleKinematics, ProbeKinematics
from needle.geometry import ImageGeometry, ProbePose


@dataclass(frozen=True)
class NeedleModel:
    """Kinematic tip = entry + s * direction; the true tip differs by an offset (bending, axial lag)."""

    entry_point: np.ndarray
    direction: np.ndarray

    @classmethod
    def from_config(cls, config: NeedleKinematics) -> "NeedleModel":
        return cls(np.asarray(config.entry_point, float), np.asarray(config.direction, float))

    @property
    def axis(self) -> np.ndarray:
        """The insertion axis as a unit vector (a calibrated direction need not be one)."""
        return self.direction / np.linalg.norm(self.direction)

    def way(self, heading: np.ndarray | None = None) -> np.ndarray:
        """The way the tip moves: its estimated heading (control/heading.py) where there is one,
        else the axis."""
        return self.direction if heading is None else np.asarray(heading)

    def kinematic_tip(self, depth: float) -> np.ndarray:
        return self.entry_point + depth * self.direction

    def kinematic_velocity(self, depth_rate: float) -> np.ndarray:
        return depth_rate * self.direction

    def along_path_distance(self, tip: np.ndarray, target: np.ndarray, heading: np.ndarray | None = None) -> float:
        """How much further the needle must insert so the tip reaches the target's depth along its
        path: along the tip's heading where one is estimated (control/heading.py), else the axis."""
        return float(self.way(heading) @ (np.asarray(target) - np.asarray(tip)))

    def lateral_miss(self, tip: np.ndarray, target: np.ndarray, heading: np.ndarray | None = None) -> float:
        """Distance from the target to the line the tip moves along (what insertion cannot correct)."""
        way = self.way(heading)
        delta = np.asarray(target) - np.asarray(tip)
        return float(np.linalg.norm(delta - (way @ delta) * way))


@dataclass(frozen=True)
class ImagingModel:
    """Where the imaging plane is and how image pixels map into W."""

    geometry: ImageGeometry
    home: np.ndarray
    slice_thickness: float

    @classmethod
    def from_config(cls, config: ProbeKinematics, geometry: ImageGeometry | None = None) -> "ImagingModel":
        return cls(geometry or ImageGeometry(), np.asarray(config.home, float), config.slice_thickness)

    def probe_pose(self, probe_x: float, probe_y: float, probe_z: float) -> ProbePose:
        x, y, z = self.home + np.array([probe_x, probe_y, probe_z])
        return ProbePose(float(x), float(y), float(z))

    def pixel_to_world(self, u: float, v: float, pose: ProbePose) -> np.ndarray:
        """A pixel lies in the imaging plane (y = 0 in P); its elevation in W is the probe's y."""
        return pose.probe_to_world(self.geometry.pixel_to_probe(u, v))

    def world_to_pixel(self, p_world: np.ndarray, pose: ProbePose) -> tuple[float, float]:
        return self.geometry.probe_to_pixel(pose.world_to_probe(p_world))

    def plane_offsets(self, p_world: np.ndarray, pose: ProbePose) -> tuple[float, float, float]:
        """(lateral from the image centre, elevation from the plane, depth below the probe face), m."""
        x, y, z = pose.world_to_probe(p_world)
        return float(x), float(y), float(z)

    def in_slice(self, p_world: np.ndarray, pose: ProbePose) -> bool:
        return abs(self.plane_offsets(p_world, pose)[1]) <= self.slice_thickness / 2.0

    def in_image(self, p_world: np.ndarray, pose: ProbePose) -> bool:
        u, v = self.world_to_pixel(p_world, pose)
        return 0.0 <= u < self.geometry.width_px and 0.0 <= v < self.geometry.height_px


@dataclass
class AxialLag:
    """The compression lag L = s - (the tip's cut length) of a first-order axial lag of time
    constant tau: L' = s_dot - L / tau, integrated exactly with the needle velocity held over each
    step. tau = 0: no lag (L stays 0)."""

    tau: float
    value: float = 0.0
    t: float | None = None

    def update(self, t: float, velocity: float) -> float:
        if self.tau <= 0 or self.t is None:
            self.t = t
            return self.value
        dt = max(0.0, t - self.t)
        decay = float(np.exp(-dt / self.tau))
        self.value = self.value * decay + self.tau * velocity * (1.0 - decay)
        self.t = t
        return self.value


def brake(position: float, velocity: float, max_acceleration: float, dt: float) -> tuple[float, float, float]:
    """One step of braking at full deceleration to rest: (position, velocity, acceleration) after dt.
    Exact for constant deceleration (trapezoidal position update), stopping exactly at rest."""
    speed = abs(velocity)
    dv = min(speed, max_acceleration * dt)
    new_velocity = velocity - np.sign(velocity) * dv
    if speed > 0 and dv < speed:
        new_position = position + 0.5 * (velocity + new_velocity) * dt
    else:  # comes to rest inside this step: travels v^2 / (2 a)
        new_position = position + np.sign(velocity) * speed ** 2 / (2.0 * max_acceleration)
    acceleration = -np.sign(velocity) * dv / dt if dt > 0 else 0.0
    return float(new_position), float(new_velocity), float(acceleration)


def braking_distance(velocity: float, max_acceleration: float) -> float:
    """Signed distance covered while braking from `velocity` at full deceleration."""
    return float(np.sign(velocity) * velocity ** 2 / (2.0 * max_acceleration))
