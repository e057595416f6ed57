"""Fast CPU selective scan: fused numba kernels, forward and reverse-time backward.

Why fused: the plain reference materialises (batch, D, L, N) tensors and is bound by memory traffic
and exp(). Here each (batch, channel) pair keeps its N-dim state in registers, and exp(delta A) is a
vectorisable float32 Cephes-style expf (range reduction to 2^k * exp(r), k put into the exponent bits
by a bitcast) because numba has no vector exp without Intel SVML. Accuracy ~2 ulp.

Backward recomputes the forward states of one (batch, group) at a time into an (L+1, N) buffer
(never a (batch, D, L, N) tensor), then runs the recurrence backwards in time:
  dh_t = C_t dy_t + A_bar_{t+1} dh_{t+1}
  d delta_t = sum_n dh_t (A_n A_bar_t h_{t-1} + B_t u_t),  dA_n += dh_t A_bar_t h_{t-1} delta_t,
  dB_t += dh_t delta_t u_t,  dC_t += dy_t h_t,  du_t = sum_n dh_t delta_t B_t + D dy_t.
It is parallel over (batch, group) so dB/dC (summed over a group's channels) need no atomics;
dA and dD are written per batch item and summed afterwards.
float64 inputs use math.exp (for gradcheck); float32 uses the fast expf.
"""
from __future__ import annotations

import math
import os
import threading

import numba
import numpy as np
import torch
from llvmlite import ir
from numba import njit, prange, types
from numba.extending import intrinsic, overload

# Threading layer: numba's OpenMP layer keeps its threads spinning after each kernel, and so does
# torch's OpenMP pool; in one process on 2 cores they starve each other (a lite forward pass is many
# times slower with "omp" than with "workqueue"). workqueue threads sleep when idle. It is not
# safe for concurrent launches from several Python threads, hence _LAUNCH_LOCK. An explicit
# NUMBA_THREADING_LAYER in the environment wins.
if "NUMBA_THREADING_LAYER" not in os.environ:
    numba.config.THREADING_LAYER = "workqueue"
_LAUNCH_LOCK = threading.Lock()

_LOG2E = np.float32(1.44269504088896341)
_LN2_HI = np.float32(0.693359375)
_LN2_LO = np.float32(-2.12194440e-4)
_EXP_LO = np.float32(-87.0)   # exp(-87) ~ 1.6e-38, the smallest normal float32 neighbourhood
_EXP_HI = np.float32(88.0)


@intrinsic
def _int_bits_to_float32(typingctx, bits):
    if not isinstance(bits, types.Integer):
        return None

    def codegen(context, builder, signature, args):
        value = args[0]
        if bits.bitwidth > 32:   # numba widens int32 arithmetic to int64; the low 32 bits hold the pattern
            value = builder.trunc(value, ir.IntType(32))
        return builder.bitcast(value, ir.FloatType())

    return types.float32(bits), codegen


def fexp(x):  # pragma: no cover - replaced by the overload below inside numba code
    return math.exp(x)


@overload(fexp, fastmath=True)
def _fexp_overload(x):
    if x == types.float32:
        def impl(x):
            x = min(max(x, _EXP_LO), _EXP_HI)
            # np.floor stays float32; math.floor would return an int64, and int64 <-> float32
            # conversions keep LLVM from vectorising the loop around this call
            k = np.floor(x * _LOG2E + np.float32(0.5))
            r = x - k * _LN2_HI - k * _LN2_LO
            p = np.float32(1.9875691500e-4)
            p = p * r + np.float32(1.3981999507e-3)
            p = p * r + np.float32(8.3334519073e-3)
            p = p * r + np.float32(4.1665795894e-2)
            p = p * r + np.float32(1.6666665459e-1)
            p = p * r + np.float32(5.0000001201e-1)
            p = p * r * r + r + np.float32(1.0)
            scale = _int_bits_to_float32((np.int32(k) + np.int32(127)) << np.int32(23))
            return p * scale
        return impl
    if x == types.float64:
        def impl(x):
            return math.exp(x)
        return impl
    return None


@njit(parallel=True, fastmath=True, cache=True, nogil=True)
def _forward_kernel(u, delta, A, Bt, Ct, Dv, y):
    """u, delta, y: (b, D, L); A: (D, N); Bt, Ct: (b, G, L, N) time-major so the state loop is contiguous.
    Two passes per (batch, channel): all exp(delta A) first (a dependency-free loop LLVM vectorises),
    then the recurrence (pure multiply-adds), which is faster than exp inside the recurrence
    (`needle bench tracker` reports the fast-vs-reference scan ratio)."""
    batch, channels, length = u.shape
    groups = Bt.shape[1]
    nstate = A.shape[1]
    per_group = channels // groups
    for item in prange(batch * channels):
        b = item // channels
        d = item % channels
        g = d // per_group
        h = np.zeros(nstate, dtype=u.dtype)
        abar = np.empty((length, nstate), dtype=u.dtype)
        arow = A[d]
        for t in range(length):
            dt = delta[b, d, t]
            for n in range(nstate):
                abar[t, n] = fexp(dt * arow[n])
        skip = Dv[d]
        for t in range(length):
            dt = delta[b, d, t]
            ut = u[b, d, t]
            du = dt * ut
            acc = ut * skip
            bt = Bt[b, g, t]
            ct = Ct[b, g, t]
            at = abar[t]
            for n in range(nstate):
                hn = at[n] * h[n] + du * bt[n]
                h[n] = hn
                acc += hn * ct[n]
            y[b, d, t] = acc


