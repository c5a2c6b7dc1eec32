"""Every scene in models/scenes: loads with its organs, survives 2 s of random instrument motion
without a single MuJoCo warning, and exposes its sensors, flex surfaces and render meshes."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest

from mjbem.reference.scenes import body_scene

import mjbem
from mjbem.plugin.scene import parse_scene

SCENES = sorted((Path(__file__).resolve().parents[1] / "models" / "scenes").glob("*.xml"))
DURATION = 2.0      # s of random motion
AMPLITUDE = 0.03    # m, sideways wandering of the instruments
SPEED = 0.1         # m/s


def _warnings(data):
    return {mujoco.mjtWarning(i).name: int(w.number) for i, w in enumerate(data.warning) if w.number}


def random_motion(model, data, plugin, seconds, seed=0):
    """Smooth random walk of every mocap body between its start and a few mm past the nearest
    organ surface point (so that instruments press and leave), random jaw commands."""
    rng = np.random.default_rng(seed)
    dt = model.opt.timestep
    start = data.mocap_pos.copy()
    surface = np.concatenate([plugin.surface(name) for name in plugin.organs])
    nearest = surface[np.argmin(np.linalg.norm(surface[None] - start[:, None], axis=2), axis=1)]
    target = start.copy()
    pos = start.copy()
    forces = []
    for k in range(int(round(seconds / dt))):
        if k % int(0.25 / dt) == 0:
            reach = rng.uniform(0.0, 1.15, (len(start), 1))
            target = start + reach * (nearest - start) + rng.uniform(-0.3, 0.3, start.shape) * AMPLITUDE
            if model.nu:
                lo, hi = model.actuator_ctrlrange.T
                data.ctrl[:] = rng.uniform(lo, hi)
        step = target - pos
        dist = np.linalg.norm(step, axis=1, keepdims=True)
        pos += step * np.minimum(1.0, SPEED * dt / np.maximum(dist, 1e-12))
        data.mocap_pos[:] = pos
        plugin.step()
        forces.append(data.sensordata.copy())
    return np.array(forces)


@pytest.mark.parametrize("path", SCENES, ids=[p.stem for p in SCENES])
def test_scene_survives_random_instrument_motion(path):
    model, data, plugin = mjbem.load_scene(path)
    spec = mujoco.MjSpec.from_file(str(path))
    organs, instruments = parse_scene(spec)
    assert organs and instruments, f"{path.name} declares no organ or no instrument"
    for entry in organs:
        assert data.sensor(f"{entry.name}_force").data.shape == (3,)
        # nothing but the instruments moves in the shipped scenes: no flex collision surface
        assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_FLEX, f"mjbem_{entry.name}_surface") < 0
        assert plugin.organs[entry.name].flex is None
        assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MESH, f"mjbem_{entry.name}_render") >= 0
    forces = random_motion(model, data, plugin, DURATION)
    assert not _warnings(data), f"{path.name}: MuJoCo warnings {_warnings(data)}"
    touched = np.abs(forces).max(axis=0)
    assert touched.max() > 0, f"{path.name}: the instruments never touched an organ"
    assert np.all(np.isfinite(forces)) and np.all(np.isfinite(data.qpos))
    for h in plugin.organs.values():
        assert np.all(np.isfinite(h.organ.particle_positions))


@pytest.mark.parametrize("path", SCENES, ids=[p.stem for p in SCENES])
def test_plain_mujoco_loads_the_scene(path):
    """The organ declaration is inert MJCF: plain MuJoCo compiles the file (without organs)."""
    model = mujoco.MjModel.from_xml_path(str(path))
    assert model.nflex == 0 and model.nmocap >= 1


def test_instruments_attached_with_a_prefix(tmp_path):
    """``<attach prefix="P">`` (no MuJoCo warning, unlike prefix=""): the instrument's bodies and
    its declaration are prefixed; the plugin finds them under the instrument's own name."""
    scene = SCENES[[p.stem for p in SCENES].index("liver")]
    text = scene.read_text().replace('prefix=""', 'prefix="left_"', 1)
    text = text.replace("../instruments/", str(scene.parents[1] / "instruments") + "/")
    text = text.replace("model=../liver", f"model={scene.parents[1] / 'liver'}")
    path = tmp_path / "prefixed.xml"
    path.write_text(text)
    model, data, plugin = mjbem.load_scene(path)
    names = [ins.name for ins in plugin.organs["liver"].coupling.instruments]
    assert sorted(names) == ["grasper", "probe"], names
    probe = plugin.organs["liver"].coupling.instruments[names.index("probe")]
    assert model.body(probe.root).name == "left_probe"
    assert data.sensor("liver_probe_force").data.shape == (3,)


