"""Bring your own organ: ``python -m mjbem.models import`` on a synthetic NIfTI segmentation (an
organ blob, a support under its posterior side, an unrelated label), the folder it writes, its
held region, an Organ and a scene built from it, and the messages for bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from dicom_fixtures import new_series_uid, write_dicom_slice
from scipy import ndimage

from mjbem import models
from mjbem.organ import Organ
from mjbem.organ.importer import import_organ, main

#: In the full run only (`-m "not slow"` leaves it out): builds organ folders from segmentations (about 50 s).
pytestmark = pytest.mark.slow

nib = pytest.importorskip("nibabel")

ROOT = Path(__file__).resolve().parents[1]
SPACING_MM = (2.0, 1.5, 1.8)
SHAPE = (36, 48, 40)
#: NIfTI affine (mm): two axes flipped and an offset, as scanners write them.
AFFINE = np.array([[-2.0, 0.0, 0.0, 120.0],
                   [0.0, -1.5, 0.0, 80.0],
                   [0.0, 0.0, 1.8, -50.0],
                   [0.0, 0.0, 0.0, 1.0]])
ORGAN, SUPPORT, FAR = 1, 2, 3
COARSE = 300
TIMEOUT = 240


def segmentation(second_piece: bool = False) -> np.ndarray:
    """Labels on SHAPE: an ellipsoid organ (26 x 20 x 22 mm semi-axes in RAS, a dent on top),
    the support (label 2) against its posterior (RAS -y) side under the middle, and a few
    voxels of label 3 in a far corner."""
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in SHAPE], indexing="ij"), -1).astype(float)
    world = ijk @ AFFINE[:3, :3].T + AFFINE[:3, 3]
    c = AFFINE[:3, :3] @ (np.array(SHAPE) / 2 - 0.5) + AFFINE[:3, 3]
    organ = ((((world - c) / [26.0, 20.0, 22.0]) ** 2).sum(-1) < 1.0)
    organ &= ~((((world - c - [0.0, 0.0, 16.0]) / [10.0, 12.0, 10.0]) ** 2).sum(-1) < 1.0)
    pieces, _ = ndimage.label(organ)
    organ = pieces == np.argmax(np.bincount(pieces.ravel())[1:]) + 1
    labels = np.zeros(SHAPE, np.int16)
    labels[organ] = ORGAN
    rel = world - c
    support = (~organ & (rel[..., 1] < -12.0) & (rel[..., 1] > -26.0)
               & (np.abs(rel[..., 0]) < 18.0) & (np.abs(rel[..., 2]) < 14.0))
    labels[support] = SUPPORT
    labels[2:5, 2:5, 2:5] = FAR
    if second_piece:
        labels[30:33, 40:44, 33:37] = ORGAN
    return labels


def write_nifti(path, labels) -> Path:
    image = nib.Nifti1Image(labels, AFFINE)
    image.header.set_xyzt_units("mm")
    nib.save(image, str(path))
    return Path(path)


def voxels_from(points, labels, value, meta) -> np.ndarray:
    """Distance (in voxels, index space) from organ-frame points (m) to the nearest voxel centre
    of one label: back to the file's world frame by the frame organ.json records, then to voxel
    indices by the NIfTI affine."""
    from scipy.spatial import cKDTree

    frame = meta["frame"]
    world = np.asarray(points) @ np.asarray(frame["to_organ"]) + np.asarray(frame["source_point_m"])
    ijk = (1e3 * world - AFFINE[:3, 3]) @ np.linalg.inv(AFFINE[:3, :3]).T
    return cKDTree(np.argwhere(labels == value)).query(ijk)[0]


def run_import(*args, check=True):
    cmd = [sys.executable, "-m", "mjbem.models", "import", *map(str, args)]
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=TIMEOUT)
    if check:
        assert done.returncode == 0, done.stderr
    return done


@pytest.fixture(scope="module")
def seg(tmp_path_factory):
    folder = tmp_path_factory.mktemp("segmentation")
    labels = segmentation()
    return write_nifti(folder / "organ_seg.nii.gz", labels), labels


@pytest.fixture(scope="module")
def imported(seg, tmp_path_factory):
    path, _ = seg
    out = tmp_path_factory.mktemp("models") / "blob"
    done = run_import(path, "--label", ORGAN, "--held-label", SUPPORT, "--out", out,
                      "--coarse-vertices", COARSE, "--young-modulus", 5e4, "--poisson-ratio", 0.45,
                      "--density", 1000, "--name", "my_blob")
    return out, done.stdout


# --------------------------------------------------------------------------------------------
# the folder
# --------------------------------------------------------------------------------------------


def test_command_writes_a_model_folder(imported):
    out, stdout = imported
    for file in ("organ.json", "surfaces.npz", "volume.npz", "coarse.obj", "README.md"):
        assert (out / file).is_file(), file
    assert "my_blob: label 1 of organ_seg.nii.gz" in stdout
    meta = json.loads((out / "organ.json").read_text())
    n = meta["coarse"]["n_vertices"]          # conforming to the held region: within 8 %
    assert abs(n - COARSE) <= 0.08 * COARSE, n
    assert f"coarse {n} vertices" in stdout and "held: the surface touching label 2" in stdout
    assert meta["name"] == "my_blob"
    assert meta["material"] == {"young_modulus": 5e4, "poisson_ratio": 0.45, "density": 1000.0,
                                "preset": "porcine_liver"}
    assert meta["source"]["labels_present"] == [ORGAN, SUPPORT, FAR]
    assert meta["fixed"]["kind"] == "label" and meta["fixed"]["label"] == SUPPORT
    assert meta["fixed"]["distance_voxels"] == 1.0
    assert meta["voxel_spacing_m"] == pytest.approx([s * 1e-3 for s in SPACING_MM])
    assert meta["volume_m3"] == pytest.approx(meta["voxel_volume_m3"], rel=0.03)
    readme = (out / "README.md").read_text()
    for text in ("# my_blob (imported)",
                 "python -m mjbem.models import organ_seg.nii.gz --label 1 --held-label 2",
                 f"| coarse mesh | {n} vertices", "coarse minimum angle", "## Held region",
                 "the surface touching label 2", "E = 50 kPa, nu = 0.45, density = 1000 kg/m^3"):
        assert text in readme, text


def test_load_reads_it_with_the_held_region_next_to_the_support(imported, seg):
    out, _ = imported
    _, labels = seg
    model = models.load(out)
    assert model.name == "my_blob"
    assert model.material["young_modulus"] == 5e4
    cv = np.asarray(model.surfaces.coarse.vertices)
    assert len(cv) == model.meta["coarse"]["n_vertices"]
    held = model.fixed
    assert 0 < held.sum() < 0.5 * len(held)
    assert model.surfaces.fixed is held
    d = voxels_from(cv, labels, SUPPORT, model.meta)
    # held: within a voxel of the support, up to the region's smoothing (measured 1.03: the
    # boundary's vertices lie on the smoothed distance's level set); free: not
    assert d[held].max() <= 1.1
    assert d[~held].min() > 1.0
    assert (d < 0.75).sum() > 5
    label_conforms(model, out)
    assert voxels_from(cv, labels, ORGAN, model.meta).max() < 1.5   # on the organ's boundary
    # the support is posterior (organ frame: z anterior): the held region is on the back
    assert cv[held, 2].max() < 0.0
    assert not held[np.argmax(cv[:, 2])]
    # the organ sits at the centre of its frame, in the patient frame (x left, y up, z anterior)
    ext = np.ptp(cv, axis=0)
    assert ext[0] > ext[2]                               # 52 mm left-right, 40 mm antero-posterior
    assert np.abs(0.5 * (cv.min(axis=0) + cv.max(axis=0))).max() < 0.005
    fine_fixed = np.load(out / "surfaces.npz")["fine_fixed"]
    assert fine_fixed.shape == (model.surfaces.fine.vertices.shape[0],) and fine_fixed.any()


def label_conforms(model, out, on_curve=0.8):
    """The coarse mesh conforms to the held label's region: the held region's boundary
    vertices lie on the zero level set of the label's smoothed distance (``on_curve`` of them
    within 1 micrometre; at 200 vertices on this 5 cm blob a few are held vertices the curve
    passes beside, as for a rule: test_held_rule), the other held vertices inside it."""
    from mjbem.organ.folder import read_volume_npz
    from mjbem.surfaces.held import LABEL_SMOOTHING, label_rule, level_set
    from mjbem.surfaces.meshcheck import held_boundary

    fixed = model.meta["fixed"]
    assert fixed["smoothing_voxels"] == LABEL_SMOOTHING and model.meta["coarse"]["conforming"]
    vol = read_volume_npz(Path(out) / model.meta["files"]["volume"])
    rule = label_rule(vol["held"], vol["spacing"], vol["origin"], vol["direction"],
                      fixed["distance_voxels"], fixed["smoothing_voxels"])
    v, f = np.asarray(model.surfaces.coarse.vertices), np.asarray(model.surfaces.coarse.faces)
    phi = level_set(v, np.zeros_like(v), rule)
    boundary = held_boundary(f, model.fixed)
    assert boundary.sum() > 5
    assert np.mean(np.abs(phi[boundary]) < 1e-6) > on_curve, np.sort(np.abs(phi[boundary]))
    assert np.all(phi[model.fixed & ~boundary] < 0) and np.all(phi[~model.fixed] > 0)


def test_other_resolution_recomputes_the_label_region(imported, seg):
    out, _ = imported
    _, labels = seg
    model = models.load(out, coarse_vertices=200)
    cv = np.asarray(model.surfaces.coarse.vertices)
    assert abs(len(cv) - 200) <= 0.08 * 200                # conforming: within 8 %
    held = model.fixed
    assert 0 < held.sum() < 0.5 * len(held)
    d = voxels_from(cv, labels, SUPPORT, model.meta)
    assert d[held].max() <= 1.1 and d[~held].min() > 1.0
    label_conforms(model, out)
    # vertex-held on request: the same region on a mesh that does not follow it
    plain = models.load(out, coarse_vertices=200, conform_held=False)
    assert len(plain.surfaces.coarse.vertices) == 200
    from mjbem.surfaces.meshcheck import held_boundary

    pv = np.asarray(plain.surfaces.coarse.vertices)
    d = voxels_from(pv, labels, SUPPORT, plain.meta)
    assert d[plain.fixed].max() <= 1.1 and d[~plain.fixed].min() > 0.9
    assert held_boundary(np.asarray(plain.surfaces.coarse.faces), plain.fixed).sum() > 5


def test_an_organ_from_it_presses_sensibly(imported):
    out, _ = imported
    organ = Organ.from_model(out, cache=False)
    assert organ.material.young_modulus == 5e4 and organ.material.poisson_ratio == 0.45
    top = int(np.argmax(organ.rest_positions[:, 2]))     # anterior, far from the support
    organ.apply_forces([0.0, 0.0, -0.5], particles=top)
    organ.step(0.002)
    u = organ.particle_targets - organ.rest_positions
    assert np.isfinite(u).all()
    assert 1e-5 < -u[top, 2] < 0.02                      # a dent of a fraction of a millimetre to cm
    peak = int(np.argmax(np.linalg.norm(u, axis=1)))     # the dent is where the press is
    assert np.linalg.norm(organ.rest_positions[peak] - organ.rest_positions[top]) < 0.01
    held_particles = organ.fixed[organ._coarse_faces[organ._particle_face]].all(axis=1)
    assert held_particles.any() and np.abs(u[held_particles]).max() < 1e-12


def test_a_scene_uses_it(imported, tmp_path):
    import mujoco

    import mjbem

    out, _ = imported
    relative = Path("..") / out.name
    scene = out.parent / "scenes" / "blob.xml"
    scene.parent.mkdir(exist_ok=True)
    scene.write_text(f"""<mujoco model="imported blob">
  <option timestep="0.002"/>
  <worldbody>
    <body name="probe" mocap="true" pos="0 0 0.06">
      <geom name="probe_tip" type="sphere" size="0.0025"/>
    </body>
  </worldbody>
  <custom>
    <text name="mjbem:organ:blob" data="model={relative.as_posix()}; pos=0 0 0.02"/>
    <text name="mjbem:instrument:probe" data="body=probe"/>
  </custom>
