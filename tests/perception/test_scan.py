"""The fast selective scan is held to the plain reference (forward, gradients, gradcheck)."""
import pytest
import torch

from needle.perception.scan import selective_scan, selective_scan_ref
from needle.perception.scan.cpu import selective_scan_cpu


def make_inputs(batch, groups, per_group, length, state, dtype=torch.float32, seed=0):
    gen = torch.Generator().manual_seed(seed)
    channels = groups * per_group
    randn = lambda *s: torch.randn(*s, generator=gen, dtype=dtype)  # noqa: E731
    u = randn(batch, channels, length)
    delta = torch.nn.functional.softplus(randn(batch, channels, length) - 1.0)
    A = -torch.exp(0.5 * randn(channels, state)) * torch.arange(1, state + 1, dtype=dtype) / 4
    B = randn(batch, groups, state, length)
    C = randn(batch, groups, state, length)
    D = randn(channels)
    return [u, delta, A, B, C, D]


def rel_err(a, b):
    return ((a - b).norm() / b.norm()).item()


@pytest.mark.parametrize("shape", [(2, 1, 3, 17, 4), (3, 4, 8, 61, 16), (1, 2, 5, 1, 8), (4, 4, 16, 143, 8)])
def test_fast_forward_matches_reference(shape):
    args = make_inputs(*shape)
    y_ref = selective_scan_ref(*args)
    y_fast = selective_scan_cpu(*args)
    assert y_fast.shape == y_ref.shape
    assert rel_err(y_fast, y_ref) <= 1e-4
    torch.testing.assert_close(y_fast, y_ref, rtol=1e-4, atol=1e-4 * y_ref.abs().max().item())


def test_fast_forward_is_not_trivially_equal_when_inputs_differ():
    """Guard against a test that passes by construction: perturbing A must change the output."""
    args = make_inputs(2, 2, 4, 30, 8)
    y = selective_scan_cpu(*args)
    args[2] = args[2] * 2
    assert rel_err(selective_scan_cpu(*args), y) > 1e-3


def test_fast_gradients_match_reference():
    args = make_inputs(3, 2, 4, 40, 8, seed=1)
    for tensor in args:
        tensor.requires_grad_(True)
    grad_out = torch.randn(3, 8, 40, generator=torch.Generator().manual_seed(2))
    ref = torch.autograd.grad(selective_scan_ref(*args), args, grad_out)
    fast = torch.autograd.grad(selective_scan_cpu(*args), args, grad_out)
    for name, r, f in zip("u delta A B C D".split(), ref, fast):
        assert f.shape == r.shape, name
        assert rel_err(f, r) <= 1e-4, name


def test_fast_gradcheck_float64():
    args = make_inputs(2, 2, 2, 6, 3, dtype=torch.float64, seed=3)
    for tensor in args:
        tensor.requires_grad_(True)
    assert torch.autograd.gradcheck(selective_scan_cpu, args, eps=1e-6, atol=1e-6, rtol=1e-5)


def test_dispatch_backends_agree_and_unknown_backend_is_refused():
    args = make_inputs(2, 1, 3, 9, 4)
    torch.testing.assert_close(selective_scan(*args, backend="auto"), selective_scan(*args, backend="reference"),
                               rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="allowed"):
        selective_scan(*args, backend="gpu-magic")


class _OnCuda(torch.Tensor):
    """A CPU tensor that says it is on CUDA: the auto backend's choice without a GPU."""

    @property
    def is_cuda(self):
        return True


def test_auto_backend_warns_when_cuda_tensors_fall_back_to_the_reference(monkeypatch):
    import warnings

    from needle.perception.scan import ScanFallbackWarning, cuda
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(cuda, "_mamba_selective_scan", None)
    monkeypatch.setattr(cuda, "_IMPORT_ERROR", "mamba_ssm is not installed")
    args = make_inputs(2, 1, 3, 9, 4)
    on_cuda = [args[0].as_subclass(_OnCuda)] + args[1:]
    with pytest.warns(ScanFallbackWarning, match=r"mamba_ssm is not installed.*reference.*\.\[cuda\]"):
        y = selective_scan(*on_cuda, backend="auto")
    torch.testing.assert_close(y.as_subclass(torch.Tensor), selective_scan_ref(*args))
    # with mamba_ssm there, the same call takes the fused kernel and says nothing
    calls = []
    monkeypatch.setattr(cuda, "_mamba_selective_scan", lambda *a, **k: calls.append(a) or a[0])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        selective_scan(*on_cuda, backend="auto")
        selective_scan(*args, backend="auto")            # CPU tensors: the numba kernel, no warning
    assert len(calls) == 1


def test_no_skip_means_zero_skip():
    args = make_inputs(1, 1, 2, 5, 2)
    no_skip = selective_scan_cpu(*args[:5], None)
    args[5] = torch.zeros_like(args[5])
    torch.testing.assert_close(no_skip, selective_scan_ref(*args), rtol=1e-4, atol=1e-6)


@pytest.mark.cuda
def test_cuda_path_matches_reference():
    from needle.perception.scan import cuda
    if not torch.cuda.is_available():
        pytest.skip("no CUDA device")
    if not cuda.available():
        pytest.skip("mamba_ssm not installed")
    args = [t.cuda() for t in make_inputs(2, 4, 16, 100, 16)]
    y_ref = selective_scan_ref(*args)
    y_cuda = selective_scan(*args, backend="cuda")
    assert rel_err(y_cuda, y_ref) <= 1e-4
    for tensor in args:
        tensor.requires_grad_(True)
    grad_out = torch.randn_like(y_ref)
    ref = torch.autograd.grad(selective_scan_ref(*args), args, grad_out)
    fast = torch.autograd.grad(selective_scan(*args, backend="cuda"), args, grad_out)
    for r, f in zip(ref, fast):
        assert rel_err(f, r) <= 1e-3


def test_fast_expf_is_accurate_over_the_scan_range():
    import numpy as np
    from numba import njit

    from needle.perception.scan.cpu import fexp

    @njit(cache=False)
    def apply(values):
        out = np.empty_like(values)
        for i in range(values.size):
            out[i] = fexp(values[i])
        return out

    x = np.concatenate([np.linspace(-87.0, 0.0, 20001), -np.logspace(-8, 0, 200)]).astype(np.float32)
    exact = np.exp(x.astype(np.float64))
    assert np.max(np.abs(apply(x) - exact) / exact) < 1e-6
