"""The needle stage's calibration from what a bench measures: a registration (hand-eye) of the
insertion axis with its stated errors, refined by a short calibration insertion.

The calibration insertion advances the needle a few millimetres at a constant speed and then dwells,
while the probe images it. Its inputs are the encoder depth at every drive cycle and the tracked tip
in W (image pixel -> probe frame -> W through the probe encoders) on every confident frame. Nothing
here knows the bench's true parameters.

The image measures the tip only in the imaging plane (lateral x and depth z of P, which is parallel
to W); its elevation is the probe's, to within the beam. So the insertion fits the in-plane heading
of the axis and its in-plane intercept, and the elevation component of the direction and entry stays
the registration's. The tissue's axial lag (the tip's cut length follows the stage depth through a
first-order lag, see control.kinematics.AxialLag) shows as the tip going on after the stage stops: its
time constant is the one whose lag-filtered stage depth explains the tracked tip best.

Stick-slip (friction holds the tip while the stage goes on, then the tissue gives and the tip jumps)
shows as a sawtooth of the tracked tip about that line, along the axis: the tip falls behind by up to
one slip, then catches up. Its height, less the tracker's own along-axis scatter, is the deficit
the controller must allow before it reads a tip that has stopped moving as a false lock
(`NeedleCalibration.stick_slip`; scenarios/run/control_setup.py turns it into the budgets).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from needle.control.plausibility import MIN_IN_IMAGE

# Lag time constants tried, s (the fit is a 1-D search; 10 ms resolution is far below what the
# tracker's noise lets a 2 s dwell resolve).
LAG_GRID = np.round(np.arange(0.0, 2.0001, 0.01), 4)
# Components of W the image measures (P's axes are parallel to W's): lateral x and depth z.
IN_PLANE = (0, 2)
# Above this in-plane residual (m, or twice the tracker's own scatter at rest) the tip's motion is not a
# first-order lag of the stage (the shipped tracker gives ~0.1 mm on a smooth insertion, 1.5 mm
# stick-slip steps ~0.4 mm).
LAG_RESIDUAL_LIMIT = 0.25e-3
# Above this (m, or 4 times the tracker's scatter at rest) the tracked points do not lie on a line at
# all (a lost or confused tracker): no fit.
LINE_RESIDUAL_LIMIT = 0.6e-3
# A fitted heading further from the registration than this many of its stated sigmas, plus what bending
# turns the tip's path by at the calibration depth (5 deg: 4 /m at 20 mm), is not believed.
HEADING_SIGMAS = 3.0
MIN_DIRECTION_SIGMA_DEG = 0.5
BEND_ALLOWANCE_DEG = 5.0
# The sawtooth's height is read between these quantiles of the along-axis residual (robust to a few
# frames locked elsewhere; a uniform sawtooth of height S spans 0.96 S between them), less this many
# along-axis tracker sigmas (what Gaussian scatter alone spans between the same quantiles).
SLIP_QUANTILES = (0.02, 0.98)
SLIP_NOISE_SIGMAS = 4.1


@dataclass(frozen=True)
class Registration:
    """The insertion axis as the bench's registration reports it, with its stated 1-sigma errors."""

    entry: tuple[float, float, float]
    direction: tuple[float, float, float]
    entry_sigma: float = 1e-3
    direction_sigma_deg: float = 1.5


@dataclass(frozen=True)
class CalibrationInsertion:
    """What the calibration insertion recorded: the encoder depth at every drive cycle, and the
    tracked tip in W at the frames whose confidence passed (time, point)."""

    encoder_t: np.ndarray          # (N,) s
    encoder_depth: np.ndarray      # (N,) m
    tip_t: np.ndarray              # (M,) s
    tip_world: np.ndarray          # (M, 3) m

    @classmethod
    def from_lists(cls, encoder_t: Sequence[float], encoder_depth: Sequence[float],
                   tip_t: Sequence[float], tip_world: Sequence[Sequence[float]]) -> "CalibrationInsertion":
        return cls(np.asarray(encoder_t, float), np.asarray(encoder_depth, float), np.asarray(tip_t, float),
                   np.asarray(tip_world, float).reshape(-1, 3))


@dataclass(frozen=True)
class NeedleCalibration:
    """The needle calibration the controller is given."""

    entry_point: tuple[float, float, float]
    direction: tuple[float, float, float]
    lag_time: float                       # s
    method: str                           # "registration" or "insertion"
    samples: int = 0                      # tracked frames the insertion fitted
    residual_rms: float | None = None     # m, in-plane residual of the fit
    notes: tuple[str, ...] = field(default_factory=tuple)
    stick_slip: float | None = None       # m, the largest stick-slip deficit the insertion saw (None: not measured)

    def as_dict(self) -> dict:
        return {"method": self.method, "entry_point_mm": [1e3 * v for v in self.entry_point],
                "direction": list(self.direction), "lag_time_s": self.lag_time, "samples": self.samples,
                "residual_rms_mm": None if self.residual_rms is None else 1e3 * self.residual_rms,
                "stick_slip_mm": None if self.stick_slip is None else 1e3 * self.stick_slip,
                "notes": list(self.notes)}


