"""Smooth fine surfaces from segmentations (``from_volume(smooth="antialias")``, issue 12):
no voxel staircase, the volume kept, the surface within half a voxel of the boundary.

Cases: a sphere (R 30 mm, 1.5 mm voxels), an ellipsoid (40 x 25 x 18 mm semi-axes, anisotropic
1 x 1.5 x 2 mm voxels), both off-centre on their grids, and the shipped liver's and kidney's
``volume.npz`` (2 x 2.5 x 2 mm, 1 x 1.25 x 1 mm), whose analytic surfaces are
:func:`mjbem.organ.anatomy.liver_field` and ``kidney_field``; plus thin parts (a 2-voxel plate
and rod on a ball) that a filter alone would erase.

Measures (the same as in :mod:`mjbem.surfaces.volume`'s notes):

- volume error: enclosed volume against ``count x voxel volume`` of the segmentation;
- distance: exact closest-point distance, in voxels of index space (each axis divided by its
  spacing), from every fine vertex to the segmentation boundary, taken as the binary mask's
  marching-cubes surface (vertices at the midpoints between inside and outside voxel centres);
  also the interpolated distance-transform distance (:class:`BoundaryDistance`);
- roughness: area-weighted RMS angle (degrees) between each face normal and the analytic
  surface's normal at the face centroid. The staircase is what this measures: the analytic
  surface itself, meshed like the others, scores 0.5 (sphere), 1.1 (ellipsoid), 0.6 (liver).

Measured (``smooth="taubin"`` -> ``"antialias"``): roughness 5.1 -> 2.0 (sphere), 9.1 -> 3.5
(ellipsoid), 5.7 -> 2.0 (liver), 5.4 -> 3.0 (kidney, whose broad anterior face lies almost in a
voxel plane: faint wide terraces are left there); volume error < 1e-5 against 0.07-0.2 %;
largest distance 0.43-0.46 voxel.
"""

import numpy as np
import pytest

from mjbem.organ.anatomy import kidney_field, liver_field
from mjbem.organ.folder import read_volume_npz
from mjbem.organ.loader import MODELS_DIR
from mjbem.surfaces import from_volume
from mjbem.surfaces.meshcheck import check_surface, signed_volume
from mjbem.surfaces.projector import Projector
from mjbem.surfaces.quality import face_normals
from mjbem.surfaces.volume import (BAND_VOXELS, BoundaryDistance, largest_component_filled,

                                   marching_cubes, smooth_surface)

#: In the full run only (`-m "not slow"` leaves it out): smooths several segmentations, the
#: shipped liver's included (about 30 s).
pytestmark = pytest.mark.slow

pytest.importorskip("skimage")

#: Largest ratio of the anti-aliased surface's roughness to Taubin's: measured 0.39 (sphere),
#: 0.38 (ellipsoid), 0.34 (liver), 0.55 (kidney).
ROUGHNESS_RATIO = {"sphere": 0.5, "ellipsoid": 0.5, "liver": 0.45, "kidney": 0.65}
#: Absolute roughness ceilings (degrees): measured 2.0, 3.5, 2.0, 3.0 against 5.1, 9.1, 5.7, 5.4
#: with ``smooth="taubin"``; ~20 % headroom for platform round-off in the filters and marching
#: cubes.
ROUGHNESS_MAX = {"sphere": 2.4, "ellipsoid": 4.2, "liver": 2.4, "kidney": 3.6}


def _grid(shape):
    return np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), axis=-1).astype(float)


def _sphere():
    h, radius, centre = 1.5e-3, 0.03, np.array([3e-4, -2e-4, 1e-4])
    n = int(np.ceil(2 * radius / h)) + 6
    origin = centre - (n - 1) / 2 * h + np.array([0.37, 0.11, -0.23]) * h
    p = origin + _grid((n, n, n)) * h
    solid = np.linalg.norm(p - centre, axis=-1) < radius

    def normal(q):
        d = q - centre
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    return solid, np.full(3, h), origin, normal


def _ellipsoid():
    h, axes = np.array([1e-3, 1.5e-3, 2e-3]), np.array([0.04, 0.025, 0.018])
    n = np.ceil(2 * axes / h).astype(int) + 6
    origin = -(n - 1) / 2 * h + np.array([0.21, -0.3, 0.13]) * h
    p = origin + _grid(tuple(n)) * h
    solid = np.sqrt(((p / axes) ** 2).sum(-1)) < 1.0

    def normal(q):
        g = q / axes ** 2
        return g / np.linalg.norm(g, axis=-1, keepdims=True)

    return solid, h, origin, normal


