"""Training loss for the centre-style head (perception/model/prediction_head.py).

Chosen loss (the paper does not state one; this is OSTrack's, which uses the same head):
  L = w_focal * focal(score, gaussian target) + w_l1 * L1(box) + w_giou * GIoU(box)
- focal: CenterNet's penalty-reduced pixel-wise focal loss (alpha 2, beta 4) on sigmoid(score), against
  a Gaussian around the true centre cell; for samples whose tip is invisible the target map is all zero,
  so the score (the tracker's confidence) learns to drop when the tip cannot be seen.
- box terms: at the ground-truth centre cell, the decoded box (offset + size) against the true box, in
  units of the search crop (L1) and as generalised IoU, only for samples with a visible tip (an invisible
  tip still has a position from the EM ground truth, so the box terms could use it; the paper's motion
  prompt exists exactly for those frames, so `box_on_invisible` keeps them by default).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from needle.perception.model.prediction_head import head_targets


@dataclass(frozen=True)
class LossWeights:
    focal: float = 1.0
    l1: float = 5.0
    giou: float = 2.0
    box_on_invisible: bool = True


def focal_loss(logits: torch.Tensor, target: torch.Tensor, alpha: float = 2.0, beta: float = 4.0) -> torch.Tensor:
    prob = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    positive = target.ge(0.999).to(prob.dtype)
    negative = 1.0 - positive
    pos_loss = -torch.log(prob) * (1 - prob) ** alpha * positive
    neg_loss = -torch.log(1 - prob) * prob ** alpha * (1 - target) ** beta * negative
    count = positive.sum().clamp(min=1.0)
    return (pos_loss.sum() + neg_loss.sum()) / count


def giou(pred: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """Generalised IoU of (x, y, w, h) boxes, per row."""
    px1, py1, px2, py2 = pred[:, 0], pred[:, 1], pred[:, 0] + pred[:, 2], pred[:, 1] + pred[:, 3]
    tx1, ty1, tx2, ty2 = truth[:, 0], truth[:, 1], truth[:, 0] + truth[:, 2], truth[:, 1] + truth[:, 3]
    inter = (torch.min(px2, tx2) - torch.max(px1, tx1)).clamp(min=0) * (torch.min(py2, ty2) - torch.max(py1, ty1)).clamp(min=0)
    union = pred[:, 2] * pred[:, 3] + truth[:, 2] * truth[:, 3] - inter
    iou = inter / union.clamp(min=1e-9)
    hull = (torch.max(px2, tx2) - torch.min(px1, tx1)) * (torch.max(py2, ty2) - torch.min(py1, ty1))
    return iou - (hull - union) / hull.clamp(min=1e-9)


def tracking_loss(maps: dict[str, torch.Tensor], boxes: torch.Tensor, visible: torch.Tensor, search_size: int,
                  weights: LossWeights = LossWeights()) -> tuple[torch.Tensor, dict[str, float]]:
    """maps: head output; boxes (B, 4) true boxes in search-crop px; visible (B,) bool."""
    side = maps["score"].shape[-1]
    targets = head_targets(boxes, search_size, side, visible=visible)
    focal = focal_loss(maps["score"], targets["score"])
    batch = boxes.shape[0]
    index = targets["index"]
    pick = lambda t: t.flatten(2)[torch.arange(batch), :, index]   # noqa: E731  (B, 2)
    offset, size = pick(maps["offset"]), pick(maps["size"])
    cell = search_size / side
    row, col = (index // side).to(boxes.dtype), (index % side).to(boxes.dtype)
    cx, cy = (col + offset[:, 0]) * cell, (row + offset[:, 1]) * cell
    w, h = size[:, 0] * search_size, size[:, 1] * search_size
    pred = torch.stack([cx - w / 2, cy - h / 2, w, h], dim=1)
    use = torch.ones_like(visible, dtype=torch.bool) if weights.box_on_invisible else visible.bool()
    if use.any():
        l1 = (pred[use] - boxes[use]).abs().mean() / search_size
        g = (1 - giou(pred[use], boxes[use])).mean()
    else:
        l1 = g = focal.new_zeros(())
    total = weights.focal * focal + weights.l1 * l1 + weights.giou * g
    return total, {"loss": float(total.detach()), "focal": float(focal.detach()), "l1": float(l1.detach()),
                   "giou": float(g.detach())}
