"""Synthetic organ models: the build script (small), the shipped models/ folders, loading."""

import json

import numpy as np
import pytest

from mjbem import models
from mjbem.organ import anatomy
from mjbem.surfaces.meshcheck import check_surface, signed_volume

#: Material ranges of Zhu & Gu (2012), Table 1 (porcine liver and kidney), in SI units.
E_RANGE = (100e3, 110e3)
NU_RANGE = (0.46, 0.5)
DENSITY_RANGE = (1000.0, 1100.0)
#: The shipped folders together stay small.
MAX_TOTAL_BYTES = 5 * 2**20
SHIPPED = {"liver": 1200, "kidney": 800}


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    out = tmp_path_factory.mktemp("models")
    assert anatomy.main(["--small", "--out", str(out)]) == 0
    return out


def test_small_build_is_complete(small):
    out = small
    for name in anatomy.ORGANS:
        for file in ("organ.json", "surfaces.npz", "volume.npz", "coarse.obj", "README.md"):
            assert (out / name / file).is_file()


@pytest.mark.parametrize("name", sorted(anatomy.ORGANS))
def test_small_models_load_valid(small, name):
    model = models.load(small / name)
    s = model.surfaces
    for mesh in (s.fine, s.coarse):
        check_surface(mesh.vertices, mesh.faces)
    # conforming to the held region: the count within conforming_mesh's 8 %, and triangles cut by
    # the region's boundary down to ~12 degrees (moves onto it are refused below 15)
    assert abs(s.coarse_quality.n_vertices - anatomy.ORGANS[name].small_coarse_vertices) <= (
        0.08 * anatomy.ORGANS[name].small_coarse_vertices)
    assert s.min_angle_deg > 10.0
    if anatomy.ORGANS[name].conforming:
        _assert_held_conforms(model)
    assert signed_volume(s.coarse.vertices, s.coarse.faces) == pytest.approx(s.fine_quality.volume, rel=0.03)
    assert 0 < model.fixed.sum() < 0.5 * model.fixed.size
    assert s.fixed is model.fixed


def _check_meta(meta):
    m = meta["material"]
    assert E_RANGE[0] <= m["young_modulus"] <= E_RANGE[1]
    assert NU_RANGE[0] <= m["poisson_ratio"] <= NU_RANGE[1]
    assert DENSITY_RANGE[0] <= m["density"] <= DENSITY_RANGE[1]
    assert meta["volume_m3"] == pytest.approx(meta["voxel_volume_m3"], rel=0.03)
    assert {"vertices", "rule", "count", "description"} <= set(meta["fixed"])


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_shipped_model(name):
    folder = models.MODELS_DIR / name
    meta = json.loads((folder / "organ.json").read_text())
    _check_meta(meta)
    assert meta["small"] is False and abs(meta["coarse"]["n_vertices"] - SHIPPED[name]) <= 0.08 * SHIPPED[name]
    conforming = anatomy.ORGANS[name].conforming
    assert meta["coarse"]["conforming"] == conforming
    assert meta["coarse"]["min_angle_deg"] > (10.0 if conforming else 30.0)
    with np.load(folder / "surfaces.npz") as data:
        fv, ff, cv, cf = (data[k] for k in ("fine_vertices", "fine_faces", "coarse_vertices", "coarse_faces"))
    check_surface(fv, ff.astype(np.int64))
    check_surface(cv, cf.astype(np.int64))
    assert len(cv) == meta["coarse"]["n_vertices"] and len(fv) > 10 * len(cv)
    # The stored fixed vertices conform to the rule (test_held_sets_conform_...), or are the
    # rule evaluated on the stored mesh's vertices; the held region is a third of the surface or
    # less, with its boundary's vertices.
    assert 0 < len(meta["fixed"]["vertices"]) == meta["fixed"]["count"] < 0.45 * len(cv)
    if not conforming:
        held = models.fixed_vertices(cv, cf, meta["fixed"]["rule"])
        assert np.flatnonzero(held).tolist() == meta["fixed"]["vertices"]


def test_shipped_models_are_small():
    total = sum(f.stat().st_size for f in models.MODELS_DIR.rglob("*") if f.is_file())
    assert total < MAX_TOTAL_BYTES


