"""Organ surfaces from a segmentation volume or a user mesh: closed, manifold, outward, well shaped,
volume-true, deterministic, and clear errors for what cannot be used."""

import warnings

import numpy as np
import pytest
from dicom_fixtures import new_series_uid, write_dicom_slice
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from mjbem.surfaces import build as S
from mjbem.surfaces import volume as V
from mjbem.surfaces.meshcheck import check_surface, signed_volume
from mjbem.surfaces.shapes import organ_like

#: Volumes of the meshes must match the voxel count times the voxel volume this closely.
VOLUME_RTOL = 0.03
#: Smallest coarse-mesh angle these tests accept (degrees); the remesher reaches ~40 here.
MIN_ANGLE_DEG = 30.0
EXACT = 1e-12
SPACING = (2.0e-3, 2.5e-3, 2.0e-3)  # CT-like: thicker slices along the second axis


def _bean_mask(spacing=SPACING):
    """A 9 x 6 x 4 cm ellipsoid with a dimple on one side (non-convex), on an (x, y, z) grid."""
    axes = [np.arange(-0.06, 0.06, h) for h in spacing]
    x, y, z = np.meshgrid(*axes, indexing="ij")
    body = (x / 0.045) ** 2 + (y / 0.03) ** 2 + (z / 0.02) ** 2 < 1.0
    dimple = (x / 0.015) ** 2 + ((y + 0.032) / 0.012) ** 2 + (z / 0.012) ** 2 < 1.0
    return body & ~dimple


@pytest.fixture(scope="module")
def bean():
    return _bean_mask()


@pytest.fixture(scope="module")
def organ(bean):
    return S.from_volume(bean, SPACING, 300, particle_density=2.0)


def _rigid(points, rotvec, translation):
    R = Rotation.from_rotvec(rotvec).as_matrix()
    return points @ R.T + translation


# ---------------------------------------------------------------------------- from_volume


def test_meshes_are_closed_manifold_outward(organ):
    for mesh in (organ.fine, organ.coarse):
        check_surface(mesh.vertices, mesh.faces)  # raises on holes, non-manifold, flipped, inward
        assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    assert organ.coarse_quality.euler == organ.fine_quality.euler == 2


def test_volumes_match_the_voxels(organ, bean):
    voxels = bean.sum() * np.prod(SPACING)
    assert organ.voxel_volume == pytest.approx(voxels)
    for mesh in (organ.fine, organ.coarse):
        assert signed_volume(mesh.vertices, mesh.faces) == pytest.approx(voxels, rel=VOLUME_RTOL)


def test_coarse_mesh_count_and_quality(organ):
    q = organ.coarse_quality
    assert q.n_vertices == len(organ.coarse.vertices) == 300
    assert q.n_faces == 2 * 300 - 4
    assert organ.min_angle_deg == q.min_angle_deg > MIN_ANGLE_DEG
    assert q.max_edge < 3.0 * q.min_edge  # isotropic
    assert organ.max_deviation < 2.0 * q.mean_edge / 4  # close to the fine surface


def test_in_metres_with_the_given_spacing(organ, bean):
    idx = np.argwhere(bean)
    voxel_extent = (idx.max(axis=0) - idx.min(axis=0) + 1) * SPACING
    np.testing.assert_allclose(np.ptp(organ.fine.vertices, axis=0), voxel_extent, rtol=0.08)


def test_from_volume_is_deterministic(bean):
    a = S.from_volume(bean, SPACING, 150, particle_density=1.5)
    b = S.from_volume(bean, SPACING, 150, particle_density=1.5)
    for x, y in [
        (a.fine.vertices, b.fine.vertices), (a.fine.faces, b.fine.faces),
        (a.coarse.vertices, b.coarse.vertices), (a.coarse.faces, b.coarse.faces),
        (a.particles.positions, b.particles.positions), (a.particles.face, b.particles.face),
        (a.render_map.data, b.render_map.data), (a.render_map.indices, b.render_map.indices),
    ]:
        assert np.array_equal(x, y)


