"""Transducer geometry: linear and convex arrays, their transmits and their receive aperture.

Coordinates are the probe frame P in the imaging plane: x lateral, z depth (metres); the face centre
is P's origin. A convex face is an arc of radius R about the apex (0, -R) (the display convention of
scan.py). Every element has a position, an outward unit normal and an array coordinate `a` (x for a
linear array, arc length R * phi for a convex one); a point's "foot" is the array coordinate of the
beam through it and its range is its depth below the face along that beam.

Transmits are unfocused, as in plane-wave / diverging-wave imaging: a linear array fires plane waves
(steered by `transmit_angles_deg`, coherently compounded), a convex array fires all elements at once,
which launches a wave diverging from the apex (tilted copies come from virtual sources moved along a
circle about the face). Each transmit has one arrival time per point, which is what makes the
synthesis a single delay per scatterer and element.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Literal, Optional

import numpy as np
from pydantic import Field

from needle.config import StrictModel
from needle.drivers.sim.physics.pulse import SOUND_SPEED, GaussianPulse
from needle.drivers.sim.scan import ScanGeometry


class ScannerParams(StrictModel):
    """The physics scanner's acquisition settings. Unset values take the defaults of the probe kind:
    linear like an L7-4 (5.2 MHz, 0.298 mm pitch, receive F 1.0), convex like a C5-2 (3.57 MHz,
    0.508 mm pitch, receive F 1.5); one unsteered transmit (compounding: several angles)."""

    centre_frequency: Optional[float] = Field(None, gt=0.5e6, le=20e6, description="Hz")
    fractional_bandwidth: float = Field(0.65, gt=0.1, le=1.5, description="two-way -6 dB bandwidth / fc")
    pitch: Optional[float] = Field(None, gt=0.05e-3, le=2e-3, description="element pitch, m")
    kerf_fraction: float = Field(0.1, ge=0, lt=1, description="gap between elements / pitch")
    receive_f_number: Optional[float] = Field(None, gt=0.3, le=10, description="dynamic receive aperture: range / width")
    receive_apodisation: Literal["hann", "rect"] = Field("hann", description="weighting over the receive aperture")
    channels: int = Field(128, ge=8, le=512, description="most elements summed for one pixel")
    acceptance_deg: float = Field(40.0, gt=5, le=89,
                                  description="element directivity cut: echoes arriving further off an "
                                              "element's normal are neither synthesised nor beamformed")
    transmit_angles_deg: Optional[tuple[float, ...]] = Field(
        None, description="plane-wave steering angles (linear) / diverging-wave tilts (convex), deg")
    sound_speed: float = Field(SOUND_SPEED, gt=1000, le=2000, description="m/s")

    def resolved(self, kind: str) -> "ScannerParams":
        linear = kind == "linear"
        # receive F-number 1 (linear): a shaft up to ~13 deg off the face still mirrors its echo into the
        # aperture, steeper ones fade, as on a scanner; convex 1.5 (its acceptance angle limits it anyway)
        defaults = {"centre_frequency": 5.2e6 if linear else 3.57e6,
                    "pitch": 0.298e-3 if linear else 0.508e-3,
                    "receive_f_number": 1.0 if linear else 1.5,
                    "transmit_angles_deg": (0.0,)}
        return self.model_copy(update={k: v for k, v in defaults.items() if getattr(self, k) is None})


@dataclass(frozen=True)
class Transmit:
    """One unfocused transmit. `source` None: a plane wave steered by `angle`; otherwise a wave
    diverging from the virtual source (x, z). Delays are arrival times at points, s, >= 0 in front of
    the face (time zero: the first element fires)."""

    angle: float
    source: Optional[tuple[float, float]]
    time_offset: float
    c: float

    def delay(self, x, z) -> np.ndarray:
        x, z = np.asarray(x, float), np.asarray(z, float)
        if self.source is None:
            return (x * math.sin(self.angle) + z * math.cos(self.angle)) / self.c - self.time_offset
        sx, sz = self.source
        return np.hypot(x - sx, z - sz) / self.c - self.time_offset


@dataclass(frozen=True)
class TransducerArray:
    """Element layout, pulse, transmits and receive aperture of one probe for one display."""

    kind: Literal["linear", "convex"]
    params: ScannerParams
    radius: float          # convex face radius, m (0 for linear)
    half_span: float       # half the array length in array coordinates, m
    element_count: int

    @classmethod
    def for_scan(cls, scan: ScanGeometry, params: ScannerParams | None = None) -> "TransducerArray":
        """The array that covers the display: as wide as a linear display, as open as a convex fan."""
        kind = scan.probe.kind
        p = (params or ScannerParams()).resolved(kind)
        if kind == "linear":
            half_span, radius = scan.width_px * scan.spacing_x / 2.0, 0.0
        else:
            radius = scan.probe.radius_m
            half_span = radius * scan.half_angle
        count = max(8, int(round(2.0 * half_span / p.pitch)))
        return cls(kind=kind, params=p, radius=radius, half_span=half_span, element_count=count)

    @property
    def linear(self) -> bool:
        return self.kind == "linear"

    @cached_property
    def pulse(self) -> GaussianPulse:
        return GaussianPulse(self.params.centre_frequency, self.params.fractional_bandwidth)

    @property
    def c(self) -> float:
        return self.params.sound_speed

    @property
    def wavelength(self) -> float:
        return self.c / self.params.centre_frequency

    @property
    def pitch(self) -> float:
        return 2.0 * self.half_span / self.element_count

    @cached_property
    def element_coordinate(self) -> np.ndarray:
        """Array coordinate a of each element's centre, m."""
        return (np.arange(self.element_count) + 0.5) * self.pitch - self.half_span

    @cached_property
    def elements(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(x, z, normal_x, normal_z) of every element, float64 arrays."""
        a = self.element_coordinate
        if self.linear:
            return a, np.zeros_like(a), np.zeros_like(a), np.ones_like(a)
        phi = a / self.radius
        nx, nz = np.sin(phi), np.cos(phi)
        return self.radius * nx, self.radius * nz - self.radius, nx, nz

    # ------------------------------------------------------------------------------ beam coordinates

    def foot_and_range(self, x, z) -> tuple[np.ndarray, np.ndarray]:
        """(array coordinate of the beam through the point, range below the face along it)."""
        x, z = np.asarray(x, float), np.asarray(z, float)
        if self.linear:
            return x, z
        R = self.radius
        return R * np.arctan2(x, z + R), np.hypot(x, z + R) - R

    def beam_point(self, foot, rng) -> tuple[np.ndarray, np.ndarray]:
        """Inverse of `foot_and_range`: P (x, z)."""
        foot, rng = np.asarray(foot, float), np.asarray(rng, float)
        if self.linear:
            return np.broadcast_arrays(foot, rng)
        phi = foot / self.radius
        r = self.radius + rng
        return r * np.sin(phi), r * np.cos(phi) - self.radius

    def beam_direction(self, foot) -> tuple[np.ndarray, np.ndarray]:
        foot = np.asarray(foot, float)
        if self.linear:
            return np.zeros_like(foot), np.ones_like(foot)
        phi = foot / self.radius
        return np.sin(phi), np.cos(phi)

    # -------------------------------------------------------------------------------------- transmit

    @cached_property
    def transmits(self) -> tuple[Transmit, ...]:
        ex, ez, _, _ = self.elements
        out = []
        for angle_deg in self.params.transmit_angles_deg:
            angle = math.radians(angle_deg)
            if self.linear:
                first = float(np.min(ex * math.sin(angle) + ez * math.cos(angle)))
                out.append(Transmit(angle, None, first / self.c, self.c))
            else:
                # a virtual source on the circle of radius R about the face centre, tilted by the angle:
                # the wavefront leaves the face tilted (angle 0: the apex, all elements at once)
                source = (-self.radius * math.sin(angle), -self.radius * math.cos(angle))
                first = float(np.min(np.hypot(ex - source[0], ez - source[1])))
                out.append(Transmit(angle, source, first / self.c, self.c))
        return tuple(out)

    def insonified(self, x, z, transmit: Transmit) -> np.ndarray:
        """Transmit amplitude in [0, 1]: 1 where the unfocused wave from the aperture reaches the point,
        with edges tapered over a few wavelengths (edge diffraction)."""
        x, z = np.asarray(x, float), np.asarray(z, float)
        taper = 3.0 * self.wavelength
        if self.linear:
            back = x - z * math.tan(transmit.angle)   # where the ray through the point left the face
            inside = self.half_span - np.abs(back)
        else:
            sx, sz = transmit.source
            ex, ez, _, _ = self.elements
            # the ray from the virtual source through the point crosses the face within the arc?
            phi_point = np.arctan2(x - sx, z - sz)
            phi_lo = math.atan2(ex[0] - sx, ez[0] - sz)
            phi_hi = math.atan2(ex[-1] - sx, ez[-1] - sz)
            dist = np.hypot(x - sx, z - sz)
            inside = np.minimum(phi_point - phi_lo, phi_hi - phi_point) * dist
        return np.clip(0.5 + inside / taper, 0.0, 1.0)

    # --------------------------------------------------------------------------------------- receive

    @property
    def cos_acceptance(self) -> float:
        return math.cos(math.radians(self.params.acceptance_deg))

    def half_aperture(self, ranges) -> np.ndarray:
        """Receive half-aperture in array coordinates at each range, m: the dynamic F-number, the
        channel count and the element acceptance angle, whichever is tightest (never below 2 pitches)."""
        table_r, table_h = self._half_aperture_table
        return np.interp(np.asarray(ranges, float), table_r, table_h)

    @cached_property
    def _half_aperture_table(self) -> tuple[np.ndarray, np.ndarray]:
        r = np.linspace(0.0, 0.4, 2001)
        half = np.minimum(np.maximum(r, 1e-6) / (2.0 * self.params.receive_f_number),
                          self.params.channels * self.pitch / 2.0)
        theta = math.radians(self.params.acceptance_deg)
        if self.linear:
            half = np.minimum(half, r * math.tan(theta))
        else:
            # an element at arc offset a from the beam foot sees the point (range r on the beam) at
            # a/R + atan2(R sin(a/R), rho - R cos(a/R)) off its normal (rho = R + r)
            R = self.radius
            rho = R + r
            trial = np.linspace(0.0, 1.5, 601)[None, :]                     # a / R
            angle = trial + np.arctan2(R * np.sin(trial), rho[:, None] - R * np.cos(trial))
            first_bad = np.argmax(angle > theta, axis=1)
            limit = np.where(angle[np.arange(len(r)), first_bad] > theta, trial[0, first_bad], 1.5) * R
            half = np.minimum(half, limit)
        return r, np.maximum(half, 2.0 * self.pitch)
