"""Confidence calibration: from the model's raw score-map peak to the probability that the tracker is
right, plus the figures that say how well that holds (expected calibration error, reliability data).

"Right" (`correct_frames`): the tip, the box centre, within `correct_within_mm` (1 mm) of the
ground truth; 4 px where a sequence has no pixel spacing. 1 mm is about 3 px at the simulator's
0.3 mm/px, a fifth of the 20 px tip box: a box that far off is still on the tip, one farther is on the
shaft or on speckle.

Two fits, both monotone in the raw score (so a threshold on the calibrated value is a threshold on the
raw one, and ranking is unchanged):
- "isotonic": pool-adjacent-violators on (raw, correct); stored as knots, applied by linear
  interpolation between them (flat beyond the ends);
- "platt": p = sigmoid(a * logit(raw) + b); temperature scaling is its special case b = 0, a = 1 / T.
"identity" is what a checkpoint without calibration gets: calibrated = raw.

A Calibration is plain JSON (`to_json` / `from_json`), stored in the checkpoint's meta, so a
checkpoint stays loadable without executing pickled code.
"""
from __future__ import annotations

import math
from typing import Literal, Optional, Sequence

import numpy as np
from pydantic import Field, model_validator

from needle.config import StrictModel, validate
from needle.errors import DataError

CORRECT_WITHIN_MM = 1.0
CORRECT_WITHIN_PX_WITHOUT_SPACING = 4.0
ECE_BINS = 10
_EPS = 1e-6


class Calibration(StrictModel):
    method: Literal["identity", "isotonic", "platt"] = "identity"
    knots_raw: tuple[float, ...] = ()            # isotonic: increasing raw scores
    knots_probability: tuple[float, ...] = ()    # isotonic: non-decreasing calibrated values there
    platt_a: float = 1.0
    platt_b: float = 0.0
    correct_within_mm: float = Field(CORRECT_WITHIN_MM, gt=0)
    # Provenance: what it was fitted on and how well it did there (free-form, for the model card).
    fitted_on: Optional[dict] = None

    @model_validator(mode="after")
    def _check(self):
        if self.method == "isotonic":
            x, y = np.asarray(self.knots_raw), np.asarray(self.knots_probability)
            if len(x) < 1 or len(x) != len(y):
                raise ValueError("isotonic calibration needs equally many (>= 1) raw and probability knots")
            if np.any(np.diff(x) <= 0) or np.any(np.diff(y) < 0) or y.min() < 0 or y.max() > 1:
                raise ValueError("isotonic knots must be increasing in raw and non-decreasing in [0, 1]")
        if self.method == "platt" and not (self.platt_a > 0 and math.isfinite(self.platt_b)):
            raise ValueError("platt calibration needs a > 0 (monotone) and a finite b")
        return self

    @property
    def is_identity(self) -> bool:
        return self.method == "identity"

    def apply(self, raw):
        """Calibrated confidence for raw score(s) in [0, 1]; a float for a float, an array for an array."""
        values = np.clip(np.asarray(raw, dtype=np.float64), 0.0, 1.0)
        if self.method == "isotonic":
            out = np.interp(values, self.knots_raw, self.knots_probability)
        elif self.method == "platt":
            clipped = np.clip(values, _EPS, 1 - _EPS)
            out = 1.0 / (1.0 + np.exp(-(self.platt_a * np.log(clipped / (1 - clipped)) + self.platt_b)))
        else:
            out = values
        return float(out) if np.ndim(out) == 0 else out

    def to_json(self) -> dict:
        return self.model_dump(mode="json")

    @classmethod
    def from_json(cls, data, source: str = "calibration") -> "Calibration":
        return validate(cls, data, source=source)


IDENTITY = Calibration()


def correct_frames(pred_boxes, gt_boxes, mm_per_px: Sequence[float] | None,
                   within_mm: float = CORRECT_WITHIN_MM) -> np.ndarray:
    """Per frame: is the predicted tip (box centre) within `within_mm` of the ground truth?"""
    pred, gt = np.asarray(pred_boxes, float).reshape(-1, 4), np.asarray(gt_boxes, float).reshape(-1, 4)
    delta = (pred[:, :2] + pred[:, 2:] / 2) - (gt[:, :2] + gt[:, 2:] / 2)
    if mm_per_px is None:
        return np.hypot(delta[:, 0], delta[:, 1]) <= CORRECT_WITHIN_PX_WITHOUT_SPACING
    error_mm = np.hypot(delta[:, 0] * mm_per_px[0], delta[:, 1] * mm_per_px[1])
    return np.isfinite(error_mm) & (error_mm <= within_mm)


def _as_pairs(confidence, correct) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(confidence, dtype=np.float64).ravel()
    y = np.asarray(correct, dtype=np.float64).ravel()
    if p.shape != y.shape:
        raise ValueError(f"{p.size} confidences for {y.size} correctness flags")
    keep = np.isfinite(p)
    return np.clip(p[keep], 0.0, 1.0), y[keep]


def reliability_table(confidence, correct, bins: int = ECE_BINS) -> list[dict]:
    """Equal-width confidence bins: [lo, hi), the last one closed; per bin the frame count, the mean
    confidence and the fraction correct (NaN for an empty bin). The data of a reliability diagram."""
    p, y = _as_pairs(confidence, correct)
    edges = np.linspace(0.0, 1.0, bins + 1)
    which = np.clip(np.searchsorted(edges, p, side="right") - 1, 0, bins - 1)
    table = []
    for b in range(bins):
        members = which == b
        count = int(members.sum())
        table.append({"lo": float(edges[b]), "hi": float(edges[b + 1]), "count": count,
                      "mean_confidence": float(p[members].mean()) if count else math.nan,
                      "accuracy": float(y[members].mean()) if count else math.nan})
    return table


