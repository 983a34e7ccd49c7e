"""The shaft's compliance from moments integrated once per beam (issue 16: the emulator pinned
a whisker at 500 Hz and integrated the beam afresh on 401 points at every step): exact to the
closed form of the linear taper at any radius, and a uniform shaft's r³/3EI."""

from __future__ import annotations

import numpy as np
import pytest

from bellabot.services.sim.whisker_mechanics import WhiskerBeam, shaft_compliance

PAPER = WhiskerBeam(length_mm=110.0, base_diameter_mm=1.3, tip_diameter_mm=0.3)


def tapered_compliance(beam: WhiskerBeam, r_mm: float) -> float:
    """∫₀ʳ (r − s)² / (E·I₀·(1 − a·s)⁴) ds in closed form, written out independently."""
    ei0 = beam.youngs_modulus_mpa * np.pi * beam.base_diameter_mm**4 / 64.0
    a = (1.0 - beam.tip_diameter_mm / beam.base_diameter_mm) / beam.length_mm
    u = 1.0 - a * r_mm
    return (-1.0 + u - u**2 / 3.0 + 1.0 / (3.0 * u)) / (ei0 * a**3)


@pytest.mark.parametrize("r_mm", [0.05, 0.3, 7.77, 20.0, 54.321, 99.99, 109.95, 110.0])
def test_the_taper_compliance_matches_its_closed_form_to_a_millionth(r_mm: float) -> None:
    assert shaft_compliance(PAPER, r_mm) == pytest.approx(tapered_compliance(PAPER, r_mm), rel=1e-6)


@pytest.mark.parametrize("r_mm", [0.2, 33.3, 110.0])
def test_a_uniform_shaft_compliance_is_r_cubed_over_3ei(r_mm: float) -> None:
    beam = WhiskerBeam(length_mm=110.0, base_diameter_mm=0.8, tip_diameter_mm=0.8)
    ei = beam.youngs_modulus_mpa * np.pi * 0.8**4 / 64.0
    assert shaft_compliance(beam, r_mm) == pytest.approx(r_mm**3 / (3.0 * ei), rel=1e-9)


def test_beyond_the_tip_the_shaft_keeps_the_tip_section() -> None:
    """As the beam integration does: the diameter is clipped at the tip's past the length."""
    inside = shaft_compliance(PAPER, 110.0)
    beyond = shaft_compliance(PAPER, 115.0)
    tip_ei = PAPER.youngs_modulus_mpa * np.pi * 0.3**4 / 64.0
    # d/dr C = 2∫(r − s)/EI ds > 0, so the compliance grows; at least by the tip segment's own.
    assert beyond > inside + 5.0**3 / (3.0 * tip_ei)