def test_liver_anatomy():
    meta = json.loads((models.MODELS_DIR / "liver" / "organ.json").read_text())
    width, height, depth = meta["extent_m"]  # x left, y superior, z anterior
    assert 0.20 <= width <= 0.25 and 0.13 <= depth <= 0.17 and 0.10 <= height <= 0.18
    assert 1.3e-3 <= meta["volume_m3"] <= 1.7e-3  # ~1.5 L
    with np.load(models.MODELS_DIR / "liver" / "surfaces.npz") as data:
        v = data["fine_vertices"].astype(float)
    # Right lobe (x < 0, patient's right) bigger than the left: more of the surface, and taller.
    right, left = v[v[:, 0] < -0.02], v[v[:, 0] > 0.03]
    assert len(right) > 1.5 * len(left)
    assert np.ptp(right[:, 1]) > 1.3 * np.ptp(left[:, 1])


def test_kidney_anatomy():
    meta = json.loads((models.MODELS_DIR / "kidney" / "organ.json").read_text())
    width, length, thickness = meta["extent_m"]
    assert length == pytest.approx(0.11, rel=0.1)
    assert width == pytest.approx(0.06, rel=0.1)
    assert thickness == pytest.approx(0.03, rel=0.15)
    # The hilum: in the mid-thickness plane the medial (-x) border is indented by > 8 mm at
    # mid-height, compared with 2 cm above and below.
    with np.load(models.MODELS_DIR / "kidney" / "surfaces.npz") as data:
        v = data["fine_vertices"].astype(float)
    plane = np.abs(v[:, 2] - 0.003) < 0.003
    mid = plane & (np.abs(v[:, 1]) < 0.005)
    beside = plane & (np.abs(np.abs(v[:, 1]) - 0.02) < 0.005)
    assert v[mid, 0].min() > v[beside, 0].min() + 0.008


def test_liver_render_map_is_bounded_and_rigid():
    s = models.load("liver").surfaces
    assert len(s.fine.vertices) > 20_000
    W = s.render_map
    lebesgue = np.abs(W).sum(axis=1).A.ravel()  # worst-case amplification of particle noise
    assert np.percentile(lebesgue, 99) < 2.5 and lebesgue.max() < 3.5
    assert np.diff(W.indptr).min() >= 6 and W.nnz / W.shape[0] < 16
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # 90 degrees about z
    moved = s.render_vertices(s.particles.positions @ R.T + [0.0, 0.1, 0.0])
    exact = np.asarray(s.fine.vertices) @ R.T + [0.0, 0.1, 0.0]
    assert np.abs(moved - exact).max() < 1e-12 * np.abs(exact).max()


def test_load_shipped_and_other_resolution():
    kidney = models.load("kidney")
    assert kidney.surfaces.coarse_quality.n_vertices == kidney.meta["coarse"]["n_vertices"]
    assert kidney.fixed.sum() == kidney.meta["fixed"]["count"]
    coarse = models.load("kidney", coarse_vertices=150)  # rebuilt from the stored volume
    assert abs(coarse.surfaces.coarse_quality.n_vertices - 150) <= 0.08 * 150   # conforming: within 8 %
    assert 0 < coarse.fixed.sum() < 0.65 * 150   # a third of the area and the boundary curve's vertices


def test_fixed_rule_kinds():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=float)
    f = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    ball = models.fixed_vertices(v, f, [{"kind": "ball", "centre": [0, 0, 0], "radius": 0.5}])
    assert ball.tolist() == [True, False, False, False]
    half = models.fixed_vertices(v, f, [{"kind": "halfspace", "point": [0, 0, 0.5], "direction": [0, 0, 1]}])
    assert half.tolist() == [False, False, False, True]
    facing = models.fixed_vertices(v, f, [{"kind": "all", "normal": [1, 1, 1], "min_cos": 0.5}])
    assert facing.tolist() == [False, True, True, True]
    with pytest.raises(ValueError, match="kind"):
        models.fixed_vertices(v, f, [{"kind": "cube"}])


def test_unknown_organ_and_missing_folder(tmp_path):
    with pytest.raises(ValueError, match="unknown organ"):
        anatomy.synthetic_volume("spleen")
    with pytest.raises(FileNotFoundError, match="python -m mjbem.models"):
        models.load("liver", root=tmp_path)


