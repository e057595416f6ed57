"""Forward stick-slip detection on the along-axis innovations of the fused tip observations.

Friction holds the tip while the needle advances, then the tissue gives and the tip jumps forward by
up to the slip the calibration insertion measured (`plausibility.slip_allowance`). The filter models
the tip's offset from the encoder kinematics as a slow random walk, which is right between slips and
wrong at them: after a 1.5 mm slip it took about half a second to follow. While the tip sticks the
estimate runs ahead of it (the innovations along the axis drift negative); the slip then shows as a
forward step of the innovation, whatever level it had. So the test is on the innovation's rise over
the last j = 1..`window` observations,

    T_j = (nu_k - nu_(k-j))^2 / (2 s),  forward (a rise) only,

against the one-degree-of-freedom chi-square quantile of the estimator's gate probability, and the
innovation itself against the same (a slip leaves the tip ahead of the estimate, beyond the noise).
The variance s is the smaller of the model's innovation variance and the innovations' own measured
scatter along the axis (control/scatter.py), floored at half a pixel so a tracker that repeats its
box does not make every sub-pixel change a slip: the model's is built for a tracker far noisier than
a good one is, and against it a 1.5 mm slip is barely two sigma. On a detection the estimator widens
the tip and its offset together along the axis by the innovation (capped at the slip allowance), so
the observation that showed the slip is followed at once.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional


@dataclass(frozen=True)
class SlipDetection:
    innovations: tuple                 # the last window + 1 along-axis innovations, newest last, m
    rise: Optional[float] = None       # the innovation's rise that was found to be a slip, m


def detect_slip(innovations: tuple, innovation: float, variance: float, threshold: float,
                window: int) -> SlipDetection:
    """Add one along-axis innovation (m, forward positive; `variance` its noise, m^2) and test its
    rise for a forward slip."""
    rise = max((innovation - earlier for earlier in innovations[-window:]), default=0.0)
    if rise > 0.0 and rise ** 2 / (2.0 * variance) > threshold and innovation ** 2 / variance > threshold:
        return SlipDetection((innovation,), rise)     # a new window starts at the slip
    return SlipDetection((innovations + (innovation,))[-(window + 1):], None)

