"""Selective scan (Mamba's S6 recurrence), with the plain reference and the fast kernels side by side.

`selective_scan(u, delta, A, B, C, D, backend="auto")`; shapes in `reference.py`.
Backends: "reference" (plain PyTorch, materialised, autograd), "cpu" (fused numba kernel with a
reverse-time backward), "cuda" (mamba_ssm, the optional `.[cuda]` extra), "auto" = cuda when mamba_ssm
works and the tensors are on CUDA, cpu for CPU tensors, and for CUDA tensors without mamba_ssm the
reference, with a ScanFallbackWarning: it is correct but one to two orders of magnitude slower.
"""
from __future__ import annotations

import warnings

from needle.perception.scan.reference import selective_scan_ref

BACKENDS = ("auto", "reference", "cpu", "cuda")


class ScanFallbackWarning(RuntimeWarning):
    """The auto backend runs CUDA tensors through the slow reference scan (mamba_ssm missing or broken)."""


def _auto_backend(u) -> str:
    if not u.is_cuda:
        return "cpu"
    from needle.perception.scan import cuda
    if cuda.available(u):
        return "cuda"
    # the default warnings filter shows this once per call site, not on every scan
    warnings.warn(f"selective scan: CUDA tensors but mamba_ssm is unusable ({cuda.unavailable_reason()}); "
                  "falling back to the slow PyTorch reference scan. Install the fused kernel with "
                  "pip install -e \".[cuda]\", or set scan_backend = \"reference\" to choose this on purpose.",
                  ScanFallbackWarning, stacklevel=3)
    return "reference"


def selective_scan(u, delta, A, B, C, D=None, backend: str = "auto"):
    if backend == "auto":
        backend = _auto_backend(u)
    if backend == "reference":
        return selective_scan_ref(u, delta, A, B, C, D)
    if backend == "cpu":
        from needle.perception.scan.cpu import selective_scan_cpu
        return selective_scan_cpu(u, delta, A, B, C, D)
    if backend == "cuda":
        from needle.perception.scan.cuda import selective_scan_cuda
        return selective_scan_cuda(u, delta, A, B, C, D)
    raise ValueError(f"unknown selective-scan backend {backend!r}; allowed: {', '.join(BACKENDS)}")


__all__ = ["selective_scan", "selective_scan_ref", "BACKENDS", "ScanFallbackWarning"]
