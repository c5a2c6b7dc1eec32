"""The Kelvin kernels against Navier's equation and Hooke's law, independently of the BEM."""

import numpy as np

from mjbem.bem.kelvin import displacement_kernel, point_force_field, shear_modulus, traction_kernel

# Central differences with step H at distances r >= 0.5 m: truncation ~(H/r)^2 <= 4e-8 of the
# gradient, round-off ~eps/H ~ 1e-12. Hooke's law multiplies the trace error by
# lambda/mu = 2 nu/(1 - 2 nu) = 49 at nu = 0.49, so 1e-5 of the largest traction component is safe.
H = 1e-4
FD_RTOL = 1e-5


def _gradient(field, y):
    """d field_k / d y_j by central differences, (3, 3) [k, j]."""
    grad = np.empty((3, 3))
    for j in range(3):
        e = np.zeros(3)
        e[j] = H
        grad[:, j] = (field(y + e) - field(y - e)) / (2 * H)
    return grad


def test_traction_kernel_is_hooke_of_displacement_kernel():
    rng = np.random.default_rng(1)
    E = 2.5
    for nu in (0.0, 0.3, 0.49, 0.5):
        mu = shear_modulus(E, nu)
        lam = 2 * mu * nu / (1 - 2 * nu) if nu < 0.5 else None
        x = rng.normal(size=3)
        for _ in range(3):
            direction = rng.normal(size=3)
            y = x + direction / np.linalg.norm(direction) * rng.uniform(0.5, 2.0)
            n = rng.normal(size=3)
            n /= np.linalg.norm(n)
            for l in range(3):
                f = np.eye(3)[l]
                u = lambda p: point_force_field(p[None], n[None], x, f, E, nu)[0][0]  # noqa: E731
                grad = _gradient(u, y)
                strain = 0.5 * (grad + grad.T)
                if lam is None:
                    # Incompressible: Kelvin's pressure is r_l / (4 pi r^3) (minus the limit of
                    # lam * div u as nu -> 1/2); the displacement itself is divergence-free.
                    d = y - x
                    pressure = d[l] / (4 * np.pi * np.linalg.norm(d) ** 3)
                    assert abs(np.trace(grad)) < 1e-6
                    sigma = -pressure * np.eye(3) + 2 * mu * strain
                else:
                    sigma = lam * np.trace(strain) * np.eye(3) + 2 * mu * strain
                t = point_force_field(y[None], n[None], x, f, E, nu)[1][0]
                np.testing.assert_allclose(t, sigma @ n, rtol=FD_RTOL, atol=FD_RTOL * np.abs(t).max())


def test_navier_equilibrium_and_symmetry():
    """div sigma = 0 away from the source (checked via the traction on a small sphere: zero net
    force), u* symmetric in l, k, and reciprocal u*(x, y) = u*(y, x)."""
    nu = 0.3
    d = np.array([0.3, -0.7, 0.5])
    U = displacement_kernel(d, nu)
    np.testing.assert_allclose(U, U.T, rtol=1e-14)
    np.testing.assert_allclose(displacement_kernel(-d, nu), U, rtol=1e-14)
    # Net traction over a closed sphere around the source balances the unit point force:
    # integral of p*_lk over a sphere enclosing x equals -delta_lk (a sphere not enclosing x: 0).
    from mjbem.surfaces.shapes import geodesic_sphere

    v, f = geodesic_sphere(24, radius=1.0)
    c = v[f].mean(axis=1)
    normal = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    area = 0.5 * np.linalg.norm(normal, axis=1)
    normal /= 2 * area[:, None]
    for src, expected in ((np.array([0.1, 0.2, -0.1]), -np.eye(3)), (np.array([3.0, 0, 0]), 0 * np.eye(3))):
        T = traction_kernel(c - src, normal, nu)
        total = np.einsum("f,flk->lk", area, T)
        # Midpoint rule on 11520 flat faces: O(h^2) ~ 1e-3 error.
        np.testing.assert_allclose(total, expected, atol=3e-3)
