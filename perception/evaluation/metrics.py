"""Tracking metrics as in the pysot toolkit (docs/ARCHITECTURE.md, "Formats").

- success AUC: mean over the 21 IoU thresholds 0, 0.05, ..., 1 of the fraction of frames with
  IoU > threshold (strict, so a perfect track scores 20/21, as in pysot);
- precision P: fraction of frames with centre error <= 20 px;
- normalised precision P_norm: fraction of frames whose centre error, after dividing both centres by
  the ground-truth (w, h), is <= 0.20;
- tip error in mm (mean, SD): the centre error scaled by the sequence's mm_per_px.
Values are fractions (0..1); tables print percent. The caller drops the initialisation frame.
Groups of sequences: AUC, P and P_norm are averaged per sequence, as pysot does (every video weighs
the same), or pooled over frames on request; the tip error's mean and SD always pool all frames, as the
paper's Table II does. Every Scores says which (`aggregation`, also in its summary).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np

IOU_THRESHOLDS = np.linspace(0.0, 1.0, 21)
PRECISION_THRESHOLDS_PX = np.arange(0, 51, dtype=float)       # pysot: 0..50 px, P read at 20
NORM_PRECISION_THRESHOLDS = np.arange(0, 51, dtype=float) / 100  # 0..0.5, P_norm read at 0.20
PRECISION_AT_PX = 20.0
NORM_PRECISION_AT = 0.20
FRAMES, SEQUENCES = "frames", "sequences"
POOLED, SEQUENCE_MEAN = "pooled over frames", "mean over sequences"


def _as_boxes(boxes) -> np.ndarray:
    array = np.asarray(boxes, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != 4:
        raise ValueError(f"boxes must be (N, 4) x, y, w, h; got shape {array.shape}")
    return array


def iou(predicted, truth) -> np.ndarray:
    """Per-frame intersection over union of (x, y, w, h) boxes; 0 for non-finite predictions."""
    p, g = _as_boxes(predicted), _as_boxes(truth)
    left = np.maximum(p[:, 0], g[:, 0])
    top = np.maximum(p[:, 1], g[:, 1])
    right = np.minimum(p[:, 0] + p[:, 2], g[:, 0] + g[:, 2])
    bottom = np.minimum(p[:, 1] + p[:, 3], g[:, 1] + g[:, 3])
    intersection = np.clip(right - left, 0, None) * np.clip(bottom - top, 0, None)
    union = p[:, 2] * p[:, 3] + g[:, 2] * g[:, 3] - intersection
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.where(union > 0, intersection / union, 0.0)
    return np.nan_to_num(np.clip(ratio, 0.0, 1.0), nan=0.0)


def centres(boxes) -> np.ndarray:
    b = _as_boxes(boxes)
    return b[:, :2] + b[:, 2:] / 2.0


def centre_error_px(predicted, truth) -> np.ndarray:
    """Euclidean distance between box centres (px); inf for non-finite predictions."""
    error = np.linalg.norm(centres(predicted) - centres(truth), axis=1)
    return np.where(np.isfinite(error), error, np.inf)


def normalised_centre_error(predicted, truth) -> np.ndarray:
    """Centre distance after dividing both centres by the ground-truth (w, h)."""
    g = _as_boxes(truth)
    error = np.linalg.norm((centres(predicted) - centres(truth)) / g[:, 2:], axis=1)
    return np.where(np.isfinite(error), error, np.inf)


def tip_error_mm(predicted, truth, mm_per_px) -> np.ndarray:
    """Physical tip error (mm): lateral and axial pixel offsets scaled by (sx, sy)."""
    offset = (centres(predicted) - centres(truth)) * np.asarray(mm_per_px, dtype=float)
    error = np.linalg.norm(offset, axis=1)
    return np.where(np.isfinite(error), error, np.inf)


@dataclass(frozen=True)
class Scores:
    """Metrics of one set of frames (fractions, mm); curves are for plots."""

    frames: int
    auc: float
    precision: float
    norm_precision: float
    tip_error_mm_mean: float | None
    tip_error_mm_sd: float | None
    success_curve: tuple[float, ...]
    precision_curve: tuple[float, ...]
    norm_precision_curve: tuple[float, ...]
    tip_errors_mm: np.ndarray | None = None   # per frame, for pooling across sequences
    # How AUC, P and P_norm were aggregated: FRAMES (pooled over all scored frames) or SEQUENCES (mean
    # of the per-sequence values, every sequence weighing the same). The tip error always pools frames.
    aggregation: str = "frames"
    sequences: int = 1

    def summary(self) -> dict:
        """The headline numbers, without curves (for tables and metrics.json), with how each was aggregated."""
        data = asdict(self)
        for key in ("success_curve", "precision_curve", "norm_precision_curve", "tip_errors_mm"):
            data.pop(key)
        rates = POOLED if self.aggregation == FRAMES else SEQUENCE_MEAN
        data["aggregation"] = {"auc": rates, "precision": rates, "norm_precision": rates, "tip_error_mm": POOLED}
        return data


def score(predicted, truth, mm_per_px=None, mask=None) -> Scores:
    """Score predicted boxes against ground truth on the frames selected by `mask` (default: all)."""
    p, g = _as_boxes(predicted), _as_boxes(truth)
    if len(p) != len(g):
        raise ValueError(f"{len(p)} predicted boxes for {len(g)} ground-truth boxes")
    if mask is not None:
        keep = np.asarray(mask, dtype=bool)
        p, g = p[keep], g[keep]
    n = len(g)
    if n == 0:
        nan_curve = tuple([float("nan")] * 21)
        return Scores(0, float("nan"), float("nan"), float("nan"), None, None, nan_curve,
                      tuple([float("nan")] * 51), tuple([float("nan")] * 51))
    overlaps = iou(p, g)
    success = np.array([(overlaps > t).mean() for t in IOU_THRESHOLDS])
    error = centre_error_px(p, g)
    precision = np.array([(error <= t).mean() for t in PRECISION_THRESHOLDS_PX])
    norm_error = normalised_centre_error(p, g)
    norm_precision = np.array([(norm_error <= t).mean() for t in NORM_PRECISION_THRESHOLDS])
    mm = None if mm_per_px is None else tip_error_mm(p, g, mm_per_px)
    mm_mean, mm_sd = _mean_sd(mm)
    return Scores(
        frames=n,
        auc=float(success.mean()),
        precision=float((error <= PRECISION_AT_PX).mean()),
        norm_precision=float((norm_error <= NORM_PRECISION_AT).mean()),
        tip_error_mm_mean=mm_mean,
        tip_error_mm_sd=mm_sd,
        success_curve=tuple(success.tolist()),
        precision_curve=tuple(precision.tolist()),
        norm_precision_curve=tuple(norm_precision.tolist()),
        tip_errors_mm=mm,
    )


def _mean_sd(errors) -> tuple[float | None, float | None]:
    if errors is None or len(errors) == 0:
        return None, None
    return float(np.mean(errors)), float(np.std(errors))


def mean_scores(per_sequence: list[Scores], by_frames: bool = False) -> Scores:
    """Aggregate per-sequence scores: pysot-style mean over sequences (every video weighs the same),
    or, with `by_frames`, weighted by frame count, which is exactly the rate pooled over all frames
    (for subsets that few sequences contain, and to show beside the mean). The tip error always pools
    all frames. Empty sequences are skipped."""
    scored = [s for s in per_sequence if s.frames > 0]
    if not scored:
        return replace(score(np.zeros((0, 4)), np.zeros((0, 4))), aggregation=FRAMES if by_frames else SEQUENCES,
                       sequences=0)
    weights = np.array([s.frames if by_frames else 1 for s in scored], dtype=float)
    weights /= weights.sum()

    def mean(values):
        return weights @ np.asarray(values, dtype=float)

    with_mm = [s.tip_errors_mm for s in scored if s.tip_errors_mm is not None]
    pooled_mm = np.concatenate(with_mm) if with_mm else None
    mm_mean, mm_sd = _mean_sd(pooled_mm)
    return Scores(
        frames=sum(s.frames for s in scored),
        auc=float(mean([s.auc for s in scored])),
        precision=float(mean([s.precision for s in scored])),
        norm_precision=float(mean([s.norm_precision for s in scored])),
        tip_error_mm_mean=mm_mean,
        tip_error_mm_sd=mm_sd,
        success_curve=tuple(mean([s.success_curve for s in scored]).tolist()),
        precision_curve=tuple(mean([s.precision_curve for s in scored]).tolist()),
        norm_precision_curve=tuple(mean([s.norm_precision_curve for s in scored]).tolist()),
        tip_errors_mm=pooled_mm,
        aggregation=FRAMES if by_frames else SEQUENCES,
        sequences=len(scored),
    )
