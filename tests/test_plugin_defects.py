"""Defects a new user hit in the MuJoCo plugin (issue 10), each fixed and kept fixed here.

- a scene load printed MuJoCo's "Attaching a spec with an empty prefix" warning three times;
- a NaN in an instrument's ``mocap_pos`` / ``mocap_quat`` / ``ctrl`` read as no contact (0 N);
- a probe moved 10 cm into the liver in one step gave 254 N and a crushed surface, silently;
- a mesh or plane geom on an instrument was silently left out of the contact.
"""

from __future__ import annotations

import warnings

import mujoco
import numpy as np
import pytest

from mjbem.models import MODELS_DIR
from mjbem.plugin.coupling import OverdriveWarning
from mjbem.plugin.detection import MAX_INDENTATION
from mjbem.plugin.scene import load_scene, spec_from_file, spec_from_string

LIVER = MODELS_DIR / "scenes" / "liver.xml"
KIDNEY = MODELS_DIR / "scenes" / "kidney.xml"


@pytest.fixture(scope="module")
def liver():
    return load_scene(LIVER)


@pytest.mark.parametrize("path", [LIVER, KIDNEY], ids=lambda p: p.stem)
def test_scene_load_prints_no_warning(path, capfd):
    """Nothing on stdout or stderr, no Python warning; MuJoCo's own warnings still pass."""
    capfd.readouterr()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model, data, plugin = load_scene(path)
        plugin.step()
    out, err = capfd.readouterr()
    assert not caught, [str(w.message) for w in caught]
    assert "WARNING" not in out and "WARNING" not in err, (out, err)
    assert "empty prefix" not in out + err
    # the handler is restored: MuJoCo's warnings are not swallowed outside the load
    assert mujoco.get_mju_user_warning() is None


@pytest.mark.slow      # several seconds: the full run only
def test_make_vec_prints_no_warning(capfd):
    """Four Palpation envs (the scene loaded four times, through envs.scenes.task_spec): silent."""
    gym = pytest.importorskip("gymnasium")
    import mjbem.envs  # noqa: F401  (registers the ids)

    capfd.readouterr()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        vec = gym.make_vec("mjbem/Palpation-v0", num_envs=4, vectorization_mode="sync")
        vec.reset(seed=0)
        vec.close()
    out, err = capfd.readouterr()
    assert "empty prefix" not in out + err, (out + err)[-2000:]
    assert not [w for w in caught if "empty prefix" in str(w.message)]


def test_spec_from_file_is_quiet_and_keeps_the_names(capfd):
    capfd.readouterr()
    spec = spec_from_file(LIVER)
    out, err = capfd.readouterr()
    assert "empty prefix" not in out + err
    assert spec.body("probe") is not None and spec.actuator("grasper_open") is not None
    xml = LIVER.read_text().replace("../instruments/", str(LIVER.parents[1] / "instruments") + "/")
    spec = spec_from_string(xml)
    out, err = capfd.readouterr()
    assert "empty prefix" not in out + err and spec.body("grasper") is not None


def _reset(plugin):
    plugin.reset()
    return plugin.model, plugin.data


@pytest.mark.parametrize("field,instrument", [("mocap_pos", "probe"), ("mocap_quat", "probe"),
                                              ("ctrl", "grasper")])
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_instrument_input_is_an_error(liver, field, instrument, bad):
    model, data, plugin = liver
    _reset(plugin)
    row = (model.body(instrument).mocapid[0] if field.startswith("mocap")
           else model.actuator("grasper_open").id)
    values = getattr(data, field)
    good = values[row].copy()
    if values.ndim == 2:
        values[row, 0] = bad
    else:
        values[row] = bad
    with pytest.raises(ValueError, match=rf"instrument '{instrument}': data\.{field}\[{row}\]"):
        plugin.step()
    values[row] = good
    plugin.step()                              # a finite input steps again
    assert np.all(np.isfinite(data.qpos))


def _probe_over_liver(plugin):
    """The probe's mocap row and the height (m, world) of the liver's surface under its tip."""
    model, data = plugin.model, plugin.data
    probe = model.body("probe").mocapid[0]
    tip = data.mocap_pos[probe]
    surface = plugin.surface("liver")
    below = surface[np.linalg.norm(surface[:, :2] - tip[:2], axis=1) < 0.004]
    assert below.size, "the probe is not above the liver"
    return probe, float(below[:, 2].max())


