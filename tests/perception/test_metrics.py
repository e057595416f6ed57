"""Metric functions against hand-computed cases (pysot conventions, docs/ARCHITECTURE.md, "Formats")."""
import numpy as np
import pytest

from needle.perception.evaluation.metrics import iou, mean_scores, score


def boxes_at(centres, w=10.0, h=8.0):
    centres = np.asarray(centres, dtype=float)
    return np.column_stack([centres[:, 0] - w / 2, centres[:, 1] - h / 2, np.full(len(centres), w), np.full(len(centres), h)])


def test_perfect_track_scores_twenty_of_twenty_one():
    gt = boxes_at(np.random.default_rng(0).uniform(50, 400, (30, 2)))
    s = score(gt, gt, mm_per_px=(0.3, 0.3))
    assert s.auc == pytest.approx(20 / 21)
    assert s.precision == 1.0 and s.norm_precision == 1.0
    assert s.tip_error_mm_mean == 0.0 and s.tip_error_mm_sd == 0.0


def test_iou_by_hand():
    a = np.array([[0, 0, 10, 10]], dtype=float)
    b = np.array([[5, 0, 10, 10]], dtype=float)   # overlap 50, union 150
    assert iou(a, b)[0] == pytest.approx(1 / 3)
    assert iou(a, np.array([[20, 20, 5, 5]], dtype=float))[0] == 0.0
    assert iou(np.array([[np.nan, 0, 10, 10]]), a)[0] == 0.0


def test_known_offsets_give_known_precision():
    gt = boxes_at([[100, 100]] * 4, w=40, h=40)
    # centre offsets 0, 10, 20 (on the threshold: counts, <=) and 30 px
    pred = boxes_at([[100, 100], [110, 100], [100, 120], [130, 100]], w=40, h=40)
    s = score(pred, gt, mm_per_px=(0.5, 0.25))
    assert s.precision == pytest.approx(3 / 4)
    # normalised by (40, 40): 0, 0.25, 0.5, 0.75 -> only the first is <= 0.20
    assert s.norm_precision == pytest.approx(1 / 4)
    # mm: 0, 10*0.5 = 5, 20*0.25 = 5, 30*0.5 = 15
    assert s.tip_error_mm_mean == pytest.approx(25 / 4)
    assert s.tip_error_mm_sd == pytest.approx(np.std([0, 5, 5, 15]))
    # IoU of a 10 px shift of a 40x40 box: 30*40 / (2*1600 - 1200) = 0.6 -> above thresholds 0..0.55 (12 of 21)
    single = score(pred[1:2], gt[1:2])
    assert single.auc == pytest.approx(12 / 21)


def test_mask_selects_frames_and_empty_is_nan():
    gt = boxes_at([[50, 50], [60, 60]])
    pred = boxes_at([[50, 50], [200, 200]])
    assert score(pred, gt, mask=[True, False]).precision == 1.0
    assert score(pred, gt, mask=[False, True]).precision == 0.0
    empty = score(pred, gt, mask=[False, False])
    assert empty.frames == 0 and np.isnan(empty.auc) and empty.tip_error_mm_mean is None


def test_groups_average_per_sequence_and_pool_mm():
    gt = boxes_at([[50, 50]] * 3)
    good = score(gt, gt, mm_per_px=(1, 1))
    bad = score(boxes_at([[100, 50]]), gt[:1], mm_per_px=(1, 1))
    group = mean_scores([good, bad, score(gt[:0], gt[:0])])
    assert group.precision == pytest.approx(0.5)          # per-sequence mean, empty one skipped
    assert group.tip_error_mm_mean == pytest.approx(50 / 4)  # pooled over the 4 frames
    assert group.frames == 4


def test_frame_weighted_groups():
    gt = boxes_at([[50, 50]] * 3)
    good = score(gt, gt)
    bad = score(boxes_at([[100, 50]]), gt[:1])
    assert mean_scores([good, bad], by_frames=True).precision == pytest.approx(3 / 4)
