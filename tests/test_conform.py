"""Conforming, graded BEM meshes (mjbem.surfaces.conform) on a sphere with analytic held regions.

The body is a unit-radius-scaled icosphere (trimesh, 5 subdivisions: 10242 vertices, edges of
~1.2 % of the radius), its "fine surface". Held: the cap ``x > 0.3 R``, exact area
``2 pi R^2 (1 - 0.3)`` on the sphere (the polyhedron's is smaller by its chord error, ~1e-4).

Tolerances, and why:
- Vertices placed on the curve are found by 30 bisection steps along an edge (2^-30 of it) and
  then projected onto the fine polyhedron, which moves them by at most its chord error
  (~5e-5 R): asserted within 1e-4 R of the plane.
- Held area: a conforming mesh's held triangles cover the cap up to the chord error of the
  coarse triangles along the curve (second order); a vertex-held mesh misses a strip up to half
  an edge wide (first order). Asserted: conforming within 3 % and 4x closer than vertex-held.
"""

from __future__ import annotations

import numpy as np
import pytest

from mjbem.surfaces import conform
from mjbem.surfaces.meshcheck import check_surface
from mjbem.surfaces.held import held_points

trimesh = pytest.importorskip("trimesh")

R = 0.05
CAP = [{"kind": "halfspace", "point": [0.3 * R, 0.0, 0.0], "direction": [1.0, 0.0, 0.0]}]
CAP_AREA = 2.0 * np.pi * R**2 * (1.0 - 0.3)


@pytest.fixture(scope="module")
def fine():
    s = trimesh.creation.icosphere(subdivisions=5, radius=R)
    return np.asarray(s.vertices, float), np.asarray(s.faces, np.int64)


@pytest.fixture(scope="module")
def coarse():
    s = trimesh.creation.icosphere(subdivisions=3, radius=R)  # 642 vertices
    return np.asarray(s.vertices, float), np.asarray(s.faces, np.int64)


def _normals(v, f):
    from mjbem.surfaces.quality import vertex_normals as _vertex_normals

    n = _vertex_normals(v, f)
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def _held_area(v, f, fixed):
    tri = v[f[fixed[f].all(axis=1)]]
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum()


