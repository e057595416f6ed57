"""`needle synth`: GOT-10k export that loads back with identical ground truth, splits, preview."""
import itertools
import json
from collections import Counter

import cv2
import numpy as np
import pytest

from needle.cli import main
from needle.drivers.sim.dataset_export import export_sequence, paper_preset, quick_preset, split_balanced
from needle.drivers.sim.sequences import SequenceSetup, frames, plan
from needle.perception.datasets.got10k import load_dataset, load_sequence


def simulated_truth(sequence):
    boxes, absent = [], []
    for world, _ in frames(sequence):
        truth = world.ground_truth()
        boxes.append(truth.box)
        absent.append(truth.absent)
    return np.asarray(boxes, dtype=np.float64), np.asarray(absent)


@pytest.fixture(scope="module")
def quick_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth") / "quick"
    assert main(["synth", "--preset", "quick", "--out", str(root), "--preview", "--no-progress", "--seed", "3"]) == 0
    return root


def test_quick_export_loads_back_with_identical_ground_truth(quick_root):
    sequences = {s.name: s for s in load_dataset(quick_root)}
    preset = quick_preset(3)
    assert set(sequences) == {setup.name for setup in preset.setups}
    media_cases = {(s.meta["medium"], s.meta["case"]) for s in sequences.values()}
    assert media_cases == set(itertools.product(("phantom", "tissue"),
                                                ("in_plane_static", "in_plane_moving", "out_of_plane")))
    for setup in preset.setups:
        loaded = sequences[setup.name]
        boxes, absent = simulated_truth(plan(setup))
        np.testing.assert_array_equal(loaded.boxes, boxes)      # bit-identical, not just close
        np.testing.assert_array_equal(loaded.absent, absent)
        assert len(loaded) == len(boxes)
        assert loaded.mm_per_px == pytest.approx((260 / 856, 150 / 492))
        assert loaded.fps == 30.0
        assert loaded.categories["preset"] == "quick"
        assert loaded.categories["medium"] == setup.medium and loaded.categories["case"] == setup.case
        assert loaded.categories["angle_deg"] == setup.angle_deg
        assert loaded.categories["speed_mm_s"] == pytest.approx(setup.speed * 1e3)
        image = loaded.load_image(0)
        assert image.shape == (492, 856) and image.dtype == np.uint8
    # the scripted occlusion of the quick preset shows up as absent frames
    assert any(s.absent.any() for s in sequences.values())


def test_quick_export_has_a_video_level_split_and_list(quick_root):
    names = set((quick_root / "list.txt").read_text().split())
    splits = {split: (quick_root / f"{split}.txt").read_text().split() for split in ("train", "val", "test")}
    assert set().union(*map(set, splits.values())) == names
    assert sum(len(v) for v in splits.values()) == len(names) == 6
    assert all(splits.values())
    assert len(load_dataset(quick_root, "test")) == len(splits["test"])


def test_preview_is_a_png_contact_sheet(quick_root):
    sheet = cv2.imread(str(quick_root / "preview.png"), cv2.IMREAD_COLOR)
    assert sheet is not None and sheet.shape[0] > 200 and sheet.shape[1] > 800
    green = (sheet[..., 1] > 200) & (sheet[..., 0] < 80) & (sheet[..., 2] < 80)
    assert green.sum() > 100  # ground-truth boxes are drawn


def test_refuses_a_non_empty_output_folder(tmp_path, capsys):
    (tmp_path / "keep.txt").write_text("x")
    assert main(["synth", "--preset", "quick", "--out", str(tmp_path), "--no-progress"]) != 0
    assert "not empty" in capsys.readouterr().err