def test_reset_restores_the_rest_state_exactly(tmp_path):
    """Reset after random motion: the particles, the collision surface (asked for with
    ``collision_surface=on``: the shipped scene has none) and the sensors at rest again."""
    scene = SCENES[[p.stem for p in SCENES].index("liver")]
    text = scene.read_text().replace('data="model=../liver;', 'data="collision_surface=on; model=../liver;')
    text = text.replace("../instruments/", str(scene.parents[1] / "instruments") + "/")
    text = text.replace("model=../liver", f"model={scene.parents[1] / 'liver'}")
    path = tmp_path / "with_surface.xml"
    path.write_text(text)
    model, data, plugin = mjbem.load_scene(path)
    assert model.nflex == 1
    rest = {n: h.organ.particle_positions.copy() for n, h in plugin.organs.items()}
    flex0 = model.flex_vert.copy()
    random_motion(model, data, plugin, 0.5, seed=3)
    plugin.reset()
    for n, h in plugin.organs.items():
        assert np.array_equal(h.organ.particle_positions, rest[n])
    assert np.array_equal(model.flex_vert, flex0)
    assert np.all(data.sensordata == 0)


# --------------------------------------------------------------------------------------------
# a free body (not an instrument) resting on the organ's flex collision surface
# --------------------------------------------------------------------------------------------

DROP_SCENE = body_scene("plate", ["<freejoint/>",
                                   '<geom name="plate" type="box" size="{half} {half} {thick}" mass="{m}"/>'],
                        instrument=False)
DROP_DT = 0.002          # s
DROP_HALF = 0.015        # m: a 3 x 3 cm plate, 6 mm thick (a sphere rolls off the convex top)
DROP_THICK = 0.003       # m, half thickness
DROP_MASS = 0.02         # kg: 0.2 N on a 100 kPa organ, ~0.2 mm of indentation
DROP_HEIGHT = 0.005      # m of free fall onto the top
DROP_SECONDS = 1.5
#: At rest: the plate's speed (m/s), and its weight against the load MuJoCo's contacts put on
#: the organ (relative: the contact forces settle within a fraction of a per cent in 1.5 s).
REST_SPEED = 2e-3
LOAD_RTOL = 0.02
#: Fall-through guard (m): at the impact MuJoCo's soft contact (default solref, 20 ms) lets the
#: plate sink a few mm into the thin flex surface (measured 2.3 mm after a 1 cm fall, 1.2 mm
#: after 5 mm); a plate that falls through goes on falling (there is no floor).
SINK_TOLERANCE = 3e-3
#: At rest the plate's underside sits on the deformed surface: within the flex radius (0.5 mm)
#: and MuJoCo's contact penetration of the moved top vertex.
REST_TOLERANCE = 1e-3


