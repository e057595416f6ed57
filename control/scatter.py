"""The tracker's scatter as the fused observations show it: half the running mean of the outer
product of successive differences of the in-image innovation (x, z of W).

The configured measurement noise (`estimator.pixel_sigma` / confidence) is what a tracker may do on
any scanner; on a given bench it may do much better, and weighing it by the configured noise makes
the estimate follow the encoder's prediction where the image says otherwise (0.3 mm ahead of a tip
that sticks while the needle advances, at 1 mm/s). Successive differences measure the noise and
not the slow errors of the model the filter is there to learn: white noise of variance s gives s, a
bias that drifts by d per frame adds only d^2 / 2. The estimator weighs each fused observation by the
smaller of the configured noise and this scatter (floored at half a pixel, scaled by 1 / confidence^2
like the configured one); the gate and the plausibility checks keep the configured noise, so what is
accepted does not change, only how much the estimate leans on it. The slip test (control/slip.py) uses
its part along the axis.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

WEIGHT = 1.0 / 30.0    # of a new difference in the running mean: about 1 s of frames at 30 fps


@dataclass(frozen=True)
class InnovationScatter:
    last: Optional[tuple] = None          # the previous fused innovation (x, z), m
    covariance: Optional[tuple] = None    # running half mean of d d^T, ((xx, xz), (xz, zz)), m^2

    def add(self, innovation: np.ndarray) -> "InnovationScatter":
        """After a fused observation with this innovation (x, z, m)."""
        innovation = np.asarray(innovation, dtype=float)
        if self.last is None:
            return InnovationScatter(tuple(innovation), self.covariance)
        d = innovation - np.asarray(self.last)
        half = 0.5 * np.outer(d, d)
        covariance = half if self.covariance is None else \
            np.asarray(self.covariance) + WEIGHT * (half - np.asarray(self.covariance))
        return InnovationScatter(tuple(innovation), tuple(map(tuple, covariance)))

    def restart(self) -> "InnovationScatter":
        """After a jump that is not noise (a slip) or a new track: the next difference would hold it."""
        return InnovationScatter(None, self.covariance)

    def matrix(self) -> Optional[np.ndarray]:
        return None if self.covariance is None else np.asarray(self.covariance)

    def along(self, u: np.ndarray) -> Optional[float]:
        """Its variance along the unit in-image direction u (x, z), m^2."""
        c = self.matrix()
        return None if c is None else float(u @ c @ u)
