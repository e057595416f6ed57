"""A short history of stage encoder samples, so that an observation acquired in the past can be
paired with where the stages were at that moment (latency compensation needs the past, not now)."""
from __future__ import annotations

import bisect
from collections import deque

from typing import Protocol

from needle.errors import DataError


class EncoderSample(Protocol):
    """What control reads from needle.types.EncoderSample (control does not import the drivers)."""

    t: float
    axis: str
    position: float
    velocity: float


class EncoderHistory:
    """Per axis, samples in time order over the last `span` seconds; linear interpolation between
    samples, extrapolation with the last velocity beyond the newest one."""

    def __init__(self, span: float):
        self.span = float(span)
        self._t: dict[str, deque] = {}
        self._p: dict[str, deque] = {}
        self._v: dict[str, deque] = {}

    def add(self, sample: EncoderSample) -> None:
        times = self._t.setdefault(sample.axis, deque())
        if times and sample.t <= times[-1]:
            if sample.t == times[-1]:
                return  # the same sample twice (a resent PDO)
            raise DataError(f"encoder sample for '{sample.axis}' at t={sample.t:.6f} s is older than the "
                            f"previous one (t={times[-1]:.6f} s); encoder samples must arrive in time order")
        times.append(float(sample.t))
        self._p.setdefault(sample.axis, deque()).append(float(sample.position))
        self._v.setdefault(sample.axis, deque()).append(float(sample.velocity))
        horizon = sample.t - self.span
        while len(times) > 2 and times[1] < horizon:
            times.popleft()
            self._p[sample.axis].popleft()
            self._v[sample.axis].popleft()

    def has(self, axis: str) -> bool:
        return bool(self._t.get(axis))

    def latest_time(self, axis: str) -> float | None:
        times = self._t.get(axis)
        return times[-1] if times else None

    def at(self, axis: str, t: float) -> tuple[float, float]:
        """(position, velocity) of `axis` at time t."""
        times = self._t.get(axis)
        if not times:
            raise DataError(f"no encoder sample for axis '{axis}' yet")
        positions, velocities = self._p[axis], self._v[axis]
        if t >= times[-1]:
            return positions[-1] + velocities[-1] * (t - times[-1]), velocities[-1]
        if t <= times[0]:
            return positions[0], velocities[0]
        i = bisect.bisect_right(times, t)  # times[i-1] <= t < times[i]
        t0, t1 = times[i - 1], times[i]
        w = (t - t0) / (t1 - t0)
        return (positions[i - 1] + w * (positions[i] - positions[i - 1]),
                velocities[i - 1] + w * (velocities[i] - velocities[i - 1]))
