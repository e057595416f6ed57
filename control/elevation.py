"""Where the tip is in elevation, from its echo: a B-mode image does not show how far the tip is from
the imaging plane, but the tip's echo falls with that distance (the beam's elevation profile), so
echoes measured at several probe elevations locate it.

Model: on a log-compressed image the echo contrast (grey levels, perception/echo.py) of a point at
elevation y seen by a probe at elevation p is close to a parabola, G = a - c (p - y)^2, from its
peak until it sinks into the tissue's own speckle near the edge of the slice. A least-squares fit
of G over the probe elevations of the last `window` seconds (with a level that may drift linearly
in time) gives the vertex y. Nothing here reads
the beam: the curvature c is fitted from the echoes themselves, with a prior that starts from the
brightest echo seen and the probe's slice thickness (the echo falls to the tissue level at the
slice edge) and follows every fit that spans enough elevation. The probe elevations come from the
probe's sweep while searching and from a small dither (`dither_amplitude`) while inserting.

Drift: bevel bending with a rolled bevel moves the tip out of the plane as the needle advances, at
a rate per metre of insertion that changes only slowly with depth. `drift_rate` fits it from the
elevation fixes over the last `drift_travel` of insertion; the estimator predicts with it (and
removes it from the samples of one fit), the supervisor leads the probe with it and starts a search
on the side it points to.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
from pydantic import Field

from needle.config import StrictModel


class ElevationConfig(StrictModel):
    window: float = Field(1.0, gt=0, description="echo samples of this many seconds make one fit, s")
    min_samples: int = Field(6, ge=3, description="fewest samples above the floor for a fit")
    echo_floor: float = Field(15.0, ge=0, description="samples with a weaker echo (grey levels) are left out: "
                                                       "the tip is in the speckle there, off the parabola")
    relative_floor: float = Field(0.2, ge=0, lt=1,
                                  description="... and samples weaker than this fraction of the window's strongest")
    echo_noise: float = Field(3.0, gt=0, description="least echo noise assumed for one sample, grey levels")
    curvature_prior_sigma: float = Field(0.3, gt=0, description="relative uncertainty of the curvature prior")
    level_drift_sigma: float = Field(30.0, gt=0,
                                     description="prior 1-sigma of the echo level's drift in time, grey levels/s (it "
                                                 "keeps a one-way sweep, whose elevation follows time, identifiable)")
    curvature_spread: float = Field(0.3e-3, gt=0,
                                    description="a fit whose probe elevations spread (std) this much updates "
                                                "the curvature prior, m")
    curvature_follow: float = Field(0.3, gt=0, le=1, description="weight of such a fit in the prior")
    max_extrapolation: float = Field(1.2e-3, ge=0,
                                     description="a vertex further than this outside the sampled elevations is "
                                                 "not trusted, m")
    min_sigma: float = Field(0.03e-3, gt=0, description="least 1-sigma of one fix, m")
    dither_amplitude: float = Field(0.1e-3, ge=0, description="probe elevation dither while inserting, m")
    dither_period: float = Field(1.0, gt=0, description="s")
    max_axis_elevation: float = Field(1.0, ge=0, le=1,
                                      description="echoes locate the tip only while the calibrated insertion axis "
                                                  "is this close to the imaging plane (|elevation component| of its "
                                                  "unit direction; 1: at any angle). The echo is the brightest spot "
                                                  "within 5 px of the tracked tip, so a crossing needle's shaft, cut "
                                                  "by the slice behind the tip, enters it only when the plane is "
                                                  "close to the tip; lower this (0.2 ~ 12 deg) for a scanner on which "
                                                  "that cut outshines the tip")
    drift_travel: float = Field(8e-3, gt=0, description="insertion over which the drift rate is fitted, m")
    drift_min_travel: float = Field(3e-3, gt=0, description="least insertion spanned by the fixes of a drift fit, m")
    drift_significance: float = Field(2.0, gt=0,
                                      description="a drift rate counts only beyond this many of its standard errors")
    max_drift_rate: float = Field(0.3, gt=0, description="largest elevation drift per metre of insertion, m/m")


@dataclass(frozen=True)
class EchoSample:
    t: float          # acquisition time, s
    probe_y: float    # probe elevation (imaging plane) in W, m
    travel: float     # how far along the axis the tip has cut (the lag model's; control/stick.py adds the
                      # deficit the image shows before a fit), m
    echo: float       # echo contrast, grey levels
    travel_variance: float = 0.0   # of `travel`, m^2
    seen: float = math.nan         # the travel the image shows (the lag model's plus the box's along-path
                                   # offset), m; NaN where the image does not see along the axis
    seen_sigma: float = 0.0        # the box's noise along the axis, m


@dataclass(frozen=True)
class ElevationFix:
    y: float            # tip elevation in W at the newest sample (at its travel), m
    variance: float     # m^2
    samples: int
    spread: float       # std of the samples' probe elevations, m
    curvature: float    # fitted c, grey levels per m^2 (> 0)
    peak: float         # fitted a, grey levels


@dataclass(frozen=True)
class DriftFix:
    depth: float        # needle depth of the fix, m
    y: float            # elevation of the tip from the kinematic tip at that depth, m
    variance: float     # m^2


def echo_locates_tip(direction: np.ndarray, cfg: ElevationConfig) -> bool:
    """Whether the echo's elevation profile is taken to peak at the tip for a needle inserted along
    `direction` (unit, W): near the imaging plane the tip is the end of a line lying in the slice;
    crossing the plane, the slice also meets the shaft wherever it passes behind the tip, which the
    echo (measured within a few px of the tracked tip) sees only near the tip's own elevation."""
    return abs(float(np.asarray(direction, float)[1])) <= cfg.max_axis_elevation