@njit(parallel=True, fastmath=True, cache=True, nogil=True)
def _backward_kernel(u, delta, A, Bt, Ct, Dv, dy, du, ddelta, dA_items, dBt, dCt, dD_items):
    batch, channels, length = u.shape
    groups = Bt.shape[1]
    nstate = A.shape[1]
    per_group = channels // groups
    for item in prange(batch * groups):
        b = item // groups
        g = item % groups
        hs = np.zeros((length + 1, nstate), dtype=u.dtype)   # hs[t + 1] = h_t, hs[0] = 0
        abar = np.empty((length, nstate), dtype=u.dtype)
        dh = np.empty(nstate, dtype=u.dtype)
        dA_local = np.empty(nstate, dtype=u.dtype)
        for d in range(g * per_group, (g + 1) * per_group):
            arow = A[d]
            for t in range(length):
                dt = delta[b, d, t]
                for n in range(nstate):
                    abar[t, n] = fexp(dt * arow[n])
            for t in range(length):
                du_t = delta[b, d, t] * u[b, d, t]
                for n in range(nstate):
                    hs[t + 1, n] = abar[t, n] * hs[t, n] + du_t * Bt[b, g, t, n]
            for n in range(nstate):
                dh[n] = 0.0
                dA_local[n] = 0.0
            skip = Dv[d]
            zero = skip - skip          # a zero of the input dtype, so float32 stays float32
            dskip = zero
            for t in range(length - 1, -1, -1):
                dt = delta[b, d, t]
                ut = u[b, d, t]
                gy = dy[b, d, t]
                dskip += gy * ut
                acc_ddt = zero
                acc_du = zero
                for n in range(nstate):
                    dhn = dh[n] + Ct[b, g, t, n] * gy
                    dCt[b, g, t, n] += hs[t + 1, n] * gy
                    a = abar[t, n]
                    bn = Bt[b, g, t, n]
                    ah = a * hs[t, n]
                    acc_ddt += dhn * (ah * A[d, n] + ut * bn)
                    dA_local[n] += dhn * ah * dt
                    dBt[b, g, t, n] += dhn * dt * ut
                    acc_du += dhn * bn
                    dh[n] = dhn * a
                ddelta[b, d, t] = acc_ddt
                du[b, d, t] = acc_du * dt + skip * gy
            for n in range(nstate):
                dA_items[b, d, n] = dA_local[n]
            dD_items[b, d] = dskip


def _as_numpy(tensor: torch.Tensor) -> np.ndarray:
    return tensor.detach().contiguous().numpy()


class _SelectiveScanCPU(torch.autograd.Function):
    @staticmethod
    def forward(ctx, u, delta, A, B, C, D):
        Bt = B.transpose(2, 3).contiguous()
        Ct = C.transpose(2, 3).contiguous()
        y = torch.empty_like(u, memory_format=torch.contiguous_format)
        with _LAUNCH_LOCK:
            _forward_kernel(_as_numpy(u), _as_numpy(delta), _as_numpy(A), Bt.numpy(), Ct.numpy(),
                            _as_numpy(D), y.numpy())
        ctx.save_for_backward(u, delta, A, Bt, Ct, D)
        return y

    @staticmethod
    def backward(ctx, dy):
        u, delta, A, Bt, Ct, D = ctx.saved_tensors
        batch, channels, _ = u.shape
        du = torch.empty_like(u, memory_format=torch.contiguous_format)
        ddelta = torch.empty_like(delta, memory_format=torch.contiguous_format)
        dA_items = u.new_empty(batch, channels, A.shape[1])
        dBt = torch.zeros_like(Bt)
        dCt = torch.zeros_like(Ct)
        dD_items = u.new_empty(batch, channels)
        with _LAUNCH_LOCK:
            _backward_kernel(_as_numpy(u), _as_numpy(delta), _as_numpy(A), Bt.numpy(), Ct.numpy(),
                             _as_numpy(D), _as_numpy(dy), du.numpy(), ddelta.numpy(), dA_items.numpy(),
                             dBt.numpy(), dCt.numpy(), dD_items.numpy())
        return (du, ddelta, dA_items.sum(0), dBt.transpose(2, 3), dCt.transpose(2, 3), dD_items.sum(0))


def selective_scan_cpu(u, delta, A, B, C, D=None):
    """Fused CPU selective scan; same contract as `reference.selective_scan_ref`."""
    if D is None:
        D = u.new_zeros(u.shape[1])
    dtype = u.dtype
    if dtype not in (torch.float32, torch.float64):
        raise TypeError(f"selective_scan_cpu: float32 or float64 tensors expected, got {dtype}")
    args = [t.to(dtype) for t in (u, delta, A, B, C, D)]
    return _SelectiveScanCPU.apply(*args)
