"""Export simulated insertions as a GOT-10k dataset (docs/ARCHITECTURE.md, "Formats") through the
project's one writer.

Per sequence folder: frames, groundtruth.txt, absence.label, meta.json (mm_per_px, fps, categories,
the simulation parameters), and with frame_step k > 1 the full-rate trajectory side files that the
writer produces. `truth.csv` adds the full-rate simulator state (tip in W, elevation offset,
visibility, encoder depth, probe position), which the GOT-10k loader ignores.
A root gets list.txt and train/val/test.txt: a video-level 7:1:2 split balanced over set-ups.

Sequences with randomised imaging also record the drawn scanner ("imaging"), the distractor counts
("distractors") and the probe's own motion ("probe_motion") in meta.json, and are written at their
drawn JPEG quality. Either renderer draws the same plans: `fast` (render.py, for training and
evaluation) or `physics` (drivers/sim/physics, evaluation only).
"""
from __future__ import annotations

import csv
import fnmatch
import itertools
import math
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Literal, Sequence as Seq

import cv2
import numpy as np

from needle.drivers.sim.render import Renderer
from needle.errors import UserError
from needle.drivers.sim.sequences import SequencePlan, SequenceSetup, frames, plan
from needle.drivers.sim.world import CASES, MEDIA
from needle.perception.datasets.got10k import SequenceWriter, load_sequence, write_lists

SPLIT_FRACTIONS = {"train": 0.7, "val": 0.1, "test": 0.2}
RendererKind = Literal["fast", "physics"]
TRUTH_COLUMNS = ("frame", "t", "encoder_depth", "tip_arc_length", "tip_x", "tip_y", "tip_z", "probe_x", "probe_y",
                 "probe_z", "u", "v", "elevation_offset", "visibility", "absent", "occluded")


@dataclass(frozen=True)
class ExportPreset:
    name: str
    setups: tuple[SequenceSetup, ...]
    frame_step: int = 1
    image_format: str = "jpg"
    jpeg_quality: int = 90
    training: bool = False        # made for training: never rendered with the evaluation-only renderer
    only_split: str | None = None  # every sequence goes to this split (a test set)


def quick_preset(seed: int = 0) -> ExportPreset:
    """Six short sequences (both media x all three cases; angles 0/30/60), seconds to export."""
    setups = []
    for index, (medium, case) in enumerate(itertools.product(MEDIA, CASES)):
        occlusions = ((0.9, 1.4),) if index == 4 else ()
        setups.append(SequenceSetup(medium=medium, case=case, angle_deg=(0.0, 30.0, 60.0)[index % 3],
                                    speed=2e-3, stroke=2.6e-3, repetition=0, seed=seed * 1000 + index,
                                    occlusions=occlusions))
    return ExportPreset("quick", tuple(setups), frame_step=1)


def paper_preset(seed: int = 0, repetitions: int = 2, stroke: float = 0.12, frame_step: int = 10) -> ExportPreset:
    """The paper's grid: {phantom, tissue} x 3 cases x {0, 30, 60} deg x {0.4, 1, 2} mm/s, `repetitions`
    each (2 gives 108 videos like the paper), `stroke` insertions (518k raw frames at 30 fps). Every
    `frame_step`-th frame's image is stored (10: ~52k JPEGs at quality 75, ~4 GB; speckle is
    high-entropy and costs ~70 kB a frame); the full-rate trajectory is always kept."""
    setups = []
    grid = itertools.product(MEDIA, CASES, (0.0, 30.0, 60.0), (0.4e-3, 1e-3, 2e-3), range(repetitions))
    for index, (medium, case, angle, speed, rep) in enumerate(grid):
        setups.append(SequenceSetup(medium=medium, case=case, angle_deg=angle, speed=speed, stroke=stroke,
                                    repetition=rep, seed=seed * 100003 + index))
    return ExportPreset("paper", tuple(setups), frame_step=frame_step, jpeg_quality=75, training=True)


def randomised_preset(seed: int = 0, repetitions: int = 2, stroke: float = 0.12, frame_step: int = 10) -> ExportPreset:
    """The paper's grid with every sequence's imaging drawn from the documented ranges (probe
    geometry, frame size, spacing, speckle grain, display and needle-echo settings, gauge, JPEG
    quality) and a light mix of distractors and probe motion: training data for more than one
    scanner. Strokes shrink to fit the drawn view."""
    paper = paper_preset(seed, repetitions, stroke, frame_step)
    setups = tuple(setup.model_copy(update={"imaging": "randomised"}) for setup in paper.setups)
    return ExportPreset("randomised", setups, frame_step=frame_step, training=True)


