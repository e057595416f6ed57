"""One simulated insertion sequence: a set-up (medium, case, angle, speed) plus the per-sequence
parameter spread drawn from a seed, and the frame loop that advances the world at the frame rate.

With `imaging="randomised"` the sequence also draws its scanner (probe geometry, frame size, pixel
spacing, speckle grain, display and needle-echo settings: imaging.py) and tissue-fixed distractors
(distractors.py); the insertion is fitted into the drawn field of view. `conditions="hard"` adds
what separates trackers: more distractors near the path (a second needle or a retraction trace,
bright lines across the path, reflectors near the tip, shadowing bodies), tip-invisible stretches
(the probe drifts out of plane for 1-5 s) and probe sway that decorrelates the speckle.

Used by the dataset exporter, the render benchmark and the `needle run` demo; the world, the
insertion program and the renderer stay independent of each other.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterator, Literal, Optional

import numpy as np
from pydantic import Field

from needle.config import StrictModel
from needle.drivers.sim.distractors import ProbeMotion, draw_probe_motion, draw_structures
from needle.drivers.sim.imaging import Imaging, ImagingRanges, draw_imaging
from needle.drivers.sim.media import MediumParams, draw_medium, preset
from needle.drivers.sim.script import InsertionProgram, ScriptedInsertion
from needle.drivers.sim.world import Case, ImageConfig, Medium, World, WorldConfig, needle_direction
from needle.types import PROBE_AXES



class SequenceSetup(StrictModel):
    """The category of one sequence (what the paper's grid varies) and its seed."""

    medium: Medium = "tissue"
    case: Case = "in_plane_static"
    angle_deg: float = Field(30.0, ge=0, le=60)
    speed: float = Field(1e-3, gt=0, le=0.02, description="m/s")
    stroke: float = Field(0.12, gt=0, le=0.3, description="insertion length, m")
    repetition: int = Field(0, ge=0)
    seed: int = 0
    occlusions: Optional[tuple[tuple[float, float], ...]] = Field(
        None, description="fixed occlusion intervals, s; None: drawn from the seed")
    initial_depth: float = Field(0.03, ge=0, le=0.2,
                                 description="out-of-plane: needle depth when the tip reaches the plane at the "
                                             "first frame, m (in-plane: the needle enters at the tissue surface or "
                                             "the image's left edge and starts with its tip in view)")
    spread: bool = Field(True, description="draw per-sequence parameter spread from the seed")
    imaging: Literal["fixed", "randomised"] = Field(
        "fixed", description="fixed: the paper's linear 856 x 492 px scanner; randomised: drawn from the ranges")
    probe: Literal["drawn", "linear", "convex"] = Field(
        "drawn", description="randomised imaging: the probe geometry kind (drawn: as the ranges' convex_fraction)")
    conditions: Literal["standard", "hard"] = Field(
        "standard", description="hard: distractors near the path, tip-invisible stretches, probe sway")

    @property
    def name(self) -> str:
        speed_mm = f"{self.speed * 1e3:g}".replace(".", "p")
        return f"{self.medium}_{self.case}_{self.angle_deg:02.0f}deg_{speed_mm}mms_r{self.repetition}"

    @property
    def categories(self) -> dict:
        return {"medium": self.medium, "case": self.case,
                "angle_deg": float(self.angle_deg), "speed_mm_s": float(self.speed * 1e3),
                "repetition": self.repetition}


@dataclass(frozen=True)
class SequencePlan:
    """Everything needed to simulate and render one sequence, fully determined by the set-up."""

    setup: SequenceSetup
    world: WorldConfig
    program: InsertionProgram
    medium: MediumParams
    world_seed: int
    render_seed: int
    imaging: Optional[Imaging] = None       # the drawn scanner (randomised imaging only)
    probe_motion: ProbeMotion = ProbeMotion()

    @property
    def jpeg_quality(self) -> Optional[int]:
        return None if self.imaging is None else self.imaging.jpeg_quality

    @property
    def duration(self) -> float:
        return self.program.duration

    @property
    def frame_count(self) -> int:
        return int(math.floor(self.duration * self.world.image.fps + 1e-9)) + 1


def plan(setup: SequenceSetup, ranges: ImagingRanges | None = None, **world_overrides) -> SequencePlan:
    """Draw the per-sequence spread (bending, lag/slip, beam, motion, occlusions, look) from the seed."""
    seeds = np.random.SeedSequence([setup.seed, 0x5E0]).generate_state(4)
    rng = np.random.default_rng(seeds[0])
    # the imaging and distractor draws have their own streams, so a fixed-imaging plan is unchanged
    extra = np.random.default_rng(np.random.SeedSequence([setup.seed, 0x1A6]))
    tissue = setup.medium == "tissue"
    if setup.probe != "drawn":
        ranges = (ranges or ImagingRanges()).model_copy(update={"convex_fraction": float(setup.probe == "convex")})
    imaging = draw_imaging(extra, ranges) if setup.imaging == "randomised" else None
    image = ImageConfig() if imaging is None else ImageConfig(**imaging.image_update())
    stroke = _fitted_stroke(setup, image) if imaging is not None else setup.stroke
    duration = stroke / setup.speed
    if setup.spread:
        # 18G bevel tips: radius of curvature ~1.5-7 m (deflection of a few mm over 120 mm)
        curvature = rng.uniform(0.15, 0.6) if tissue else rng.uniform(0.05, 0.35)
        # the bevel is set up to bend the needle within the view (in-plane: within the image plane;
        # out-of-plane: sideways), up to a few degrees off, so the tip drifts slowly out of the plane
        roll = rng.uniform(-6.0, 6.0) if setup.case != "out_of_plane" else 90.0 + rng.uniform(-15.0, 15.0)
        roll += 180.0 if rng.random() < 0.5 else 0.0
        roll = (roll + 180.0) % 360.0 - 180.0
        lag_time = rng.uniform(0.3, 0.8) if tissue else rng.uniform(0.1, 0.3)
        slip = rng.uniform(0.2e-3, 0.8e-3) if tissue else rng.uniform(0.0, 0.1e-3)
        beam = rng.uniform(1.2e-3, 2.2e-3)
        motion = (0.0, 0.0, 0.0)
        period = 4.0
        if tissue and rng.random() < 0.3:
            motion = (rng.uniform(0, 1e-3), 0.0, rng.uniform(0, 1e-3))
            period = rng.uniform(3.0, 6.0)
        jitter = np.array([rng.uniform(-0.01, 0.01), 0.0, rng.uniform(-0.008, 0.008)])
        if setup.case == "out_of_plane":
            jitter = np.array([rng.uniform(-0.03, 0.03), 0.0, rng.uniform(-0.008, 0.008)])
    else:
        curvature, roll, lag_time, slip, beam = 0.4, 10.0, 0.4, 0.3e-3, 1.5e-3
        motion, period, jitter = (0.0, 0.0, 0.0), 4.0, np.zeros(3)
    if setup.occlusions is not None:
        occlusions = tuple(setup.occlusions)
    else:
        occlusions = _draw_occlusions(rng, duration) if setup.spread else ()
    if imaging is not None:
        # jitter scaled to the drawn field of view (the paper's 260 x 150 mm otherwise)
        jitter = jitter * np.array([image.width_m / 0.260, 1.0, image.depth_m / 0.150])
    entry, initial_depth = _entry(setup, jitter, image if imaging is not None else None, stroke)
    config = dict(medium=setup.medium, case=setup.case, insertion_angle_deg=setup.angle_deg,
                  entry=tuple(float(v) for v in entry), initial_depth=initial_depth, curvature=curvature,
                  bevel_roll_deg=roll, lag_time=lag_time, slip_step=slip, tissue_motion_amplitude=motion,
                  tissue_motion_period=period, beam_half_width=beam, occlusions=occlusions)
    if imaging is not None:
        config.update(image=image, needle_od=imaging.needle_od)
    config.update(world_overrides)
    world = WorldConfig(**config)
    follow_lag = world.lag_time * (rng.uniform(0.7, 1.3) if setup.spread else 1.0)
    program = InsertionProgram(speed=setup.speed, stroke=stroke, follow_lag=follow_lag)
    look_rng = np.random.default_rng(seeds[1])
    medium = draw_medium(setup.medium, look_rng) if setup.spread else preset(setup.medium)
    probe_motion = ProbeMotion()
    if imaging is not None:
        medium = medium.model_copy(update=imaging.medium_update())
        hard = setup.conditions == "hard"
        structures = draw_structures(extra, World(world), stroke, setup.speed, hard=hard)
        world = world.model_copy(update={"structures": structures})
        probe_motion = draw_probe_motion(extra, duration, world.beam_half_width, hard=hard)
    return SequencePlan(setup=setup, world=world, program=program, medium=medium,
                        world_seed=int(seeds[2]), render_seed=int(seeds[3]), imaging=imaging,
                        probe_motion=probe_motion)


def _fitted_stroke(setup: SequenceSetup, image: ImageConfig) -> float:
    """The set-up's stroke, shortened so the whole insertion stays in the drawn view: in-plane the
    tip sweeps at most 60 % of the width (static probe) and 60 % of the depth; out-of-plane it goes
    at most 55 % of the depth deeper."""
    d = needle_direction(setup.case, setup.angle_deg)
    limits = [setup.stroke, 0.6 * image.depth_m / max(d[2], 1e-6) if setup.case != "out_of_plane"
              else 0.55 * image.depth_m / max(d[2], 1e-6)]
    if setup.case == "in_plane_static":
        width = image.width_m if image.probe.kind == "linear" else 0.6 * image.width_m
        limits.append(0.6 * width / max(d[0], 1e-6))
    return float(min(limits))


def _entry(setup: SequenceSetup, jitter: np.ndarray, image: ImageConfig | None = None,
           stroke: float | None = None) -> tuple[np.ndarray, float]:
    """Entry point and initial insertion depth. In-plane, the needle comes in from the tissue surface
    or from beyond the image's left edge (as through the side of the sample) and its tip starts in
    view, placed so the whole insertion stays in view; out-of-plane it reaches the imaging plane at
    `initial_depth`, placed so the insertion stays within the imaging depth."""
    fitted = image is not None
    image = image or ImageConfig()
    depth_m, width_m = image.depth_m, image.width_m
    stroke = setup.stroke if stroke is None else stroke
    d = needle_direction(setup.case, setup.angle_deg)
    centre_z = 0.47 * depth_m
    if image.probe.kind == "convex":   # the fan's top is above the surface on its sides
        centre_z = 0.5 * (depth_m + image.scan().z_top)
    if setup.case == "out_of_plane":
        s0 = min(setup.initial_depth, 0.5 * centre_z / max(d[2], 1e-6)) if fitted else setup.initial_depth
        z_entry = max(0.003, centre_z - d[2] * (s0 + stroke / 2.0))
        return np.array([jitter[0], -d[1] * s0, z_entry + abs(jitter[2])]), s0
    if setup.case == "in_plane_static":   # the tip sweeps the view: centre the sweep
        start = np.array([0.0, 0.0, centre_z]) - d * stroke / 2.0
    else:                                 # the probe follows laterally: the tip only goes deeper
        start = np.array([-0.05 * width_m / 0.260, 0.0, centre_z - d[2] * stroke / 2.0])
    start = start + jitter
    start[2] = max(start[2], min(0.012, 0.15 * depth_m))
    back = [(start[0] + width_m / 2.0 + 0.01) / d[0]]          # to beyond the left image edge
    if d[2] > 1e-6:
        back.append((start[2] - 0.003) / d[2])                 # to the tissue surface
    s0 = max(0.0, min(back))
    return start - d * s0, s0


def _draw_occlusions(rng: np.random.Generator, duration: float) -> tuple[tuple[float, float], ...]:
    """Occasional occluders: in ~40 % of sequences, one or two stretches of 0.5-2.5 s (never in the
    first second, so the tracker's initialisation frame sees the tip)."""
    if duration < 2.0 or rng.random() >= 0.4:
        return ()
    intervals = []
    for _ in range(int(rng.integers(1, 3))):
        length = rng.uniform(0.5, 2.5)
        start = rng.uniform(1.0, max(1.0, duration - length))
        intervals.append((round(start, 3), round(start + length, 3)))
    intervals.sort()
    merged: list[tuple[float, float]] = []
    for start, end in intervals:
        if merged and start <= merged[-1][1]:
            merged[-1] = (merged[-1][0], max(end, merged[-1][1]))
        else:
            merged.append((start, end))
    return tuple(merged)


def frames(sequence: SequencePlan, count: int | None = None) -> Iterator[tuple[World, int]]:
    """Advance a fresh world frame by frame at the image rate; yields (world, raw frame index) with the
    world at that frame's acquisition time (frame 0 at t = 0). Read what you need from the world."""
    world = World(sequence.world, seed=sequence.world_seed)
    script = ScriptedInsertion(world, sequence.program)
    motion = sequence.probe_motion
    start = {name: world.axes[name].position for name in PROBE_AXES}
    dt = 1.0 / sequence.world.image.fps
    total = sequence.frame_count if count is None else count
    for index in range(total):
        if index:
            script.command(world, lookahead=dt / 2.0)
            if not motion.still:
                # the probe's own motion rides on what the program commands (or on its start pose)
                t = world.t + dt / 2.0
                offset, rate = motion.offset(t), motion.rate(t)
                for k, name in enumerate(PROBE_AXES):
                    axis = world.axes[name]
                    followed = (script.follow == "lateral" and k == 0) or (script.follow == "elevation" and k == 1)
                    base = axis.state.setpoint if followed else start[name]
                    base_rate = axis.state.setpoint_velocity if followed else 0.0
                    axis.command(base + offset[k], base_rate + rate[k])
            world.step(dt)
        yield world, index

