"""GOT-10k reader/writer: round trip, folders written by others, and bad folders."""
import json

import cv2
import numpy as np
import pytest

from needle.errors import DataError
from needle.perception.datasets.got10k import SequenceWriter, load_dataset, load_sequence, write_lists


def image(seed, shape=(48, 64)):
    return np.random.default_rng(seed).integers(0, 255, shape, dtype=np.uint8)


def foreign_sequence(folder, n=5, sep=",", shape=(48, 64), with_absence=False):
    """A sequence folder as another tool would write it: only frames and groundtruth.txt."""
    folder.mkdir(parents=True)
    for i in range(n):
        cv2.imwrite(str(folder / f"{i + 1:08d}.png"), image(i, shape))
    (folder / "groundtruth.txt").write_text("".join(f"{10 + i}{sep}{20.5}{sep}{8}{sep}{6}\n" for i in range(n)))
    if with_absence:
        (folder / "absence.label").write_text("".join(f"{int(i == 2)}\n" for i in range(n)))
    return folder


def test_round_trip_is_bit_identical(tmp_path):
    rng = np.random.default_rng(1)
    boxes = rng.uniform(0, 400, (7, 4))
    absent = rng.random(7) > 0.5
    meta = {"mm_per_px": [0.3037, 0.3049], "fps": 30, "case": "out_of_plane", "angle_deg": 30}
    with SequenceWriter(tmp_path / "seq", meta=meta, image_format="png") as writer:
        for i in range(7):
            writer.add(boxes[i], absent[i], image(i))
    seq = load_sequence(tmp_path / "seq")
    assert len(seq) == 7
    np.testing.assert_array_equal(seq.boxes, boxes)
    np.testing.assert_array_equal(seq.absent, absent)
    assert seq.mm_per_px == (0.3037, 0.3049) and seq.fps == 30.0
    assert seq.categories == {"case": "out_of_plane", "angle_deg": 30}
    np.testing.assert_array_equal(seq.load_image(3), image(3))


def test_jpeg_frames_keep_size(tmp_path):
    with SequenceWriter(tmp_path / "seq") as writer:
        writer.add((1, 2, 3, 4), False, image(0))
    seq = load_sequence(tmp_path / "seq")
    assert seq.frame_paths[0].name == "00000001.jpg" and seq.load_image(0).shape == (48, 64)


def test_sparse_export_keeps_full_rate_trajectory(tmp_path):
    boxes = np.column_stack([np.arange(10.0), np.zeros(10), np.full(10, 4.0), np.full(10, 4.0)])
    with SequenceWriter(tmp_path / "seq", meta={"fps": 30}, frame_step=3, image_format="png") as writer:
        for i in range(10):
            writer.add(boxes[i], i == 4, image(i) if i % 3 == 0 else None)
    seq = load_sequence(tmp_path / "seq")
    assert len(seq) == 4 and seq.frame_step == 3
    np.testing.assert_array_equal(seq.raw_index, [0, 3, 6, 9])
    np.testing.assert_array_equal(seq.raw_boxes, boxes)
    np.testing.assert_array_equal(seq.boxes, boxes[[0, 3, 6, 9]])
    assert seq.raw_absent[4] and not seq.absent.any()
    np.testing.assert_array_equal(seq.load_image(2), image(6))


@pytest.mark.parametrize("sep", [",", "\t", " "])
def test_reads_folders_written_by_others(tmp_path, sep):
    seq = load_sequence(foreign_sequence(tmp_path / "other", sep=sep))
    assert len(seq) == 5 and not seq.absent.any() and seq.meta == {} and seq.mm_per_px is None
    np.testing.assert_array_equal(seq.boxes[:, 0], [10, 11, 12, 13, 14])
    np.testing.assert_array_equal(seq.raw_boxes, seq.boxes)
    np.testing.assert_allclose(seq.centres[0], [14.0, 23.5])


def test_dataset_root_with_and_without_lists(tmp_path):
    for name in ("b", "a", "c"):
        foreign_sequence(tmp_path / name, with_absence=True)
    assert [s.name for s in load_dataset(tmp_path)] == ["a", "b", "c"]
    write_lists(tmp_path, {"train": ["c", "a"], "test": ["b"]})
    assert [s.name for s in load_dataset(tmp_path, "train")] == ["c", "a"]
    assert [s.name for s in load_dataset(tmp_path)] == ["c", "a", "b"]
    assert load_dataset(tmp_path / "b")[0].absent.tolist() == [False, False, True, False, False]
    with pytest.raises(DataError, match="val.txt"):
        load_dataset(tmp_path, "val")


def test_bad_folders_are_named(tmp_path):
    short = foreign_sequence(tmp_path / "short")
    (short / "groundtruth.txt").write_text("1,2,3,4\n")
    with pytest.raises(DataError, match="1 lines for 5 frames"):
        load_sequence(short)
    text = foreign_sequence(tmp_path / "text")
    (text / "groundtruth.txt").write_text("1,2,3,4\n" * 2 + "a,b,c,d\n" + "1,2,3,4\n" * 2)
    with pytest.raises(DataError, match="line 3: not numeric"):
        load_sequence(text)
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match="no groundtruth.txt"):
        load_sequence(tmp_path / "empty")
    (tmp_path / "noframes").mkdir()
    (tmp_path / "noframes" / "groundtruth.txt").write_text("")
    with pytest.raises(DataError, match="no frames"):
        load_sequence(tmp_path / "noframes")
    mixed = foreign_sequence(tmp_path / "mixed")
    cv2.imwrite(str(mixed / "00000004.png"), image(9, (40, 64)))
    seq = load_sequence(mixed)
    with pytest.raises(DataError, match="first frame is 64x48"):
        seq.load_image(3)
    bad_meta = foreign_sequence(tmp_path / "badmeta")
    (bad_meta / "meta.json").write_text(json.dumps({"mm_per_px": [0.3]}))
    with pytest.raises(DataError, match="mm_per_px"):
        load_sequence(bad_meta)
    with pytest.raises(DataError, match="no such folder"):
        load_dataset(tmp_path / "absent")


def test_writer_refuses_to_overwrite(tmp_path):
    foreign_sequence(tmp_path / "taken")
    with pytest.raises(DataError, match="not empty"):
        SequenceWriter(tmp_path / "taken")
    assert len(load_sequence(tmp_path / "taken")) == 5
