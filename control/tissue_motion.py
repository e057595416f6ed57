"""Tissue motion as the image shows it, and how much of it the embedded tip follows.

Breathing moves the tissue, and the tissue carries the needle tip embedded in it; the needle's base
is held by the stage, so the tip follows only part of the motion (more the deeper it is embedded).
The encoder kinematics know nothing of this: a tip moved back along the axis by the tissue looks
like a tip that does not move with the needle, and the filter's slow offset cannot follow a motion
of a few millimetres per second.

What a bench can see: the in-plane displacement of the tissue around the target (the tracked target,
scenarios/run/target_tracking.py), given to the control loop with each image. The estimator works in
tissue-at-rest coordinates: an observation is moved back by `coupling * displacement` before
anything else looks at it, and the estimate is moved forward by it again. The coupling is fitted
from the observations themselves: over the last `window` seconds, the observed tip minus the
encoder-kinematic tip is regressed on the tissue displacement, next to a constant and a slope in
needle depth (calibration error, bending, compression), with a prior around `coupling_prior`.
Nothing here reads the simulated world.
"""
from __future__ import annotations

from collections import deque
import numpy as np
from pydantic import Field

from needle.config import StrictModel


class TissueMotionConfig(StrictModel):
    window: float = Field(6.0, gt=0, description="observations of this many seconds fit the coupling, s "
                                                 "(longer than a breathing period)")
    coupling_prior: float = Field(0.5, ge=0, le=1, description="fraction of the tissue displacement the tip is "
                                                                "assumed to follow before the fit knows better")
    coupling_prior_sigma: float = Field(0.3, gt=0, description="1-sigma of that prior")
    residual_sigma: float = Field(0.15e-3, gt=0, description="scatter of one observation about the fit "
                                                              "(tracker noise, slips), m")
    history: float = Field(8.0, gt=0, description="displacements kept, s")
    extrapolation: float = Field(0.2, ge=0, description="a displacement is extrapolated at most this far past the "
                                                        "newest image, s")
    velocity_span: float = Field(0.2, gt=0, description="the tissue velocity is the slope over this span, s")


class TissueMotion:
    """Feed the displacement with each image (`add`) and the observed tip's residual from the
    encoder kinematics with each fused observation (`add_residual`); read `coupling`, `at(t)` and
    `velocity(t)`."""

    def __init__(self, cfg: TissueMotionConfig | None = None):
        self.cfg = cfg or TissueMotionConfig()
        self._t: deque = deque()
        self._d: deque = deque()
        self._fit: deque = deque()      # (t, depth, residual x, residual z, displacement x, displacement z)
        self.coupling = self.cfg.coupling_prior

    @property
    def seen(self) -> bool:
        return bool(self._t)

    def add(self, t: float, displacement) -> None:
        """The tissue's in-plane displacement (W, m; its elevation is not seen) in the image of time t."""
        d = np.asarray(displacement, float).copy()
        d[1] = 0.0
        if self._t and t <= self._t[-1]:
            if t == self._t[-1]:
                self._d[-1] = d
            return
        self._t.append(float(t))
        self._d.append(d)
        while len(self._t) > 2 and self._t[1] < t - self.cfg.history:
            self._t.popleft()
            self._d.popleft()

    def at(self, t: float) -> np.ndarray:
        """The displacement at time t (interpolated; past the newest image, extrapolated with the
        tissue's velocity for at most `extrapolation`)."""
        if not self._t:
            return np.zeros(3)
        times = np.fromiter(self._t, float)
        if t >= times[-1]:
            return self._d[-1] + self.velocity(t) * min(t - times[-1], self.cfg.extrapolation)
        if t <= times[0]:
            return self._d[0].copy()
        values = np.array(self._d)
        return np.array([np.interp(t, times, values[:, k]) for k in range(3)])

    def velocity(self, t: float) -> np.ndarray:
        """The tissue's velocity (least-squares slope over the last `velocity_span` before t), m/s."""
        if len(self._t) < 2:
            return np.zeros(3)
        times = np.fromiter(self._t, float)
        keep = (times <= t + 1e-9) & (times >= min(t, times[-1]) - self.cfg.velocity_span)
        if keep.sum() < 2:
            return np.zeros(3)
        tt = times[keep] - times[keep].mean()
        if not (tt @ tt) > 0.0:
            return np.zeros(3)
        values = np.array(self._d)[keep]
        return (tt @ (values - values.mean(axis=0))) / (tt @ tt)

    def tip_shift(self, t: float) -> np.ndarray:
        """How far the tissue has carried the tip at time t (W, m)."""
        return self.coupling * self.at(t)

    def add_residual(self, t: float, depth: float, residual) -> None:
        """A fused observation's tip minus the encoder-kinematic tip at its depth (W, m): refits the
        coupling over the window."""
        if not self._t:
            return
        r, d = np.asarray(residual, float), self.at(t)
        self._fit.append((float(t), float(depth), r[0], r[2], d[0], d[2]))
        while self._fit and self._fit[0][0] < t - self.cfg.window:
            self._fit.popleft()
        self.coupling = self._fitted()

    def _fitted(self) -> float:
        """Least squares of the residual (x and z) on [1, depth, coupling * displacement], each axis
        with its own constant and depth slope, one coupling for both, with the prior on the coupling."""
        cfg = self.cfg
        rows = np.array(self._fit)
        if len(rows) < 4:
            return self.coupling
        depth = rows[:, 1] - rows[:, 1].mean()
        n = len(rows)
        # unknowns: a_x, b_x, a_z, b_z, c
        A = np.zeros((2 * n, 5))
        A[:n, 0], A[:n, 1], A[:n, 4] = 1.0, depth, rows[:, 4]
        A[n:, 2], A[n:, 3], A[n:, 4] = 1.0, depth, rows[:, 5]
        y = np.concatenate([rows[:, 2], rows[:, 3]])
        w = 1.0 / cfg.residual_sigma ** 2
        info = w * A.T @ A
        rhs = w * A.T @ y
        info[4, 4] += 1.0 / cfg.coupling_prior_sigma ** 2
        rhs[4] += cfg.coupling_prior / cfg.coupling_prior_sigma ** 2
        try:
            solution = np.linalg.solve(info, rhs)
        except np.linalg.LinAlgError:
            return self.coupling
        return float(np.clip(solution[4], 0.0, 1.0))