def test_level_set_sign_is_the_rule():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2000, 3)) * 0.03
    n = rng.normal(size=(2000, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    rule = [{"kind": "ball", "centre": [0.01, 0, 0], "radius": 0.02, "normal": [0, 0, 1], "min_cos": 0.2},
            {"kind": "slab", "point": [0, 0, 0], "direction": [0, 1, 0], "half_width": 0.005},
            {"kind": "halfspace", "point": [0, 0, 0.02], "direction": [0, 0, 1],
             "normal": [0, 0, 1], "min_cos": 0.5}]
    np.testing.assert_array_equal(conform.level_set(x, n, rule) < 0, held_points(x, n, rule))
    with pytest.raises(ValueError, match="kind"):
        conform.level_set(x, n, [{"kind": "cone"}])


def test_box_and_intersection_regions_are_their_definitions():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(4000, 3)) * 0.02
    n = rng.normal(size=(4000, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    c = np.array([0.01, -0.005, 0.0])
    axes = np.array([[np.cos(0.4), np.sin(0.4), 0.0], [-np.sin(0.4), np.cos(0.4), 0.0], [0.0, 0.0, 1.0]])
    half = np.array([0.02, 0.01, 0.015])
    box = {"kind": "box", "centre": c.tolist(), "half_extents": half.tolist(), "axes": axes.tolist()}
    local = (x - c) @ axes.T
    in_box = np.all(np.abs(local) < half, axis=1)
    assert 0.05 < in_box.mean() < 0.6        # the sample exercises both sides
    np.testing.assert_array_equal(held_points(x, n, [box]), in_box)
    # axis-aligned by default
    plain = {"kind": "box", "centre": c.tolist(), "half_extents": half.tolist()}
    np.testing.assert_array_equal(held_points(x, n, [plain]), np.all(np.abs(x - c) < half, axis=1))
    # an intersection: the box, below a plane, facing +z; its level set's sign is the same
    ball = {"kind": "ball", "centre": [0, 0, 0], "radius": 0.025}
    below = {"kind": "halfspace", "point": [0, 0, 0.005], "direction": [0, 0, -1]}
    both = {"kind": "intersection", "regions": [box, below, ball], "normal": [0, 0, 1], "min_cos": 0.1}
    expected = in_box & (x[:, 2] < 0.005) & (np.linalg.norm(x, axis=1) < 0.025) & (n[:, 2] > 0.1)
    assert expected.sum() > 20
    np.testing.assert_array_equal(held_points(x, n, [both]), expected)
    np.testing.assert_array_equal(conform.level_set(x, n, [both]) < 0, expected)
    with pytest.raises(ValueError, match="half_extents"):
        held_points(x, n, [{"kind": "box", "centre": [0, 0, 0], "half_extents": [0.01, -0.01, 0.01]}])
    with pytest.raises(ValueError, match="intersection needs"):
        held_points(x, n, [{"kind": "intersection", "regions": []}])
    with pytest.raises(ValueError, match="non-empty list"):
        held_points(x, n, box)


def test_label_region_is_the_distance_to_the_label():
    """A held label's region (:func:`mjbem.surfaces.held.label_rule`) on a grid with anisotropic
    voxels, a rotated frame and an offset origin: for a label that fills a half-space of
    voxels the distance to its voxel centres is linear across the plane, and the Gaussian
    leaves a linear field as it is, so the level set is exactly ``(i - 8 - d) * mean spacing``
    (to round-off, away from the grid's faces, where the Gaussian's border mode bends it): on
    the voxel lines the distance to the voxel centres, trilinear between them; off the grid
    nothing is held. Around a ball of voxels the region is within a quarter voxel of the raw
    one (distance to the nearest voxel centre <= ``d``: bumpy at the voxel scale off the voxel
    lines, which the trilinear field and the smoothing even out; measured held up to 1.15,
    free from 0.79, for ``d`` = 1)."""
    from mjbem.surfaces.held import label_rule, level_set, voxel_distance

    shape, spacing = (24, 20, 22), np.array([2.0e-3, 1.5e-3, 1.8e-3])
    t = 0.3
    direction = np.array([[np.cos(t), -np.sin(t), 0.0], [np.sin(t), np.cos(t), 0.0], [0.0, 0.0, 1.0]])
    origin = np.array([0.01, -0.02, 0.005])
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1)
    half = ijk[..., 0] < 9                                  # voxels i <= 8
    rule = label_rule(half, spacing, origin, direction, 1.5)
    rng = np.random.default_rng(3)
    inner = rng.uniform([9, 5, 5], [15, 15, 17], size=(500, 3))       # continuous indices
    x = origin + (inner * spacing) @ direction.T
    phi = level_set(x, np.zeros_like(x), rule)
    expected = (inner[:, 0] - 8.0 - 1.5) * spacing.mean()
    np.testing.assert_allclose(phi, expected, atol=1e-12)
    # on voxel lines (integer j, k) that is the distance to the label's voxel centres itself
    on_lines = np.c_[inner[:, 0], np.round(inner[:, 1:])]
    y = origin + (on_lines * spacing) @ direction.T
    np.testing.assert_allclose(voxel_distance(y, half, spacing, origin, direction), inner[:, 0] - 8.0,
                               atol=1e-9)
    outside = origin + (np.array([[-2.0, 10, 10], [10, 10, 30.0]]) * spacing) @ direction.T
    assert not held_points(outside, np.zeros_like(outside), rule).any()
    ball = np.linalg.norm((ijk - [12, 10, 11]) * spacing, axis=-1) < 0.008
    rule = label_rule(ball, spacing, origin, direction, 1.0)
    idx = rng.uniform([0, 0, 0], np.array(shape) - 1, size=(6000, 3))
    idx = idx[np.linalg.norm((idx - [12, 10, 11]) * spacing, axis=1) > 0.008]   # outside the ball
    pts = origin + (idx * spacing) @ direction.T
    d = voxel_distance(pts, ball, spacing, origin, direction)
    held = held_points(pts, np.zeros_like(pts), rule)
    assert held.sum() > 50 and np.all(d[held] < 1.25) and np.all(d[~held] > 0.75), (
        held.sum(), d[held].max(), d[~held].min())
    with pytest.raises(ValueError, match="at least one voxel"):
        label_rule(np.zeros(shape, bool), spacing, origin, direction, 1.0)
    with pytest.raises(ValueError, match="distance_voxels"):
        label_rule(ball, spacing, origin, direction, 0.0)


def test_conforming_mesh_follows_the_cap(fine, coarse):
    fv, ff = fine
    # Graded as on the clamped benchmark: boundary edges 0.3 h0, growing by 1 per unit distance.
    v, f, fixed = conform.conforming_mesh(*coarse, fv, ff, CAP, edge_ratio=0.3, grading=1.0)
    check_surface(v, f)  # closed, manifold, outward, no degenerate triangle
    assert conform._min_angle_deg(v, f) > 10.0
    x = v[:, 0] - 0.3 * R
    # Every edge has its ends on one side, or one end on the curve.
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    on = fixed & (x < 1e-4 * R)  # held vertices not strictly inside are on the curve
    assert np.all(np.abs(x[on]) < 1e-4 * R)
    s = np.where(on, 0, np.sign(x))
    assert not np.any(s[edges[:, 0]] * s[edges[:, 1]] < 0)
    assert on.sum() > 20
    # Held = the cap exactly (on the curve or inside).
    np.testing.assert_array_equal(fixed, on | (x > 0))
    # Graded: the edges along the curve are well below the base mesh's (0.3 h0, bisection
    # stops within a factor 1.4).
    h0 = conform.mean_edge(*coarse)
    e = np.linalg.norm(v[edges[:, 0]] - v[edges[:, 1]], axis=1)
    at_curve = on[edges[:, 0]] & on[edges[:, 1]]
    assert np.median(e[at_curve]) < 0.6 * h0


def test_held_area_converges_faster_than_vertex_held(fine):
    fv, ff = fine
    errors = {}
    for sub in (2, 3):
        s = trimesh.creation.icosphere(subdivisions=sub, radius=R)
        cv, cf = np.asarray(s.vertices, float), np.asarray(s.faces, np.int64)
        v, f, fixed = conform.conforming_mesh(cv, cf, fv, ff, CAP)
        plain = held_points(cv, _normals(cv, cf), CAP)
        errors[sub] = (abs(_held_area(v, f, fixed) / CAP_AREA - 1),
                       abs(_held_area(cv, cf, plain) / CAP_AREA - 1))
    for sub, (conf, plain) in errors.items():
        assert conf < 0.03 and conf < 0.25 * plain, (sub, conf, plain)
    assert errors[3][0] < errors[2][0]


def test_n_target_and_normal_condition(fine, coarse):
    fv, ff = fine
    # Cap by the normal only: n . x > 0.7 (a cone of 45.6 degrees about +x).
    rule = [{"kind": "all", "normal": [1.0, 0.0, 0.0], "min_cos": 0.7}]
    v, f, fixed = conform.conforming_mesh(*coarse, fv, ff, rule, n_target=600)
    check_surface(v, f)
    assert abs(len(v) - 600) < 0.1 * 600
    # On the sphere the normal condition is the plane x = 0.7 R.
    x = v[:, 0] / R - 0.7
    on = fixed & (x < 1e-3)
    assert on.sum() > 10 and np.all(np.abs(x[on]) < 2e-3)  # interpolated normals: ~1e-3
    with pytest.raises(ValueError, match="n_target"):
        conform.conforming_mesh(*coarse, fv, ff, rule, n_target=5)
    with pytest.raises(ValueError, match="edge_ratio"):
        conform.conforming_mesh(*coarse, fv, ff, rule, edge_ratio=0.0)
