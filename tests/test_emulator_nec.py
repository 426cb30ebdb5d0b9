"""NEC-2 (PyNEC) against the textbook: mutual impedance of two side-by-side half-wave dipoles."""

import numpy as np
import pytest
from scipy.special import sici

from polo.errors import PoloError
from polo.sdr.emulator.nec import WireDipole, WireStructure
from polo.sdr.emulator.nport import NPortModel

FREQUENCY_HZ = 922e6
WAVELENGTH_M = 299_792_458.0 / FREQUENCY_HZ
ETA_OHM = 376.730313


def induced_emf_mutual_ohm(spacing_m: float) -> complex:
    """Balanis, Antenna Theory, eq. 8-71: side-by-side half-wave dipoles, sinusoidal currents."""
    k = 2 * np.pi / WAVELENGTH_M
    half = WAVELENGTH_M / 2
    u0 = k * spacing_m
    u1 = k * (np.hypot(spacing_m, half) + half)
    u2 = k * (np.hypot(spacing_m, half) - half)
    (si0, ci0), (si1, ci1), (si2, ci2) = sici(u0), sici(u1), sici(u2)
    r = ETA_OHM / (4 * np.pi) * (2 * ci0 - ci1 - ci2)
    x = -ETA_OHM / (4 * np.pi) * (2 * si0 - si1 - si2)
    return complex(r, x)


def nec_mutual_ohm(spacing_m: float, radius_m: float, segments: int = 21) -> complex:
    pair = WireStructure(
        (WireDipole((0.0, 0.0, 0.0), WAVELENGTH_M / 2, radius_m, segments),
         WireDipole((spacing_m, 0.0, 0.0), WAVELENGTH_M / 2, radius_m, segments)),
        FREQUENCY_HZ,
    )
    return complex(NPortModel.from_structure(pair).z_ohm[0, 1])


def test_closed_form_is_the_textbook_value():
    z = induced_emf_mutual_ohm(WAVELENGTH_M / 4)
    assert z.real == pytest.approx(40.8, abs=0.1)
    assert z.imag == pytest.approx(-28.3, abs=0.1)


def test_nec_mutual_impedance_matches_induced_emf_for_a_thin_wire():
    nec = nec_mutual_ohm(WAVELENGTH_M / 4, WAVELENGTH_M / 1e5)
    emf = induced_emf_mutual_ohm(WAVELENGTH_M / 4)
    assert abs(nec.real - emf.real) < 1.5
    assert abs(nec.imag - emf.imag) < 5.0


def test_nec_converges_to_the_thin_wire_closed_form():
    # the induced-EMF result assumes an infinitely thin wire; MoM must approach it as the radius shrinks
    emf = induced_emf_mutual_ohm(WAVELENGTH_M / 4)
    errors = [abs(nec_mutual_ohm(WAVELENGTH_M / 4, WAVELENGTH_M / r) - emf) for r in (2e3, 2e4, 1e6)]
    assert errors[0] > errors[1] > errors[2]
    assert errors[2] < 4.0


@pytest.mark.parametrize("spacing_wavelengths", [0.15, 0.5, 1.0])
def test_nec_mutual_impedance_other_spacings(spacing_wavelengths):
    d = spacing_wavelengths * WAVELENGTH_M
    assert abs(nec_mutual_ohm(d, WAVELENGTH_M / 1e5) - induced_emf_mutual_ohm(d)) < 6.0


def test_raw_port_admittances_are_reciprocal():
    structure = WireStructure(
        (WireDipole((0.0, 0.0, 0.0), 0.13, 5e-4, 11), WireDipole((0.08, 0.0, 0.0), 0.12, 5e-4, 11),
         WireDipole((0.0, -0.1, 0.0), 0.15, 5e-4, 11)), FREQUENCY_HZ)
    y = structure.port_solves()[structure.port_segments, :]
    assert np.abs(y - y.T).max() < 1e-4 * np.abs(y).max()


def test_structure_rejects_even_segments():
    with pytest.raises(PoloError):
        WireStructure((WireDipole((0.0, 0.0, 0.0), 0.13, 5e-4, 10),), FREQUENCY_HZ)