</mujoco>
""")
    model, data, plugin = mjbem.load_scene(scene)
    surface = plugin.surface("blob")
    top = surface[np.argmax(surface[:, 2])]
    start = top + [0.0, 0.0, 0.01]
    forces = []
    for k in range(300):                                 # down 13 mm at 50 mm/s: 3 mm into the organ
        data.mocap_pos[0] = start - [0.0, 0.0, min(k * 0.002 * 0.05, 0.013)]
        plugin.step()
        forces.append(data.sensor("blob_force").data.copy())
    forces = np.array(forces)
    assert np.isfinite(forces).all()
    assert forces[-1, 2] > 0.01                          # the organ pushes the probe back up (N)
    assert np.abs(forces[:50]).max() == 0.0              # before contact
    assert not any(w.number for w in data.warning), {mujoco.mjtWarning(i).name: w.number
                                                      for i, w in enumerate(data.warning) if w.number}


def test_held_rule(seg, tmp_path):
    path, _ = seg
    rule = {"kind": "halfspace", "point": [0.0, 0.0, -0.01], "direction": [0.0, 0.0, -1.0],
            "name": "posterior surface"}
    out = tmp_path / "ruled"
    done = run_import(path, "--label", ORGAN, "--held-rule", json.dumps(rule), "--out", out,
                      "--coarse-vertices", 200)
    assert "where the geometric rule" in done.stdout
    model = models.load(out)
    cv = np.asarray(model.surfaces.coarse.vertices)
    assert model.meta["fixed"]["rule"] == [rule]
    # the coarse mesh conforms to the plane: its held region's boundary vertices lie on it (the
    # volume match, which moves the other vertices along the fine normal, leaves them there).
    # Most of them: at this coarse a resolution (200 vertices on a 5 cm blob) a few boundary
    # vertices are held vertices the curve passes beside (measured 4 of 32, up to 3.6 mm off,
    # 0.7 of an edge; open in issue 12's closing note). A vertex-held mesh has none on it.
    def conforms(m):
        from mjbem.surfaces.meshcheck import held_boundary

        v, f = np.asarray(m.surfaces.coarse.vertices), np.asarray(m.surfaces.coarse.faces)
        boundary = held_boundary(f, m.fixed)
        assert m.meta["coarse"]["conforming"] and boundary.sum() > 5
        assert np.mean(np.abs(v[boundary, 2] + 0.01) < 1e-6) > 0.8
        assert np.all(v[m.fixed & ~boundary, 2] < -0.01)
    conforms(model)
    assert abs(len(model.fixed) - 200) <= 0.08 * 200
    assert model.material["young_modulus"] == 100e3      # the porcine liver default
    conforms(models.load(out, coarse_vertices=240))
    assert '"kind": "halfspace"' in (out / "README.md").read_text()


def write_dicom_series(folder, labels) -> Path:
    """The same label map (same patient anatomy) as a DICOM series: one slice per NIfTI k (RAS z
    = DICOM z), rows along j, columns along i; LPS = (-R, -A, S)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    series = new_series_uid()
    for k in range(labels.shape[2]):
        write_dicom_slice(folder / f"slice{k:03d}.dcm", labels[:, :, k].T, series,
                          (SPACING_MM[1], SPACING_MM[0]),            # between rows (j), columns (i)
                          (-AFFINE[0, 3], -AFFINE[1, 3], AFFINE[2, 3] + SPACING_MM[2] * k))
    return folder