def test_zyx_axes_give_the_same_surfaces(bean):
    a = S.from_volume(bean, SPACING, 100)
    b = S.from_volume(np.ascontiguousarray(bean.transpose(2, 1, 0)), SPACING[::-1], 100, axes="zyx")
    assert np.array_equal(a.coarse.vertices, b.coarse.vertices)


def test_origin_shifts_the_surfaces(bean):
    a = S.from_volume(bean, SPACING, 100)
    b = S.from_volume(bean, SPACING, 100, origin=(0.1, -0.2, 0.3))
    shift = np.array([0.1, -0.2, 0.3])
    np.testing.assert_allclose(b.fine.vertices - a.fine.vertices, np.tile(shift, (len(a.fine.vertices), 1)),
                               atol=1e-12)
    # The remesher's discrete choices see round-off: the coarse mesh moves with the origin as a
    # whole (centroid), not vertex by vertex.
    np.testing.assert_allclose(b.coarse.centroid - a.coarse.centroid, shift, atol=2e-4)


def test_fine_mesh_can_be_decimated(bean, organ):
    s = S.from_volume(bean, SPACING, 100, fine_vertices=1500)
    check_surface(s.fine.vertices, s.fine.faces)
    assert abs(len(s.fine.vertices) - 1500) < 50 < len(organ.fine.vertices) - 1500
    assert s.fine_quality.volume == pytest.approx(s.voxel_volume, rel=VOLUME_RTOL)


def test_largest_component_with_cavities_filled():
    mask = np.zeros((40, 40, 40), dtype=bool)
    mask[5:30, 5:30, 5:30] = True
    mask[12:20, 12:20, 12:20] = False  # an internal cavity
    mask[33:37, 33:37, 33:37] = True  # a separate stray blob
    s = S.from_volume(mask, 2e-3, 100)
    assert s.voxel_volume == pytest.approx(25**3 * 8e-9)
    assert s.fine_quality.euler == 2  # one closed surface, no inner one
    assert signed_volume(s.fine.vertices, s.fine.faces) == pytest.approx(s.voxel_volume, rel=VOLUME_RTOL)


def test_labelled_volume(bean):
    labels = bean.astype(np.int16)
    labels[:10] = 2 * bean[:10]
    s = S.from_volume(labels, SPACING, 80, label=1)
    assert s.voxel_volume == pytest.approx((labels == 1).sum() * np.prod(SPACING))
    with pytest.raises(ValueError, match="label="):
        S.from_volume(labels, SPACING, 80)


@pytest.mark.parametrize(
    "mask, spacing, kwargs, match",
    [
        (np.zeros((8, 8, 8), bool), 1e-3, {}, "empty"),
        (None, float("nan"), {}, "finite"),
        (None, (1e-3, -1e-3, 1e-3), {}, "> 0"),
        (None, 1.5, {}, "metres"),
        (None, (1e-3, 1e-3), {}, "3 numbers"),
        (np.ones((8, 8)), 1e-3, {}, "3-D"),
        (np.ones((8, 8, 8)), 1e-3, {}, "boolean or integer"),
        (None, 1e-3, {"label": 1}, "integer"),
        (None, 1e-3, {"axes": "yxz"}, "axes"),
        (None, 1e-3, {"particle_density": 0.5}, ">= 1"),
        (None, 1e-3, {"coarse_vertices": 5}, ">= 20"),
        (None, 1e-3, {"origin": (0, 0)}, "origin"),
    ],
)
def test_from_volume_rejects_bad_input(bean, mask, spacing, kwargs, match):
    with pytest.raises(ValueError, match=match):
        S.from_volume(bean if mask is None else mask, spacing, **kwargs)


# ---------------------------------------------------------------------------- particles and maps


def test_particles_at_rho_1_are_the_coarse_vertices(organ):
    p = S.sample_particles(organ.coarse.vertices, organ.coarse.faces, 1.0)
    assert np.array_equal(p.positions, organ.coarse.vertices)
    faces = np.asarray(organ.coarse.faces)[p.face]
    assert (faces[np.arange(len(p)), np.argmax(p.barycentric, axis=1)] == np.arange(len(p))).all()
    assert np.array_equal(np.sort(p.barycentric, axis=1), np.tile([0.0, 0.0, 1.0], (len(p), 1)))