HARD_TEST_SEED_BASE = 0x4A7D000   # far from the training presets' seeds (seed * 100003 + index)


def hard_test_preset(seed: int = 0, stroke: float = 0.045) -> ExportPreset:
    """Tracker-separating test set, full frame rate: {phantom, tissue} x 3 cases x 3 set-ups
    (10 deg at 1 mm/s, 30 deg at 1.5 mm/s, 50 deg at 2 mm/s) = 18 whole insertions of up to
    `stroke` (fitted to each drawn view: ~10-45 s, ~300-1350 frames), randomised imaging with linear
    and convex probes alternating (9 each; 3 of each per case), hard
    conditions: a second needle or retraction trace, bright lines across the path, reflectors near
    the tip, cysts, a shadowing body, probe sway, out-of-plane drifts of 1-5 s."""
    setups = []
    variants = ((10.0, 1e-3), (30.0, 1.5e-3), (50.0, 2e-3))
    for index, (medium, case, (angle, speed)) in enumerate(itertools.product(MEDIA, CASES, variants)):
        setups.append(SequenceSetup(medium=medium, case=case, angle_deg=angle, speed=speed, stroke=stroke,
                                    repetition=0, seed=HARD_TEST_SEED_BASE + seed * 1000 + index,
                                    imaging="randomised", probe=("linear", "convex")[index % 2], conditions="hard"))
    return ExportPreset("hard-test", tuple(setups), frame_step=1, only_split="test")


PRESETS: dict[str, Callable[[int], ExportPreset]] = {"quick": quick_preset, "paper": paper_preset,
                                                     "randomised": randomised_preset, "hard-test": hard_test_preset}


def physics_renderer_class():
    """The physics-based renderer's class, or a UserError saying why it cannot be used."""
    try:
        from needle.drivers.sim.physics.renderer import PhysicsRenderer
    except ImportError as error:
        raise UserError(f"--renderer physics: the physics-based renderer is not available ({error}); "
                        "use --renderer fast") from None
    return PhysicsRenderer


def make_renderer(kind: RendererKind, sequence: SequencePlan, world):
    """The renderer of one sequence: the same plan and world either way."""
    if kind == "fast":
        return Renderer(world.geometry, sequence.medium, seed=sequence.render_seed, probe=world.config.image.probe)
    if kind == "physics":
        return physics_renderer_class().for_world(world, seed=sequence.render_seed, medium=sequence.medium,
                                                  imaging=sequence.imaging)
    raise ValueError(f"renderer {kind!r}: allowed fast, physics")


def check_renderer_for_preset(kind: RendererKind, preset: ExportPreset) -> None:
    if kind == "physics" and preset.training:
        raise UserError(f"--renderer physics with --preset {preset.name}: the physics renderer is for evaluation "
                        "only (nothing is trained on it); use it with --preset hard-test or quick")


