"""A second, physically based B-mode image formation, kept for evaluation only (nothing trains on it).

It stands in for a scanner the tracker has never seen: the same world and kinematics (so the ground
truth comes for free), but images formed from first principles instead of the fast renderer's
precomputed speckle textures.

  pulse.py         the two-way pulse: a Gaussian-modulated sinusoid, its spectrum and analytic widths
  arrays.py        transducer geometry: linear and convex arrays, transmits, receive aperture
  scatterers.py    point scatterers fixed to the tissue (speckle, echogenicity, structures) and the
                   needle (diffuse scatterers + a coherent line that reflects specularly)
  rf.py            per-element RF synthesis, Hilbert transform to baseband IQ
  beamform.py      delay-and-sum with dynamic receive apodisation, coherent compounding, envelope
  scan_convert.py  log compression and scan conversion to the display (black outside a convex fan)
  shadows.py       shadows and enhancement along the beams behind bodies
  calibration.py   the point response along depth: speckle normalisation, dB levels -> amplitudes
  renderer.py      `PhysicsRenderer`: the class `needle synth --renderer physics` uses
  presets.py       the physics scanner's default display geometries (linear, convex)
  benchmark.py     frames/s against the fast renderer in the same run; PSF figures
  reference.py     the PSF against pymust (SIMUS), an optional reference (pip install .[reference])
  sheet.py         physics vs fast renderer on the same hard-test scenes (contact sheet)

Use: `needle synth --renderer physics --preset hard-test` (the exporter builds one PhysicsRenderer
per sequence with `PhysicsRenderer.for_world`), `needle bench render --renderer physics`,
`python -m needle.drivers.sim.physics.reference`. Costs: far more per frame than the fast renderer
(scatterer count x receive aperture; `needle bench render --renderer physics` measures both in the
same run); numba uses every core it is given.
"""