def expected_calibration_error(confidence, correct, bins: int = ECE_BINS) -> float:
    """ECE = sum over bins of (frames in bin / frames) * |accuracy - mean confidence|, equal-width bins."""
    return expected_calibration_error_from_table(reliability_table(confidence, correct, bins))


def fit_isotonic(raw, correct, fitted_on: dict | None = None, max_knots: int = 64) -> Calibration:
    """Pool-adjacent-violators: the non-decreasing step function of raw closest (least squares) to the
    correctness flags. Knots sit at each block's mean raw score; at most `max_knots` (blocks are merged by
    quantile first, so the stored calibration stays small)."""
    p, y = _as_pairs(raw, correct)
    if p.size < 2:
        raise DataError(f"calibration: {p.size} frames to fit on; need at least 2")
    order = np.argsort(p, kind="stable")
    p, y = p[order], y[order]
    # blocks: [sum_y, count, sum_p]
    blocks: list[list[float]] = []
    for pi, yi in zip(p, y):
        blocks.append([yi, 1.0, pi])
        while len(blocks) > 1 and blocks[-2][0] / blocks[-2][1] >= blocks[-1][0] / blocks[-1][1]:
            s, c, q = blocks.pop()
            blocks[-1][0] += s
            blocks[-1][1] += c
            blocks[-1][2] += q
    knots_x = np.array([b[2] / b[1] for b in blocks])
    knots_y = np.array([b[0] / b[1] for b in blocks])
    counts = np.array([b[1] for b in blocks])
    if len(knots_x) > max_knots:   # merge neighbouring blocks into count-weighted groups (keeps monotony)
        groups = np.minimum((np.cumsum(counts) - counts / 2) / counts.sum() * max_knots, max_knots - 1).astype(int)
        knots_x = np.array([np.average(knots_x[groups == g], weights=counts[groups == g]) for g in np.unique(groups)])
        knots_y = np.array([np.average(knots_y[groups == g], weights=counts[groups == g]) for g in np.unique(groups)])
    # strictly increasing x for interpolation (ties after merging are collapsed)
    keep = np.concatenate([[True], np.diff(knots_x) > 1e-12])
    knots_x, knots_y = knots_x[keep], np.maximum.accumulate(knots_y[keep])
    return Calibration(method="isotonic", knots_raw=tuple(map(float, knots_x)),
                       knots_probability=tuple(map(float, np.clip(knots_y, 0, 1))), fitted_on=fitted_on)


def fit_platt(raw, correct, fitted_on: dict | None = None, iterations: int = 100) -> Calibration:
    """Logistic regression of correctness on logit(raw) (Newton's method with a small ridge so that a
    perfectly separable set stays finite); the slope is kept positive so the map stays monotone."""
    p, y = _as_pairs(raw, correct)
    if p.size < 2:
        raise DataError(f"calibration: {p.size} frames to fit on; need at least 2")
    clipped = np.clip(p, _EPS, 1 - _EPS)
    x = np.log(clipped / (1 - clipped))
    design = np.stack([x, np.ones_like(x)], axis=1)
    weights = np.array([1.0, 0.0])
    ridge = 1e-3 * np.eye(2)
    for _ in range(iterations):
        q = 1.0 / (1.0 + np.exp(-(design @ weights)))
        gradient = design.T @ (q - y) + ridge @ weights
        hessian = (design * (q * (1 - q))[:, None]).T @ design + ridge
        step = np.linalg.solve(hessian, gradient)
        weights = weights - step
        if np.abs(step).max() < 1e-9:
            break
    a = float(max(weights[0], 1e-3))
    return Calibration(method="platt", platt_a=a, platt_b=float(weights[1]), fitted_on=fitted_on)


FITS = {"isotonic": fit_isotonic, "platt": fit_platt}


def plot_reliability(tables: dict[str, list[dict]], path, title: str = "Reliability") -> None:
    """Reliability diagram: accuracy against mean confidence per bin, one line per table, the diagonal
    for reference, and the frame count per bin underneath."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, (top, bottom) = plt.subplots(2, 1, figsize=(4.8, 5.6), dpi=110, sharex=True,
                                         gridspec_kw={"height_ratios": [3, 1]})
    top.plot([0, 1], [0, 1], color="0.6", linestyle="--", linewidth=1, label="perfectly calibrated")
    width = 1.0 / max(len(next(iter(tables.values()))), 1)
    for k, (label, table) in enumerate(tables.items()):
        filled = [row for row in table if row["count"]]
        ece = expected_calibration_error_from_table(table)
        top.plot([r["mean_confidence"] for r in filled], [r["accuracy"] for r in filled], marker="o",
                 label=f"{label} (ECE {ece:.3f})")
        offset = (k + 0.5) / len(tables) - 0.5
        bottom.bar([(r["lo"] + r["hi"]) / 2 + offset * width for r in table], [r["count"] for r in table],
                   width=width / len(tables), label=label)
    top.set(ylabel="fraction correct", xlim=(0, 1), ylim=(0, 1), title=title)
    top.legend(fontsize=7, loc="upper left")
    bottom.set(xlabel="confidence", ylabel="frames")
    bottom.set_yscale("symlog")
    for axes in (top, bottom):
        axes.grid(alpha=0.3)
    figure.tight_layout()
    figure.savefig(path)
    plt.close(figure)


def expected_calibration_error_from_table(table: list[dict]) -> float:
    total = sum(row["count"] for row in table)
    if total == 0:
        return math.nan
    return float(sum(row["count"] / total * abs(row["accuracy"] - row["mean_confidence"])
                     for row in table if row["count"]))
