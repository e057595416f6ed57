"""Plain PyTorch selective scan: the reference every fast path is held to (as in mamba_ssm).

Shapes (the mamba_ssm `selective_scan_fn` convention, with groups):
  u, delta : (batch, D, L)      D = G * Dg channels; delta already positive (softplus applied by the caller)
  A        : (D, N)             continuous-time state matrix (diagonal), normally negative
  B, C     : (batch, G, N, L)   input-dependent, shared by the Dg channels of a group
  D        : (D,) or None       skip connection
ZOH discretisation as in Mamba: A_bar = exp(delta A), B_bar u = delta B u (the Euler simplification
of (delta A)^-1 (exp(delta A) - I) delta B that Mamba uses), h_t = A_bar h_{t-1} + B_bar u_t,
y_t = C_t h_t + D u_t.

`selective_scan_ref` materialises exp(delta A) and delta B u (batch, D, L, N) and loops over time:
clear and differentiable by autograd, slow and memory-hungry; it is the baseline of the speed ratio.
"""
from __future__ import annotations

import torch


def _expand_groups(M: torch.Tensor, channels: int) -> torch.Tensor:
    """(batch, G, N, L) -> (batch, D, N, L) by repeating each group over its Dg channels."""
    groups = M.shape[1]
    return M.repeat_interleave(channels // groups, dim=1)


def selective_scan_ref(u, delta, A, B, C, D=None):
    batch, channels, length = u.shape
    Bx = _expand_groups(B, channels)            # (b, D, N, L)
    Cx = _expand_groups(C, channels)
    delta_A = torch.exp(delta.unsqueeze(-1) * A.unsqueeze(0).unsqueeze(2))        # (b, D, L, N)
    delta_B_u = (delta * u).unsqueeze(-1) * Bx.transpose(2, 3)                    # (b, D, L, N)
    h = u.new_zeros(batch, channels, A.shape[1])
    ys = []
    for t in range(length):
        h = delta_A[:, :, t] * h + delta_B_u[:, :, t]
        ys.append((h * Cx[:, :, :, t]).sum(-1))
    y = torch.stack(ys, dim=-1)
    if D is not None:
        y = y + D.unsqueeze(-1) * u
    return y
