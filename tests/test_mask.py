"""The pressure mask conserves force exactly and spreads it with decreasing Gaussian weights."""

import numpy as np
import pytest

from mjbem.bem.mask import SUPPORT_WIDTHS, PressureMask, vertex_adjacency
from mjbem.surfaces.shapes import geodesic_sphere, organ_like

# Weights are normalized per column; sums of a few hundred float64 terms carry ~1e-15 error.
CONSERVATION_TOL = 1e-12


@pytest.fixture(scope="module")
def organ():
    return organ_like(9)  # 812 vertices


@pytest.fixture(scope="module")
def organ_mask(organ):
    return PressureMask(*organ, scale=0.02)


def _random_load(n, k, seed):
    rng = np.random.default_rng(seed)
    return rng.integers(0, n, size=k), rng.normal(size=(k, 3))


def test_adjacency(organ):
    v, f = organ
    adj = vertex_adjacency(f, len(v))
    assert (adj != adj.T).nnz == 0 and adj.diagonal().sum() == 0
    # Closed triangle mesh: E = 3F/2 edges, each stored twice.
    assert adj.nnz == 3 * len(f)


@pytest.mark.parametrize("kw", [dict(depth=2), dict(radius=0.012), dict(scale=0.02), dict(scale=0.05)])
def test_total_force_conserved(organ, kw):
    v, f = organ
    mask = PressureMask(v, f, **kw)
    colsum = np.asarray(mask.matrix.sum(axis=0)).ravel()
    assert np.abs(colsum - 1.0).max() < CONSERVATION_TOL
    for seed, k in enumerate((1, 2, 5, 40)):
        idx, force = _random_load(len(v), k, seed)
        out_idx, out_force = mask.spread(idx, force)
        assert np.all(np.diff(out_idx) > 0)  # sorted, unique
        np.testing.assert_allclose(out_force.sum(axis=0), force.sum(axis=0), rtol=0, atol=CONSERVATION_TOL)
        dense = np.zeros((len(v), 3))
        np.add.at(dense, idx, force)
        spread = mask.spread_dense(dense)
        np.testing.assert_allclose(spread.sum(axis=0), force.sum(axis=0), rtol=0, atol=CONSERVATION_TOL)
        # Sparse and dense forms agree, and nothing lands outside the returned indices.
        np.testing.assert_allclose(spread[out_idx], out_force, rtol=0, atol=1e-14)
        rest = np.ones(len(v), bool)
        rest[out_idx] = False
        assert np.all(spread[rest] == 0.0)


def test_weights_decrease_with_distance_and_are_nearly_symmetric(organ, organ_mask):
    v, _ = organ
    s = organ_mask.matrix
    for j in (0, 100, 400, 811):
        idx, w = organ_mask.neighbourhood(j)
        assert j in idx and np.isclose(w.sum(), 1.0)
        r = np.linalg.norm(v[idx] - v[j], axis=1)
        order = np.argsort(r)
        assert np.all(np.diff(w[order]) <= 1e-15)  # non-increasing with distance
        assert w[idx == j][0] == w.max()
        # Gaussian of width support / SUPPORT_WIDTHS: edge weight exp(-SUPPORT_WIDTHS^2) of centre.
        assert w.min() / w.max() == pytest.approx(np.exp(-SUPPORT_WIDTHS**2), rel=1e-9)
    # Symmetric-ish: where both S[i, j] and S[j, i] exist they are of the same size (the mesh is
    # nearly uniform, so neighbourhoods have similar supports).
    both = s.multiply(s.T > 0).tocoo()
    ratio = both.data / np.asarray(s.T[both.row, both.col]).ravel()
    assert np.median(np.abs(np.log(ratio))) < 0.25


def test_depth_zero_is_identity(organ):
    v, f = organ
    mask = PressureMask(v, f, depth=0)
    np.testing.assert_array_equal(mask.matrix.toarray(), np.eye(len(v)))
    idx, force = _random_load(len(v), 5, 3)
    force[1:] = 0
    out_idx, out_force = mask.spread(idx[:1], force[:1])
    assert out_idx.tolist() == [idx[0]]
    np.testing.assert_array_equal(out_force, force[:1])


def test_depth_rings():
    v, f = geodesic_sphere(5)
    mask = PressureMask(v, f, depth=1)
    adj = vertex_adjacency(f, len(v))
    np.testing.assert_array_equal(mask.sizes, np.diff(adj.indptr) + 1)  # the vertex + 1 ring


