"""Sparse surface maps: barycentric (coarse -> particles) and spiky kernel (particles -> render)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mjbem.surfaces.interp import (
    MAX_NEIGHBOURS,
    barycentric_map,
    kernel_map,
    spiky_kernel,
)
from mjbem.surfaces.shapes import organ_like
from mjbem.surfaces.particles import sample_particles
from mjbem.surfaces.quality import vertex_normals as _vertex_normals

#: Round-off allowance for maps that are exact in exact arithmetic (relative to the field size).
EXACT = 1e-12


@pytest.fixture(scope="module")
def coarse():
    return organ_like(8, 0.1)  # 642 vertices, a 10 cm bean


@pytest.fixture(scope="module")
def render():
    v, f = organ_like(32, 0.1)  # 10242 vertices: a finer surface of the same body
    return v, f


def _affine(points, a, b):
    return a + points @ b.T


def _rigid(points, rotvec, translation):
    R = Rotation.from_rotvec(rotvec).as_matrix()
    return points @ R.T - points + translation


# ---------------------------------------------------------------------------- barycentric


def test_barycentric_map_reproduces_linear_fields(coarse):
    v, f = coarse
    particles = sample_particles(v, f, 3.0, seed=1)
    B = barycentric_map(f, particles.face, particles.barycentric, v.shape[0])
    assert B.shape == (len(particles), v.shape[0])
    assert np.diff(B.indptr).max() <= 3
    np.testing.assert_allclose(np.asarray(B.sum(axis=1)).ravel(), 1.0, atol=EXACT)
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=3), rng.normal(size=(3, 3))
    u = _affine(v, a, b)
    exact = _affine(particles.positions, a, b)
    assert np.abs(B @ u - exact).max() <= EXACT * np.abs(exact).max()
    # At rho = 1 the map is the identity (particle i is vertex i).
    ones = sample_particles(v, f, 1.0)
    B1 = barycentric_map(f, ones.face, ones.barycentric, v.shape[0])
    assert np.array_equal(B1.toarray(), np.eye(v.shape[0]))


@pytest.mark.parametrize(
    "change, match",
    [
        (lambda face, bary: (face, bary * 1.1), "sum to 1"),
        (lambda face, bary: (face, bary[:, [1, 0, 2]] - [0.2, -0.2, 0.0]), "non-negative"),
        (lambda face, bary: (face + 10**6, bary), "outside"),
        (lambda face, bary: (face[:-1], bary), "differ in length"),
    ],
)
def test_barycentric_map_rejects_bad_input(coarse, change, match):
    v, f = coarse
    p = sample_particles(v, f, 2.0)
    face, bary = change(p.face, p.barycentric)
    with pytest.raises(ValueError, match=match):
        barycentric_map(f, face, bary, v.shape[0])


# ---------------------------------------------------------------------------- kernel


def test_spiky_kernel_is_normalized_with_compact_support():
    h = 0.02
    r = np.linspace(0.0, h, 200001)
    w = spiky_kernel(r, h)
    assert w[-1] == 0.0 and spiky_kernel(1.5 * h, h) == 0.0 and (w[:-1] > 0).all()
    integral = np.trapezoid(4.0 * np.pi * r**2 * w, r)  # unit mass in 3-D
    assert abs(integral - 1.0) < 1e-6


def test_every_render_vertex_has_support(coarse, render):
    particles = coarse[0]
    far = np.vstack([render[0], [[0.5, 0.5, 0.5], [-1.0, 2.0, 0.0]]])  # far outside the organ
    W, h = kernel_map(particles, far, return_radius=True)
    nnz = np.diff(W.indptr)
    assert nnz.min() >= 6 and nnz.max() <= MAX_NEIGHBOURS
    assert 8 <= nnz.mean() <= 16  # modest rows: the render map is a cheap mat-vec
    assert (h > 0).all() and np.isfinite(h).all()
    np.testing.assert_allclose(np.asarray(W.sum(axis=1)).ravel(), 1.0, atol=EXACT)


def test_kernel_map_reproduces_constant_and_rigid_displacements(coarse, render):
    particles, rv = coarse[0], render[0]
    W = kernel_map(particles, rv)
    shift = np.array([0.013, -0.004, 0.021])
    assert np.abs(W @ np.tile(shift, (particles.shape[0], 1)) - shift).max() <= EXACT * 0.021
    for rotvec in ([1e-3, -2e-3, 5e-4], [0.4, 1.1, -0.7], [0.0, 0.0, np.pi]):
        u = _rigid(particles, rotvec, shift)
        exact = _rigid(rv, rotvec, shift)
        assert np.abs(W @ u - exact).max() <= EXACT * np.abs(exact).max(), rotvec
    # ... and any affine field, which is what makes it exact for rotations.
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=3), rng.normal(size=(3, 3))
    exact = _affine(rv, a, b)
    assert np.abs(W @ _affine(particles, a, b) - exact).max() <= EXACT * np.abs(exact).max()


def test_plain_kernel_mean_is_not_rigid(coarse, render):
    """The paper's order-0 mean keeps translations but not rotations: why order=1 is default."""
    particles, rv = coarse[0], render[0]
    W0 = kernel_map(particles, rv, order=0)
    assert W0.data.min() > 0.0  # a convex combination
    u = _rigid(particles, [0.0, 0.0, 0.5], np.zeros(3))
    exact = _rigid(rv, [0.0, 0.0, 0.5], np.zeros(3))
    assert np.abs(W0 @ u - exact).max() > 1e-5
    shift = np.array([0.01, 0.02, -0.03])
    assert np.abs(W0 @ np.tile(shift, (particles.shape[0], 1)) - shift).max() <= EXACT * 0.03


