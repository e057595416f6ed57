"""CPU threads of the tracker's forward passes: torch's OpenMP pool and numba's scan workers, together.

Why. torch's CPU build runs its intra-op pool on GNU OpenMP (libgomp), whose idle workers busy-wait
between parallel regions unless OMP_WAIT_POLICY=PASSIVE. A lite forward pass is a few hundred small
torch ops with the numba scan kernels between them, so with 2 torch threads the spinning worker holds
a core for the whole pass: inside the process it competes with numba's scan workers (the "workqueue"
layer, whose threads sleep when idle), outside with every other process, and on a busy 2-core machine
each op's barrier then waits for a descheduled spinner. On a loaded 2-core machine two spinning torch
threads then made the tracker several times slower than one, and OMP_WAIT_POLICY=PASSIVE removed the
difference; `needle bench tracker --threads 2` measures 2 threads against 1 in the same run.

So (1) importing needle.perception sets OMP_WAIT_POLICY=PASSIVE unless the environment already names a
policy; it counts only if torch is not loaded yet (libgomp reads it once, at load), and processes
started from here inherit it; (2) `cpu_threads(n)` gives one forward pass n torch threads and n numba
threads, but torch only 1 where its pool may spin (torch was loaded before needle.perception, or an
active policy was asked for).
"""
from __future__ import annotations

import os
import sys
from contextlib import contextmanager

_POLICY_GIVEN = os.environ.get("OMP_WAIT_POLICY")
# whether torch's OpenMP workers sleep when idle, as far as this process can know
OPENMP_PASSIVE = (_POLICY_GIVEN.strip().upper() == "PASSIVE") if _POLICY_GIVEN else "torch" not in sys.modules
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


def torch_threads_for(budget: int) -> int:
    """torch intra-op threads for a pass with `budget` CPU threads: all of them only if idle OpenMP
    workers sleep; a spinning pool is worse with 2 threads than with 1 (see the module notes)."""
    return budget if OPENMP_PASSIVE else 1


@contextmanager
def cpu_threads(budget: int | None, scan: bool = True):
    """Run the block with `budget` CPU threads: torch intra-op (see `torch_threads_for`) and, with
    `scan`, the numba scan kernels' workers (numba's count is per calling thread, so another thread's
    setting is untouched). None leaves both as they are. Restored afterwards."""
    if budget is None:
        yield
        return
    import torch

    previous_torch = torch.get_num_threads()
    restore_numba = None
    if scan:
        import numba

        from needle.perception.scan import cpu  # noqa: F401  (chooses numba's threading layer first)
        restore_numba = numba.get_num_threads()
        numba.set_num_threads(min(budget, numba.config.NUMBA_NUM_THREADS))
    wanted = torch_threads_for(budget)
    if wanted != previous_torch:
        torch.set_num_threads(wanted)
    try:
        yield
    finally:
        if wanted != previous_torch:
            torch.set_num_threads(previous_torch)
        if restore_numba is not None:
            numba.set_num_threads(restore_numba)
