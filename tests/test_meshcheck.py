"""Bad input at the public boundary raises a ValueError that names the problem and its numbers."""

import numpy as np
import pytest

from mjbem.surfaces import meshcheck as mc
from mjbem.surfaces.shapes import geodesic_sphere, organ_like


@pytest.fixture(scope="module")
def sphere():
    return geodesic_sphere(4)  # 162 vertices, 320 faces


def test_good_meshes_pass():
    for v, f in (geodesic_sphere(1), geodesic_sphere(5), organ_like(4), organ_like(9)):
        vv, ff = mc.check_surface(v, f)
        assert vv.dtype == np.float64 and vv.flags.c_contiguous and vv.shape == v.shape
        assert ff.dtype == np.int64 and ff.shape == f.shape
        assert mc.signed_volume(vv, ff) > 0


def test_accepts_int32_faces_and_lists(sphere):
    v, f = sphere
    mc.check_surface(v.tolist(), f.astype(np.int32))


@pytest.mark.parametrize(
    "vertices, match",
    [
        (np.zeros((10, 2)), r"vertices must have shape \(n, 3\); got shape \(10, 2\)"),
        (np.zeros(30), r"got shape \(30,\)"),
        (np.array([["a", "b", "c"]] * 4), r"real numeric.*dtype <U1"),
    ],
)
def test_bad_vertex_shapes(sphere, vertices, match):
    with pytest.raises(ValueError, match=match):
        mc.check_surface(vertices, sphere[1])


def test_nan_and_inf_vertices(sphere):
    v, f = sphere
    v = v.copy()
    v[7, 1] = np.nan
    v[9, 0] = np.inf
    with pytest.raises(ValueError, match=r"non-finite values \(NaN: 1, inf: 1\) in 2 rows of 162; first rows \[7, 9\]"):
        mc.check_surface(v, f)


def test_bad_face_shapes_and_dtypes(sphere):
    v, f = sphere
    with pytest.raises(ValueError, match=r"faces must have shape \(f, 3\).*\(320, 4\)"):
        mc.check_surface(v, np.c_[f, f[:, :1]])
    with pytest.raises(ValueError, match=r"integer array.*float64"):
        mc.check_surface(v, f.astype(float))
    with pytest.raises(ValueError, match=r"at least 4 faces; got 2"):
        mc.check_surface(v, f[:2])


def test_face_index_out_of_range(sphere):
    v, f = sphere
    f = f.copy()
    f[11, 2] = 162
    f[40, 0] = -1
    with pytest.raises(ValueError, match=r"2 vertex indices outside \[0, 162\) in 2 faces: first faces \[11, 40\]"):
        mc.check_surface(v, f)


def test_unused_vertex(sphere):
    v, f = sphere
    with pytest.raises(ValueError, match=r"2 unused vertices.*\[162, 163\].*singular"):
        mc.check_surface(np.vstack([v, [[5, 5, 5], [6, 6, 6]]]), f)


def test_degenerate_repeated_index(sphere):
    v, f = sphere
    f = f.copy()
    f[5, 2] = f[5, 0]
    with pytest.raises(ValueError, match=r"1 degenerate triangle with a repeated vertex index \(faces \[5\]\)"):
        mc.check_surface(v, f)


def test_degenerate_zero_area(sphere):
    v, f = sphere
    v = v.copy()
    a, b, c = f[3]
    v[c] = 0.5 * (v[a] + v[b])  # corner on the opposite edge: zero area
    with pytest.raises(ValueError, match=r"degenerate triangle of \(near\) zero area \(faces \[3"):
        mc.check_surface(v, f)


def test_duplicate_face_any_order(sphere):
    v, f = sphere
    with pytest.raises(ValueError, match=r"1 duplicate triangle .*faces \[320\] repeat faces \[5\]"):
        mc.check_surface(v, np.vstack([f, f[5][[2, 1, 0]]]))


def test_hole(sphere):
    v, f = sphere
    with pytest.raises(ValueError, match=r"holes: 3 boundary edges .* forming 1 hole loop"):
        mc.check_surface(v, np.delete(f, 17, axis=0))
    far = np.argmax(np.linalg.norm(v[f].mean(axis=1) - v[f[17]].mean(axis=0), axis=1))
    with pytest.raises(ValueError, match=r"6 boundary edges .* forming 2 hole loops"):
        mc.check_surface(v, np.delete(f, [17, far], axis=0))


def test_non_manifold_edge_fin(sphere):
    v, f = sphere
    a, b, _ = f[0]
    fin = np.vstack([f, [[a, b, len(v)]]])
    with pytest.raises(ValueError, match=r"1 non-manifold edge \(used by more than two faces, up to 3\)"):
        mc.check_surface(np.vstack([v, v[a] + [0.0, 0.0, 0.5]]), fin)


