"""Can the loop reach its target and follow the tip there? One answer, used twice: at load (every
point of the nominal path from the start depth to the target) and at run time (the predicted tip a
little ahead, in INSERT).

The needle reaches a target if the encoder depth it needs is within the insertion depth limit and
the needle axis' travel. The probe can follow a tip point if some probe position inside the probe
axes' limits, with the face at the contact depth, puts the point within `follow_margin` of the
slice half-width of the imaging plane (elevation) and inside the image (lateral, depth). All of it
is the controller's own configuration (calibrated axis, limits, image geometry).
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from needle.errors import ConfigError
from needle.geometry import ImageGeometry

from needle.control.config import ControlConfig
from needle.control.kinematics import NeedleModel

PATH_STEP = 5e-4     # m between the nominal path points checked at load


class Workspace:
    def __init__(self, config: ControlConfig, geometry: ImageGeometry | None = None, prefix: str = ""):
        """`prefix`: how the messages name the control settings (a scenario's "control.")."""
        self.config = config
        self.prefix = prefix
        self.geometry = geometry or ImageGeometry()
        self.needle = NeedleModel.from_config(config.needle)
        self.home = np.asarray(config.probe.home, float)
        self.elevation_allowance = config.supervisor.follow_margin * config.probe.slice_thickness / 2.0

    def depth_limit(self) -> float:
        limits = self.config.limits
        return min(limits.insertion_depth_limit, limits.needle.position_max)

    def target_depth(self) -> float:
        """Encoder depth at which the kinematic tip reaches the target's depth along the path."""
        target = np.asarray(self.config.supervisor.target, float)
        return float(self.needle.direction @ (target - self.needle.entry_point))

    def follow_problem(self, point: np.ndarray) -> Optional[str]:
        """Why no probe position inside the limits images `point` (None: one does)."""
        limits, g = self.config.limits, self.geometry
        p = np.asarray(point, float) - self.home
        elevation = limits.probe_y
        if p[1] > elevation.position_max + self.elevation_allowance:
            return (f"the tip at elevation {p[1] * 1e3:.1f} mm needs probe_y beyond "
                    f"{self.prefix}limits.probe_y.position_max {elevation.position_max * 1e3:.1f} mm")
        if p[1] < elevation.position_min - self.elevation_allowance:
            return (f"the tip at elevation {p[1] * 1e3:.1f} mm needs probe_y beyond "
                    f"{self.prefix}limits.probe_y.position_min {elevation.position_min * 1e3:.1f} mm")
        lateral = limits.probe_x
        half_width = g.width_m / 2.0
        if p[0] > lateral.position_max + half_width or p[0] < lateral.position_min - half_width:
            bound = "position_max" if p[0] > 0 else "position_min"
            return (f"the tip at lateral {p[0] * 1e3:.1f} mm is outside the image for every probe_x within "
                    f"{self.prefix}limits.probe_x.{bound} {getattr(lateral, bound) * 1e3:.1f} mm")
        face = self.config.supervisor.probe_contact_z
        depth = float(point[2]) - face
        if not 0.0 <= depth <= g.depth_m:
            return (f"the tip at {depth * 1e3:.1f} mm below the probe face ({self.prefix}supervisor.probe_contact_z "
                    f"{face * 1e3:.1f} mm) is outside the imaging depth 0 to {g.depth_m * 1e3:.1f} mm")
        contact = face - self.home[2]
        if not limits.probe_z.position_min <= contact <= limits.probe_z.position_max:
            return (f"the contact depth needs probe_z {contact * 1e3:.1f} mm, outside {self.prefix}limits.probe_z "
                    f"[{limits.probe_z.position_min * 1e3:.1f}, {limits.probe_z.position_max * 1e3:.1f}] mm")
        return None

    def target_problem(self, start_depth: float) -> Optional[tuple[str, str]]:
        """(which limit, why) if the target cannot be reached from `start_depth`; None if it can."""
        needed, limit = self.target_depth(), self.depth_limit()
        if needed > limit:
            key = self.prefix + ("limits.insertion_depth_limit"
                                 if self.config.limits.insertion_depth_limit <= self.config.limits.needle.position_max
                                 else "limits.needle.position_max")
            return key, (f"the target needs {needed * 1e3:.1f} mm of insertion, beyond {key} {limit * 1e3:.1f} mm")
        if needed < 0:
            return f"{self.prefix}supervisor.target", "the target lies behind the needle's entry point"
        for depth in np.arange(max(0.0, start_depth), needed + PATH_STEP, PATH_STEP):
            problem = self.follow_problem(self.needle.kinematic_tip(min(depth, needed)))
            if problem is not None:
                return "probe workspace", f"at {min(depth, needed) * 1e3:.1f} mm of insertion {problem}"
        return None


def check_reachable(config: ControlConfig, geometry: ImageGeometry | None, start_depth: float, source: str,
                    target_key: str = "supervisor.target", prefix: str = "") -> None:
    """Raise ConfigError (one line naming the target's key and the limit) if the target is out of reach."""
    problem = Workspace(config, geometry, prefix).target_problem(start_depth)
    if problem is not None:
        raise ConfigError(f"{source}: {target_key} is out of reach: {problem[1]}")