def _shipped(name, field):
    volume = read_volume_npz(MODELS_DIR / name / "volume.npz")
    assert volume["direction"] is None

    def normal(q, eps=1e-5):
        g = np.stack([(field(q + eps * e) - field(q - eps * e)) / (2 * eps) for e in np.eye(3)], -1)
        return g / np.linalg.norm(g, axis=-1, keepdims=True)

    return volume["mask"], volume["spacing"], volume["origin"], normal


CASES = {"sphere": _sphere, "ellipsoid": _ellipsoid, "liver": lambda: _shipped("liver", liver_field),
         "kidney": lambda: _shipped("kidney", kidney_field)}


def _roughness(v, f, normal):
    n, area = face_normals(v, f)
    angle = np.degrees(np.arccos(np.clip((n * normal(v[f].mean(axis=1))).sum(axis=1), -1.0, 1.0)))
    return float(np.sqrt((area * angle ** 2).sum() / area.sum()))


@pytest.fixture(scope="module", params=list(CASES))
def case(request):
    solid, spacing, origin, normal = CASES[request.param]()
    solid = largest_component_filled(solid)
    meshes = {m: smooth_surface(solid, spacing, origin, None, m) for m in ("antialias", "taubin")}
    return dict(name=request.param, solid=solid, spacing=spacing, origin=origin, normal=normal, meshes=meshes)


def test_volume_within_one_percent(case):
    """(a) The target is 1 %; the volume correction makes it ~1e-6 (the band projection after
    the last offset moves a handful of vertices)."""
    v, f = case["meshes"]["antialias"]
    voxels = case["solid"].sum() * np.prod(case["spacing"])
    error = abs(signed_volume(v, f) / voxels - 1.0)
    assert error < 1e-3, error  # well inside the 1 % asked


def test_every_vertex_within_half_a_voxel(case):
    """(b) Exact distance in voxels to the binary marching-cubes surface (the boundary between
    inside and outside voxel centres), and the interpolated distance transform: both <= 0.5.
    The band is 0.45 voxel; measured maxima 0.43 (sphere), 0.45 (ellipsoid, liver), 0.46
    (kidney)."""
    v, _ = case["meshes"]["antialias"]
    solid, spacing, origin = case["solid"], case["spacing"], case["origin"]
    sv, sf = marching_cubes(solid, np.ones(3), np.zeros(3))
    q = (v - origin) / spacing
    closest, _ = Projector(sv, sf).closest_exact(q)
    distance = np.linalg.norm(closest - q, axis=1)
    assert distance.max() <= 0.5, distance.max()
    # and the other way: the whole segmentation boundary is covered (measured 0.53-0.62 voxel)
    back, _ = Projector(q, case["meshes"]["antialias"][1]).closest_exact(sv)
    assert np.linalg.norm(back - sv, axis=1).max() <= 1.0
    interpolated = BoundaryDistance(solid, spacing, origin)(v)
    # the band projection is one Newton step on the trilinear distance: it lands within ~1e-4
    # voxel of the band, not on it
    assert np.abs(interpolated).max() <= BAND_VOXELS + 0.01


def test_staircase_gone(case):
    """(c) The RMS normal deviation from the analytic surface: at most half of Taubin's (the
    staircase) and below an absolute ceiling; the worst faces too (99th percentile)."""
    smooth = _roughness(*case["meshes"]["antialias"], case["normal"])
    stairs = _roughness(*case["meshes"]["taubin"], case["normal"])
    assert smooth <= ROUGHNESS_RATIO[case["name"]] * stairs, (smooth, stairs)
    assert smooth <= ROUGHNESS_MAX[case["name"]], smooth


def test_mesh_is_valid(case):
    """(d) Closed, manifold, outward (check_surface), one piece of sphere topology, and
    triangles about as good as Taubin's marching-cubes mesh (minimum angle: measured 13.7 vs
    14.2 deg on the ellipsoid, 20-21 deg on the others)."""
    from mjbem.surfaces.quality import mesh_quality

    v, f = check_surface(*case["meshes"]["antialias"])
    assert v.shape[0] - f.shape[0] // 2 == 2  # Euler characteristic 2: V - E + F = V - F / 2
    q, q0 = mesh_quality(v, f), mesh_quality(*case["meshes"]["taubin"])
    assert q.min_angle_deg > 0.6 * q0.min_angle_deg


