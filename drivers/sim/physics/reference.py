"""The point-spread function against a reference: pymust (the MUST toolbox's SIMUS in Python).

`python -m needle.drivers.sim.physics.reference` simulates one point scatterer with pymust (SIMUS
RF synthesis, rf2iq, dasmtx delay-and-sum) and with this package for the same probe (pymust's
L11-5v linear and C5-2v convex parameters), the same unfocused transmit (plane wave / all elements
at once), the same receive aperture rule (elements that see the pixel within atan(1 / 2F) of their
normal, uniform weights, as dasmtx) and this package's Gaussian pulse matched to the spectral peak
and envelope length of pymust's two-way pulse, and prints the -6 dB axial and lateral widths and
their ratios (and against the analytic widths).
pymust is an optional reference (LGPL, pip install pymust), never a runtime dependency.
"""
from __future__ import annotations

import argparse
import json
import math

import numpy as np
import scipy.signal

from needle.drivers.sim.physics.arrays import ScannerParams, TransducerArray
from needle.drivers.sim.physics.beamform import Beamformer, BeamGrid
from needle.drivers.sim.physics.calibration import analytic_widths, fwhm
from needle.drivers.sim.physics.pulse import SOUND_SPEED
from needle.drivers.sim.physics.rf import RFSynthesizer
from needle.drivers.sim.scan import ProbeGeometry, ScanGeometry

PROBES = {"linear": "L11-5v", "convex": "C5-2v"}
_STEP = 20e-6          # m, sampling of the widths' grid (both simulators)
_HALF_X, _HALF_Z = 4e-3, 1.5e-3


def _widths(env: np.ndarray) -> tuple[float, float]:
    """(axial, lateral) -6 dB widths of an envelope on a (z, x) grid of _STEP spacing."""
    k, l = np.unravel_index(np.argmax(env), env.shape)
    return fwhm(env[:, l], _STEP), fwhm(env[k, :], _STEP)


def pymust_widths(kind: str, depth: float, f_number: float) -> dict:
    import pymust

    param = pymust.getparam(PROBES[kind])
    param.fnumber = f_number
    param.fs = 4 * param.fc
    delays = np.zeros((1, param.Nelements))          # plane wave (linear) / diverging from the apex (convex)
    chord = 0.0
    if kind == "convex":
        # pymust puts z = 0 on the chord between the end elements; this package on the face centre
        half = (param.Nelements - 1) / 2.0 * param.pitch / param.radius
        chord = param.radius * (1.0 - math.cos(half))
    x0, z0 = np.array([0.0]), np.array([depth + chord])
    rf = pymust.simus(x0, z0, np.ones(1), delays, param)[0]
    iq = pymust.rf2iq(rf, param)
    xi = np.arange(-_HALF_X, _HALF_X + _STEP / 2, _STEP)
    zi = z0[0] + np.arange(-_HALF_Z, _HALF_Z + _STEP / 2, _STEP)
    X, Z = np.meshgrid(xi, zi)
    matrix = pymust.dasmtx(iq, X, Z, delays, param)
    env = np.abs((matrix @ iq.flatten(order="F")).reshape(X.shape, order="F"))
    axial, lateral = _widths(env)
    # the two-way pulse pymust actually uses (one-cycle excitation x the transducer's response):
    # this package's Gaussian pulse is matched to its spectral peak and its envelope's length
    pulse = np.asarray(pymust.getpulse(param, 2)[0], float).ravel()
    spectrum = np.abs(np.fft.rfft(pulse, 1 << 16))
    freq = np.fft.rfftfreq(1 << 16, 1e-9)
    envelope = np.abs(scipy.signal.hilbert(pulse))
    return {"probe": PROBES[kind], "fc_mhz": param.fc / 1e6, "bandwidth": param.bandwidth / 100.0,
            "pulse_peak_mhz": float(freq[np.argmax(spectrum)]) / 1e6,
            "pulse_envelope_mm": fwhm(envelope, 1e-9) * param.c / 2.0 * 1e3,
            "pitch_mm": param.pitch * 1e3, "elements": int(param.Nelements), "radius_mm": float(param.radius) * 1e3,
            "axial_mm": axial * 1e3, "lateral_mm": lateral * 1e3}