def from_registration(registration: Registration, lag_time: float, note: str = "") -> NeedleCalibration:
    """The registration alone (no calibration insertion): the lag is the given prior."""
    direction = np.asarray(registration.direction, float)
    direction /= np.linalg.norm(direction)
    return NeedleCalibration(tuple(float(v) for v in registration.entry), tuple(float(v) for v in direction),
                             float(lag_time), "registration", notes=(note,) if note else ())


def lag_filtered(t: np.ndarray, depth: np.ndarray, tau: float) -> np.ndarray:
    """The cut length a first-order axial lag of time constant tau makes of the stage depth
    (starting settled), sampled at the encoder times."""
    if tau <= 0 or len(depth) == 0:
        return depth.copy()
    out = np.empty_like(depth)
    out[0] = depth[0]
    decay = np.exp(-np.diff(t) / tau)
    for k in range(1, len(depth)):
        out[k] = depth[k] + (out[k - 1] - depth[k]) * decay[k - 1]
    return out


def _fit_in_plane(s: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
    """Line p = a + b s through the in-plane components, robust to the tracker's outliers (a frame
    locked on something else): least squares, then again without the points beyond 3 robust sigmas.
    (a, b, residual rms of the points kept, which points were kept)."""
    design = np.stack([np.ones_like(s), s], axis=1)
    keep = np.ones(len(s), dtype=bool)
    for _ in range(2):
        coeffs, *_ = np.linalg.lstsq(design[keep], points[keep], rcond=None)
        distance = np.linalg.norm(points - design @ coeffs, axis=1)
        # never trims the tracker's own scatter (or a stick-slip step): only points further off than a
        # misplaced tip would be
        sigma = 1.4826 * float(np.median(distance[keep]))
        keep = distance <= max(3.0 * sigma, LINE_RESIDUAL_LIMIT)
        if keep.sum() < 3:
            keep = np.ones(len(s), dtype=bool)
            break
    coeffs, *_ = np.linalg.lstsq(design[keep], points[keep], rcond=None)
    residual = points[keep] - design[keep] @ coeffs
    return coeffs[0], coeffs[1], float(np.sqrt(np.mean(np.sum(residual ** 2, axis=1)))), keep


def fit_insertion(record: CalibrationInsertion, registration: Registration, lag_prior: float,
                  min_samples: int = 20, min_travel: float = 1e-3) -> NeedleCalibration:
    """The calibration from the insertion's record, the registration where the image cannot see.
    Too few tracked frames or too little travel leaves the registration and `lag_prior` (and says so)."""
    reg = from_registration(registration, lag_prior)
    if len(record.tip_t) < min_samples:
        return _fallback(reg, f"calibration insertion: {len(record.tip_t)} tracked frames (< {min_samples}); "
                              "the registration is used and the lag is not identified")
    travel = float(np.ptp(record.encoder_depth)) if len(record.encoder_depth) else 0.0
    if travel < min_travel:
        return _fallback(reg, f"calibration insertion: {travel * 1e3:.2f} mm of travel (< {min_travel * 1e3:g} mm); "
                              "the registration is used and the lag is not identified")
    points = record.tip_world[:, IN_PLANE]
    best = None
    for tau in LAG_GRID:
        cut = np.interp(record.tip_t, record.encoder_t, lag_filtered(record.encoder_t, record.encoder_depth, tau))
        a, b, rms, keep = _fit_in_plane(cut, points)
        if best is None or rms < best[0] - 1e-12:
            best = (rms, float(tau), a, b, keep, cut)
    rms, tau, intercept, slope, keep, cut = best
    notes = []
    scatter = _rest_scatter(record)
    line_limit = max(LINE_RESIDUAL_LIMIT, 4.0 * scatter)
    lag_limit = max(LAG_RESIDUAL_LIMIT, 2.0 * scatter)
    if rms > line_limit:
        return _fallback(from_registration(registration, lag_prior),
                         f"calibration insertion: residual {rms * 1e3:.2f} mm (> {line_limit * 1e3:.2f} mm): the "
                         "tracked points do not lie on an insertion line (not the tip); the registration and the lag "
                         "prior are used")
    if rms > lag_limit:
        # the tip does not follow the stage through a first-order lag (stick-slip jumps, a tracker that
        # wanders): the best time constant then fits the steps, not the tissue's compression
        notes.append(f"calibration insertion: residual {rms * 1e3:.2f} mm (> {lag_limit * 1e3:.2f} mm): the tip's "
                     f"motion is no first-order lag, the lag is not identified (prior {lag_prior:g} s)")
        tau = float(lag_prior)
        cut = np.interp(record.tip_t, record.encoder_t, lag_filtered(record.encoder_t, record.encoder_depth, tau))
        intercept, slope, _, keep = _fit_in_plane(cut, points)
    reg_direction = np.asarray(reg.direction)
    reg_entry = np.asarray(reg.entry_point)
    heading = slope / max(float(np.linalg.norm(slope)), 1e-12)
    # the in-plane part of the unit direction keeps the registration's length; the elevation component
    # (what the image cannot measure) stays the registration's
    in_plane_length = float(np.sqrt(max(1.0 - reg_direction[1] ** 2, 0.0)))
    direction = reg_direction.copy()
    direction[list(IN_PLANE)] = in_plane_length * heading
    direction /= np.linalg.norm(direction)
    # intercept for the unit direction: the tip = entry + direction * cut length; the fitted slope's
    # length (below 1 with axial loss) is left to the estimator's offset, as bending is
    entry = reg_entry.copy()
    entry[list(IN_PLANE)] = np.median(points - np.outer(cut, direction[list(IN_PLANE)]), axis=0)
    turn = float(np.degrees(np.arccos(np.clip(direction @ reg_direction, -1.0, 1.0))))
    limit = HEADING_SIGMAS * max(registration.direction_sigma_deg, MIN_DIRECTION_SIGMA_DEG) + BEND_ALLOWANCE_DEG
    if turn > limit:
        # the insertion disagrees with the registration by far more than its stated error: the tracked
        # points are not the tip's (a lost or confused tracker), so they are not believed
        return _fallback(from_registration(registration, lag_prior),
                         f"calibration insertion: its heading is {turn:.1f} deg from the registration's (> {limit:.1f} "
                         f"deg: {HEADING_SIGMAS:g} times its stated error plus {BEND_ALLOWANCE_DEG:g} deg of bending): the "
                         "registration and the lag prior are used")
    slip = stick_slip_deficit(cut, points, intercept, slope, keep)
    return NeedleCalibration(tuple(float(v) for v in entry), tuple(float(v) for v in direction), tau, "insertion",
                             samples=int(len(record.tip_t)), residual_rms=rms, notes=tuple(notes), stick_slip=slip)


def stick_slip_deficit(cut: np.ndarray, points: np.ndarray, a: np.ndarray, b: np.ndarray,
                       keep: np.ndarray) -> float | None:
    """The height of the tracked tip's sawtooth along the axis, m (0: a smooth insertion; None: the image
    cannot see the motion along the axis, a needle across the imaging plane).

    `cut`: the lag-filtered stage depth at the tracked frames, `points`: their in-plane tip positions,
    `a`, `b`, `keep`: the line _fit_in_plane fitted to them and the points it kept.
    The along-axis residual about the fitted line p = a + b cut, in units of cut length, spans the
    slips; its spread over the last quarter of the frames (the dwell, where the tip stands still)
    is the tracker's own. Only the points the line fit kept count (a frame locked elsewhere is no
    slip). A tracker whose scatter is as large as the slips reads less than them (its noise is
    subtracted): the budgets then stay the configured ones, the safe side."""
    if float(b @ b) < MIN_IN_IMAGE:
        return None      # the residual along the axis would be the tracker's scatter magnified
    length = float(np.linalg.norm(b))
    along = ((points - (a + np.outer(cut, b))) @ (b / length) / length)[keep]
    tail = along[-max(len(along) // 4, 5):]
    sigma = 1.4826 * float(np.median(np.abs(tail - np.median(tail))))
    lo, hi = np.quantile(along, SLIP_QUANTILES)
    return max(0.0, float(hi - lo) - SLIP_NOISE_SIGMAS * sigma)


def _rest_scatter(record: CalibrationInsertion) -> float:
    """The tracker's own scatter, m: the in-plane spread (robust sigma) of the tracked tip over the last
    quarter of the frames, late in the dwell, where the tip has all but settled. The residual limits
    scale with it (a noisier tracker leaves a larger residual on a smooth insertion)."""
    tail = record.tip_world[-max(len(record.tip_t) // 4, 5):][:, IN_PLANE]
    spread = np.linalg.norm(tail - np.median(tail, axis=0), axis=1)
    return 1.4826 * float(np.median(spread))


def _fallback(reg: NeedleCalibration, note: str) -> NeedleCalibration:
    return NeedleCalibration(reg.entry_point, reg.direction, reg.lag_time, "registration", notes=(note,))