def test_denser_particles_lie_on_the_coarse_faces_and_spread_evenly(organ):
    p, cv, cf = organ.particles, np.asarray(organ.coarse.vertices), np.asarray(organ.coarse.faces)
    assert len(p) == 600 and p.density == 2.0
    assert np.array_equal(p.positions[:300], cv)
    assert (p.barycentric >= 0).all()
    np.testing.assert_allclose(p.barycentric.sum(axis=1), 1.0, atol=EXACT)
    np.testing.assert_allclose(np.einsum("pk,pki->pi", p.barycentric, cv[cf[p.face]]), p.positions, atol=EXACT)
    spacing = cKDTree(p.positions).query(p.positions, k=2)[0][:, 1]
    assert spacing.min() > 0.25 * organ.coarse_quality.mean_edge  # blue-noise: no clumps
    assert spacing.max() < 1.0 * organ.coarse_quality.mean_edge  # and no gaps


def test_maps_shapes_and_rest_state(organ):
    p, r, n = len(organ.particles), len(organ.fine.vertices), len(organ.coarse.vertices)
    assert organ.particle_map.shape == (p, n) and organ.render_map.shape == (r, p)
    assert np.abs(organ.particle_map @ organ.coarse.vertices - organ.particles.positions).max() < EXACT
    rest = organ.render_vertices(organ.particles.positions)
    assert np.abs(rest - organ.fine.vertices).max() < EXACT
    assert np.diff(organ.render_map.indptr).min() >= 6  # every render vertex has support


def test_rigid_motion_moves_the_render_mesh_rigidly(organ):
    rotvec, shift = [0.2, -0.9, 0.4], [0.05, 0.0, -0.02]
    coarse = _rigid(np.asarray(organ.coarse.vertices), rotvec, shift)
    particles = organ.particle_map @ coarse
    render = organ.render_vertices(particles)
    exact = _rigid(np.asarray(organ.fine.vertices), rotvec, shift)
    assert np.abs(render - exact).max() < EXACT * np.abs(exact).max()


def test_resample_keeps_meshes(organ):
    dense = organ.resample(3.0, seed=2)
    assert len(dense.particles) == 900 and dense.coarse is organ.coarse
    assert dense.render_map.shape == (len(organ.fine.vertices), 900)


# ---------------------------------------------------------------------------- remesh, smoothing


def test_remesh_reaches_the_count_with_good_angles():
    v, f = organ_like(24, 0.1)
    rv, rf = S.remesh(v, f, 400)
    check_surface(rv, rf)
    q = S.mesh_quality(rv, rf)
    assert q.n_vertices == 400 and q.min_angle_deg > 35.0


def test_taubin_smoothing_keeps_the_volume(bean):
    solid = V.largest_component_filled(bean)
    v, f = V.marching_cubes(solid, np.asarray(SPACING), np.zeros(3))
    smooth = S.taubin_smooth(v, f)
    # Taubin's lambda/mu pairs neither shrink (plain Laplacian) nor noticeably inflate: 0.3 % here.
    assert signed_volume(smooth, f) == pytest.approx(signed_volume(v, f), rel=1e-2)
    assert signed_volume(smooth, f) == pytest.approx(solid.sum() * np.prod(SPACING), rel=1e-2)
    fn = trimesh.Trimesh(smooth, f, process=False).face_normals
    fn_raw = trimesh.Trimesh(v, f, process=False).face_normals
    adj = trimesh.Trimesh(v, f, process=False).face_adjacency
    bend = lambda n: np.mean(np.einsum("ij,ij->i", n[adj[:, 0]], n[adj[:, 1]]))  # noqa: E731
    assert bend(fn) > bend(fn_raw)  # smoother: neighbouring normals agree better


# ---------------------------------------------------------------------------- from_mesh


@pytest.fixture(scope="module")
def user_mesh():
    return organ_like(14, 0.1)  # 1962 vertices


