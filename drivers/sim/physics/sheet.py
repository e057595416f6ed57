"""Side-by-side contact sheet: the physics and the fast renderer on the same hard-test scenes.

`python -m needle.drivers.sim.physics.sheet --out sheet.png --sequences 0,13,7` renders, for each
listed hard-test sequence (dataset_export.hard_test_preset), the frame at `--at` (fraction of the
sequence) with both renderers as `needle synth` builds them, with the ground-truth box (green;
red when the tip counts as absent) and the sequence's name and probe kind on each tile.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np


def pair_tile(index: int, at: float, seed: int = 0, width: int = 700) -> np.ndarray:
    from needle.drivers.sim.dataset_export import hard_test_preset, make_renderer
    from needle.drivers.sim.sequences import frames, plan

    setup = hard_test_preset(seed).setups[index]
    sequence = plan(setup)
    target = int(round(at * (sequence.frame_count - 1)))
    for world, _ in frames(sequence, target + 1):
        pass
    scene, truth = world.snapshot(), world.ground_truth()
    x, y, w, h = truth.box
    colour = (0, 0, 255) if truth.absent else (0, 255, 0)
    tiles = []
    for kind in ("physics", "fast"):
        image = cv2.cvtColor(make_renderer(kind, sequence, world).render(scene), cv2.COLOR_GRAY2BGR)
        cv2.rectangle(image, (int(round(x)), int(round(y))), (int(round(x + w)), int(round(y + h))), colour, 1)
        label = f"{kind}: {setup.name} ({sequence.world.image.probe.kind}) #{target + 1}"
        cv2.putText(image, label, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(cv2.copyMakeBorder(image, 0, 0, 0, 4, cv2.BORDER_CONSTANT))
    row = np.hstack(tiles)
    return cv2.resize(row, None, fx=width / row.shape[1], fy=width / row.shape[1], interpolation=cv2.INTER_AREA)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--sequences", default="0,13,9,14", help="hard-test sequence indices, comma-separated")
    parser.add_argument("--at", type=float, default=0.6, help="where in each sequence, 0..1")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    from needle.drivers.sim.dataset_export import hard_test_preset

    count = len(hard_test_preset(args.seed).setups)
    try:
        picks = [int(i) for i in args.sequences.split(",")]
    except ValueError:
        parser.error(f"--sequences {args.sequences!r}: comma-separated integers 0-{count - 1}")
    if not all(0 <= i < count for i in picks) or not 0.0 <= args.at <= 1.0:
        parser.error(f"--sequences: indices 0-{count - 1} (hard-test has {count}); --at: 0..1")
    rows = [pair_tile(i, args.at, args.seed) for i in picks]
    width = max(r.shape[1] for r in rows)
    sheet = np.vstack([cv2.copyMakeBorder(r, 0, 4, 0, width - r.shape[1], cv2.BORDER_CONSTANT) for r in rows])
    cv2.imwrite(str(args.out), sheet)
    print(args.out)


if __name__ == "__main__":
    main()