def test_dicom_series_gives_the_same_organ(seg, imported, tmp_path):
    _, labels = seg
    nifti = models.load(imported[0])
    folder = write_dicom_series(tmp_path / "series", labels)
    out = tmp_path / "from_dicom"
    meta = import_organ(folder, out, label=ORGAN, held_label=SUPPORT, coarse_vertices=COARSE)
    assert meta["frame"]["source"].startswith("LPS")
    model = models.load(out)
    # the same anatomy in the same organ frame: same place, size and volume, held on the back
    np.testing.assert_allclose(model.meta["frame"]["source_point_m"] * np.array([-1, -1, 1]),
                               nifti.meta["frame"]["source_point_m"], atol=1e-9)
    np.testing.assert_allclose(model.surfaces.fine.bounds, nifti.surfaces.fine.bounds, atol=1e-6)
    assert model.meta["volume_m3"] == pytest.approx(nifti.meta["volume_m3"], rel=1e-4)
    cv = np.asarray(model.surfaces.coarse.vertices)
    assert 0 < model.fixed.sum() < 0.5 * len(cv) and cv[model.fixed, 2].max() < 0.0
    assert model.fixed.sum() == pytest.approx(nifti.fixed.sum(), rel=0.2)


# --------------------------------------------------------------------------------------------
# bad input
# --------------------------------------------------------------------------------------------


