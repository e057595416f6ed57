"""SSMX-Corr (paper Sec. III-C) and the ConvX-Corr ablation (v3).

SSMXCorr: the search map x is unfolded into n submaps x_i of z's size (stride H_z / 2); the scan orders
of `cis.py` build K directions of CIS(z, x_i, m); a selective SSM (per direction: input-dependent B, C
and Delta = softplus(bias + Linear(x)), learned A = -exp(A_log), ZOH, skip D) runs over the sequences;
the inverse scan separates the outputs, z-hat and m-hat are dropped, the K directions of x_i-hat are
averaged and the submaps folded back (overlaps averaged).

Layouts (ModelConfig.xcorr_scan): "global" scans one sequence per direction, u = Cat_i CIS(z, x_i, m),
so the state carries across submaps (the paper's global search); with scan_order="concat" (v2) that
one sequence is [m, z, x] over the whole, not unfolded, search map. "per_submap" scans each submap's
CIS on its own (n sequences per direction, the state restarting at zero in each).

Projections (x_proj, dt_proj) are per token, so they are computed once on the token pool
[m, z, x_1..x_n] and gathered into the sequences rather than recomputed for every copy of z and m.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from needle.perception.model.cis import (fold_submaps, global_sequences, scan_orders, token_positions,
                                         unfold_submaps)
from needle.perception.model.config import ModelConfig
from needle.perception.scan import selective_scan


class SelectiveScan(nn.Module):
    """Parameter-free wrapper so the benchmark can time the scan with module hooks."""

    def __init__(self, backend: str):
        super().__init__()
        self.backend = backend

    def forward(self, u, delta, A, B, C, D):
        return selective_scan(u, delta, A, B, C, D, backend=self.backend)


class SSMXCorr(nn.Module):
    def __init__(self, config: ModelConfig):
        super().__init__()
        self.hz = config.template_feat
        self.hx = config.search_feat
        self.motion_tokens = config.motion_tokens
        self.pixels = self.hz * self.hz
        channels, state, rank = config.inner, config.state, config.rank
        self.K, self.D, self.N, self.R = config.directions, channels, state, rank
        side = config.submaps_per_side
        # v2 in the global layout is [m, z, x] over the whole search map: nothing to unfold
        self.whole_map = config.xcorr_scan == "global" and config.scan_order == "concat"
        search_tokens = self.hx * self.hx if self.whole_map else side * side * self.pixels
        pool_size = self.motion_tokens + self.pixels + search_tokens
        if config.xcorr_scan == "per_submap":
            orders = scan_orders(config.scan_order, self.motion_tokens, self.hz, self.hz)    # (K, L)
            sequences = self._per_submap_index(orders, side * side)                       # (n, K, L)
            positions = token_positions(orders, self.motion_tokens + 2 * self.pixels)
        else:
            full = torch.arange(pool_size).unsqueeze(0) if self.whole_map else \
                global_sequences(config.scan_order, self.motion_tokens, self.hz, side)      # (K, n L)
            sequences = full.unsqueeze(0)                                                  # (1, K, n L)
            positions = token_positions(full, pool_size)
        self.register_buffer("pool_index", sequences, persistent=False)      # (S, K, L): S sequences per item
        # where each x token of a sequence sits in it: (K, P) per submap, or (K, n P) / (K, H_x W_x) global
        self.register_buffer("x_positions", positions[:, self.motion_tokens + self.pixels:].contiguous(),
                             persistent=False)
        K = self.K
        self.x_proj = nn.Parameter(torch.empty(K, rank + 2 * state, channels))
        self.dt_proj = nn.Parameter(torch.empty(K, channels, rank))
        self.dt_bias = nn.Parameter(torch.empty(K, channels))
        self.A_log = nn.Parameter(torch.log(torch.arange(1, state + 1, dtype=torch.float32)).repeat(K * channels, 1))
        self.skip = nn.Parameter(torch.ones(K * channels))
        self.scan = SelectiveScan(config.scan_backend)
        self._init_mamba(channels, rank)

    def _init_mamba(self, channels: int, rank: int) -> None:
        # Mamba's initialisation: dt in [1e-3, 1e-1] log-uniform through the softplus inverse.
        nn.init.uniform_(self.x_proj, -channels ** -0.5, channels ** -0.5)
        nn.init.uniform_(self.dt_proj, -rank ** -0.5, rank ** -0.5)
        dt = torch.exp(torch.rand(self.dt_bias.shape) * (math.log(0.1) - math.log(1e-3)) + math.log(1e-3))
        with torch.no_grad():
            self.dt_bias.copy_(dt + torch.log(-torch.expm1(-dt)))

    def _per_submap_index(self, orders: torch.Tensor, n: int) -> torch.Tensor:
        shared = self.motion_tokens + self.pixels
        index = orders.unsqueeze(0).repeat(n, 1, 1)
        is_x = index >= shared
        offsets = (torch.arange(n) * self.pixels).view(n, 1, 1)
        return torch.where(is_x, index + offsets, index)

    def _gather(self, per_token: torch.Tensor, sequences: int) -> torch.Tensor:
        """(B, K or 1, ch, L_pool) -> (B, S, K, ch, L): each sequence's tokens, in scan order.

        One gather along the token axis over broadcast views writes the scan's layout directly; advanced
        indexing (tensor[..., index]) put the index dimensions first and needed a permuted copy after it,
        several times slower per frame for the same values."""
        batch, _, channels, pool_size = per_token.shape
        shape = (batch, sequences, self.K, channels)
        index = self.pool_index.view(1, sequences, self.K, 1, -1)
        return torch.gather(per_token.unsqueeze(1).expand(*shape, pool_size), 4,
                            index.expand(*shape, index.shape[-1]))

    def forward(self, x: torch.Tensor, z: torch.Tensor, m: torch.Tensor | None) -> torch.Tensor:
        """x (B, D, H_x, W_x), z (B, D, P), m (B, D, T') or None -> x-hat (B, D, H_x, W_x)."""
        batch = x.shape[0]
        if self.whole_map:
            search = x.flatten(2)                                             # (B, D, H_x W_x)
        else:
            submaps = unfold_submaps(x, self.hz)                              # (B, n, D, P)
            n = submaps.shape[1]
            search = submaps.permute(0, 2, 1, 3).reshape(batch, self.D, -1)
        parts = ([m] if self.motion_tokens else []) + [z, search]
        pool = torch.cat(parts, dim=2)                                        # (B, D, L_pool)
        proj = torch.einsum("bdl,kcd->bkcl", pool, self.x_proj)              # (B, K, R + 2N, L_pool)
        dt_low, Bp, Cp = proj.split([self.R, self.N, self.N], dim=2)
        # softplus on the pool, before the gather: the same values, computed once per token
        dt = F.softplus(torch.einsum("bkrl,kdr->bkdl", dt_low, self.dt_proj) + self.dt_bias.unsqueeze(-1))
        S, K, L = self.pool_index.shape
        u = self._gather(pool.unsqueeze(1), S)                                # (B, S, K, D, L)
        delta = self._gather(dt, S)                                           # (B, S, K, D, L)
        Bs, Cs = self._gather(Bp, S), self._gather(Cp, S)                     # (B, S, K, N, L)
        rows = batch * S
        y = self.scan(u.reshape(rows, K * self.D, L), delta.reshape(rows, K * self.D, L),
                      -torch.exp(self.A_log), Bs.reshape(rows, K, self.N, L), Cs.reshape(rows, K, self.N, L),
                      self.skip)
        y = y.view(batch, S, K, self.D, L)
        positions = self.x_positions.view(1, 1, K, 1, -1).expand(batch, S, K, self.D, -1)
        x_hat = torch.gather(y, 4, positions).mean(dim=2)                     # (B, S, D, Q)
        if self.whole_map:
            return x_hat.view(batch, self.D, self.hx, self.hx)
        if S == 1:                                                            # global: Q = n P, submap-major
            x_hat = x_hat.view(batch, self.D, n, self.pixels).transpose(1, 2)
        return fold_submaps(x_hat, self.hz, self.hx)


class ConvXCorr(nn.Module):
    """Ablation v3: SiamRPN++ depthwise cross-correlation of x with z as the kernel ('same' padding, so
    the heads stay cascadable), normalised by the kernel size. The paper does not say how v3 uses m;
    here the mean motion token is added as a per-channel bias so v3 differs from v4 only in X-Corr."""

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.hz = config.template_feat
        self.motion = nn.Linear(config.inner, config.inner) if config.motion_tokens else None

    def forward(self, x: torch.Tensor, z: torch.Tensor, m: torch.Tensor | None) -> torch.Tensor:
        batch, channels, height, width = x.shape
        kernel = z.reshape(batch * channels, 1, self.hz, self.hz)
        pad_lo, pad_hi = self.hz // 2, self.hz - 1 - self.hz // 2
        padded = F.pad(x.reshape(1, batch * channels, height, width), (pad_lo, pad_hi, pad_lo, pad_hi))
        out = F.conv2d(padded, kernel, groups=batch * channels).view(batch, channels, height, width)
        out = out / (self.hz * self.hz)
        if self.motion is not None and m is not None:
            out = out + self.motion(m.mean(dim=2)).view(batch, channels, 1, 1)
        return out
