"""The half-space (Boussinesq) solutions behind the sub-element contact compliance, against
their closed forms and brute-force quadrature."""

import numpy as np
import pytest

from mjbem.bem import halfspace as hs

A = 2.0e-3  # m, a patch radius


def test_centre_values_match_the_contact_laws():
    # Hertz: the centre displacement equals the approach a^2 / R when F = 4/3 E* a^3 / R
    assert hs.hertz_normal(0.0, A) == pytest.approx(3.0 / (4.0 * A), rel=1e-14)
    # Boussinesq's flat punch: F = 2 a E* d
    assert hs.punch_normal(0.0, A) == pytest.approx(1.0 / (2.0 * A), rel=1e-14)
    # uniform disc: 2 p a / E* with p = F / (pi a^2)
    assert hs.disc_normal(0.0, A) == pytest.approx(2.0 / (np.pi * A), rel=1e-12)


@pytest.mark.parametrize("law", [hs.hertz_normal, hs.punch_normal, hs.disc_normal])
def test_continuous_at_the_rim_and_a_point_load_far_away(law):
    eps = 1e-9
    inside, outside = law(A * (1 - eps), A), law(A * (1 + eps), A)
    assert inside == pytest.approx(outside, rel=1e-4)   # sqrt(eps)-type rim slopes at most
    # far field: Boussinesq's point load 1 / (pi r), the patch's size entering as (a / r)^2
    r = 50 * A
    assert law(r, A) == pytest.approx(hs.point_normal(r), rel=(A / r) ** 2)


def test_tangential_factor_of_an_incompressible_patch():
    assert hs.tangential_factor(0.5) == pytest.approx(1.5)
    assert hs.tangential_factor(0.0) == pytest.approx(1.0)


def _hexagon(side):
    ang = np.arange(6) * np.pi / 3
    v = np.vstack([[0.0, 0.0, 0.0], np.c_[side * np.cos(ang), side * np.sin(ang), np.zeros(6)]])
    f = np.array([[0, 1 + i, 1 + (i + 1) % 6] for i in range(6)])
    return v, f


def _monte_carlo_hat(v, f, x, n=200_000, seed=0):
    rng = np.random.default_rng(seed)
    total, area = 0.0, 0.0
    for tri in v[f]:
        r1, r2 = rng.random(n), rng.random(n)
        s = np.sqrt(r1)
        p = (1 - s)[:, None] * tri[0] + (s * (1 - r2))[:, None] * tri[1] + (s * r2)[:, None] * tri[2]
        a = 0.5 * np.linalg.norm(np.cross(tri[1] - tri[0], tri[2] - tri[0]))
        total += a * np.mean((1 - s) / np.linalg.norm(p - x, axis=1))
        area += a / 3
    return total / (np.pi * area)


@pytest.mark.parametrize("x", [(0.0, 0.0, 0.0), (2e-3, 1e-3, 0.0), (4e-3, -3e-3, 0.0), (2e-2, 0, 0)])
def test_hat_traction_against_brute_force(x):
    v, f = _hexagon(7e-3)
    x = np.asarray(x)
    # 200 000 samples per triangle: the 1/r integrand's Monte Carlo error is below 1 %
    assert hs.hat_normal(v, f, 0, x) == pytest.approx(_monte_carlo_hat(v, f, x), rel=1e-2)


def test_hat_traction_is_a_point_load_far_away():
    v, f = _hexagon(7e-3)
    r = 0.2
    # the hat's second moment over r^2: (7 mm / 20 cm)^2 ~ 1e-3
    assert hs.hat_normal(v, f, 0, np.array([r, 0, 0])) == pytest.approx(hs.point_normal(r), rel=2e-3)


def test_bad_radius_is_refused():
    with pytest.raises(ValueError, match="radius"):
        hs.hertz_normal(0.0, 0.0)