def prior_curvature(peak_echo: float, half_slice: float) -> float:
    """Starting curvature: the echo falls from its peak to the tissue level at the slice edge."""
    return max(peak_echo, 1.0) / half_slice ** 2


def fit_elevation(samples: Sequence[EchoSample], curvature_prior: float, drift: float,
                  cfg: ElevationConfig) -> Optional[ElevationFix]:
    """The vertex of the echo parabola over `samples` (the newest last), or None where they do not
    locate it. `drift` (the tip's elevation change per metre of travel: the insertion axis's own
    elevation component and the bending drift) moves each sample's probe elevation to the newest
    sample's travel first, so a tip moving in elevation during the window does not smear the fit.
    The travel is the tip's own, not the encoder's: a tip that sticks while the needle advances (and
    then slips) stays at one elevation, and moving its samples by the encoder's travel would put the
    fix ahead of it by the axis's elevation share of what the tissue held back."""
    if not samples:
        return None
    newest = samples[-1]
    g = np.array([s.echo for s in samples], float)
    ok = np.isfinite(g)
    if not ok.any():
        return None
    floor = max(cfg.echo_floor, cfg.relative_floor * float(g[ok].max()))
    keep = ok & (g >= floor)
    if int(keep.sum()) < cfg.min_samples:
        return None
    p = np.array([s.probe_y - drift * (s.travel - newest.travel) for s in samples], float)[keep]
    g = g[keep]
    centre = float(p.mean())
    x = p - centre
    spread = float(x.std())
    age = np.array([s.t - newest.t for s in samples], float)[keep]
    # G = a + k age + b x + e x^2 with the prior e ~ -curvature_prior. The echo's level drifts as the
    # tip goes deeper (attenuation, the shaft's angle to the beam); left out, a drift over a dither
    # period would read as a slope, i.e. as an elevation offset; a prior keeps it small, since a one-way
    # sweep moves with time and could not tell the two apart. Weights 1/noise^2 after a first pass.
    A = np.stack([np.ones_like(x), age, x, x * x], axis=1)
    prior_sigma = cfg.curvature_prior_sigma * curvature_prior
    noise = cfg.echo_noise
    for _ in range(2):
        info = A.T @ A / noise ** 2
        rhs = A.T @ g / noise ** 2
        info[1, 1] += 1.0 / cfg.level_drift_sigma ** 2
        info[3, 3] += 1.0 / prior_sigma ** 2
        rhs[3] += -curvature_prior / prior_sigma ** 2
        try:
            cov = np.linalg.inv(info)
        except np.linalg.LinAlgError:
            return None
        a, k, b, e = cov @ rhs
        residual = g - A @ np.array([a, k, b, e])
        dof = max(1, len(g) - 4)
        noise = max(cfg.echo_noise, float(np.sqrt(residual @ residual / dof)))
    if not e < 0.0:
        return None
    offset = -b / (2.0 * e)
    if not (x.min() - cfg.max_extrapolation <= offset <= x.max() + cfg.max_extrapolation):
        return None
    grad = np.array([0.0, 0.0, -1.0 / (2.0 * e), b / (2.0 * e * e)])
    # the fix is the tip's elevation at the newest sample's travel: that travel's noise moves it whole
    variance = max(float(grad @ cov @ grad) + drift ** 2 * newest.travel_variance, cfg.min_sigma ** 2)
    return ElevationFix(y=centre + float(offset), variance=variance, samples=int(len(g)), spread=spread,
                        curvature=float(-e), peak=float(a - b * b / (4.0 * e)))


