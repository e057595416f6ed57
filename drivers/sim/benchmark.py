"""`needle bench render`: simulated B-mode rendering speed at the configured image size.

Figures per medium preset, for an in-plane (moving probe) and an out-of-plane sequence (the probe
moves in elevation, so the tissue plane is re-blended every frame): frames/s of `Renderer.render` alone, of a full simulated frame (world
step + snapshot + ground truth + render), and the one-off texture precompute time. As a baseline
measured in the same run: a naive renderer that draws fresh speckle per frame (complex noise,
Fourier-domain PSF, log compression), to show what the precomputed tissue textures buy.

Domain-randomised imaging at the same 492 x 856 display: `randomised-linear/...` and
`randomised-convex/...` render hard-test sequences (drawn speckle grain and display settings,
tissue-fixed distractors, probe sway; convex adds the polar beam grid and scan conversion), each
with `vs_fixed_imaging`: its frames/s over the un-randomised renderer's on the same medium and case,
measured in the same run (the variants' timing rounds interleaved, so they share the machine's load).
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import time

import numpy as np


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--frames", type=int, default=None, metavar="N",
                        help="frames per measurement (default 300, --quick 40; physics: 8, --quick 2)")
    parser.add_argument("--renderer", default="fast", choices=("fast", "physics"),
                        help="physics: the evaluation-only physics renderer against the fast one (physics/bench.py)")


def _naive_frame(rng: np.random.Generator, height: int, width: int) -> np.ndarray:
    noise = rng.standard_normal((height, width), np.float32) + 1j * rng.standard_normal((height, width), np.float32)
    fy = np.fft.fftfreq(height)[:, None]
    fx = np.fft.fftfreq(width)[None, :]
    psf = np.exp(-2 * math.pi ** 2 * ((fy * 1.0) ** 2 + (fx * 1.9) ** 2))
    field = np.fft.ifft2(np.fft.fft2(noise) * psf)
    power = (field.real ** 2 + field.imag ** 2).astype(np.float32)
    return np.clip(46 + 49 * np.log10(np.maximum(power, 1e-6)), 0, 255).astype(np.uint8)


def _randomised(sequence, probe_kind: str):
    """A hard-test plan redrawn with a probe of the given kind, shown on the paper's 492 x 856 display."""
    from needle.drivers.sim.imaging import ImagingRanges
    from needle.drivers.sim.sequences import plan
    from needle.drivers.sim.world import ImageConfig

    setup = sequence.setup.model_copy(update={"imaging": "randomised", "conditions": "hard"})
    ranges = ImagingRanges(convex_fraction=1.0 if probe_kind == "convex" else 0.0)
    drawn = plan(setup, ranges=ranges)
    image = ImageConfig(probe=drawn.world.image.probe)   # 856 x 492 px over 260 x 150 mm
    return dataclasses.replace(drawn, world=drawn.world.model_copy(update={"image": image}))


def run(args: argparse.Namespace) -> dict:
    if getattr(args, "renderer", "fast") == "physics":
        from needle.drivers.sim.physics.benchmark import run as physics_run
        return physics_run(args)
    from needle.drivers.sim.render import Renderer
    from needle.drivers.sim.sequences import SequenceSetup, frames, plan

    count = args.frames or (40 if getattr(args, "quick", False) else 300)
    seed = getattr(args, "seed", 0)
    figures: dict = {}
    variants = ("", "randomised-linear/", "randomised-convex/")
    for medium, case in [(m, c) for m in ("phantom", "tissue") for c in ("in_plane_moving", "out_of_plane")]:
        fixed = plan(SequenceSetup(medium=medium, case=case, angle_deg=30.0, speed=1e-3,
                                   seed=seed, occlusions=((1.0, 2.0),)))
        prepared = {}
        for prefix in variants:
            sequence = _randomised(fixed, prefix.split("-")[1].rstrip("/")) if prefix else fixed
            geometry = sequence.world.image.geometry()
            started = time.perf_counter()
            renderer = Renderer(geometry, sequence.medium, seed=sequence.render_seed,
                                probe=sequence.world.image.probe)
            precompute = time.perf_counter() - started
            scenes = []
            started = time.perf_counter()
            for world, _ in frames(sequence, count):
                world.ground_truth()
                scenes.append(world.snapshot())
            physics = (time.perf_counter() - started) / count
            for scene in scenes[:5]:
                renderer.render(scene)  # warm-up
            prepared[prefix] = (renderer, scenes, physics, precompute, geometry)
        best = dict.fromkeys(variants, math.inf)
        for _ in range(3):  # best of three, the variants interleaved: the machine is shared
            for prefix, (renderer, scenes, *_) in prepared.items():
                started = time.perf_counter()
                for scene in scenes:
                    renderer.render(scene)
                best[prefix] = min(best[prefix], (time.perf_counter() - started) / count)
        for prefix, (renderer, scenes, physics, precompute, geometry) in prepared.items():
            figures[f"{prefix}{medium}/{case}"] = {
                "image": f"{geometry.height_px}x{geometry.width_px}",
                "render_fps": 1.0 / best[prefix],
                "render_ms": best[prefix] * 1e3,
                "frame_fps_with_physics": 1.0 / (best[prefix] + physics),
                "physics_ms": physics * 1e3,
                "texture_precompute_s": precompute,
                "frames": count,
            }
            if prefix:
                figures[f"{prefix}{medium}/{case}"]["vs_fixed_imaging"] = best[""] / best[prefix]
    rng = np.random.default_rng(seed)
    naive_count = max(5, count // 10)
    started = time.perf_counter()
    for _ in range(naive_count):
        _naive_frame(rng, geometry.height_px, geometry.width_px)
    naive = (time.perf_counter() - started) / naive_count
    figures["baseline_naive_speckle_per_frame"] = {"render_fps": 1.0 / naive, "frames": naive_count}
    for key, value in list(figures.items()):
        if key != "baseline_naive_speckle_per_frame":
            value["speedup_vs_naive"] = value["render_fps"] * naive
    figures["target_fps"] = 100.0
    figures["slowest_fps"] = min(v["render_fps"] for k, v in figures.items()
                                 if isinstance(v, dict) and "/" in k and "naive" not in k)
    return figures