def test_sparse_export_keeps_the_full_rate_trajectory(tmp_path):
    sequence = plan(SequenceSetup(medium="phantom", case="out_of_plane", angle_deg=30.0, speed=2e-3, stroke=1.5e-3,
                                  seed=9))
    summary = export_sequence(sequence, tmp_path / "seq", frame_step=4, image_format="png")
    loaded = load_sequence(tmp_path / "seq")
    boxes, absent = simulated_truth(sequence)
    np.testing.assert_array_equal(loaded.raw_boxes, boxes)
    np.testing.assert_array_equal(loaded.raw_absent, absent)
    np.testing.assert_array_equal(loaded.boxes, boxes[::4])
    np.testing.assert_array_equal(loaded.raw_index, np.arange(len(loaded)) * 4)
    assert len(loaded) == summary["images"] == -(-len(boxes) // 4)
    truth_csv = (tmp_path / "seq" / "truth.csv").read_text().splitlines()
    assert len(truth_csv) == len(boxes) + 1 and truth_csv[0].startswith("frame,t,")
    meta = json.loads((tmp_path / "seq" / "meta.json").read_text())
    assert meta["simulation"]["world"]["case"] == "out_of_plane"


def test_paper_preset_mirrors_the_paper_grid():
    preset = paper_preset(0)
    setups = preset.setups
    assert len(setups) == 108
    grid = Counter((s.medium, s.case, s.angle_deg, s.speed) for s in setups)
    assert len(grid) == 2 * 3 * 3 * 3 and set(grid.values()) == {2}
    assert {s.stroke for s in setups} == {0.12}
    assert len({s.name for s in setups}) == 108
    assert preset.frame_step > 1


def test_split_is_7_1_2_and_balanced_over_set_ups():
    items = [(f"v{i}", (medium, case)) for i, (medium, case, _) in
             enumerate(itertools.product(("phantom", "tissue"), ("a", "b", "c"), range(18)))]
    splits = split_balanced(items, {"train": 0.7, "val": 0.1, "test": 0.2}, seed=0)
    counts = {k: len(v) for k, v in splits.items()}
    assert sum(counts.values()) == 108
    assert abs(counts["train"] - 75.6) <= 1.5 and abs(counts["val"] - 10.8) <= 1.5 and abs(counts["test"] - 21.6) <= 1.5
    stratum = dict(items)
    for split, members in splits.items():
        per_stratum = Counter(stratum[name] for name in members)
        assert len(per_stratum) == 6                               # every set-up group is in every split
        expected = {"train": 12.6, "val": 1.8, "test": 3.6}[split]
        assert all(abs(n - expected) <= 1.5 for n in per_stratum.values())
    assert split_balanced(items, {"train": 0.7, "val": 0.1, "test": 0.2}, seed=0) == splits


def test_sequence_spread_is_drawn_from_the_seed():
    setup = SequenceSetup(medium="tissue", case="in_plane_moving", angle_deg=30.0, speed=1e-3, seed=21)
    assert plan(setup) == plan(setup)
    other = plan(setup.model_copy(update={"seed": 22}))
    first = plan(setup)
    assert other.world.curvature != first.world.curvature
    assert other.medium.gain_db != first.medium.gain_db and other.medium.shaft_db != first.medium.shaft_db
    # in-plane: the needle comes in from beyond the image's left edge or the surface, tip in view
    world = next(frames(first))[0]
    truth = world.ground_truth()
    assert truth.in_view and not truth.absent
    assert world.entry[0] < -0.13 or world.entry[2] < 0.004


def test_one_split_and_a_frame_window_can_be_exported(tmp_path):
    from needle.drivers.sim.dataset_export import export_dataset, quick_preset
    from needle.perception.datasets.got10k import load_dataset

    whole = tmp_path / "whole"
    whole.mkdir()
    export_dataset(quick_preset(), whole, show_progress=False)
    part = tmp_path / "part"
    part.mkdir()
    summary = export_dataset(quick_preset(), part, show_progress=False, split="test", max_frames=10)
    expected = (whole / "test.txt").read_text()
    assert (part / "test.txt").read_text() == expected and (part / "list.txt").read_text() == expected
    sequences = load_dataset(part, "test")
    assert summary["sequences"] == len(sequences) >= 1
    for sequence in sequences:
        assert len(sequence) == 10
        full = load_dataset(whole / sequence.name)[0]
        assert (sequence.boxes == full.boxes[:10]).all()   # the same sequence, cut to its first frames


def test_sequences_pattern_exports_only_the_matching_sequences_with_the_presets_splits(tmp_path, quick_root, capsys):
    out = tmp_path / "phantom"
    assert main(["synth", "--preset", "quick", "--out", str(out), "--no-progress", "--seed", "3",
                 "--sequences", "phantom_*", "--max-frames", "3"]) == 0
    names = sorted(p.name for p in out.iterdir() if p.is_dir())
    assert names == sorted(n for n in (p.name for p in quick_root.iterdir() if p.is_dir()) if n.startswith("phantom_"))
    for split in ("train", "val", "test"):          # each exported sequence keeps the split it has in the whole preset
        full = quick_root / f"{split}.txt"
        part = out / f"{split}.txt"
        expected = [n for n in full.read_text().split() if n.startswith("phantom_")] if full.exists() else []
        assert (part.read_text().split() if part.exists() else []) == expected
    capsys.readouterr()
    assert main(["synth", "--preset", "quick", "--out", str(tmp_path / "none"), "--no-progress",
                 "--sequences", "liver_*"]) != 0
    assert "matches no sequence" in capsys.readouterr().err and not (tmp_path / "none").exists()
