"""How far the tip has fallen behind the needle (its stick-slip deficit) over the echo window.

Friction holds the tip while the needle advances, so its deficit D (how far the tip is behind where
the lag model puts it, along the axis) grows by the needle's advance; then the tissue gives and the
tip jumps forward, D falls back to about zero. The image sees the tip's along-axis position, but a
needle crossing the imaging plane shows only a fraction of its axis in the plane, so one frame
measures it with a tenth of a millimetre of noise or more: taken frame by frame, that noise smears
the echo's samples over the beam (control/elevation.py); shrunk towards the encoder's travel, each
stick shows only in part, and the elevation fix runs ahead of a held tip by the rest.

Here the window's samples are smoothed together under that model (a hidden Markov chain on a grid of
deficits, forward-backward): each frame either sticks (D grows by the lag model's advance of the
needle) or slips (D is released to about zero), with the hazard of a tissue whose releases are
spread uniformly up to the calibrated slip allowance (`plausibility.slip_allowance`, 1.5 times the
deficit the calibration insertion measured, never below the 0.5 mm default). The image gives
y_i = c - D_i + noise, with c (the offset of a tip with no deficit: bending and calibration errors)
constant over the window and found by expectation-maximisation. The result is the deficit of every
sample, posterior mean and variance. A precise tracker shows each stick and each slip; a noisy one
leaves the model's expectation, a travel that follows the encoder's; no deficit allowed (allowance 0)
leaves the encoder's travel. A tip that cuts smoothly reads as one that slips often by little: a second,
smoothly cutting regime in the chain served such tissue better but, on the development seeds' stick-
slip, took the sticks for cutting (elevation RMS 0.131 -> 0.147 mm), so the chain has none.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

BINS = 32                 # grid of deficits over [0, GRID_REACH * allowance]
GRID_REACH = 1.25         # room above the allowance for a deficit the calibration under-measured
HAZARD_FLOOR = 0.01       # least chance per frame of a release (a tissue that gives early)
RELEASE = (0.7, 0.3)      # a slip leaves the deficit in the lowest two bins, in these shares
MISMATCH = 0.1            # share of each transition spread to the neighbouring bins (model error)
EM_ITERATIONS = 3


def deficit_posterior(kinematic, seen, sigma, allowance: float) -> tuple[np.ndarray, np.ndarray]:
    """Posterior mean and variance (m, m^2) of the tip's deficit at each sample of a window (oldest
    first). `kinematic`: the lag model's travel of the tip (encoder depth less the modelled lag) per
    sample; `seen`: the travel the image shows (the same plus the along-path offset of the box);
    `sigma`: the image's noise along the axis per sample (scalar or per sample), m."""
    kinematic = np.asarray(kinematic, float)
    y = np.asarray(seen, float) - kinematic
    n = len(y)
    if n == 0 or not allowance > 0.0:
        return np.zeros(n), np.zeros(n)
    grid = np.linspace(0.0, GRID_REACH * allowance, BINS)
    sigma = np.broadcast_to(np.maximum(np.asarray(sigma, float), 1e-9), (n,))
    T = np.stack([_step(float(d), float(allowance)) for d in np.diff(kinematic)]) if n > 1 else \
        np.zeros((0, BINS, BINS))
    c = float(np.mean(y)) + allowance / 2.0      # the deficit's mean under the uniform release
    for _ in range(EM_ITERATIONS):
        likelihood = np.exp(-0.5 * ((y[:, None] - (c - grid[None, :])) / sigma[:, None]) ** 2) + 1e-300
        posterior = _forward_backward(likelihood, T)
        mean = posterior @ grid
        c = float(np.mean(y + mean))
    variance = np.maximum(posterior @ grid ** 2 - mean ** 2, 0.0)
    return mean, variance


@lru_cache(maxsize=512)
def _step(advance: float, allowance: float) -> np.ndarray:
    """One step's transitions (BINS, BINS, row-stochastic), cached: the window slides one frame at a
    time, so all but the newest step of a window were built for the frame before."""
    grid = np.linspace(0.0, GRID_REACH * allowance, BINS)
    T = _blurred(_sticking(advance, grid, allowance))
    T.flags.writeable = False
    return T


def _sticking(advance: float, grid: np.ndarray, allowance: float) -> np.ndarray:
    """Stick (the deficit grows by the advance) or release (to about zero)."""
    h = grid[1] - grid[0]
    forward = max(advance, 0.0)
    # a release comes at a deficit spread uniformly up to the allowance: of those not yet released at
    # D, the share that goes within the next `forward` of advance
    hazard = np.clip(forward / np.maximum(allowance - grid, h), HAZARD_FLOOR, 1.0)
    hazard = np.where(grid >= allowance, 1.0, hazard)
    if forward <= 0.0:
        hazard = np.zeros_like(grid)                     # a held or withdrawn needle pulls nothing loose
    target = np.clip(grid + advance, 0.0, None)          # withdrawal takes the tip back at once
    hazard = np.where(target > grid[-1], 1.0, hazard)
    T = _moved(target, 1.0 - hazard, grid)
    T[:, 0] += hazard * RELEASE[0]
    T[:, 1] += hazard * RELEASE[1]
    return T


def _moved(target: np.ndarray, share: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Transitions (BINS, BINS) that move `share` of each bin's mass to the deficit `target` (per
    bin), split between the two grid bins around it."""
    bins = len(grid)
    position = np.minimum(target, grid[-1]) / (grid[1] - grid[0])
    low = np.minimum(np.floor(position).astype(int), bins - 1)
    high = np.minimum(low + 1, bins - 1)
    frac = position - low
    rows = np.arange(bins)
    T = np.zeros((bins, bins))
    np.add.at(T, (rows, low), share * (1.0 - frac))
    np.add.at(T, (rows, high), share * frac)
    return T


def _blurred(T: np.ndarray) -> np.ndarray:
    """Spread MISMATCH of each transition to the neighbouring bins (model error), rows re-normalised."""
    spread = (1.0 - MISMATCH) * T
    spread[:, 1:] += 0.5 * MISMATCH * T[:, :-1]
    spread[:, :-1] += 0.5 * MISMATCH * T[:, 1:]
    spread[:, 0] += 0.5 * MISMATCH * T[:, 0]       # what would fall off the grid stays at its edges
    spread[:, -1] += 0.5 * MISMATCH * T[:, -1]
    return spread / spread.sum(axis=1, keepdims=True)


def _forward_backward(likelihood: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Smoothed state probabilities (samples, BINS), from a uniform start."""
    n, bins = likelihood.shape
    alpha = np.empty((n, bins))
    alpha[0] = likelihood[0] / likelihood[0].sum()
    for i in range(1, n):
        a = (alpha[i - 1] @ T[i - 1]) * likelihood[i]
        alpha[i] = a / a.sum()
    beta = np.ones((n, bins))
    for i in range(n - 2, -1, -1):
        b = T[i] @ (likelihood[i + 1] * beta[i + 1])
        beta[i] = b / b.sum()
    posterior = alpha * beta
    return posterior / posterior.sum(axis=1, keepdims=True)
