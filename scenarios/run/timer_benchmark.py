"""needle bench timer: how late a bare periodic loop wakes up on this machine, at the drive rates a
real-time run may choose. This is the floor under any real-time dry run's deadline figures: a cycle
cannot be more punctual than the machine's wake-ups (on a shared VM they are tens of ms late now and
then, whatever the loop does)."""
from __future__ import annotations

import argparse
import time

import numpy as np

RATES_HZ = (30.0, 60.0, 90.0)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seconds", type=float, default=20.0, help="seconds per rate (default 20)")


def wakeup_lateness(rate_hz: float, seconds: float) -> dict:
    """Sleep to each period's start like the runner does; how late each wake-up comes (ms)."""
    period = 1.0 / rate_hz
    origin = time.monotonic()
    late = []
    for k in range(1, int(seconds * rate_hz) + 1):
        due = origin + k * period
        remaining = due - time.monotonic()
        if remaining > 0:
            time.sleep(remaining)
        late.append(time.monotonic() - due)
    ms = 1e3 * np.asarray(late)
    return {"cycles": int(ms.size), "median_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99)),
            "max_ms": float(ms.max()), "late_by_a_period": int((ms >= 1e3 * period).sum())}


def run(args: argparse.Namespace) -> dict:
    seconds = 2.0 if args.quick else args.seconds
    return {f"{rate:.0f} Hz": wakeup_lateness(rate, seconds) for rate in RATES_HZ}
