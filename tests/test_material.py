"""Material: SI units, the paper's presets, the mapping of its spring numbers, validation."""

from __future__ import annotations

import dataclasses
import math

import pytest

from mjbem.organ.material import PAPER_TIME_UNIT, Material


def test_default_is_porcine_liver():
    assert Material() == Material.porcine_liver()


def test_presets_lie_in_the_papers_ranges():
    for material in (Material.porcine_liver(), Material.porcine_kidney()):
        assert 100e3 <= material.young_modulus <= 110e3            # Pa
        assert 0.46 <= material.poisson_ratio <= 0.5
        assert 1000.0 <= material.density <= 1100.0                # kg/m^3
        tau, ulp = PAPER_TIME_UNIT, 1e-12                          # (rounding of tau^2)
        assert 0.2 - ulp <= material.stiffness * tau**2 <= 0.6 + ulp   # paper's k, no unit
        assert 0.3 - ulp <= material.damping * tau <= 0.8 + ulp        # paper's d, no unit


def test_paper_mapping():
    m = Material.from_paper(100.0, 0.48, 1.05, 0.4, 0.6)
    assert m.young_modulus == 100e3
    assert m.density == pytest.approx(1050.0)
    assert m.stiffness == pytest.approx(0.4 / PAPER_TIME_UNIT**2)   # 1/s^2
    assert m.damping == pytest.approx(0.6 / PAPER_TIME_UNIT)        # 1/s
    # The damping ratio does not depend on the time unit; the frequency scales with 1/tau.
    slow = Material.from_paper(100.0, 0.48, 1.05, 0.4, 0.6, time_unit=1.0)
    assert slow.damping_ratio == pytest.approx(m.damping_ratio, rel=1e-15)
    assert m.natural_frequency == pytest.approx(10 * slow.natural_frequency, rel=1e-15)


def test_paper_ranges_give_visible_dynamics():
    """Over the paper's ranges: underdamped (it shows vibrations), 0.5-1.5 Hz, decay in < 1 s."""
    for k in (0.2, 0.6):
        for d in (0.3, 0.8):
            m = Material.from_paper(100.0, 0.48, 1.05, k, d)
            assert 0.15 < m.damping_ratio < 0.9
            assert 0.5 < m.natural_frequency / (2 * math.pi) < 1.5
            assert 0.2 < 1.0 / m.decay_rate < 0.7


def test_derived_quantities():
    m = Material(stiffness=40.0, damping=6.0, young_modulus=100e3, poisson_ratio=0.5)
    assert m.natural_frequency == pytest.approx(math.sqrt(40.0))
    assert m.damping_ratio == pytest.approx(6.0 / (2 * math.sqrt(40.0)))
    assert m.damped_frequency == pytest.approx(math.sqrt(40.0 - 9.0))
    assert m.decay_rate == 3.0
    assert m.shear_modulus == pytest.approx(100e3 / 3.0)
    # Overdamped: slow rate k / (a + sqrt(a^2 - k)), which tends to k / d.
    viscous = m.replace(damping=2e4)
    a = 1e4
    assert viscous.decay_rate == pytest.approx(a - math.sqrt(a * a - 40.0), rel=1e-6)
    assert viscous.decay_rate == pytest.approx(40.0 / 2e4, rel=1e-6)
    assert viscous.damped_frequency == 0.0


def test_frozen_and_hashable():
    m = Material()
    with pytest.raises(dataclasses.FrozenInstanceError):
        m.stiffness = 1.0
    assert hash(m) == hash(Material.porcine_liver())


def test_fields_are_plain_floats():
    import numpy as np

    m = Material(young_modulus=np.float32(1e5), stiffness=np.int64(40))
    assert type(m.young_modulus) is float and type(m.stiffness) is float


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("young_modulus", 0.0, r"young_modulus must be finite and > 0 \(Pa\); got 0.0"),
        ("young_modulus", -5.0, r"young_modulus must be finite and > 0 \(Pa\); got -5.0"),
        ("young_modulus", math.inf, r"young_modulus must be finite and > 0 \(Pa\); got inf"),
        ("poisson_ratio", 0.5000001, r"poisson_ratio must be in \(-1, 0.5\] .*; got 0.5000001"),
        ("poisson_ratio", -1.0, r"poisson_ratio must be in \(-1, 0.5\] .*; got -1.0"),
        ("poisson_ratio", math.nan, r"poisson_ratio must be in \(-1, 0.5\] .*; got nan"),
        ("density", 0.0, r"density must be finite and > 0 \(kg/m\^3\); got 0.0"),
        ("stiffness", 0.0, r"stiffness must be finite and > 0 \(1/s\^2, per unit particle mass\); got 0.0"),
        ("damping", -0.1, r"damping must be finite and >= 0 \(1/s, per unit particle mass\); got -0.1"),
        ("damping", "soft", r"damping must be a real number .*; got 'soft'"),
        ("density", None, r"density must be a real number .*; got None"),
    ],
)
def test_validation(field, value, message):
    with pytest.raises(ValueError, match=message):
        Material(**{field: value})


def test_edge_values_are_accepted():
    Material(poisson_ratio=0.5)       # incompressible: fine for the BEM
    Material(poisson_ratio=-0.999)
    Material(damping=0.0)             # undamped springs


def test_replace_validates():
    with pytest.raises(ValueError, match="stiffness"):
        Material().replace(stiffness=-1.0)


def test_from_paper_rejects_a_bad_time_unit():
    with pytest.raises(ValueError, match=r"time_unit must be finite and > 0 \(s\)"):
        Material.from_paper(100, 0.48, 1.05, 0.4, 0.6, time_unit=0.0)
