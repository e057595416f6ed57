"""`needle bench render --renderer physics`: the physics renderer's speed against the fast renderer's,
both measured in the same run on the same scenes and displays, and its PSF against the analytic widths.

Runs: the physics scanner's own displays (presets.py: a 38 mm linear array at 0.10 mm/px, a C5-2-like
convex array at 0.30 mm/px), tissue, in-plane with the probe following the tip (the scatterers
change every frame); and hard-test plans with drawn (randomised) imaging, one linear and one convex,
as `needle synth --renderer physics --preset hard-test` renders them. Per run: frames/s of `render`
with every numba thread and with one (per core, also as CPU seconds per frame, steadier on a shared
machine), the fast renderer's frames/s on the same scenes,
the ratio, the one-off construction time (array, calibration, noise response) and the scatterer count;
for the two physics displays also the speckle grain (intensity autocovariance FWHM over the middle
half of the depth) next to the measured PSF.
"""
from __future__ import annotations

import argparse
import math
import time

import numpy as np


def _preset_plan(kind: str, seed: int):
    from needle.drivers.sim.physics.presets import physics_image
    from needle.drivers.sim.sequences import SequenceSetup, plan

    image = physics_image(kind)
    # an entry that keeps the tip in this smaller view
    entry, depth = ((-0.022, 0.0, 0.004), 0.012) if kind == "linear" else ((-0.06, 0.0, 0.004), 0.05)
    setup = SequenceSetup(medium="tissue", case="in_plane_moving", angle_deg=30.0, speed=2e-3, seed=seed)
    return plan(setup, image=image, entry=entry, initial_depth=depth)


def _hard_test_plan(kind: str, seed: int):
    from needle.drivers.sim.imaging import ImagingRanges
    from needle.drivers.sim.sequences import SequenceSetup, plan

    setup = SequenceSetup(medium="tissue", case="in_plane_moving", angle_deg=30.0, speed=1e-3, seed=seed,
                          imaging="randomised", conditions="hard")
    return plan(setup, ranges=ImagingRanges(convex_fraction=1.0 if kind == "convex" else 0.0))


def _fps(render, scenes, repeats: int) -> float:
    best = math.inf
    for _ in range(repeats):
        started = time.perf_counter()
        for scene in scenes:
            render(scene)
        best = min(best, (time.perf_counter() - started) / len(scenes))
    return 1.0 / best


def run(args: argparse.Namespace) -> dict:
    import numba

    from needle.drivers.sim.physics.calibration import analytic_widths, speckle_grain
    from needle.drivers.sim.physics.renderer import PhysicsRenderer
    from needle.drivers.sim.render import Renderer
    from needle.drivers.sim.sequences import frames
    from needle.drivers.sim.world import World

    quick = getattr(args, "quick", False)
    count = args.frames or (2 if quick else 8)
    seed = getattr(args, "seed", 0)
    threads = numba.get_num_threads()
    figures: dict = {"numba_threads": threads}
    runs = [(f"physics-{k}", _preset_plan, k) for k in ("linear", "convex")] + \
           [(f"hard-test-{k}", _hard_test_plan, k) for k in ("linear", "convex")]
    for name, make_plan, kind in runs:
        sequence = make_plan(kind, seed)
        scenes = [world.snapshot() for world, _ in frames(sequence, count)]
        world = World(sequence.world, seed=sequence.world_seed)
        started = time.perf_counter()
        physics = PhysicsRenderer.for_world(world, seed=sequence.render_seed, medium=sequence.medium)
        construction = time.perf_counter() - started
        fast = Renderer(world.geometry, sequence.medium, seed=sequence.render_seed, probe=sequence.world.image.probe)
        physics.render(scenes[0])                                     # warm-up (numba, tissue tiles)
        fast.render(scenes[0])
        physics_fps = _fps(physics.render, scenes, 1)
        numba.set_num_threads(1)
        try:
            cpu_started = time.process_time()
            per_core = _fps(physics.render, scenes, 1)
            cpu_per_frame = (time.process_time() - cpu_started) / len(scenes)
        finally:
            numba.set_num_threads(threads)
        fast_fps = _fps(fast.render, scenes, 3)
        response = physics.response
        mid = len(response.ranges) // 2
        axial, lateral = analytic_widths(physics.array, response.ranges[mid:mid + 1])
        g = world.geometry
        figures[name] = {
            "display": f"{g.height_px}x{g.width_px} at {g.spacing_x * 1e3:.3f} mm/px ({physics.array.kind})",
            "array": f"{physics.array.element_count} elements, {physics.array.params.centre_frequency / 1e6:.2f} MHz",
            "beam_grid": "x".join(map(str, physics.grid.shape)),
            "scatterers_per_frame": int(np.mean([len(physics.scatterers(s).x) for s in scenes[:2]])),
            "physics_fps": physics_fps,
            "physics_fps_one_thread": per_core,
            # CPU seconds per frame on one thread: what one core's share costs on a shared machine
            "physics_cpu_s_per_frame": cpu_per_frame,
            "fast_fps": fast_fps,
            "physics_over_fast": physics_fps / fast_fps,
            "construction_s": construction,
            "psf_mid_range_mm": float(response.ranges[mid] * 1e3),
            "psf_axial_mm": float(response.axial_fwhm[mid] * 1e3), "analytic_axial_mm": float(axial * 1e3),
            "psf_lateral_mm": float(response.lateral_fwhm[mid] * 1e3),
            "analytic_lateral_mm": float(lateral[0] * 1e3),
            "frames": count,
        }
        if name.startswith("physics-"):
            # speckle grain of the last frame (tissue with its layers and the needle: a rough figure)
            power = physics.power(scenes[-1])
            rows = slice(len(physics.grid.ranges) // 4, 3 * len(physics.grid.ranges) // 4)
            axial_grain, lateral_grain = speckle_grain(power[rows])
            scale = 1.0 if physics.array.linear else (physics.array.radius + response.ranges[mid]) / physics.array.radius
            foot_step = physics.grid.feet[1] - physics.grid.feet[0]
            figures[name]["speckle_grain_axial_mm"] = axial_grain * (physics.grid.ranges[1] - physics.grid.ranges[0]) * 1e3
            figures[name]["speckle_grain_lateral_mm"] = lateral_grain * foot_step * scale * 1e3
    return figures