def test_free_body_comes_to_rest_on_the_deforming_organ():
    """A 20 g plate (a free body, not an instrument) dropped onto the organ-like body lying on
    its support: MuJoCo collides it with the organ's flex surface, :meth:`FlexSurface.
    contact_loads` hands the contact forces to the organ, the organ deforms under the plate, and
    the plate comes to rest on the deformed surface: no fall-through, no NaN, no MuJoCo
    warning, and the organ carries the plate's weight."""
    from organ_fixtures import organ_like_organ

    organ = organ_like_organ(100e3, held="bottom")
    v = np.asarray(organ.surfaces.coarse.vertices)
    i = int(np.argmax(v[:, 2]))                       # the organ's highest (free) vertex
    top = v[i]
    assert not organ.fixed[i]
    xml = DROP_SCENE.format(dt=DROP_DT, x=top[0], y=top[1], z=top[2] + DROP_THICK + DROP_HEIGHT,
                            half=DROP_HALF, thick=DROP_THICK, m=DROP_MASS)
    model, data, plugin = mjbem.load_scene(mujoco.MjSpec.from_string(xml), organs={"organ": organ})
    plate = model.body("plate").id
    lowest = []
    for _ in range(int(round(DROP_SECONDS / DROP_DT))):
        plugin.step()
        lowest.append(data.xpos[plate][2] - DROP_THICK)
    lowest = np.array(lowest)
    weight = DROP_MASS * abs(model.opt.gravity[2])
    _, nodal = organ.load
    load = nodal.sum(axis=0)                          # force on the organ (N): the weight, down
    dip = organ.displacements[i, 2]
    speed = float(np.linalg.norm(data.qvel[:3]))
    gap = lowest[-1] - (top[2] + dip)
    msg = (f"plate underside: lowest {1e3 * (lowest.min() - top[2]):+.3f} mm from the rest top, "
           f"at rest {1e3 * gap:+.3f} mm from the moved top vertex; speed {speed:.2e} m/s "
           f"(< {REST_SPEED}); load on the organ {load.round(5)} N against the weight "
           f"{weight:.4f} N; top vertex moved {1e6 * dip:+.1f} um")
    print(msg)
    assert not _warnings(data), f"MuJoCo warnings {_warnings(data)}; {msg}"
    assert np.all(np.isfinite(data.qpos)) and np.all(np.isfinite(organ.particle_positions)), msg
    assert lowest.min() > top[2] - SINK_TOLERANCE, f"the plate sank into the organ: {msg}"
    assert speed < REST_SPEED, f"the plate is not at rest: {msg}"
    assert abs(-load[2] - weight) < LOAD_RTOL * weight, f"the organ does not carry the plate: {msg}"
    assert dip < -1e-5, f"the organ did not deform under the plate: {msg}"
    assert abs(gap) < REST_TOLERANCE, f"the plate does not rest on the surface: {msg}"


RK4_SCENE = """
<mujoco>
  <option timestep="{dt}" integrator="{integrator}"/>
  <worldbody>
    <body name="pendulum" pos="1 0 0.5">
      <joint name="hinge" type="hinge" axis="0 1 0" damping="0.01"/>
      <geom type="capsule" fromto="0 0 0 0 0 -0.3" size="0.01" mass="0.1"
            contype="0" conaffinity="0"/>
    </body>
  </worldbody>
  <custom>
    <text name="mjbem:organ:organ" data="pos=0 0 0"/>
  </custom>
</mujoco>"""
RK4_DT = 0.01            # s: coarse, so that Euler and RK4 differ visibly
RK4_STEPS = 100
RK4_FORCE = (0.2, 0.0, 0.05)   # N on the pendulum (xfrc_applied), held over the run


def _pendulum_run(organ, integrator, with_plugin):
    """A 30 cm pendulum (a metre away from the organ) released at 1 rad under a constant applied
    force, stepped ``RK4_STEPS`` times with ``plugin.step`` or plain ``mj_step``: its angle."""
    xml = RK4_SCENE.format(dt=RK4_DT, integrator=integrator)
    model, data, plugin = mjbem.load_scene(mujoco.MjSpec.from_string(xml), organs={"organ": organ})
    data.qpos[0] = 1.0
    data.xfrc_applied[model.body("pendulum").id, :3] = RK4_FORCE
    for _ in range(RK4_STEPS):
        plugin.step() if with_plugin else mujoco.mj_step(model, data)
    return float(data.qpos[0]), float(data.qvel[0])


def test_rk4_models_step_with_rk4():
    """``plugin.step`` on an RK4 model integrates with RK4 (``mj_step2`` alone would be Euler):
    the pendulum's state after 1 s matches plain MuJoCo ``mj_step`` with RK4 and the same
    applied force to round-off, and differs from Euler's by far more than that."""
    from organ_fixtures import organ_like_organ

    organ = organ_like_organ(100e3, held="bottom")
    rk4 = _pendulum_run(organ, "RK4", with_plugin=True)
    plain = _pendulum_run(organ, "RK4", with_plugin=False)
    euler = _pendulum_run(organ, "Euler", with_plugin=False)
    msg = f"plugin RK4 {rk4}, plain RK4 {plain}, plain Euler {euler} (angle rad, rate rad/s)"
    print(msg)
    # same arithmetic as MuJoCo's own RK4 step, up to round-off
    assert np.allclose(rk4, plain, rtol=0, atol=1e-9), msg
    # Euler with 10 ms steps ends 3.6e-3 rad (and 0.08 rad/s) away from RK4 after 1 s here
    assert abs(rk4[0] - euler[0]) > 1e-3, msg