def follow_curvature(prior: float, fix: ElevationFix, cfg: ElevationConfig) -> float:
    """The curvature prior after a fix: a fit that spans enough elevation pulls it towards its own."""
    if fix.spread < cfg.curvature_spread:
        return prior
    return prior + cfg.curvature_follow * (fix.curvature - prior)


def drift_rate(fixes: Sequence[DriftFix], cfg: ElevationConfig) -> float:
    """Elevation drift per metre of insertion from fixes over the last `drift_travel` (weighted
    straight-line fit of y over depth); 0 where they span too little insertion or the slope is not
    significant (its standard error from the fixes' scatter, or from their variances where larger:
    fixes that share samples scatter less than they are uncertain). Bounded by `max_drift_rate`: the
    estimator predicts with it, and a runaway rate would carry the estimate off."""
    if len(fixes) < 3:
        return 0.0
    s = np.array([f.depth for f in fixes])
    if float(s.max() - s.min()) < cfg.drift_min_travel:
        return 0.0
    y = np.array([f.y for f in fixes])
    w = 1.0 / np.array([f.variance for f in fixes])
    sm = float(np.sum(w * s) / w.sum())
    ym = float(np.sum(w * y) / w.sum())
    denom = float(np.sum(w * (s - sm) ** 2))
    if not denom > 0.0:
        return 0.0
    rate = float(np.sum(w * (s - sm) * (y - ym)) / denom)
    residual = y - (ym + rate * (s - sm))
    scatter = float(np.sum(w * residual ** 2)) / max(1, len(fixes) - 2)
    standard_error = math.sqrt(max(scatter, 1.0) / denom)
    if abs(rate) < cfg.drift_significance * standard_error:
        return 0.0
    return float(np.clip(rate, -cfg.max_drift_rate, cfg.max_drift_rate))


def keep_recent(fixes: tuple, depth: float, cfg: ElevationConfig) -> tuple:
    """The drift fixes within `drift_travel` of insertion behind `depth`."""
    return tuple(f for f in fixes if depth - f.depth <= cfg.drift_travel)


def dither(t: np.ndarray | float, cfg: ElevationConfig) -> np.ndarray | float:
    """Probe elevation dither at time(s) t, m: a sinusoid the echo fit needs to see both flanks."""
    return cfg.dither_amplitude * np.sin(2.0 * math.pi * np.asarray(t, float) / cfg.dither_period)