def test_from_mesh_file_with_safe_repairs(tmp_path, user_mesh):
    v, f = user_mesh
    path = tmp_path / "organ.stl"  # STL stores every triangle's corners: duplicates to merge
    trimesh.Trimesh(v * 1000.0, f, process=False).export(path)
    s = S.from_mesh(path, 200, scale=1e-3)
    assert len(s.fine.vertices) == len(v)
    assert s.coarse_quality.n_vertices == 200 and s.min_angle_deg > MIN_ANGLE_DEG
    assert signed_volume(s.fine.vertices, s.fine.faces) == pytest.approx(signed_volume(v, f), rel=1e-6)


def test_from_mesh_fixes_winding(user_mesh):
    v, f = user_mesh
    inverted = S.from_mesh(trimesh.Trimesh(v, f[:, ::-1], process=False), 100)
    mixed_faces = f.copy()
    mixed_faces[::3] = mixed_faces[::3, ::-1]
    mixed = S.from_mesh(trimesh.Trimesh(v, mixed_faces, process=False), 100)
    for s in (inverted, mixed):
        check_surface(s.fine.vertices, s.fine.faces)
        assert s.fine_quality.volume == pytest.approx(signed_volume(v, f), rel=1e-9)


def test_from_mesh_drops_duplicate_and_collapsed_faces(user_mesh):
    v, f = user_mesh
    faces = np.vstack([f, f[:5], [[0, 0, 1]]])  # five duplicates, one repeated index
    s = S.from_mesh(trimesh.Trimesh(v, faces, process=False), 100)
    assert len(s.fine.faces) == len(f)


def test_hole_is_rejected_with_its_boundary_edges(user_mesh):
    v, f = user_mesh
    with pytest.raises(ValueError, match=r"holes: 3 boundary edges .* 1 hole loop"):
        S.from_mesh(trimesh.Trimesh(v, f[1:], process=False), 100)
    with pytest.raises(ValueError, match=r"holes: 5 boundary edges"):
        S.from_mesh(trimesh.Trimesh(v, f[3:], process=False), 100)  # three adjacent faces


def test_non_manifold_mesh_is_rejected():
    # Two tetrahedra sharing the edge (0, 1): closed, but that edge has four faces.
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [0, -1, 0], [0, 0, -1]], dtype=float)
    tet = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    other = np.array([[0, 4, 1], [0, 1, 5], [0, 5, 4], [1, 4, 5]])
    faces = np.vstack([tet, other[:, ::-1]])
    with pytest.raises(ValueError, match=r"1 non-manifold edge \(shared by more than two faces, up to 4\)"):
        S.from_mesh(trimesh.Trimesh(v * 0.05, faces, process=False), 20)


def test_several_pieces_are_rejected(user_mesh):
    v, f = user_mesh
    two = trimesh.Trimesh(np.vstack([v, v + 0.3]), np.vstack([f, f + len(v)]), process=False)
    with pytest.raises(ValueError, match="2 separate pieces"):
        S.from_mesh(two, 100)


def test_from_mesh_bad_sources(tmp_path, user_mesh):
    with pytest.raises(ValueError, match="not found"):
        S.from_mesh(tmp_path / "missing.stl")
    with pytest.raises(ValueError, match="file path or a trimesh"):
        S.from_mesh(np.zeros((3, 3)))
    v, f = user_mesh
    bad = v.copy()
    bad[7] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        S.from_mesh(trimesh.Trimesh(bad, f, process=False))
    with pytest.raises(ValueError, match="scale"):
        S.from_mesh(trimesh.Trimesh(v, f, process=False), scale=0.0)


def test_millimetre_mesh_warns(user_mesh):
    v, f = user_mesh
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        S.from_mesh(trimesh.Trimesh(v * 1000.0, f, process=False), 60)
    assert any("scale=1e-3" in str(w.message) for w in caught)


# ---------------------------------------------------------------------------- medical image files


def _world_centroid(mask, spacing, origin, direction):
    idx = np.argwhere(mask).mean(axis=0)
    return origin + direction @ (idx * spacing)


