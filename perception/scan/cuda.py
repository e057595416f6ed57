"""Optional CUDA path: mamba_ssm's fused selective-scan kernel (`pip install -e ".[cuda]"`), used only
when it is installed and the tensors are on a CUDA device. Never required; `available()` says whether
it can be used and `unavailable_reason()` why not."""
from __future__ import annotations

import torch

try:  # mamba-ssm is an optional extra (CUDA builds only)
    from mamba_ssm.ops.selective_scan_interface import selective_scan_fn as _mamba_selective_scan
    _IMPORT_ERROR: str | None = None
except Exception as exc:  # ImportError, or a broken CUDA build raising at import
    _mamba_selective_scan = None
    _IMPORT_ERROR = ("mamba_ssm is not installed" if isinstance(exc, ModuleNotFoundError)
                     else f"mamba_ssm failed to import: {type(exc).__name__}: {exc}")


def available(tensor: torch.Tensor | None = None) -> bool:
    if _mamba_selective_scan is None or not torch.cuda.is_available():
        return False
    return tensor is None or tensor.is_cuda


def unavailable_reason() -> str:
    if _mamba_selective_scan is None:
        return _IMPORT_ERROR or "mamba_ssm is not installed"
    if not torch.cuda.is_available():
        return "no CUDA device"
    return "the tensors are not on a CUDA device"


def selective_scan_cuda(u, delta, A, B, C, D=None):
    """Same contract as `reference.selective_scan_ref` (delta already positive)."""
    if not available(u):
        raise RuntimeError(f"mamba_ssm CUDA selective scan not available for these tensors: {unavailable_reason()}")
    # mamba_ssm wants contiguous float tensors; B/C with groups are (batch, G, N, L) as here.
    return _mamba_selective_scan(u.contiguous(), delta.contiguous(), A.contiguous(), B.contiguous(),
                                 C.contiguous(), None if D is None else D.contiguous().float(),
                                 z=None, delta_bias=None, delta_softplus=False)
