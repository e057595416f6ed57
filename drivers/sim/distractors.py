"""Seeded draws of what makes a sequence hard to track: tissue-fixed distractors placed around the
needle's path, and the probe's own motion (sway that decorrelates the speckle, elevation drifts that
take the tip out of the imaging plane for 1-5 s).

`hard=False` gives the lighter mix the randomised training data carries; `hard=True` the test
conditions. Placement is relative to the path the needle will cut (World.path_point), in the tissue
frame, so the distractors sit where the tracker looks.
"""
from __future__ import annotations

import math

import numpy as np
from pydantic import Field

from needle.config import StrictModel
from needle.drivers.sim.structures import Cyst, PointReflector, Sheet, Shadower, Structures, Track


class ProbeMotion(StrictModel):
    """The probe's own motion on top of the insertion program, in W, m."""

    sway_amplitude: tuple[float, float, float] = (0.0, 0.0, 0.0)
    sway_period: tuple[float, float, float] = (4.0, 4.0, 4.0)
    sway_phase: tuple[float, float, float] = (0.0, 0.0, 0.0)
    drifts: tuple[tuple[float, float, float], ...] = Field(
        (), description="(t_start, t_end, elevation offset m): the probe drifts out of plane and back")
    ramp: float = Field(0.4, gt=0, description="s to drift out (and back)")

    @property
    def still(self) -> bool:
        return not (any(self.sway_amplitude) or self.drifts)

    def offset(self, t: float) -> np.ndarray:
        out = np.array([a * math.sin(2 * math.pi * t / p + f)
                        for a, p, f in zip(self.sway_amplitude, self.sway_period, self.sway_phase)])
        for start, end, size in self.drifts:
            if start < t < end:
                rise = min(1.0, (t - start) / self.ramp, (end - t) / self.ramp)
                out[1] += size * 0.5 * (1.0 - math.cos(math.pi * rise))
        return out

    def rate(self, t: float, h: float = 1e-3) -> np.ndarray:
        return (self.offset(t + h) - self.offset(t - h)) / (2 * h)


def draw_probe_motion(rng: np.random.Generator, duration: float, beam_half_width: float,
                      hard: bool) -> ProbeMotion:
    """Hard: sway in x/z of 0.3-1.5 mm and in elevation of 0.2-0.6 mm (about the speckle's elevation
    correlation length, so the speckle decorrelates), and elevation drifts of 1.3-2x the beam
    half-width lasting 1-5 s that cover about 6-10 % of the sequence (with shadowing bodies and an
    out-of-plane needle's own excursions the tip is invisible on more) (none in the first 1.5 s).
    Otherwise: sway in half the sequences, one short drift in a third."""
    if hard or rng.random() < 0.5:
        lateral = (0.3e-3, 1.5e-3) if hard else (0.0, 1.0e-3)
        elevation = (0.2e-3, 0.6e-3) if hard else (0.0, 0.4e-3)
        sway = (rng.uniform(*lateral), rng.uniform(*elevation), rng.uniform(*lateral) * 0.5)
        period = tuple(float(rng.uniform(1.5, 6.0)) for _ in range(3))
        phase = tuple(float(rng.uniform(0, 2 * math.pi)) for _ in range(3))
    else:
        sway, period, phase = (0.0, 0.0, 0.0), (4.0, 4.0, 4.0), (0.0, 0.0, 0.0)
    target = rng.uniform(0.06, 0.10) * duration if hard else (rng.uniform(1.0, 3.0) if rng.random() < 1 / 3 else 0.0)
    drifts: list[tuple[float, float, float]] = []
    covered, tries = 0.0, 0
    while covered < target and tries < 50:
        tries += 1
        length = float(min(rng.uniform(1.0, 5.0), target - covered + 0.8)) + 0.8  # + the two ramps
        start = float(rng.uniform(1.5, max(1.5, duration - length - 0.5)))
        if start + length > duration or any(start < e + 1.0 and start + length > s - 1.0 for s, e, _ in drifts):
            continue
        size = float(rng.choice([-1.0, 1.0]) * rng.uniform(1.3, 2.0) * beam_half_width)
        drifts.append((round(start, 3), round(start + length, 3), size))
        covered += length - 0.8
    return ProbeMotion(sway_amplitude=tuple(float(v) for v in sway), sway_period=period, sway_phase=phase,
                       drifts=tuple(sorted(drifts)))