def test_steady_press_past_the_tips_equator_grows_smoothly(liver):
    """The probe pressed straight down at 0.14 m/s (0.28 mm a 2 ms step) until its 2.5 mm tip
    is 1.5 cm deep, far past its equator (the tissue then meets the shaft too). Before the fix,
    the curved patch's apex row (mjbem.plugin.patch_kernels.apexes) took a line through the
    tip's centre that pointed out of the organ once the dented surface lay below that centre:
    a negative depth, a 27 mm patch, and the force alternated 5 / 27 N every step from 4 mm
    deep (on a 1000-vertex mesh it then fell to 0 N). Then, while the tip's equator passed the
    surface (1.5-2.5 N, six steps), contact points changed between the tip and the shaft and
    the force saw-toothed by up to 0.25 N (15 %); now the apex is the body's deepest curved
    geom's (the tip's while it reaches the organ, the shaft's only where it does not) and its
    line runs through the core on either side of the dented surface: the force grows by
    0.06-0.31 N a step all the way. Asserted on every step after the first contact: the force
    never falls (by more than 1e-3 N), never jumps by more than 0.5 N (measured at most
    0.31 N; on a conforming liver mesh of 1198 vertices the shaft's side, deep, made the
    increments alternate between 0.15 and 0.7 N), and ends above 10 N (13.8 N measured)."""
    model, data, plugin = liver
    _reset(plugin)
    probe, top = _probe_over_liver(plugin)
    radius = float(model.geom("probe_tip").size[0])
    start = top + radius + 1e-3
    forces = []
    for k in range(int(0.0175 / 0.28e-3)):
        data.mocap_pos[probe, 2] = start - 0.28e-3 * k
        plugin.step()
        forces.append(float(np.linalg.norm(plugin.force("liver", "probe"))))
    forces = np.array(forces)
    first = int(np.argmax(forces > 0))
    steps = np.diff(forces[first:])
    assert forces[first:].min() > 0.0, "contact lost during the press"
    assert np.all(steps > -1e-3), np.round(forces[first:], 3)
    assert steps.max() < 0.5, np.round(forces[first:], 3)
    assert forces[-1] > 10.0, forces[-1]


def test_probe_teleported_10_cm_deep_is_flagged_and_bounded(liver):
    """A 10 cm jump into the liver asks for five times the small-deformation range
    (MAX_INDENTATION, 2 cm): a warning, the flag (coupling and plugin), and a finite force near
    that of a press to the range (280 N without the cap, against 16 N at 1.8 cm). Capped at
    the range, the indentation is at most 1 / 0.9 of the in-range press's (the curved patch's
    apex row too, whose depth through the tip's centre is capped like the detector's); the
    shaft, which crosses the surface too, adds a few touched points: 1.5 / 0.9 of the in-range
    force bounds it (20 N measured; 46 N while the apex row's depth was not capped)."""
    model, data, plugin = liver
    _reset(plugin)
    coupling = plugin.organs["liver"].coupling
    probe, top = _probe_over_liver(plugin)
    radius = float(model.geom("probe_tip").size[0])

    def press(depth):
        """Force (N) 10 steps after the tip jumped ``depth`` below the rest surface, and the
        warnings issued."""
        _reset(plugin)
        data.mocap_pos[probe, 2] = top + radius + 1e-3          # just above the surface
        plugin.step(20)
        assert not plugin.overdriven("liver")
        data.mocap_pos[probe, 2] = top + radius - depth
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            plugin.step(10)
        return np.linalg.norm(plugin.force("liver", "probe")), caught

    f_in_range, caught = press(0.9 * MAX_INDENTATION)
    assert not caught and not plugin.overdriven("liver"), [str(w.message) for w in caught]
    f_deep, caught = press(0.10)
    over = [w for w in caught if issubclass(w.category, OverdriveWarning)]
    assert len(over) == 1 and "'probe'" in str(over[0].message), [str(w.message) for w in caught]
    assert plugin.overdriven("liver", "probe") and coupling.overdriven.tolist() == [True, False]
    assert np.isfinite(f_deep) and f_in_range < f_deep < 1.5 / 0.9 * f_in_range, (f_deep, f_in_range)
    assert np.all(np.isfinite(plugin.organs["liver"].organ.particle_positions))
    # back in range: the flag clears, and a new episode of the condition warns again
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        data.mocap_pos[probe, 2] = top + 0.02
        plugin.step(200)
        assert not plugin.overdriven("liver")
        data.mocap_pos[probe, 2] = top + radius - 0.10
        plugin.step(10)
        assert plugin.overdriven("liver", "probe")
        assert len([w for w in caught if issubclass(w.category, OverdriveWarning)]) == 1
    _reset(plugin)
    assert not plugin.overdriven("liver")


@pytest.mark.parametrize("kind", ["plane", "mesh"])
def test_unsupported_contact_geom_is_an_error_at_load(kind):
    spec = spec_from_file(LIVER)
    geom = spec.body("probe").add_geom()
    geom.name = f"probe_{kind}_part"
    if kind == "plane":
        geom.type = mujoco.mjtGeom.mjGEOM_PLANE
        geom.size = [0.01, 0.01, 0.001]
    else:
        mesh = spec.add_mesh()
        mesh.name = "probe_mesh"
        mesh.uservert = [0, 0, 0, 0.01, 0, 0, 0, 0.01, 0, 0, 0, 0.01]
        geom.type = mujoco.mjtGeom.mjGEOM_MESH
        geom.meshname = "probe_mesh"
    with pytest.raises(ValueError, match=rf"instrument 'probe': contact geom 'probe_{kind}_part' "
                                         rf"is a {kind}"):
        load_scene(spec)


def test_non_colliding_mesh_geoms_stay_allowed():
    """A visual mesh (contype = conaffinity = 0) on an instrument is not a contact geom."""
    spec = spec_from_file(LIVER)
    mesh = spec.add_mesh()
    mesh.name = "probe_mesh"
    mesh.uservert = [0, 0, 0, 0.01, 0, 0, 0, 0.01, 0, 0, 0, 0.01]
    geom = spec.body("probe").add_geom()
    geom.type = mujoco.mjtGeom.mjGEOM_MESH
    geom.meshname = "probe_mesh"
    geom.contype = geom.conaffinity = 0
    from mjbem.plugin.scene import _subtree_geoms

    names = [g.name for g in _subtree_geoms(spec.body("probe"), "probe")]
    assert sorted(names) == ["probe_shaft", "probe_tip"], names