def test_smooth_field_error_is_bounded_and_shrinks_with_refinement(render):
    """u = A sin(k . x) (wavelengths 8 cm and 4 cm on a 10 cm organ): the first-order map's
    error is O(h^2 |grad^2 u|). Stated bound: below 10 % of A with 642 particles (spacing about
    7 mm; measured 8.2 %), and halving the spacing cuts it at least 2.5x (measured 3.0x)."""
    rv = render[0]
    k = 2.0 * np.pi / 0.08 * np.array([1.0, 0.6, 0.3])  # 8 cm wavelength along x
    amplitude = 0.002

    def field(x):
        return amplitude * np.column_stack([np.sin(x @ k), np.cos(x @ k), np.sin(2 * x[:, 0] * k[0])])

    errors = []
    for frequency in (8, 16):  # 642 and 2562 particles: spacing halves
        particles = organ_like(frequency, 0.1)[0]
        W = kernel_map(particles, rv)
        errors.append(np.abs(W @ field(particles) - field(rv)).max() / amplitude)
    assert errors[0] < 0.10
    assert errors[1] < errors[0] / 2.5


def test_normals_keep_the_other_side_of_a_thin_part_out():
    """Two parallel sheets 2 mm apart: a vertex on the top sheet uses only top particles."""
    g = np.linspace(-0.02, 0.02, 11)
    x, y = np.meshgrid(g, g)
    top = np.column_stack([x.ravel(), y.ravel(), np.full(x.size, 0.001)])
    bottom = top * [1, 1, -1]
    particles = np.vstack([top, bottom])
    normals = np.vstack([np.tile([0, 0, 1.0], (top.shape[0], 1)), np.tile([0, 0, -1.0], (top.shape[0], 1))])
    vertex = np.array([[0.001, 0.002, 0.0012]])
    W = kernel_map(particles, vertex, particle_normals=normals, render_normals=[[0, 0, 1.0]], order=0)
    assert (W.indices < top.shape[0]).all()
    W_all = kernel_map(particles, vertex, order=0)
    assert (W_all.indices >= top.shape[0]).any()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"support": 1.0}, "support"),
        ({"support": float("nan")}, "support"),
        ({"order": 2}, "order"),
        ({"neighbours": 3}, "neighbours"),
        ({"particle_normals": np.ones((5, 3))}, "both"),
    ],
)
def test_kernel_map_rejects_bad_arguments(coarse, kwargs, match):
    with pytest.raises(ValueError, match=match):
        kernel_map(coarse[0], coarse[0][:50], **kwargs)


def test_kernel_map_rejects_nan_positions(coarse):
    bad = coarse[0].copy()
    bad[3, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        kernel_map(bad, coarse[0])


def test_kernel_map_with_surface_normals_stays_rigid(coarse, render):
    (pv, pf), (rv, rf) = coarse, render
    W = kernel_map(pv, rv, particle_normals=_vertex_normals(pv, pf), render_normals=_vertex_normals(rv, rf))
    u = _rigid(pv, [0.3, -0.2, 0.9], [0.0, 0.01, 0.0])
    exact = _rigid(rv, [0.3, -0.2, 0.9], [0.0, 0.01, 0.0])
    assert np.abs(W @ u - exact).max() <= EXACT * np.abs(exact).max()


def test_weights_stay_bounded_where_particles_are_dense(coarse, render):
    """Dense particles (rho = 3) make small neighbourhoods with little depth: without growth the
    first-order weights explode; with the default Lebesgue target they stay near it."""
    pv, pf = coarse
    particles = sample_particles(pv, pf, 3.0).positions
    rv = render[0]
    grown = kernel_map(particles, rv)
    fixed = kernel_map(particles, rv, lebesgue_target=None)
    lebesgue = lambda W: np.abs(W).sum(axis=1).A.ravel()  # noqa: E731
    assert lebesgue(grown).max() < 2.5
    assert lebesgue(fixed).max() > 10.0
    u = _rigid(particles, [0.5, 0.2, -0.4], [0.01, 0.0, 0.0])
    exact = _rigid(rv, [0.5, 0.2, -0.4], [0.01, 0.0, 0.0])
    assert np.abs(grown @ u - exact).max() <= EXACT * np.abs(exact).max()