def test_one_flipped_triangle(sphere):
    v, f = sphere
    f = f.copy()
    f[42] = f[42][::-1]
    with pytest.raises(ValueError, match=r"inconsistent orientation: 3 directed edges used twice.*flipped triangles\): 1 \(first \[42\]\)"):
        mc.check_surface(v, f)


def test_inverted_mesh():
    v, f = organ_like(4)
    with pytest.raises(ValueError, match=r"faces point inward: signed volume -\d.*m\^3; reverse the winding"):
        mc.check_surface(v, f[:, ::-1])


def test_non_manifold_vertex(sphere):
    """Two spheres touching at one shared vertex: every edge is fine, the vertex is not."""
    v, f = sphere
    k, j = np.argmax(v[:, 0]), np.argmin(v[:, 0])
    v2 = v + (v[k] - v[j])
    f2 = f + len(v)
    f2[f2 == len(v) + j] = k
    keep = np.ones(2 * len(v), bool)
    keep[len(v) + j] = False
    remap = np.cumsum(keep) - 1
    with pytest.raises(ValueError, match=rf"1 non-manifold vertex .*\[{k}\]"):
        mc.check_surface(np.vstack([v, v2])[keep], remap[np.vstack([f, f2])])


def test_two_disjoint_bodies_pass(sphere):
    v, f = sphere
    mc.check_surface(np.vstack([v, v + [3.0, 0, 0]]), np.vstack([f, f + len(v)]))


def test_as_points():
    p = mc.as_points("points", [[0, 1, 2]])
    assert p.dtype == np.float64 and p.shape == (1, 3)
    assert mc.as_points("u", np.zeros((4, 2, 3)), shape_tail=(2, 3)).shape == (4, 2, 3)
    with pytest.raises(ValueError, match=r"u must have shape \(n, 3\); got shape \(4, 2\)"):
        mc.as_points("u", np.zeros((4, 2)))
    with pytest.raises(ValueError, match=r"t has non-finite values \(NaN: 0, inf: 1\) in 1 row of 3; first rows \[2\]"):
        mc.as_points("t", [[0, 0, 0], [0, 0, 0], [0, -np.inf, 0]])
    with pytest.raises(ValueError, match="real numeric"):
        mc.as_points("t", np.zeros((2, 3), complex))


def test_material():
    assert mc.check_material(1e5, 0.5) == (1e5, 0.5)
    assert mc.check_material(np.float32(2e4), -0.9)[1] == pytest.approx(-0.9)
    with pytest.raises(ValueError, match=r"poisson_ratio must be in \(-1, 0.5\].*got 0.7"):
        mc.check_material(1e5, 0.7)
    with pytest.raises(ValueError, match=r"poisson_ratio .* got -1.0"):
        mc.check_material(1e5, -1.0)
    with pytest.raises(ValueError, match=r"poisson_ratio .* got nan"):
        mc.check_material(1e5, float("nan"))
    with pytest.raises(ValueError, match=r"young_modulus must be finite and > 0 \(Pa\); got -5.0"):
        mc.check_material(-5.0, 0.3)
    with pytest.raises(ValueError, match=r"young_modulus .* got 0.0"):
        mc.check_material(0.0, 0.3)
    with pytest.raises(ValueError, match=r"young_modulus .* got inf"):
        mc.check_material(np.inf, 0.3)
    with pytest.raises(ValueError, match=r"young_modulus must be a real number"):
        mc.check_material("1e5", 0.3)


def test_fixed():
    mask = np.zeros(10, bool)
    mask[:3] = True
    assert np.array_equal(mc.check_fixed(mask, 10), mask)
    assert np.array_equal(mc.check_fixed([0, 1, 2, 2], 10), mask)
    with pytest.raises(ValueError, match=r"no vertex is fixed: .*rigid-body modes \(six zero-energy"):
        mc.check_fixed(np.zeros(10, bool), 10)
    with pytest.raises(ValueError, match=r"no vertex is fixed"):
        mc.check_fixed([], 10)
    with pytest.raises(ValueError, match=r"every vertex is fixed \(10 of 10\): nothing is left to deform"):
        mc.check_fixed(np.ones(10, bool), 10)
    with pytest.raises(ValueError, match=r"shape \(10,\); got shape \(9,\)"):
        mc.check_fixed(np.ones(9, bool), 10)
    with pytest.raises(ValueError, match=r"2 indices outside \[0, 10\).*values \[10, -1\]"):
        mc.check_fixed([1, 10, -1], 10)
    with pytest.raises(ValueError, match=r"dtype float64"):
        mc.check_fixed([0.0, 1.0], 10)