def export_sequence(sequence: SequencePlan, folder: Path, frame_step: int = 1, image_format: str = "jpg",
                    jpeg_quality: int = 90, progress: Callable[[int], None] | None = None,
                    preset_name: str = "custom", count: int | None = None, renderer: RendererKind = "fast") -> dict:
    """Simulate one sequence and write it (its first `count` raw frames if given); only the stored
    frames are rendered. A sequence with drawn imaging is written at its drawn JPEG quality."""
    world_config = sequence.world
    geometry = world_config.image.geometry()
    if sequence.jpeg_quality is not None:
        jpeg_quality = sequence.jpeg_quality
    meta = {"mm_per_px": list(geometry.mm_per_px), "fps": world_config.image.fps, "preset": preset_name,
            **sequence.setup.categories,
            "source": f"needle synth (simulated, {renderer} renderer)", "renderer": renderer,
            "probe": world_config.image.probe.kind,
            "distractors": world_config.structures.counts(),
            **({"imaging": sequence.imaging.record()} if sequence.imaging is not None else {}),
            "probe_motion": sequence.probe_motion.model_dump(mode="json"),
            "simulation": {"world": world_config.model_dump(mode="json"),
                           "program": sequence.program.model_dump(mode="json"),
                           "medium": sequence.medium.model_dump(mode="json"),
                           "world_seed": sequence.world_seed, "render_seed": sequence.render_seed}}
    rows = []
    absent_count = 0
    image_renderer = None
    with SequenceWriter(folder, meta=meta, frame_step=frame_step, image_format=image_format,
                        jpeg_quality=jpeg_quality) as writer:
        for world, index in frames(sequence, count):
            if image_renderer is None:
                image_renderer = make_renderer(renderer, sequence, world)
            truth = world.ground_truth()
            image = image_renderer.render(world.snapshot()) if index % frame_step == 0 else None
            writer.add(truth.box, truth.absent, image)
            absent_count += truth.absent
            probe = world.probe_pose()
            rows.append((index, truth.t, truth.encoder_depth, truth.tip_arc_length, *truth.tip_world,
                         probe.x, probe.y, probe.z, *truth.tip_px, truth.elevation_offset, truth.visibility,
                         int(truth.absent), int(world.occluded())))
            if progress is not None:
                progress(1)
    with (folder / "truth.csv").open("w", newline="") as handle:
        out = csv.writer(handle)
        out.writerow(TRUTH_COLUMNS)
        out.writerows([r[0], *(f"{v:.9g}" for v in r[1:-2]), r[-2], r[-1]] for r in rows)
    return {"name": folder.name, "raw_frames": len(rows), "images": math.ceil(len(rows) / frame_step),
            "absent_frames": absent_count, "distractors": world_config.structures.counts()}


def _export_job(job, progress: Callable[[int], None] | None = None) -> dict:
    sequence, folder, frame_step, image_format, quality, preset_name, count, renderer = job
    return export_sequence(sequence, folder, frame_step, image_format, quality, progress=progress,
                           preset_name=preset_name, count=count, renderer=renderer)