def test_nifti_volume_with_an_oblique_affine(tmp_path, bean):
    nib = pytest.importorskip("nibabel")
    labels = bean.astype(np.uint8) * 3
    R = Rotation.from_rotvec([0.3, 0.0, 0.5]).as_matrix() @ np.diag([-1.0, 1.0, 1.0])  # RAS flip
    affine = np.eye(4)
    affine[:3, :3] = R * np.asarray(SPACING) * 1e3  # millimetres
    affine[:3, 3] = [10.0, -20.0, 5.0]
    image = nib.Nifti1Image(labels, affine)
    image.header.set_xyzt_units("mm")
    nib.save(image, tmp_path / "seg.nii.gz")
    vol = S.read_volume(tmp_path / "seg.nii.gz")
    np.testing.assert_allclose(vol.spacing, SPACING, rtol=1e-6)
    np.testing.assert_allclose(vol.origin, [0.010, -0.020, 0.005])
    s = S.from_volume(vol, coarse_vertices=100, label=3)
    check_surface(s.coarse.vertices, s.coarse.faces)
    assert s.fine_quality.volume == pytest.approx(s.voxel_volume, rel=VOLUME_RTOL)
    expected = _world_centroid(bean, np.asarray(SPACING), vol.origin, vol.direction)
    np.testing.assert_allclose(s.fine.center_mass, expected, atol=5e-4)


def test_dicom_series_of_a_label_map(tmp_path):
    mask = _bean_mask((2.5e-3, 2e-3, 2e-3))  # (slices, rows, columns)
    row_spacing, col_spacing, step = 2.0, 2.0, 2.5  # mm
    series = new_series_uid()
    for k in np.random.default_rng(0).permutation(mask.shape[0]):  # files out of order
        write_dicom_slice(tmp_path / f"slice{k:03d}.dcm", mask[k].astype(np.uint16) * 7, series,
                          (row_spacing, col_spacing), (-50.0, -40.0, 100.0 + step * k))
    (tmp_path / "notes.txt").write_text("not a DICOM file")
    vol = S.read_volume(tmp_path)
    assert vol.data.shape == mask.shape and np.array_equal(vol.data == 7, mask)
    np.testing.assert_allclose(vol.spacing, [2.5e-3, 2e-3, 2e-3])
    s = S.from_volume(vol, coarse_vertices=100)
    check_surface(s.fine.vertices, s.fine.faces)
    expected = _world_centroid(mask, vol.spacing, vol.origin, vol.direction)
    np.testing.assert_allclose(s.fine.center_mass, expected, atol=5e-4)
    # The slices stack along +z from z = 100 mm: the organ lies between 0.10 and 0.25 m.
    assert 0.10 < s.fine.bounds[0, 2] < s.fine.bounds[1, 2] < 0.10 + 0.0025 * mask.shape[0]


def test_read_volume_errors(tmp_path):
    with pytest.raises(ValueError, match="no such file"):
        S.read_volume(tmp_path / "missing.nii")
    (tmp_path / "x.mha").write_text("?")
    with pytest.raises(ValueError, match="unknown volume format"):
        S.read_volume(tmp_path / "x.mha")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match="no DICOM"):
        S.read_volume(empty)
    with pytest.raises(ValueError, match="own spacing"):
        S.from_volume(S.Volume(np.ones((4, 4, 4), bool), np.ones(3) * 1e-3, np.zeros(3), np.eye(3)), 1e-3)
    with pytest.raises(ValueError, match="orthonormal"):
        S.from_volume(np.ones((4, 4, 4), bool), 1e-3, direction=np.diag([1.0, 2.0, 1.0]))


def test_mean_curvature_of_a_sphere_converges():
    # 1 / rho on a sphere of radius rho: the cotangent Laplacian over mixed Voronoi areas
    from mjbem.surfaces.quality import mean_curvature
    from mjbem.surfaces.shapes import geodesic_sphere

    errors = []
    for frequency in (4, 8):
        v, f = geodesic_sphere(frequency)
        H = mean_curvature(0.05 * np.asarray(v), np.asarray(f))
        errors.append(np.abs(H * 0.05 - 1.0).max())
    assert errors[0] < 2e-4 and errors[-1] < 5e-5  # measured 8.9e-5, 2.1e-5: O(h^2)
    assert errors[1] < errors[0] / 3