def test_absent_label_lists_the_labels(seg, tmp_path):
    path, _ = seg
    done = run_import(path, "--label", 7, "--held-label", SUPPORT, "--out", tmp_path / "x", check=False)
    assert done.returncode == 2
    assert "label 7 is absent from organ_seg.nii.gz: labels present: [1, 2, 3]" in done.stderr
    assert not (tmp_path / "x").exists()
    with pytest.raises(ValueError, match=r"held label 9 is absent .*labels present: \[1, 2, 3\]"):
        import_organ(path, tmp_path / "y", label=ORGAN, held_label=9)
    with pytest.raises(ValueError, match="must differ"):
        import_organ(path, tmp_path / "y", label=ORGAN, held_label=ORGAN)


def test_organ_of_several_pieces(tmp_path):
    path = write_nifti(tmp_path / "two.nii.gz", segmentation(second_piece=True))
    with pytest.raises(ValueError, match=r"label 1 of two.nii.gz is 2 separate pieces .*must be one piece"):
        import_organ(path, tmp_path / "x", label=ORGAN, held_label=SUPPORT)


def test_held_label_that_touches_nothing(seg, tmp_path, capsys):
    path, _ = seg
    assert main([str(path), "--label", "1", "--held-label", "3", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert "held label 3 touches nothing: its nearest voxel is" in err and "mm from label 1" in err


def test_held_region_that_holds_nothing_or_everything(seg, tmp_path):
    path, _ = seg
    far = {"kind": "ball", "centre": [1.0, 1.0, 1.0], "radius": 0.01}
    with pytest.raises(ValueError, match="holds none of the 200 coarse vertices"):
        import_organ(path, tmp_path / "x", label=ORGAN, held_rule=json.dumps(far), coarse_vertices=200)
    with pytest.raises(ValueError, match="holds all 200 coarse vertices"):
        import_organ(path, tmp_path / "x", label=ORGAN, held_rule='{"kind": "all"}', coarse_vertices=200)


def test_bad_arguments(seg, tmp_path, capsys):
    path, _ = seg
    with pytest.raises(ValueError, match="exactly one held region"):
        import_organ(path, tmp_path / "x", label=ORGAN)
    with pytest.raises(ValueError, match="exactly one held region"):
        import_organ(path, tmp_path / "x", label=ORGAN, held_label=SUPPORT, held_rule='{"kind": "all"}')
    with pytest.raises(ValueError, match="lacks 'radius'"):
        import_organ(path, tmp_path / "x", label=ORGAN, held_rule='{"kind": "ball", "centre": [0, 0, 0]}')
    with pytest.raises(ValueError, match="unknown fixed-region kind 'cube'"):
        import_organ(path, tmp_path / "x", label=ORGAN, held_rule='[{"kind": "cube"}]')
    with pytest.raises(ValueError, match="not valid JSON"):
        import_organ(path, tmp_path / "x", label=ORGAN, held_rule="{kind: ball")
    with pytest.raises(ValueError, match="poisson"):
        import_organ(path, tmp_path / "x", label=ORGAN, held_label=SUPPORT, poisson_ratio=0.7)
    with pytest.raises(ValueError, match="no such file"):
        import_organ(tmp_path / "missing.nii.gz", tmp_path / "x", label=ORGAN, held_label=SUPPORT)
    with pytest.raises(SystemExit) as exit_:
        main([str(path), "--label", str(ORGAN), "--out", str(tmp_path / "x")])
    assert exit_.value.code == 2
    assert "one of the arguments --held-label --held-rule is required" in capsys.readouterr().err


def test_help_lists_both_commands():
    done = subprocess.run([sys.executable, "-m", "mjbem.models", "--help"], cwd=ROOT, capture_output=True,
                          text=True, timeout=TIMEOUT)
    assert done.returncode == 0
    assert "python -m mjbem.models import SEGMENTATION --label L" in done.stdout
    assert "--small" in done.stdout
