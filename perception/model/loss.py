"""Training loss for the centre head (OSTrack's recipe; the paper does not give its loss).

focal: CenterNet's penalty-reduced focal loss of sigmoid(score) against the Gaussian target (an
       invisible tip has an all-zero target, which teaches the confidence to drop);
l1:    size and offset at the ground-truth centre cell;
giou:  generalised IoU of the box decoded at the ground-truth cell.
total = focal_weight * focal + giou_weight * giou + l1_weight * l1 (OSTrack: 1, 2, 5).
The box terms cover invisible tips too by default (`box_on_invisible`): the ground truth (EM in the
paper, the simulator here) knows where an invisible tip is, and locating it from the motion prompt
is what the descriptor is for. With `box_on_invisible=False` only visible samples train the box.
"""
from __future__ import annotations

import torch


def focal_loss(logits: torch.Tensor, target: torch.Tensor, alpha: float = 2.0, beta: float = 4.0) -> torch.Tensor:
    prob = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    positive = target.eq(1.0).to(prob.dtype)
    pos_loss = -torch.log(prob) * (1 - prob) ** alpha * positive
    neg_loss = -torch.log(1 - prob) * prob ** alpha * (1 - target) ** beta * (1 - positive)
    return (pos_loss.sum() + neg_loss.sum()) / positive.sum().clamp(min=1.0)


def giou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Boxes (N, 4) as (x, y, w, h) -> GIoU (N,)."""
    a1, a2 = a[:, :2], a[:, :2] + a[:, 2:]
    b1, b2 = b[:, :2], b[:, :2] + b[:, 2:]
    inter = (torch.min(a2, b2) - torch.max(a1, b1)).clamp(min=0).prod(1)
    union = a[:, 2:].prod(1) + b[:, 2:].prod(1) - inter
    iou = inter / union.clamp(min=1e-9)
    hull = (torch.max(a2, b2) - torch.min(a1, b1)).clamp(min=0).prod(1)
    return iou - (hull - union) / hull.clamp(min=1e-9)


def tracking_loss(maps: dict[str, torch.Tensor], targets: dict[str, torch.Tensor], search_size: int,
                  visible: torch.Tensor | None = None, focal_weight: float = 1.0, giou_weight: float = 2.0,
                  l1_weight: float = 5.0, box_on_invisible: bool = False,
                  box_mask: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """`targets` from prediction_head.head_targets (same boxes, same search_size). `box_mask` (B,)
    bool, where given, also drops the box terms of samples whose crop misses the tip on purpose."""
    batch = maps["score"].shape[0]
    focal = focal_loss(maps["score"], targets["score"])
    visible = torch.ones(batch, dtype=torch.bool, device=maps["score"].device) if visible is None else visible.bool()
    index = targets["index"]
    rows = torch.arange(batch, device=index.device)
    size = maps["size"].flatten(2)[rows, :, index]
    offset = maps["offset"].flatten(2)[rows, :, index]
    side = int(round(maps["score"][0, 0].numel() ** 0.5))
    cell = search_size / side
    col, row = (index % side).to(size.dtype), (index // side).to(size.dtype)
    centre = torch.stack([col + offset[:, 0], row + offset[:, 1]], dim=1) * cell
    wh = size * search_size
    predicted = torch.cat([centre - wh / 2, wh], dim=1)
    t_centre = torch.stack([col + targets["offset"][:, 0], row + targets["offset"][:, 1]], dim=1) * cell
    t_wh = targets["size"] * search_size
    target_box = torch.cat([t_centre - t_wh / 2, t_wh], dim=1)
    weight = torch.ones_like(size[:, 0]) if box_on_invisible else visible.to(size.dtype)
    if box_mask is not None:
        weight = weight * box_mask.to(size.dtype)
    count = weight.sum().clamp(min=1.0)
    l1 = (((size - targets["size"]).abs().sum(1) + (offset - targets["offset"]).abs().sum(1)) * weight).sum() / count
    giou_loss = ((1 - giou(predicted, target_box)) * weight).sum() / count
    total = focal_weight * focal + giou_weight * giou_loss + l1_weight * l1
    return {"total": total, "focal": focal, "giou": giou_loss, "l1": l1}