@pytest.mark.parametrize("scale", [0.01, 0.02, 0.05])
def test_neighbourhood_count_matches_scale(organ, scale):
    v, f = organ
    mask = PressureMask(v, f, scale=scale)
    expected = round(scale * len(v))
    assert np.all(mask.sizes == expected)
    assert mask.mask_scale == pytest.approx(scale, rel=0.05)


def test_radius_support(organ):
    v, f = organ
    radius = 0.012
    mask = PressureMask(v, f, radius=radius)
    coo = mask.matrix.tocoo()
    r = np.linalg.norm(v[coo.row] - v[coo.col], axis=1)
    assert r.max() <= radius
    assert np.all(mask.support == radius)


def test_excluded_vertices_get_nothing(organ):
    v, f = organ
    held = v[:, 0] < np.quantile(v[:, 0], 0.2)  # one end held
    mask = PressureMask(v, f, scale=0.03, exclude=held)
    assert np.all(mask.matrix[held].sum(axis=1) == 0)
    colsum = np.asarray(mask.matrix.sum(axis=0)).ravel()
    assert np.abs(colsum - 1.0).max() < CONSERVATION_TOL
    # Free vertices still get exactly the target count of eligible neighbours.
    assert np.all(mask.sizes == round(0.03 * len(v)))
    for seed in range(3):
        idx, force = _random_load(len(v), 6, seed)
        out_idx, out_force = mask.spread(idx, force)
        assert not held[out_idx].any()
        np.testing.assert_allclose(out_force.sum(axis=0), force.sum(axis=0), rtol=0, atol=CONSERVATION_TOL)


def test_force_near_fixed_region(organ):
    """A load at the rim of the held region stays on the free side, total unchanged."""
    v, f = organ
    held = v[:, 0] < np.quantile(v[:, 0], 0.2)
    adj = vertex_adjacency(f, len(v))
    rim = np.flatnonzero(~held & (adj @ held.astype(int) > 0))
    inside = np.flatnonzero(held & (adj @ (~held).astype(int) == 0))
    for kw in (dict(depth=2), dict(radius=0.015), dict(scale=0.02)):
        free_only = PressureMask(v, f, exclude=held, **kw)
        everywhere = PressureMask(v, f, **kw)
        j = rim[0]
        force = np.array([[0.0, 0.0, -1.0]])
        idx, out = free_only.spread([j], force)
        idx_all, _ = everywhere.spread([j], force)
        assert held[idx_all].any() and not held[idx].any()
        np.testing.assert_allclose(out.sum(axis=0), force[0], rtol=0, atol=CONSERVATION_TOL)
        # A load deep inside the held region moves to the nearest free vertices, conserved.
        idx, out = free_only.spread([inside[0]], force)
        assert idx.size >= 1 and not held[idx].any()
        np.testing.assert_allclose(out.sum(axis=0), force[0], rtol=0, atol=CONSERVATION_TOL)


def test_repeated_indices_add(organ_mask):
    idx, out = organ_mask.spread([5, 5], [[1.0, 0, 0], [2.0, 0, 0]])
    idx1, out1 = organ_mask.spread([5], [[3.0, 0, 0]])
    np.testing.assert_array_equal(idx, idx1)
    np.testing.assert_allclose(out, out1, rtol=1e-14)


def test_bad_arguments(organ, organ_mask):
    v, f = organ
    with pytest.raises(ValueError, match="give one of depth, radius, scale; got depth, scale"):
        PressureMask(v, f, depth=1, scale=0.02)
    with pytest.raises(ValueError, match=r"scale .* must be in \(0, 1\]; got 2.0"):
        PressureMask(v, f, scale=2.0)
    with pytest.raises(ValueError, match=r"depth must be an integer >= 0"):
        PressureMask(v, f, depth=-1)
    with pytest.raises(ValueError, match=r"radius must be finite and > 0"):
        PressureMask(v, f, radius=0.0)
    with pytest.raises(ValueError, match="exclude covers all"):
        PressureMask(v, f, depth=1, exclude=np.ones(len(v), bool))
    with pytest.raises(ValueError, match=r"indices must be in \[0, 812\)"):
        organ_mask.spread([812], [[0, 0, 1.0]])
    with pytest.raises(ValueError, match="disagree"):
        organ_mask.spread([1, 2], [[0, 0, 1.0]])
    empty_idx, empty_force = organ_mask.spread([], np.zeros((0, 3)))
    assert empty_idx.size == 0 and empty_force.shape == (0, 3)