def split_balanced(items: Seq[tuple[str, tuple]], fractions: dict[str, float], seed: int) -> dict[str, list[str]]:
    """Video-level split: items (name, stratum key) shuffled within strata, then dealt stratum by
    stratum to the split furthest below its target share, so each stratum and the whole set get the
    fractions as closely as whole videos allow."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5B1]))
    strata: dict[tuple, list[str]] = {}
    for name, key in items:
        strata.setdefault(key, []).append(name)
    splits = {split: [] for split in fractions}
    dealt = 0
    for key in sorted(strata):
        names = list(strata[key])
        rng.shuffle(names)
        for name in names:
            dealt += 1
            deficit = {split: fractions[split] * dealt - len(members) for split, members in splits.items()}
            splits[max(deficit, key=lambda s: (deficit[s], fractions[s]))].append(name)
    return splits


def export_dataset(preset: ExportPreset, root: Path, seed: int = 0, workers: int = 1,
                   show_progress: bool = True, split: str | None = None, max_frames: int | None = None,
                   renderer: RendererKind = "fast", sequences: str | None = None) -> dict:
    """Export every sequence of the preset under root (which must exist and be empty).
    `split`: export only that split's sequences (the split is the same as for the whole preset);
    `sequences`: only those whose name matches this shell pattern (splits as for the whole preset);
    `max_frames`: only the first N raw frames of each sequence (e.g. a full-rate evaluation window)."""
    from tqdm import tqdm

    check_renderer_for_preset(renderer, preset)
    if renderer == "physics":
        physics_renderer_class()   # fail before anything is written
    plans = [plan(setup) for setup in preset.setups]
    strata = [(p.setup.name, (p.setup.medium, p.setup.case, p.setup.angle_deg, p.setup.speed)) for p in plans]
    if len({key for _, key in strata}) * 3 > len(strata):
        # too few videos per set-up to split each one 7:1:2: balance over medium x case instead
        strata = [(p.setup.name, (p.setup.medium, p.setup.case)) for p in plans]
    splits = split_balanced(strata, SPLIT_FRACTIONS, seed) if preset.only_split is None \
        else {preset.only_split: [p.setup.name for p in plans]}
    if split is not None:
        if split not in splits:
            raise ValueError(f"split {split!r}: allowed {', '.join(splits)}")
        chosen = set(splits[split])
        plans = [p for p in plans if p.setup.name in chosen]
        splits = {split: [n for n in splits[split]]}
    if sequences is not None:
        plans = [p for p in plans if fnmatch.fnmatchcase(p.setup.name, sequences)]
        if not plans:
            raise UserError(f"--sequences {sequences!r} matches no sequence of preset {preset.name}; names look "
                            f"like {preset.setups[0].name}")
        chosen = {p.setup.name for p in plans}
        splits = {name: [n for n in names if n in chosen] for name, names in splits.items()}
        splits = {name: names for name, names in splits.items() if names}
    counts = [p.frame_count if max_frames is None else min(max_frames, p.frame_count) for p in plans]
    results = []
    with tqdm(total=sum(counts), unit="frame", desc=f"synth {preset.name}", disable=not show_progress,
              dynamic_ncols=True) as bar:
        jobs = [(p, root / p.setup.name, preset.frame_step, preset.image_format, preset.jpeg_quality, preset.name, n,
                 renderer) for p, n in zip(plans, counts)]
        if workers <= 1:
            for job in jobs:
                results.append(_export_job(job, progress=bar.update))
        else:
            with ProcessPoolExecutor(max_workers=workers) as pool:
                for count, result in zip(counts, pool.map(_export_job, jobs)):
                    results.append(result)
                    bar.update(count)
    write_lists(root, splits)
    raw = sum(r["raw_frames"] for r in results)
    absent = sum(r["absent_frames"] for r in results)
    distractors = {key: sum(r["distractors"][key] for r in results) for key in results[0]["distractors"]} \
        if results else {}
    return {"preset": preset.name, "renderer": renderer, "sequences": len(results), "raw_frames": raw,
            "images": sum(r["images"] for r in results), "absent_frames": absent,
            "absent_fraction": round(absent / raw, 4) if raw else 0.0,
            "frames_per_sequence": [min(r["raw_frames"] for r in results), max(r["raw_frames"] for r in results)]
            if results else [],
            "distractors": distractors,
            "splits": {k: len(v) for k, v in splits.items()}, "frame_step": preset.frame_step}


def contact_sheet(folders: Iterable[Path], out_path: Path, columns: int = 4, per_sequence: int = 2,
                  tile_size: tuple[int, int] = (428, 246), picks: Iterable[Seq[int]] | None = None,
                  captions: Iterable[str] | None = None) -> Path:
    """A PNG grid of sample frames with the ground-truth box (green; red when the tip is absent),
    each fitted into a `tile_size` (w, h) tile (frames may differ in size). `picks`: the stored
    frame indices per folder (default: `per_sequence` spread over the sequence); `captions`: a
    second label line per folder."""
    tiles = []
    folders = list(folders)
    pick_lists = list(picks) if picks is not None else [None] * len(folders)
    caption_list = list(captions) if captions is not None else [""] * len(folders)
    tw, th = tile_size
    for folder, chosen, caption in zip(folders, pick_lists, caption_list):
        sequence = load_sequence(folder)
        if chosen is None:
            chosen = np.unique(np.linspace(0, len(sequence) - 1, per_sequence).round().astype(int))
        for index in chosen:
            image = cv2.cvtColor(sequence.load_image(int(index)), cv2.COLOR_GRAY2BGR)
            x, y, w, h = sequence.boxes[index]
            colour = (0, 0, 255) if sequence.absent[index] else (0, 255, 0)
            cv2.rectangle(image, (int(round(x)), int(round(y))), (int(round(x + w)), int(round(y + h))), colour, 2)
            scale = min(tw / image.shape[1], th / image.shape[0])
            fitted = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
            tile = np.full((th, tw, 3), 40, np.uint8)
            tile[:fitted.shape[0], :fitted.shape[1]] = fitted
            label = f"{sequence.name} #{int(sequence.raw_index[index]) + 1}"
            for line, text in enumerate(t for t in (label, caption) if t):
                cv2.putText(tile, text, (6, 16 + 16 * line), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (255, 255, 255), 1,
                            cv2.LINE_AA)
            tiles.append(tile)
    if not tiles:
        raise ValueError("no frames for the contact sheet")
    h, w = th, tw
    rows = math.ceil(len(tiles) / columns)
    sheet = np.zeros((rows * h + (rows - 1) * 4, columns * w + (columns - 1) * 4, 3), np.uint8)
    for i, tile in enumerate(tiles):
        r, c = divmod(i, columns)
        sheet[r * (h + 4):r * (h + 4) + h, c * (w + 4):c * (w + 4) + w] = tile
    cv2.imwrite(str(out_path), sheet)
    return out_path