def _tracked_files(root, folder):
    """Files of ``folder`` that git tracks (what a clone has), relative to it; every file when
    this is not a git checkout. Run-time litter (MuJoCo's log) is not shipped."""
    import subprocess

    try:
        out = subprocess.run(["git", "ls-files", "--", folder], cwd=root, capture_output=True,
                             text=True, check=True).stdout.split()
        return [p[len(folder) + 1:] for p in out]
    except (OSError, subprocess.CalledProcessError):
        return [p.relative_to(root / folder).as_posix() for p in (root / folder).rglob("*")
                if p.is_file() and p.name != "MUJOCO_LOG.TXT"]


def test_every_shipped_model_file_is_package_data():
    """A wheel (non-editable install) carries models/ as ``mjbem/_models``: every file there must
    match one of pyproject's package-data patterns, or the installed package lacks it."""
    import fnmatch
    import tomllib
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    config = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert config["package-dir"]["mjbem._models"] == "models"
    patterns = config["package-data"]["mjbem._models"]
    shipped = _tracked_files(root, "models")
    missed = [p for p in shipped
              if not any(fnmatch.fnmatch(p, pat) and p.count("/") == pat.count("/") for pat in patterns)]
    assert shipped and not missed, f"models/ files not installed by a wheel: {missed}"


def test_models_dir_is_the_source_folder_in_a_checkout():
    from pathlib import Path

    assert models.MODELS_DIR == Path(__file__).resolve().parents[1] / "models"
    assert (models.MODELS_DIR / "scenes" / "liver.xml").is_file()


def _assert_held_conforms(model):
    """A conforming mesh's held set: every vertex the rule holds at its closest fine-surface
    point (with the fine normals, as the FEM decides), and the vertices on the region's boundary
    curve (on both held and free faces); no vertex the rule leaves free is held."""
    from mjbem.surfaces.meshcheck import held_boundary
    from mjbem.surfaces.projector import Projector as _Projector

    fine, coarse = model.surfaces.fine, model.surfaces.coarse
    v, f = np.asarray(coarse.vertices), np.asarray(coarse.faces)
    x, n = _Projector(np.asarray(fine.vertices), np.asarray(fine.faces)).project(v)
    inside = models.held_points(x, n / np.linalg.norm(n, axis=1, keepdims=True), model.meta["fixed"]["rule"])
    on_curve = held_boundary(f, model.fixed)
    assert np.array_equal(model.fixed & ~on_curve, inside & ~on_curve)
    assert not (inside & ~model.fixed).any()
    assert 0 < model.fixed.sum() < len(v)


@pytest.mark.parametrize("name", sorted(SHIPPED))
def test_held_sets_conform_and_held_points_checks_shapes(name):
    m = models.load(name, conform_held=True)        # the stored mesh, or the same size rebuilt
    _assert_held_conforms(m)
    # a rebuilt resolution conforms to the held rule too (a few seconds a mesh)
    other = models.load(name, coarse_vertices=300)
    assert other.surfaces.coarse_quality.min_angle_deg > 10.0     # cut triangles: ~12 degrees
    _assert_held_conforms(other)
    v = m.surfaces.coarse.vertices
    with pytest.raises(ValueError, match=r"\(m, 3\)"):
        models.held_points(v, v[:-1], m.meta["fixed"]["rule"])


@pytest.mark.slow      # several seconds: the full run only
def test_load_conform_held():
    # The conforming coarse mesh (mjbem.surfaces.conform): about the stored vertex count (within the
    # 8 % count tolerance of conforming_mesh, 10 % asserted), a valid surface, and a held set
    # that contains the rule's vertices by the fine surface's normals.
    from mjbem.surfaces.meshcheck import check_surface
    from mjbem.surfaces.projector import Projector as _Projector

    plain = models.load("kidney")
    m = models.load("kidney", conform_held=True)
    v, f = np.asarray(m.surfaces.coarse.vertices), np.asarray(m.surfaces.coarse.faces)
    check_surface(v, f)
    assert abs(len(v) - len(plain.surfaces.coarse.vertices)) <= 0.1 * len(plain.surfaces.coarse.vertices)
    assert m.fixed.shape == (len(v),) and np.array_equal(m.surfaces.fixed, m.fixed)
    fine = m.surfaces.fine
    x, n = _Projector(np.asarray(fine.vertices), np.asarray(fine.faces)).project(v)
    inside = models.held_points(x, n, m.meta["fixed"]["rule"])
    assert np.all(m.fixed[inside]) and 0 < m.fixed.sum() < len(v)
