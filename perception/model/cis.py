"""Cross-map interleaved scan (paper Sec. III-B) and the unfold / fold of SSMX-Corr (Sec. III-A).

Sequences are built over a local token pool [m (T'), z (P), x_i (P)] (P = H_z W_z), so one order per
direction describes every submap. Directions (VMamba's cross-scan, our reading of Fig. 3):
  0: row-major (left to right, top to bottom)      1: column-major (top to bottom, left to right)
  2: reversed row-major                            3: reversed column-major
In every direction m comes first, in time order (it is a time series, not an image), then z and x_i
alternate pixel by pixel, z's pixel before x_i's: m_1..m_T, z_a, x_a, z_b, x_b, ...
Ablations: "cis_zmx" (v1) keeps the four directions but orders blocks [z, m, x_i]; "concat" (v2) is a
single raster sequence [m, z, x_i] without interleaving.

Global layout (the paper's u = Cat_i CIS(z, x_i, m)): one sequence per direction, the n submaps' CIS
sequences back to back, each with its own m first and its z/x_i interleaving, over the pool
[m, z, x_1 .. x_n]. Direction k visits the submaps in its own pixel order on the submap grid (row-major,
column-major and their reverses), so the state carries forward across submaps in directions 0 / 1 and
backward in 2 / 3: together they reach every submap from every other.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F


def pixel_orders(height: int, width: int) -> list[list[int]]:
    raster = list(range(height * width))
    column = [r * width + c for c in range(width) for r in range(height)]
    return [raster, column, raster[::-1], column[::-1]]


def scan_orders(mode: str, motion_tokens: int, height: int, width: int) -> torch.Tensor:
    """(K, L) long tensor: position l of direction k's sequence holds local-pool token orders[k, l]."""
    pixels = height * width
    m = list(range(motion_tokens))
    z0, x0 = motion_tokens, motion_tokens + pixels
    if mode == "concat":
        return torch.tensor([m + [z0 + p for p in range(pixels)] + [x0 + p for p in range(pixels)]])
    rows = []
    for order in pixel_orders(height, width):
        if mode == "cis":
            rows.append(m + [token for p in order for token in (z0 + p, x0 + p)])
        elif mode == "cis_zmx":
            rows.append([z0 + p for p in order] + m + [x0 + p for p in order])
        else:
            raise ValueError(f"unknown scan order {mode!r}; allowed: cis, cis_zmx, concat")
    return torch.tensor(rows)


def global_sequences(mode: str, motion_tokens: int, size: int, submaps_per_side: int) -> torch.Tensor:
    """(K, n L) long tensor: position l of direction k's one sequence holds pool token [k, l], over the pool
    [m (T'), z (P), x_1 (P) .. x_n (P)], submaps numbered row-major as `unfold_submaps` gives them."""
    local = scan_orders(mode, motion_tokens, size, size)                    # (K, L) over [m, z, x_i]
    pixels = size * size
    is_x = local >= motion_tokens + pixels
    visits = pixel_orders(submaps_per_side, submaps_per_side)
    return torch.stack([torch.cat([torch.where(is_x[k], local[k] + i * pixels, local[k]) for i in visits[k]])
                        for k in range(local.shape[0])])


def token_positions(sequences: torch.Tensor, pool_size: int) -> torch.Tensor:
    """(K, L) pool indices -> (K, pool_size): where in direction k's sequence each pool token sits (the
    inverse scan). For a token that occurs more than once (m and z in the global layout) one of its
    positions; SSMX-Corr only reads back the x tokens, which occur once."""
    positions = torch.full((sequences.shape[0], pool_size), -1, dtype=torch.long)
    positions.scatter_(1, sequences, torch.arange(sequences.shape[1]).expand_as(sequences).contiguous())
    return positions


def inverse_orders(orders: torch.Tensor) -> torch.Tensor:
    """(K, L): position in direction k's sequence of each local-pool token (the exact inverse scan)."""
    inverse = torch.empty_like(orders)
    positions = torch.arange(orders.shape[1]).expand_as(orders)
    inverse.scatter_(1, orders, positions)
    return inverse


def unfold_submaps(x: torch.Tensor, size: int) -> torch.Tensor:
    """(B, D, H_x, W_x) -> (B, n, D, P): submaps of size x size taken with stride size / 2."""
    batch, channels = x.shape[:2]
    patches = F.unfold(x, kernel_size=size, stride=size // 2)          # (B, D * P, n)
    return patches.view(batch, channels, size * size, -1).permute(0, 3, 1, 2)


def fold_submaps(submaps: torch.Tensor, size: int, out_size: int) -> torch.Tensor:
    """(B, n, D, P) -> (B, D, H_x, W_x); overlapping pixels are averaged (each pixel lies in 1, 2 or 4
    submaps), so fold(unfold(x)) == x exactly."""
    batch, n, channels, pixels = submaps.shape
    cols = submaps.permute(0, 2, 3, 1).reshape(batch, channels * pixels, n)
    summed = F.fold(cols, output_size=out_size, kernel_size=size, stride=size // 2)
    ones = torch.ones(1, pixels, n, dtype=submaps.dtype, device=submaps.device)
    count = F.fold(ones, output_size=out_size, kernel_size=size, stride=size // 2)
    return summed / count
