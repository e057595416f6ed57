"""`needle eval`'s per-frame prediction files, re-scored by an independent scorer.

The scorer below is written from the metric's definition (success AUC = mean over the 21 IoU
thresholds 0, 0.05, ..., 1 of the fraction of frames with IoU > threshold; the initialisation frame is
not scored; a group's AUC is the mean over its sequences) and reads only the text files: it imports
nothing from the project's metrics, so a mistake in either shows up as a mismatch.
"""
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from needle.cli import main


def write_uneven_dataset(root: Path) -> None:
    """Two sequences of different lengths: in one the texture and the box move together (easy), in the
    other the box drifts over a still image (the tracker stays, the overlap decays), so the mean over
    sequences and the pool over frames differ."""
    texture = cv2.GaussianBlur(np.random.default_rng(5).integers(0, 255, (100, 160), dtype=np.uint8), (3, 3), 0)
    for name, frames, image_moves in (("moving", 24, True), ("drifting", 9, False)):
        folder = root / name
        folder.mkdir(parents=True)
        lines = []
        for i in range(frames):
            shift = 1.5 * i
            image = cv2.warpAffine(texture, np.float32([[1, 0, shift if image_moves else 0], [0, 1, 0]]), (160, 100),
                                   borderMode=cv2.BORDER_REFLECT)
            cv2.imwrite(str(folder / f"{i + 1:08d}.png"), image)
            lines.append(f"{60 + shift},{40},{12},{12}")
        (folder / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    (root / "list.txt").write_text("moving\ndrifting\n")


def read_boxes(path: Path) -> list[tuple[float, float, float, float]]:
    rows = []
    for line in path.read_text().splitlines():
        if line.strip():
            x, y, w, h = (float(v) for v in line.replace("\t", ",").replace(" ", ",").split(",") if v)
            rows.append((x, y, w, h))
    return rows


def overlap(a, b) -> float:
    ax, ay, aw, ah = a
    bx, by, bw, bh = b
    iw = max(0.0, min(ax + aw, bx + bw) - max(ax, bx))
    ih = max(0.0, min(ay + ah, by + bh) - max(ay, by))
    union = aw * ah + bw * bh - iw * ih
    return iw * ih / union if union > 0 else 0.0


def success_auc(ious: list[float]) -> float:
    thresholds = [k / 20 for k in range(21)]
    return sum(sum(1 for v in ious if v > t) / len(ious) for t in thresholds) / len(thresholds)


def rescore(data: Path, results: Path) -> tuple[dict[str, float], float, float]:
    """Per-sequence AUC, their mean over sequences, and the AUC pooled over all scored frames."""
    per_sequence, pooled = {}, []
    for folder in sorted(p for p in results.iterdir() if p.is_dir()):
        name = folder.name
        predicted = read_boxes(folder / f"{name}_001.txt")
        truth = read_boxes(data / name / "groundtruth.txt")
        assert len(predicted) == len(truth), name
        assert predicted[0] == truth[0], "line 1 must be the initialisation box"
        ious = [overlap(p, g) for p, g in zip(predicted[1:], truth[1:])]
        per_sequence[name] = success_auc(ious)
        pooled += ious
    return per_sequence, sum(per_sequence.values()) / len(per_sequence), success_auc(pooled)


def test_rescored_mean_and_pool_differ_and_match(tmp_path):
    write_uneven_dataset(tmp_path / "data")
    out = tmp_path / "eval"
    assert main(["eval", "--data", str(tmp_path / "data"), "--tracker", "ncc", "--out", str(out), "--json"]) == 0
    ncc = json.loads((out / "metrics.json").read_text())["trackers"]["ncc"]
    per_sequence, mean_auc, pooled_auc = rescore(tmp_path / "data", out / "results" / "GOT-10k" / "ncc")
    assert per_sequence["drifting"] < per_sequence["moving"] - 0.2
    assert abs(mean_auc - pooled_auc) > 0.05
    assert ncc["overall"]["auc"] == pytest.approx(mean_auc, abs=1e-12)
    assert ncc["overall_pooled"]["auc"] == pytest.approx(pooled_auc, abs=1e-12)
    assert ncc["overall"]["frames"] == ncc["overall_pooled"]["frames"] == 23 + 8


def test_prediction_files_rescore_to_metrics_json(quick_dataset, tmp_path):
    out = tmp_path / "eval"
    assert main(["eval", "--data", str(quick_dataset), "--tracker", "ncc", "--split", "train",
                 "--out", str(out), "--json"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    ncc = metrics["trackers"]["ncc"]
    results = out / metrics["info"]["predictions"] / "ncc"
    per_sequence, mean_auc, pooled_auc = rescore(quick_dataset, results)
    assert set(per_sequence) == set(ncc["per_sequence"]) and len(per_sequence) == 4
    for name, auc in per_sequence.items():
        assert ncc["per_sequence"][name]["auc"] == pytest.approx(auc, abs=1e-12), name
    assert ncc["overall"]["auc"] == pytest.approx(mean_auc, abs=1e-12)
    assert ncc["overall_pooled"]["auc"] == pytest.approx(pooled_auc, abs=1e-12)
    assert ncc["overall"]["aggregation"]["auc"] == "mean over sequences"
    assert ncc["overall_pooled"]["aggregation"]["auc"] == "pooled over frames"
    assert 0.2 < mean_auc < 20 / 21          # a real, imperfect track: the check is not vacuous

    for name in per_sequence:
        folder = results / name
        frames = len((quick_dataset / name / "groundtruth.txt").read_text().splitlines())
        confidence = (folder / f"{name}_001_confidence.value").read_text().split("\n")
        assert confidence[0] == "" and len(confidence) == frames + 1   # empty init line, final newline
        assert all(0.0 <= float(v) <= 1.0 for v in confidence[1:-1])
        assert len((folder / f"{name}_time.txt").read_text().splitlines()) == frames
        # the GOT-10k toolkit reads every `<sequence>_[0-9]*.txt` of the folder as a box file
        assert [p.name for p in folder.glob(f"{name}_[0-9]*.txt")] == [f"{name}_001.txt"]
        status = (folder / f"{name}_001_status.value").read_text().splitlines()
        assert status[0] == "init" and len(status) == frames
    assert not list(out.rglob("*.tmp")), "temporary files must be renamed into place"


def test_atomic_writes_give_the_usual_file_mode(tmp_path):
    import os

    from needle.perception.evaluation.predictions import write_text_atomic

    mask = os.umask(0o022)
    try:
        write_text_atomic(tmp_path / "tables.txt", "x")
    finally:
        os.umask(mask)
    assert (tmp_path / "tables.txt").stat().st_mode & 0o777 == 0o644   # not mkstemp's 0600
