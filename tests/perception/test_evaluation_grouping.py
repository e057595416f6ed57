"""Grouping by medium and case from other people's meta.json: accepted spellings, missing or unusable
keys, and the one line that says so (stderr and metrics.json)."""
import json

import cv2
import numpy as np

from needle.cli import main
from needle.perception.datasets.got10k import load_dataset, load_sequence
from needle.perception.evaluation.grouping import resolve_groups


def write_sequence(folder, meta=None, frames=4):
    folder.mkdir(parents=True)
    texture = np.random.default_rng(len(folder.name)).integers(0, 255, (60, 80), dtype=np.uint8)
    for i in range(frames):
        cv2.imwrite(str(folder / f"{i + 1:08d}.png"), texture)
    (folder / "groundtruth.txt").write_text("".join(f"30,20,10,10\n" for _ in range(frames)))
    if meta is not None:
        (folder / "meta.json").write_text(json.dumps(meta))


def test_accepted_spellings_are_read(tmp_path):
    write_sequence(tmp_path / "a", {"Tissue-Type": "phantom", "Scenario": "out_of_plane"})
    write_sequence(tmp_path / "b", {"medium": "tissue", "case": "in_plane_static", "tissue": "ignored"})
    grouping = resolve_groups(load_dataset(tmp_path))
    assert grouping.of("a") == ("phantom", "out_of_plane")
    assert grouping.of("b") == ("tissue", "in_plane_static")     # the canonical key wins
    note = grouping.note()
    assert note.count("\n") == 0
    assert "read from 'Tissue-Type' (1 sequence)" in note and "read from 'Scenario'" in note
    assert "ungrouped" not in note


def test_missing_and_unusable_keys_are_reported_once(tmp_path):
    write_sequence(tmp_path / "a", {"organ": "liver", "mm_per_px": [0.2, 0.2]})
    write_sequence(tmp_path / "b", {"medium": {"name": "phantom"}, "case": "in_plane_moving"})
    write_sequence(tmp_path / "c")                                       # no meta.json at all
    grouping = resolve_groups(load_dataset(tmp_path))
    assert grouping.of("a") == ("all", "all") and grouping.of("b") == ("all", "in_plane_moving")
    note = grouping.note()
    assert "medium 3 of 3 sequences ungrouped" in note
    assert "'medium' is a dict, not a name" in note
    assert "found: organ" in note and "mm_per_px" not in note.split("found:")[1].split(")")[0]
    assert "1 without meta.json" in note
    assert "case 2 of 3 sequences ungrouped" in note
    medium = grouping.to_json()["medium"]
    assert medium["ungrouped_sequences"] == ["a", "b", "c"] and medium["without_meta_json"] == 1


def test_clean_metadata_says_nothing(tmp_path):
    write_sequence(tmp_path / "a", {"medium": "phantom", "case": "out_of_plane"})
    assert resolve_groups([load_sequence(tmp_path / "a")]).note() is None


def test_eval_prints_the_grouping_line_once_and_records_it(tmp_path, capsys):
    write_sequence(tmp_path / "data" / "a", {"Medium": "phantom"})
    write_sequence(tmp_path / "data" / "b", {"material": "tissue"})
    assert main(["eval", "--data", str(tmp_path / "data"), "--tracker", "ncc", "--out", str(tmp_path / "out"),
                 "--json"]) == 0
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if "grouping:" in line]
    assert len(lines) == 1 and "case 2 of 2 sequences ungrouped" in lines[0]
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert metrics["info"]["grouping"]["note"] in lines[0]
    assert metrics["info"]["grouping"]["medium"]["keys_used"] == {"Medium": 1, "material": 1}
    ncc = metrics["trackers"]["ncc"]
    assert set(ncc["per_medium"]) == {"phantom", "tissue"}
    assert set(ncc["per_category"]) == {"phantom/all", "tissue/all"}


def test_reacquisition_mask_takes_the_visible_frames_after_each_invisible_stretch():
    import numpy as np

    from needle.perception.evaluation.runner import reacquisition_mask

    absent = np.zeros(100, dtype=bool)
    absent[10:20] = True          # a stretch ending at frame 20
    absent[40:45] = True          # another, with a third starting 10 frames after it ends
    absent[55:60] = True
    mask = reacquisition_mask(absent, frames=30)
    assert not mask[:20].any() and mask[20:40].all()
    assert not mask[40:45].any() and mask[45:55].all() and not mask[55:60].any() and mask[60:90].all()
    assert not mask[90:].any()
    assert not reacquisition_mask(np.zeros(10, dtype=bool)).any()
    assert not reacquisition_mask(np.ones(10, dtype=bool)).any()   # never visible again
