"""Every scene in models/scenes: loads with its organs, survives 2 s of random instrument motion
without a single MuJoCo warning, and exposes its sensors, flex surfaces and render meshes."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np
import pytest

import mjbem
from mjbem.scene import parse_scene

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
        assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_FLEX, f"mjbem_{entry.name}_surface") >= 0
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


def test_reset_restores_the_rest_state_exactly():
    path = SCENES[0]
    model, data, plugin = mjbem.load_scene(path)
    rest = {n: h.organ.particle_positions.copy() for n, h in plugin.organs.items()}
    flex0 = model.flex_vert.copy()
    random_motion(model, data, plugin, 0.5, seed=3)
    plugin.reset()
    for n, h in plugin.organs.items():
        assert np.array_equal(h.organ.particle_positions, rest[n])
    assert np.array_equal(model.flex_vert, flex0)
    assert np.all(data.sensordata == 0)
