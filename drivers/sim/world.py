"""The simulated bench: needle stage, needle-tissue interaction, tissue, probe stage (frames and units:
docs/ARCHITECTURE.md, "Frames, units and time").

Physics only: no images and no files here. The renderer reads an immutable `Scene` from
`World.snapshot()`; exporters read `World.ground_truth()`.

Frames: W is fixed to the bench, the tissue surface is the plane z = 0 (z grows into the tissue).
The needle stage inserts along a unit vector `direction` in W from `entry`; its encoder reads the
insertion depth s >= 0. The true tip differs from the kinematic prediction `entry + s * direction`:

* axial lag and slip: the tissue compresses ahead of the needle and friction holds the tip, so the
  cut length (arc length of needle inside tissue) follows s through a first-order lag (time constant
  `lag_time`) and, with `slip_step` > 0, in stick-slip jumps of about that size (membrane punctures);
* bevel bending: the asymmetric bevel makes the tip cut a constant-curvature arc (curvature
  `curvature`, 1/m) in the plane set by the bevel's roll, so the tip drifts sideways and out of the
  imaging plane as it goes deeper; the shaft follows the path the tip has cut;
* optional slow tissue motion (breathing-like sinusoid) that displaces the tissue and drags the
  embedded needle with it.

The probe stage's three axes give the position of the probe frame P in W (axes parallel to W).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Optional

import numpy as np
from pydantic import Field, model_validator

from needle.config import StrictModel
from needle.drivers.sim.axis import AxisLimits, StageAxis
from needle.drivers.sim.scan import ProbeGeometry, ScanGeometry
from needle.drivers.sim.structures import Structures
from needle.types import AXES
from needle.geometry import ImageGeometry, ProbePose, box_around

Medium = Literal["phantom", "tissue"]
Case = Literal["in_plane_static", "in_plane_moving", "out_of_plane"]
CASES: tuple[str, ...] = ("in_plane_static", "in_plane_moving", "out_of_plane")
MEDIA: tuple[str, ...] = ("phantom", "tissue")

NEEDLE_18G_OD = 1.27e-3  # m


class ImageConfig(StrictModel):
    """B-mode image size and field of view (paper set-up: 492 x 856 px = 150 mm depth x 260 mm width)."""

    width_px: int = Field(856, ge=16, le=4096)
    height_px: int = Field(492, ge=16, le=4096)
    width_m: float = Field(0.260, gt=0, le=1.0, description="lateral field of view, m")
    depth_m: float = Field(0.150, gt=0, le=1.0, description="imaging depth, m")
    fps: float = Field(30.0, gt=0, le=1000)
    probe: ProbeGeometry = ProbeGeometry()

    def geometry(self) -> ImageGeometry:
        return ImageGeometry.from_extent(self.width_px, self.height_px, self.width_m, self.depth_m)

    def scan(self) -> ScanGeometry:
        g = self.geometry()
        return ScanGeometry(self.probe, g.width_px, g.height_px, g.spacing_x, g.spacing_z)


class WorldConfig(StrictModel):
    """Everything about the bench that does not change during a run. SI units. TOML-loadable."""

    medium: Medium = "tissue"
    case: Case = "in_plane_static"
    insertion_angle_deg: float = Field(30.0, ge=0, le=60, description="angle between needle and probe face")
    entry: Optional[tuple[float, float, float]] = Field(
        None, description="needle entry point in W, m; default: placed so a 120 mm insertion stays in view")
    initial_depth: float = Field(0.02, ge=0, le=0.3, description="insertion depth s at t = 0, m")
    needle_od: float = Field(NEEDLE_18G_OD, gt=0, le=5e-3, description="needle outer diameter, m (18G)")
    curvature: float = Field(0.4, ge=0, le=10, description="bevel-induced path curvature, 1/m")
    bevel_roll_deg: float = Field(10.0, ge=-180, le=180,
                                  description="roll of the bending plane: 0 bends within the needle's vertical "
                                              "plane, 90 bends sideways (horizontal)")
    lag_time: float = Field(0.4, ge=0, le=10, description="tissue compression time constant, s")
    axial_loss: float = Field(0.0, ge=0, le=0.3,
                              description="fraction of the stage travel (beyond the initial depth) the tip does not "
                                          "make: tissue compression and shaft friction that persist at rest")
    slip_step: float = Field(0.3e-3, ge=0, le=0.01, description="mean stick-slip jump of the tip, m (0: smooth)")
    tissue_motion_amplitude: tuple[float, float, float] = Field((0.0, 0.0, 0.0),
                                                               description="tissue motion amplitude x,y,z, m")
    tissue_motion_period: float = Field(4.0, gt=0, description="s")
    probe_start: tuple[float, float, float] = Field((0.0, 0.0, 0.0), description="probe origin in W at t=0, m")
    image: ImageConfig = ImageConfig()
    beam_half_width: float = Field(1.5e-3, gt=0, le=0.02,
                                   description="elevation half-width of the imaging beam, m (tip ~invisible beyond)")
    occlusions: tuple[tuple[float, float], ...] = Field(
        (), description="(t_start, t_end) intervals, s, in which an occluder shadows the tip")
    structures: Structures = Field(Structures(), description="tissue-fixed distractors (tissue frame)")
    box_size_px: tuple[float, float] = Field((20.0, 20.0), description="ground-truth box w, h, px")
    absent_below: float = Field(0.25, ge=0, le=1, description="visibility under which the tip counts as absent")
    physics_dt: float = Field(1e-3, gt=0, le=0.01, description="internal integration step, s")
    needle_axis: AxisLimits = AxisLimits(travel_min=0.0, travel_max=0.3, max_velocity=0.02, max_acceleration=0.2)
    probe_axis: AxisLimits = AxisLimits(travel_min=-0.2, travel_max=0.2, max_velocity=0.02, max_acceleration=0.2)

    @model_validator(mode="after")
    def _check_intervals(self) -> "WorldConfig":
        for start, end in self.occlusions:
            if not end > start:
                raise ValueError(f"occlusion interval ({start}, {end}) must have t_end > t_start")
        return self


def beam_profile(elevation_offset, half_width: float):
    """Relative two-way echo power of a point at a distance from the imaging plane: Gaussian in
    elevation, -40 dB at the half-width (so a bright tip there is lost in the speckle) and falling
    fast beyond."""
    r = np.asarray(elevation_offset, dtype=float) / half_width
    return np.power(10.0, -4.0 * r * r)


def visibility_weight(elevation_offset, half_width: float):
    """Ground-truth visibility in [0, 1]: the tip's echo level on a 40 dB scale, 1 in the plane,
    0 at and beyond the beam half-width (= 1 + 10 log10(beam_profile) / 40)."""
    r = np.asarray(elevation_offset, dtype=float) / half_width
    return np.clip(1.0 - r * r, 0.0, 1.0)


def visibility_edge(half_width: float, absent_below: float) -> float:
    """Elevation offset at which the tip stops counting as visible: where `visibility_weight` falls to
    `absent_below` (found on the function itself by bisection, so it follows any change of the profile)."""
    if absent_below <= 0.0:
        return half_width
    lo, hi = 0.0, half_width
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if float(visibility_weight(mid, half_width)) >= absent_below:
            lo = mid
        else:
            hi = mid
    return lo


def needle_direction(case: str, angle_deg: float) -> np.ndarray:
    """Unit insertion direction in W. In-plane: in the x-z plane (imaging plane of a probe at y=0);
    out-of-plane: in the y-z plane, so the needle crosses the imaging plane."""
    a = math.radians(angle_deg)
    if case == "out_of_plane":
        return np.array([0.0, math.cos(a), math.sin(a)])
    return np.array([math.cos(a), 0.0, math.sin(a)])


def default_entry(case: str, angle_deg: float, initial_depth: float, stroke: float = 0.12,
                  depth_m: float = 0.150) -> np.ndarray:
    """An entry point that keeps the tip in view for an insertion of `stroke` after `initial_depth`
    with a static probe at the origin (in-plane) or a probe following in elevation (out-of-plane)."""
    d = needle_direction(case, angle_deg)
    s_mid = initial_depth + stroke / 2.0
    z_mid = depth_m * 0.45
    z_entry = max(0.004, z_mid - d[2] * s_mid)
    if case == "out_of_plane":
        # the tip reaches the imaging plane (y = 0) at the initial depth
        return np.array([0.0, -d[1] * initial_depth, z_entry])
    return np.array([-d[0] * s_mid, 0.0, z_entry])


@dataclass(frozen=True)
class NeedleRegistration:
    """What the bench's hand-eye registration of the needle stage reports: the insertion axis in W
    (entry point, unit direction), with the registration's stated 1-sigma errors. In the simulator it
    is the hidden truth plus errors of the stated size in seeded random directions."""

    entry: tuple[float, float, float]
    direction: tuple[float, float, float]
    entry_sigma: float              # m
    direction_sigma_deg: float


def _unit_perpendicular(vector: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    while True:
        candidate = rng.normal(size=3)
        candidate -= vector * float(candidate @ vector)
        norm = float(np.linalg.norm(candidate))
        if norm > 1e-6:
            return candidate / norm


@dataclass(frozen=True)
class Scene:
    """Immutable state the renderer needs for one image."""

    t: float
    probe: ProbePose
    tissue_offset: tuple[float, float, float]     # tissue displacement in W, m
    shaft: np.ndarray                             # (N, 3) points in W from entry to tip (read-only)
    tip: np.ndarray                               # (3,) true tip in W
    direction: np.ndarray                         # (3,) unit tip tangent in W
    occluded: bool
    needle_od: float
    beam_half_width: float
    structures: Structures = Structures()         # tissue-fixed content, tissue frame (W - tissue_offset)


@dataclass(frozen=True)
class GroundTruth:
    """Per-frame ground truth (like the paper's EM sensor: exists also when the tip is invisible)."""

    t: float
    tip_world: tuple[float, float, float]
    tip_px: tuple[float, float]                   # (u, v), continuous pixel coordinates
    box: tuple[float, float, float, float]        # (x, y, w, h) centred on the tip
    elevation_offset: float                       # tip y in P (distance from the imaging plane), m
    visibility: float                             # in [0, 1]
    absent: bool
    in_view: bool                                 # tip projects inside the image
    encoder_depth: float                          # needle axis position s, m
    tip_arc_length: float                         # cut length inside tissue, m
    tip_heading: tuple[float, float, float]       # unit tangent of the cut path at the tip (where it moves next)


class World:
    """Deterministic seeded bench. `axes` are the stage axes keyed by needle.types.AXES."""

    def __init__(self, config: WorldConfig | None = None, seed: int = 0):
        self.config = config or WorldConfig()
        self.seed = int(seed)
        self._rng = np.random.default_rng(np.random.SeedSequence([self.seed, 0x5EED]))
        c = self.config
        self.geometry = c.image.geometry()
        self.scan = c.image.scan()
        self.direction = needle_direction(c.case, c.insertion_angle_deg)
        self.entry = np.asarray(c.entry if c.entry is not None else
                                default_entry(c.case, c.insertion_angle_deg, c.initial_depth,
                                              depth_m=c.image.depth_m), dtype=float)
        self.bend_normal = self._bend_normal()
        self.axes: dict[str, StageAxis] = {name: StageAxis(name, limits=(c.needle_axis if name == "needle"
                                                                         else c.probe_axis))
                                           for name in AXES}
        self.axes["needle"].reset(c.initial_depth)
        for name, start in zip(AXES[1:], c.probe_start):
            self.axes[name].reset(start)
        self.t = 0.0
        self._smooth_depth = c.initial_depth    # compression-lagged depth
        self._stuck_depth = c.initial_depth     # where friction holds the tip
        self._next_slip = self._draw_slip()

    # ------------------------------------------------------------------------------------ physics

    def _bend_normal(self) -> np.ndarray:
        """Unit normal of the bending, perpendicular to the insertion direction."""
        d = self.direction
        down = np.array([0.0, 0.0, 1.0])
        vertical = down - d * float(down @ d)          # in the needle's vertical plane
        if np.linalg.norm(vertical) < 1e-9:
            vertical = np.array([1.0, 0.0, 0.0])
        vertical /= np.linalg.norm(vertical)
        sideways = np.cross(d, vertical)
        roll = math.radians(self.config.bevel_roll_deg)
        return math.cos(roll) * vertical + math.sin(roll) * sideways

    def _draw_slip(self) -> float:
        step = self.config.slip_step
        return 0.0 if step <= 0 else float(step * self._rng.uniform(0.5, 1.5))

    def step(self, dt: float) -> None:
        """Advance time by dt: stage axes (drive loop + mechanics) and the needle-tissue interaction."""
        if dt < 0:
            raise ValueError("dt must be >= 0")
        substeps = max(1, int(math.ceil(dt / self.config.physics_dt - 1e-9)))
        h = dt / substeps
        for _ in range(substeps):
            for axis in self.axes.values():
                axis.step(h)
            self._step_needle(h)
            self.t += h

    def _step_needle(self, h: float) -> None:
        c = self.config
        s = self.axes["needle"].position
        if c.axial_loss > 0:
            s = c.initial_depth + (1.0 - c.axial_loss) * (s - c.initial_depth)
        if c.lag_time > 0:
            self._smooth_depth += (s - self._smooth_depth) * (1.0 - math.exp(-h / c.lag_time))
        else:
            self._smooth_depth = s
        if self._smooth_depth < self._stuck_depth:
            # withdrawal pulls the tip back at once (friction cannot push it forward)
            self._stuck_depth = self._smooth_depth
        elif self._smooth_depth - self._stuck_depth >= self._next_slip:
            self._stuck_depth = self._smooth_depth  # the tissue gives: the tip jumps forward
            self._next_slip = self._draw_slip()

    # ---------------------------------------------------------------------------------- geometry

    @property
    def encoder_depth(self) -> float:
        return self.axes["needle"].position

    @property
    def tip_arc_length(self) -> float:
        """Needle length inside the tissue along the cut path (<= encoder depth when lagging)."""
        return max(0.0, self._stuck_depth)

    def tissue_offset(self, t: float | None = None) -> np.ndarray:
        t = self.t if t is None else t
        amplitude = np.asarray(self.config.tissue_motion_amplitude, dtype=float)
        return amplitude * math.sin(2.0 * math.pi * t / self.config.tissue_motion_period)

    def path_point(self, arc: np.ndarray | float) -> np.ndarray:
        """Point(s) of the constant-curvature cut path at arc length(s) from the entry, W, without
        tissue motion: p(l) = entry + d sin(k l)/k + n (1 - cos(k l))/k."""
        arc = np.asarray(arc, dtype=float)
        k = self.config.curvature
        if k < 1e-9:
            along, across = arc, 0.5 * k * arc ** 2
        else:
            along, across = np.sin(k * arc) / k, (1.0 - np.cos(k * arc)) / k
        return (self.entry + np.multiply.outer(along, self.direction)
                + np.multiply.outer(across, self.bend_normal))

    def _dragged(self, points: np.ndarray, arc: np.ndarray) -> np.ndarray:
        # the embedded needle moves with the tissue, more so the deeper it is embedded
        offset = self.tissue_offset()
        if not offset.any():
            return points
        weight = np.asarray(arc, dtype=float) / (np.asarray(arc, dtype=float) + 0.02)
        return points + np.multiply.outer(weight, offset)

    def needle_tip(self) -> np.ndarray:
        """True tip in W, m."""
        arc = self.tip_arc_length
        return self._dragged(self.path_point(arc), np.asarray(arc))

    def path_tangent(self, arc: float) -> np.ndarray:
        """Unit tangent of the cut path at arc length `arc`: the way a tip there heads as it goes on."""
        k = self.config.curvature
        tangent = self.direction * math.cos(k * arc) + self.bend_normal * math.sin(k * arc)
        return tangent / np.linalg.norm(tangent)

    def tip_direction(self) -> np.ndarray:
        return self.path_tangent(self.tip_arc_length)

    def kinematic_tip(self) -> np.ndarray:
        """What the encoder kinematics predict: entry + s * direction (no bending, no lag)."""
        return self.entry + self.encoder_depth * self.direction

    def shaft_points(self, spacing: float = 2e-4) -> np.ndarray:
        """Points along the needle inside the tissue, entry to tip, W (read-only array)."""
        arc_tip = self.tip_arc_length
        count = max(2, int(math.ceil(arc_tip / spacing)) + 1)
        arc = np.linspace(0.0, arc_tip, count)
        points = self._dragged(self.path_point(arc), arc)
        points.setflags(write=False)
        return points

    def probe_pose(self) -> ProbePose:
        return ProbePose(self.axes["probe_x"].position, self.axes["probe_y"].position,
                         self.axes["probe_z"].position)

    def occluded(self, t: float | None = None) -> bool:
        t = self.t if t is None else t
        return any(start <= t < end for start, end in self.config.occlusions)

    def beam_profile(self, elevation_offset) -> np.ndarray | float:
        return beam_profile(elevation_offset, self.config.beam_half_width)

    @property
    def visibility_edge(self) -> float:
        """Elevation offset beyond which the tip counts as absent, m (about 1.3 mm for 1.5 mm beam)."""
        return visibility_edge(self.config.beam_half_width, self.config.absent_below)

    def registration(self, direction_error_deg: float, entry_error: float,
                     entry_offset: tuple[float, float, float] = (0.0, 0.0, 0.0), seed: int = 0) -> NeedleRegistration:
        """The needle stage's registration as a bench's hand-eye calibration would report it: the true
        direction turned by `direction_error_deg` about a random axis, the true entry moved by
        `entry_error` in a random direction plus `entry_offset` (a deliberate, named error)."""
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, int(seed), 0xCA1B]))
        d = self.direction / np.linalg.norm(self.direction)
        angle = math.radians(direction_error_deg)
        direction = math.cos(angle) * d + math.sin(angle) * _unit_perpendicular(d, rng)
        shift = rng.normal(size=3)
        shift *= entry_error / max(float(np.linalg.norm(shift)), 1e-12)
        entry = self.entry + shift + np.asarray(entry_offset, dtype=float)
        return NeedleRegistration(tuple(float(v) for v in entry), tuple(float(v) for v in direction / np.linalg.norm(direction)),
                                  float(entry_error), float(direction_error_deg))

    def tissue_point(self, point_at_rest: np.ndarray, t: float | None = None) -> np.ndarray:
        """Where a point fixed in the tissue (given where it is with the tissue at rest) is at time t."""
        return np.asarray(point_at_rest, dtype=float) + self.tissue_offset(t)

    # ------------------------------------------------------------------------------------- outputs

    def snapshot(self) -> Scene:
        tip = self.needle_tip()
        tip.setflags(write=False)
        direction = self.tip_direction()
        direction.setflags(write=False)
        return Scene(t=self.t, probe=self.probe_pose(), tissue_offset=tuple(float(v) for v in self.tissue_offset()),
                     shaft=self.shaft_points(), tip=tip, direction=direction, occluded=self.occluded(),
                     needle_od=self.config.needle_od, beam_half_width=self.config.beam_half_width,
                     structures=self.config.structures)

    def tip_shadowed(self, tip: np.ndarray, probe: ProbePose) -> bool:
        """Whether a tissue-fixed shadower hides the tip (>= 20 dB of shadow over it)."""
        structures = self.config.structures
        if not structures.shadowers:
            return False
        to_probe = np.asarray(self.tissue_offset()) - probe.position
        centres = [np.asarray(body.centre) + to_probe for body in structures.shadowers]
        return structures.shadow_attenuation_db(probe.world_to_probe(tip), centres, self.scan) >= 20.0

    def ground_truth(self) -> GroundTruth:
        c = self.config
        tip = self.needle_tip()
        probe = self.probe_pose()
        in_probe = probe.world_to_probe(tip)
        u, v = self.scan.probe_to_pixel(in_probe)
        in_view = 0.0 <= u <= self.geometry.width_px and 0.0 <= v <= self.geometry.height_px
        if not self.scan.linear:
            in_view = in_view and bool(self.scan.in_fan(in_probe[0], in_probe[2]))
        inside_tissue = self.tip_arc_length > 0 and tip[2] > 0
        visibility = float(visibility_weight(in_probe[1], c.beam_half_width))
        if not (in_view and inside_tissue) or self.occluded() or self.tip_shadowed(tip, probe):
            visibility = 0.0
        w, h = c.box_size_px
        return GroundTruth(t=self.t, tip_world=tuple(float(x) for x in tip), tip_px=(u, v),
                           box=box_around(u, v, w, h), elevation_offset=float(in_probe[1]),
                           visibility=visibility, absent=visibility < c.absent_below, in_view=in_view,
                           encoder_depth=self.encoder_depth, tip_arc_length=self.tip_arc_length,
                           tip_heading=tuple(float(x) for x in self.tip_direction()))
