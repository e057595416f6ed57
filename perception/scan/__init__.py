"""Selective scan (Mamba's S6 recurrence), with the plain reference and the fast kernels side by side.

`selective_scan(u, delta, A, B, C, D, backend="auto")`; shapes in `reference.py`.
Backends: "reference" (plain PyTorch, materialised, autograd), "cpu" (fused numba kernel with a
reverse-time backward), "cuda" (mamba_ssm, optional), "auto" = cuda when installed and the tensors are on
CUDA, cpu for CPU tensors, reference otherwise (e.g. CUDA tensors without mamba_ssm).
"""
from __future__ import annotations

from needle.perception.scan.reference import selective_scan_ref

BACKENDS = ("auto", "reference", "cpu", "cuda")


def selective_scan(u, delta, A, B, C, D=None, backend: str = "auto"):
    if backend == "auto":
        from needle.perception.scan import cuda
        if u.is_cuda:
            backend = "cuda" if cuda.available(u) else "reference"
        else:
            backend = "cpu"
    if backend == "reference":
        return selective_scan_ref(u, delta, A, B, C, D)
    if backend == "cpu":
        from needle.perception.scan.cpu import selective_scan_cpu
        return selective_scan_cpu(u, delta, A, B, C, D)
    if backend == "cuda":
        from needle.perception.scan.cuda import selective_scan_cuda
        return selective_scan_cuda(u, delta, A, B, C, D)
    raise ValueError(f"unknown selective-scan backend {backend!r}; allowed: {', '.join(BACKENDS)}")


__all__ = ["selective_scan", "selective_scan_ref", "BACKENDS"]