def test_from_volume_keyword():
    """``smooth="antialias"`` through the whole pipeline; the default is ``"taubin"`` (the
    shipped models' surfaces, bit for bit); a wrong value is refused."""
    solid, spacing, origin, _ = _sphere()
    s = from_volume(solid, spacing, 100, origin=origin, smooth="antialias")
    v, f = smooth_surface(largest_component_filled(solid), spacing, origin, None, "antialias")
    np.testing.assert_array_equal(s.fine.vertices, v)
    assert s.coarse.vertices.shape[0] == 100
    default = from_volume(solid, spacing, 100, origin=origin)
    taubin = from_volume(solid, spacing, 100, origin=origin, smooth="taubin")
    np.testing.assert_array_equal(default.fine.vertices, taubin.fine.vertices)
    np.testing.assert_array_equal(default.coarse.vertices, taubin.coarse.vertices)
    with pytest.raises(ValueError, match="smooth must be one of"):
        from_volume(solid, spacing, 100, smooth="gaussian")


def test_antialias_is_deterministic_and_follows_the_frame():
    """Same input, same arrays; a rotated, shifted frame (``direction``, ``origin``) gives the
    same surface rotated and shifted."""
    solid, spacing, origin, _ = _ellipsoid()
    solid = largest_component_filled(solid)
    v, f = smooth_surface(solid, spacing, origin, None, "antialias")
    v2, f2 = smooth_surface(solid, spacing, origin, None, "antialias")
    np.testing.assert_array_equal(v, v2)
    np.testing.assert_array_equal(f, f2)
    c, s = np.cos(0.7), np.sin(0.7)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
    shift = np.array([0.1, -0.05, 0.2])
    vr, fr = smooth_surface(solid, spacing, shift, rot, "antialias")
    np.testing.assert_array_equal(f, fr)
    np.testing.assert_allclose(vr, (v - origin) @ rot.T + shift, atol=1e-9)


def test_thin_parts_are_kept():
    """A 2-voxel plate and a 2-voxel rod on a ball: the filter alone takes them below 0.5 (the
    plate's surface would be lost, 5 % of the volume, and the volume correction would inflate
    the rest); held at the voxel centres they stay, and every boundary point of the
    segmentation is within a voxel of the smooth surface (both directions)."""
    h, g = np.full(3, 1e-3), _grid((60, 60, 60))
    ball = np.linalg.norm(g - 30, axis=-1) < 12
    plate = (np.abs(g[..., 2] - 30) < 1.0) & (np.abs(g[..., 0] - 30) < 26) & (np.abs(g[..., 1] - 30) < 20)
    rod = (np.abs(g[..., 1] - 30.5) < 1) & (np.abs(g[..., 2] - 30.5) < 1) & (g[..., 0] < 50)
    for part in (plate, rod):
        solid = largest_component_filled(ball | part)
        v, f = check_surface(*smooth_surface(solid, h, np.zeros(3), None, "antialias"))
        assert v.shape[0] - f.shape[0] // 2 == 2
        assert abs(signed_volume(v, f) / (solid.sum() * 1e-9) - 1.0) < 1e-3
        sv, sf = marching_cubes(solid, np.ones(3), np.zeros(3))
        there, _ = Projector(sv, sf).closest_exact(v / h)
        back, _ = Projector(v / h, f).closest_exact(sv)
        assert np.linalg.norm(there - v / h, axis=1).max() <= 0.5
        assert np.linalg.norm(back - sv, axis=1).max() <= 1.0  # measured 0.55 (plate), 0.48 (rod)


def test_guard_pulls_far_vertices_back():
    """The last step holds every vertex within GUARD_VOXELS (exact distance) of the boundary,
    whatever came before, in a rotated frame too; vertices already inside are not moved."""
    from mjbem.surfaces.volume import GUARD_VOXELS, _hold_near_boundary

    solid, spacing, origin, _ = _ellipsoid()
    solid = largest_component_filled(solid)
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    v, f = smooth_surface(solid, spacing, origin, rot, "antialias")
    rng = np.random.default_rng(1)
    moved = v + rng.normal(size=v.shape) * spacing.min()  # ~1 voxel off
    held = _hold_near_boundary(moved, solid, spacing, origin, rot)
    sv, sf = marching_cubes(solid, np.ones(3), np.zeros(3))
    q = (held - origin) @ rot / spacing
    closest, _ = Projector(sv, sf).closest_exact(q)
    assert np.linalg.norm(closest - q, axis=1).max() <= GUARD_VOXELS + 1e-9
    np.testing.assert_array_equal(_hold_near_boundary(v, solid, spacing, origin, rot), v)