def _point(p: np.ndarray) -> tuple[float, float, float]:
    return (float(p[0]), float(p[1]), float(p[2]))


def draw_structures(rng: np.random.Generator, world, stroke: float, speed: float, hard: bool) -> Structures:
    """Distractors around the path of the world's needle (world at t = 0, no tissue motion: its W is
    the tissue frame), inserted at `speed` m/s. Counts: hard / otherwise, each drawn uniformly in the
    range. A shadowing body is sized so the tip passes through its shadow in 1-5 s: laterally
    (in-plane, the tip or the probe moves sideways) or in elevation (out-of-plane, the probe follows
    the tip through the body's thickness)."""
    c = world.config
    out_of_plane = c.case == "out_of_plane"
    l0 = world.tip_arc_length
    l1 = l0 + stroke
    depth = c.image.depth_m

    def along(lo=0.0, hi=1.0) -> tuple[np.ndarray, np.ndarray]:
        arc = rng.uniform(l0 + lo * (l1 - l0), l0 + hi * (l1 - l0))
        p = world.path_point(arc)
        ahead = world.path_point(arc + 1e-3) - p
        return p, ahead / np.linalg.norm(ahead)

    def across(direction: np.ndarray) -> np.ndarray:
        """Unit vector in the image plane (x-z) perpendicular to the path, or lateral if out-of-plane."""
        if out_of_plane:
            return np.array([1.0, 0.0, 0.0])
        normal = np.array([-direction[2], 0.0, direction[0]])
        return normal / max(np.linalg.norm(normal), 1e-9)

    def count(hard_range, soft_range) -> int:
        lo, hi = hard_range if hard else soft_range
        return int(rng.integers(lo, hi + 1))

    reflectors = []
    for _ in range(count((4, 8), (0, 4))):          # near the path: where the tip will be
        p, d = along()
        offset = across(d) * rng.choice([-1, 1]) * rng.uniform(1e-3, 4e-3) + d * rng.uniform(-2e-3, 2e-3)
        q = p + offset
        if q[2] > 1e-3:
            reflectors.append(PointReflector(position=_point(q), level_db=float(rng.uniform(18, 32))))
    for _ in range(count((3, 8), (0, 6))):          # scattered through the view
        p, _ = along()
        q = np.array([p[0] + rng.uniform(-0.4, 0.4) * c.image.width_m, p[1] + rng.uniform(-2e-3, 2e-3),
                      rng.uniform(0.1, 0.95) * depth])
        reflectors.append(PointReflector(position=_point(q), level_db=float(rng.uniform(15, 30))))

    sheets = []
    for _ in range(count((1, 3), (0, 2))):          # bright lines crossing the path
        p, _ = along(0.15, 0.95)
        tilt = math.radians(rng.uniform(-25, 25))
        half = rng.uniform(0.1, 0.3) * c.image.width_m
        e = np.array([math.cos(tilt), 0.0, math.sin(tilt)]) * half
        a, b = p - e, p + e
        sheets.append(Sheet(start=(float(a[0]), float(max(a[2], 1e-3))), end=(float(b[0]), float(max(b[2], 1e-3))),
                            thickness=float(rng.uniform(0.3e-3, 0.8e-3)), level_db=float(rng.uniform(8, 16))))

    cysts = []
    for _ in range(count((1, 2), (0, 2))):
        p, d = along()
        radius = rng.uniform(1.5e-3, 5e-3)
        q = p + across(d) * rng.choice([-1, 1]) * (radius + rng.uniform(1e-3, 6e-3))
        if q[2] > radius + 2e-3:
            cysts.append(Cyst(centre=_point(q), radius=float(radius), echo_db=float(rng.uniform(-25, -12)),
                              enhancement_db=float(rng.uniform(1, 4))))

    shadowers = []
    scan = world.scan
    probe = world.probe_pose().position
    crossing = speed * float(np.hypot(*world.direction[:2]))   # m/s the shadow edge passes the tip
    for _ in range(count((1, 1), (0, 1))):          # above the path: the tip passes through its shadow
        p, _ = along(0.2, 0.9)
        half = float(np.clip(rng.uniform(1.0, 5.0) * crossing / 2.0, 0.5e-3, 4e-3))
        half_width, half_thickness = (rng.uniform(1.0e-3, 3e-3), half) if out_of_plane else \
            (half, rng.uniform(3e-3, 8e-3))
        fraction = rng.uniform(0.35, 0.65)
        if scan.linear:
            q = np.array([p[0], p[1], p[2] * fraction])
        else:   # on the beam from the apex through the path point
            apex = probe + np.array([0.0, 0.0, -scan.probe.radius_m])
            ray = p - apex
            q = apex + ray * (scan.probe.radius_m + fraction * (np.linalg.norm(ray) - scan.probe.radius_m)) \
                / np.linalg.norm(ray)
        if q[2] < 3e-3:
            continue
        shadowers.append(Shadower(centre=_point(q), half_width=float(half_width),
                                  half_thickness=float(half_thickness),
                                  edge_db=float(rng.uniform(10, 18)), attenuation_db=float(rng.uniform(15, 35))))

    tracks = []
    entry = world.path_point(0.0)
    tip_end = world.path_point(l1)
    direction = (tip_end - entry) / np.linalg.norm(tip_end - entry)
    total = float(np.linalg.norm(tip_end - entry))
    if hard:   # always one of the two: a trace (50 %), a second needle (30 %) or both (20 %)
        pick = rng.random()
        want_trace, want_needle = pick < 0.5 or pick >= 0.8, pick >= 0.5
    else:
        want_trace, want_needle = rng.random() < 0.3, rng.random() < 0.15
    if want_trace:                      # a withdrawn needle's track, a few degrees off
        turn = math.radians(rng.choice([-1, 1]) * rng.uniform(3, 10))
        d = _rotated(direction, turn, out_of_plane)
        start = entry + (np.array([rng.uniform(1.5e-3, 4e-3), 0, 0]) * rng.choice([-1, 1]) if out_of_plane else 0.0)
        end = start + d * total * rng.uniform(0.4, 0.9)
        tracks.append(Track(kind="trace", points=(_point(start), _point(end)), od=c.needle_od,
                            level_db=float(rng.uniform(8, 16))))
    if want_needle:                                 # a second needle beside the path
        turn = math.radians(rng.uniform(-15, 15))
        d = _rotated(direction, turn, out_of_plane)
        side = np.array([1.0, 0.0, 0.0]) if out_of_plane else across(direction)
        start = entry + side * rng.choice([-1, 1]) * rng.uniform(4e-3, 12e-3)
        if start[2] < 0:
            start[2] = 0.0
        end = start + d * total * rng.uniform(0.5, 1.0)
        tracks.append(Track(kind="needle", points=(_point(start), _point(end)), od=float(rng.uniform(0.7e-3, 1.3e-3)),
                            level_db=float(rng.uniform(24, 36))))
    return Structures(reflectors=tuple(reflectors), cysts=tuple(cysts), sheets=tuple(sheets),
                      shadowers=tuple(shadowers), tracks=tuple(tracks))


def _rotated(direction: np.ndarray, angle: float, out_of_plane: bool) -> np.ndarray:
    """The direction turned by `angle` within its own vertical plane (x-z in-plane, y-z out-of-plane)."""
    a, b = (1, 2) if out_of_plane else (0, 2)
    out = direction.copy()
    out[a] = direction[a] * math.cos(angle) - direction[b] * math.sin(angle)
    out[b] = direction[a] * math.sin(angle) + direction[b] * math.cos(angle)
    return out
