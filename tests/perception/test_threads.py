"""The tracker's CPU threads: torch and the numba scan set together for a pass, restored afterwards, and
torch kept to one thread where its OpenMP pool may spin."""
import numba
import pytest
import torch

from needle.perception import threads


@pytest.fixture(autouse=True)
def _restore_thread_counts():
    before = torch.get_num_threads(), numba.get_num_threads()
    yield
    torch.set_num_threads(before[0])
    numba.set_num_threads(before[1])


def test_cpu_threads_sets_both_pools_for_the_block_and_restores_them(monkeypatch):
    from needle.perception.scan import cpu  # noqa: F401  (numba's threading layer before its first launch)

    monkeypatch.setattr(threads, "OPENMP_PASSIVE", True)
    torch.set_num_threads(1)
    numba.set_num_threads(1)
    budget = min(2, numba.config.NUMBA_NUM_THREADS)
    with threads.cpu_threads(budget):
        assert torch.get_num_threads() == budget and numba.get_num_threads() == budget
    assert torch.get_num_threads() == 1 and numba.get_num_threads() == 1
    with threads.cpu_threads(budget, scan=False):
        assert torch.get_num_threads() == budget and numba.get_num_threads() == 1
    with threads.cpu_threads(None):
        assert torch.get_num_threads() == 1


def test_a_spinning_openmp_pool_gets_one_torch_thread_and_the_scan_keeps_the_budget(monkeypatch):
    monkeypatch.setattr(threads, "OPENMP_PASSIVE", False)
    assert threads.torch_threads_for(2) == 1
    torch.set_num_threads(1)
    budget = min(2, numba.config.NUMBA_NUM_THREADS)
    with threads.cpu_threads(budget):
        assert torch.get_num_threads() == 1 and numba.get_num_threads() == budget
    monkeypatch.setattr(threads, "OPENMP_PASSIVE", True)
    assert threads.torch_threads_for(2) == 2


def test_importing_needle_perception_asks_for_a_passive_openmp_pool_before_torch_loads():
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    probe = ("import os, needle.perception.threads as t, torch; "
             "print(os.environ['OMP_WAIT_POLICY'], t.OPENMP_PASSIVE)")
    out = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["PASSIVE", "True"]
    late = "import torch, os, needle.perception.threads as t; print(os.environ['OMP_WAIT_POLICY'], t.OPENMP_PASSIVE)"
    out = subprocess.run([sys.executable, "-c", late], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["PASSIVE", "False"]      # torch came first: its pool may spin
    out = subprocess.run([sys.executable, "-c", probe], env={**env, "OMP_WAIT_POLICY": "ACTIVE"},
                         capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["ACTIVE", "False"]        # an explicit policy wins
