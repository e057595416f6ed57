"""Physics renderer's PSF against pymust (SIMUS + dasmtx), when the optional reference is installed."""
import pytest

pytest.importorskip("pymust")


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["linear", "convex"])
def test_point_spread_widths_match_pymust(kind):
    from needle.drivers.sim.physics.reference import own_widths, pymust_widths

    reference = pymust_widths(kind, 0.03, 1.5)
    own = own_widths(kind, 0.03, 1.5, reference)
    assert own["lateral_mm"] == pytest.approx(reference["lateral_mm"], rel=0.12)
    # pymust's IQ demodulation low-pass widens its envelope ~13 % beyond its own pulse's; ours follows
    # the matched Gaussian pulse (within 5 %)
    assert own["axial_mm"] == pytest.approx(reference["pulse_envelope_mm"], rel=0.05)
    assert own["axial_mm"] == pytest.approx(reference["axial_mm"], rel=0.15)
