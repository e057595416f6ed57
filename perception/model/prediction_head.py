"""Centre-style prediction head (as OSTrack's CenterPredictor) and its target / decoding convention.

Maps the final x-hat (B, C, H, W) (H = W = search_size / stride) to three maps:
  score  (B, 1, H, W): LOGITS; sigmoid(score) is the probability that the tip (box centre) lies in the cell.
  size   (B, 2, H, W): sigmoid, box (w, h) as a fraction of the search crop side (search_size px).
  offset (B, 2, H, W): sigmoid, sub-cell position of the centre, (dx, dy) in [0, 1] of one cell.
Convention, in search-crop pixel coordinates (continuous, pixel (i, j) centre at (i+0.5, j+0.5)):
  cell = search_size / H px; the centre (cx, cy) falls in cell (col, row) = floor(c / cell);
  offset target = c / cell - floor(c / cell); size target = (w, h) / search_size;
  score target = a Gaussian around the centre cell (CenterNet), see `head_targets`.
Decoding (`decode`): the argmax cell of the score gives (row, col); centre = (col + dx, row + dy) * cell,
(w, h) = size * search_size, confidence = sigmoid(max score) in [0, 1].
"""
from __future__ import annotations

import torch
from torch import nn


def _branch(in_ch: int, hidden: int, out_ch: int) -> nn.Sequential:
    half = max(hidden // 2, 4)
    return nn.Sequential(
        nn.Conv2d(in_ch, hidden, 3, padding=1, bias=False), nn.BatchNorm2d(hidden), nn.ReLU(inplace=True),
        nn.Conv2d(hidden, half, 3, padding=1, bias=False), nn.BatchNorm2d(half), nn.ReLU(inplace=True),
        nn.Conv2d(half, out_ch, 1))


class CentreHead(nn.Module):
    def __init__(self, in_ch: int, hidden: int):
        super().__init__()
        self.score = _branch(in_ch, hidden, 1)
        self.size = _branch(in_ch, hidden, 2)
        self.offset = _branch(in_ch, hidden, 2)
        nn.init.constant_(self.score[-1].bias, -2.19)   # prior p = 0.1 (focal-loss practice)

    def forward(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        return {"score": self.score(x), "size": torch.sigmoid(self.size(x)), "offset": torch.sigmoid(self.offset(x))}


def decode(maps: dict[str, torch.Tensor], search_size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """-> boxes (B, 4) as (x, y, w, h) in search-crop px, confidence (B,) in [0, 1]."""
    score = maps["score"].flatten(1)
    batch, cells = score.shape
    side = int(round(cells ** 0.5))
    best, index = score.max(dim=1)
    row, col = index // side, index % side
    take = lambda t: t.flatten(2)[torch.arange(batch), :, index]   # noqa: E731  (B, 2)
    offset, size = take(maps["offset"]), take(maps["size"])
    cell = search_size / side
    cx = (col.to(score.dtype) + offset[:, 0]) * cell
    cy = (row.to(score.dtype) + offset[:, 1]) * cell
    w, h = size[:, 0] * search_size, size[:, 1] * search_size
    return torch.stack([cx - w / 2, cy - h / 2, w, h], dim=1), torch.sigmoid(best)


def head_targets(boxes: torch.Tensor, search_size: int, side: int, visible: torch.Tensor | None = None,
                 sigma_cells: float = 1.0) -> dict[str, torch.Tensor]:
    """Targets for ground-truth boxes (B, 4) (x, y, w, h) in search-crop px. Returns the Gaussian score
    target (B, 1, side, side) (all zeros where `visible` is False, so the score learns to drop when the
    tip is invisible), the centre cell index (B,), the offset (B, 2) and size (B, 2) targets there."""
    cell = search_size / side
    cx = (boxes[:, 0] + boxes[:, 2] / 2) / cell
    cy = (boxes[:, 1] + boxes[:, 3] / 2) / cell
    col = cx.floor().clamp(0, side - 1)
    row = cy.floor().clamp(0, side - 1)
    grid = torch.arange(side, dtype=boxes.dtype, device=boxes.device)
    gy = torch.exp(-((grid.view(1, side) - row.view(-1, 1)) ** 2) / (2 * sigma_cells ** 2))
    gx = torch.exp(-((grid.view(1, side) - col.view(-1, 1)) ** 2) / (2 * sigma_cells ** 2))
    score = (gy.unsqueeze(2) * gx.unsqueeze(1)).unsqueeze(1)
    if visible is not None:
        score = score * visible.to(score.dtype).view(-1, 1, 1, 1)
    return {"score": score, "index": (row * side + col).long(),
            "offset": torch.stack([cx - col, cy - row], dim=1).clamp(0, 1),
            "size": (boxes[:, 2:] / search_size).clamp(0, 1)}
