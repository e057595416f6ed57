"""Contact sheets of the randomised fast renderer across its ranges (docs/ figures).

    python -m needle.drivers.sim.contact_sheets --out docs

writes `synth_randomised_grain.png` (linear and convex probes, fine and coarse speckle) and
`synth_randomised_needle.png` (a bright shaft with a faint tip at a steep angle, and the hard test
conditions: distractors, shadowing, a tip-invisible stretch). Each tile is one exported frame with
its ground-truth box (green; red when the tip is absent) and the drawn values that matter for it.
"""
from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from needle.drivers.sim.dataset_export import contact_sheet, export_sequence
from needle.drivers.sim.imaging import ImagingRanges
from needle.drivers.sim.sequences import SequenceSetup, plan

FINE = dict(psf_axial_px=(0.7, 0.8), psf_lateral_px=(1.1, 1.3))
COARSE = dict(psf_axial_px=(2.3, 2.6), psf_lateral_px=(4.0, 4.5))
BRIGHT_SHAFT_FAINT_TIP = dict(shaft_db=(36.0, 38.0), tip_minus_shaft_db=(-14.0, -12.0),
                              specular_width_deg=(55.0, 60.0), specular_floor=(0.08, 0.1))
LINEAR, CONVEX = dict(convex_fraction=0.0), dict(convex_fraction=1.0)

# (title, medium, case, angle, imaging ranges, conditions, seed, frame to show)
GRAIN = [
    ("linear, fine speckle", "phantom", "in_plane_static", 30.0, LINEAR | FINE, "standard", 1, 150),
    ("linear, coarse speckle", "phantom", "in_plane_static", 30.0, LINEAR | COARSE, "standard", 2, 150),
    ("convex, fine speckle", "tissue", "in_plane_static", 30.0, CONVEX | FINE, "standard", 3, 150),
    ("convex, coarse speckle", "tissue", "in_plane_static", 30.0, CONVEX | COARSE, "standard", 4, 150),
]
NEEDLE = [
    ("linear, steep: bright shaft, faint tip", "phantom", "in_plane_static", 55.0,
     LINEAR | BRIGHT_SHAFT_FAINT_TIP, "standard", 5, 200),
    ("convex, steep: bright shaft, faint tip", "tissue", "in_plane_static", 55.0,
     CONVEX | BRIGHT_SHAFT_FAINT_TIP, "standard", 6, 200),
    ("hard: distractors, linear", "tissue", "in_plane_moving", 30.0, LINEAR, "hard", 7, 300),
    ("hard: distractors, convex", "phantom", "out_of_plane", 30.0, CONVEX, "hard", 8, 300),
]


def _caption(sequence) -> str:
    m = sequence.imaging
    return (f"{m.probe.kind} {m.width_px}x{m.height_px} {m.spacing_mm:.2f}mm/px psf {m.psf_axial_px:.1f}/"
            f"{m.psf_lateral_px:.1f}px DR {m.dynamic_range_db:.0f} shaft {m.shaft_db:.0f} tip {m.tip_db:.0f} "
            f"{m.gauge}G")


def sheet(rows, out_path: Path, work: Path) -> Path:
    folders, picks, captions = [], [], []
    for title, medium, case, angle, ranges, conditions, seed, frame in rows:
        setup = SequenceSetup(medium=medium, case=case, angle_deg=angle, speed=2e-3, stroke=0.04,
                              seed=9000 + seed, imaging="randomised", conditions=conditions)
        sequence = plan(setup, ranges=ImagingRanges(**ranges))
        folder = work / f"{seed}_{setup.name}"
        count = min(frame + 1, sequence.frame_count)
        export_sequence(sequence, folder, count=count, preset_name="contact-sheet")
        folders.append(folder)
        picks.append([count - 1])
        captions.append(f"{title}: {_caption(sequence)}")
    return contact_sheet(folders, out_path, columns=2, picks=picks, captions=captions, tile_size=(560, 330))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("docs"))
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as work:
        for name, rows in (("synth_randomised_grain.png", GRAIN), ("synth_randomised_needle.png", NEEDLE)):
            path = sheet(rows, args.out / name, Path(work))
            print(f"{path} ({path.stat().st_size / 1e3:.0f} kB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