def own_widths(kind: str, depth: float, f_number: float, reference: dict) -> dict:
    """This package's point response for the reference's probe parameters."""
    pitch = reference["pitch_mm"] * 1e-3
    span = reference["elements"] * pitch
    if kind == "linear":
        probe = ProbeGeometry(kind="linear")
        scan = ScanGeometry(probe, 100, 100, span / 100, (depth + 0.01) / 100)
    else:
        radius = reference["radius_mm"] * 1e-3
        probe = ProbeGeometry(kind="convex", radius_m=radius, sector_deg=math.degrees(span / radius))
        scan = ScanGeometry(probe, 100, 100, 0.001, (depth + 0.01) / 100)
    fc = reference["pulse_peak_mhz"] * 1e6
    # the Gaussian whose envelope is as long as pymust's pulse (axial FWHM = 0.441 c / (B fc))
    bandwidth = 2.0 * math.log(2.0) / math.pi * SOUND_SPEED / (fc * reference["pulse_envelope_mm"] * 1e-3)
    # dasmtx's aperture: elements seeing the pixel within atan(1 / (2 F)) of their normal, uniform weights
    acceptance = math.degrees(math.atan(1.0 / (2.0 * f_number)))
    params = ScannerParams(centre_frequency=fc, fractional_bandwidth=bandwidth, pitch=pitch, receive_f_number=0.31,
                           transmit_angles_deg=(0.0,), acceptance_deg=acceptance, receive_apodisation="rect")
    array = TransducerArray.for_scan(scan, params)
    synth = RFSynthesizer(array, 2.5 * (depth + 0.01) / array.c, aperture_margin=_HALF_X)
    x, z = np.array([0.0]), np.array([depth])
    transmit = array.transmits[0]
    data = synth.synthesise(x, z, np.ones(1), transmit.delay(x, z))
    # a Cartesian grid around the point: lines are vertical for a linear array; for a convex one the
    # grid's lines are beams, so sample feet / ranges finely and read the widths at the centre
    scale = 1.0 if array.linear else (array.radius + depth) / array.radius
    feet = np.arange(-_HALF_X, _HALF_X + _STEP / 2, _STEP) / scale
    ranges = depth + np.arange(-_HALF_Z, _HALF_Z + _STEP / 2, _STEP)
    former = Beamformer(BeamGrid(array, feet, ranges))
    env = former.envelope(former.accumulate(data, transmit))
    axial, lateral = _widths(env)
    analytic_axial, analytic_lateral = analytic_widths(array, np.array([depth]))
    return {"axial_mm": axial * 1e3, "lateral_mm": lateral * 1e3,
            "analytic_axial_mm": analytic_axial * 1e3, "analytic_lateral_mm": float(analytic_lateral[0]) * 1e3}


def compare(depths=(0.02, 0.04), f_number: float = 1.5) -> dict:
    out = {}
    for kind in PROBES:
        for depth in depths:
            reference = pymust_widths(kind, depth, f_number)
            own = own_widths(kind, depth, f_number, reference)
            out[f"{kind}/{depth * 1e3:.0f}mm"] = {
                "pymust": reference, "physics": own,
                "axial_ratio_vs_pymust": own["axial_mm"] / reference["axial_mm"],
                "lateral_ratio_vs_pymust": own["lateral_mm"] / reference["lateral_mm"],
                "axial_ratio_vs_analytic": own["axial_mm"] / own["analytic_axial_mm"],
                "lateral_ratio_vs_analytic": own["lateral_mm"] / own["analytic_lateral_mm"]}
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--f-number", type=float, default=1.5)
    parser.add_argument("--depths-mm", type=float, nargs="+", default=[20.0, 40.0])
    args = parser.parse_args(argv)
    print(json.dumps(compare(tuple(d * 1e-3 for d in args.depths_mm), args.f_number), indent=2))


if __name__ == "__main__":
    main()
