"""Small organs and scenes for the coupling tests: an organ-like body and a thin plate.

Both use one particle per coarse vertex, a once-subdivided render mesh and the real BEM
compliance (cached on disk after the first build).
"""

from __future__ import annotations

import functools

from types import SimpleNamespace

import mujoco
import numpy as np
import trimesh

from mjbem.interp import kernel_map
from mjbem.material import Material
from mjbem.organ import Organ
from mjbem.scene import load_scene
from mjbem.shapes import organ_like


def _surfaces(v, f, fixed):
    coarse = trimesh.Trimesh(v, f, process=False)
    n = len(v)
    incident = np.empty(n, dtype=np.int64)
    for j in range(3):
        incident[f[:, j]] = np.arange(len(f))
    bary = (f[incident] == np.arange(n)[:, None]).astype(float)
    fine = coarse.subdivide()
    particles = SimpleNamespace(positions=np.asarray(v, float).copy(), face=incident, barycentric=bary)
    return SimpleNamespace(coarse=coarse, fine=fine, particles=particles,
                           render_map=kernel_map(v, fine.vertices), fixed=fixed)


def organ_like_organ(young_modulus=100e3, frequency=7, held="end", **material):
    """The 10 cm organ-like body (``shapes.organ_like``), held on the quarter of it at -x
    (``held="end"``: a cantilever) or on its bottom (``held="bottom"``: lying on a support)."""
    v, f = organ_like(frequency)
    if held == "end":
        fixed = v[:, 0] < v[:, 0].min() + 0.25 * np.ptp(v[:, 0])
    else:
        fixed = v[:, 2] < v[:, 2].min() + 0.3 * np.ptp(v[:, 2])
    s = _surfaces(v, f, fixed)
    mat = Material.porcine_liver().replace(young_modulus=young_modulus, **material)
    return Organ(s, mat, fixed=fixed)


@functools.lru_cache(maxsize=2)
def _plate_mesh(size, n_vertices):
    from mjbem.surfaces import remesh

    box = trimesh.creation.box(extents=size)
    v, f = np.asarray(box.vertices), np.asarray(box.faces)
    for _ in range(5):
        v, f = trimesh.remesh.subdivide(v, f)
    return remesh(v, f, n_vertices)


def plate_organ(young_modulus=100e3, size=(0.10, 0.06, 0.012), n_vertices=600, mask_scale=None):
    """A flap (10 x 6 x 1.2 cm, remeshed to 600 vertices) held at its -x fifth: tissue a
    grasper can close on. No pressure mask by default: the mask spreads a load over the
    topological neighbourhood, which on a plate this thin wraps around the edge onto the other
    face and turns a squeeze between the jaws into forces that cancel."""
    v, f = _plate_mesh(tuple(size), int(n_vertices))
    fixed = v[:, 0] < -0.5 * size[0] + 0.2 * size[0]
    s = _surfaces(v, f, fixed)
    return Organ(s, Material.porcine_liver().replace(young_modulus=young_modulus), fixed=fixed,
                 mask_scale=mask_scale)


def top_point(organ, x=0.02):
    """A free coarse vertex on the organ's top near ``x`` (index, position, normal)."""
    v = np.asarray(organ.surfaces.coarse.vertices)
    free = np.flatnonzero(~organ.fixed)
    score = v[free, 2] - 10 * np.abs(v[free, 0] - x) - 10 * np.abs(v[free, 1])
    i = int(free[np.argmax(score)])
    return i, v[i]


PROBE_RADIUS = 0.0025

MOCAP_PROBE = """
<mujoco>
  <option timestep="{dt}"/>
  <worldbody>
    <light pos="0 0 1"/>
    <body name="probe" mocap="true" pos="{x} {y} {z}">
      <geom name="tip" type="sphere" size="{r}"/>
      <geom name="shaft" type="capsule" size="{r} 0.05" pos="0 0 0.05"/>
    </body>
  </worldbody>
  <custom>
    <text name="mjbem:organ:organ" data="pos=0 0 0"/>
    <text name="mjbem:instrument:probe" data="body=probe"/>
  </custom>
</mujoco>"""

SLIDE_PROBE = """
<mujoco>
  <option timestep="{dt}" integrator="implicitfast"/>
  <worldbody>
    <body name="probe" pos="{x} {y} {z}">
      <joint name="slide" type="slide" axis="0 0 1"/>
      <geom name="tip" type="sphere" size="{r}" mass="0.015"/>
      <geom name="shaft" type="capsule" size="{r} 0.05" pos="0 0 0.05" mass="0.05"/>
    </body>
  </worldbody>
  <actuator>
    <position name="press" joint="slide" kp="{kp}" kv="{kv}" ctrlrange="-0.2 0.2"/>
  </actuator>
  <custom>
    <text name="mjbem:organ:organ" data="pos=0 0 0"/>
    <text name="mjbem:instrument:probe" data="body=probe"/>
  </custom>
</mujoco>"""

FREE_PROBE = """
<mujoco>
  <option timestep="{dt}" integrator="implicitfast"/>
  <worldbody>
    <body name="probe" pos="{x} {y} {z}">
      <freejoint/>
      <geom name="tip" type="sphere" size="{r}" mass="0.015"/>
      <geom name="shaft" type="capsule" size="{r} 0.05" pos="0 0 0.05" mass="0.05"/>
    </body>
  </worldbody>
  <custom>
    <text name="mjbem:organ:organ" data="pos=0 0 0"/>
    <text name="mjbem:instrument:probe" data="body=probe"/>
  </custom>
</mujoco>"""


def probe_scene(organ, template, dt, at, height=0.005, **kw):
    """A scene with ``organ`` and a probe whose tip hovers ``height`` above point ``at``."""
    x, y, z = at
    xml = template.format(dt=dt, x=x, y=y, z=z + PROBE_RADIUS + height, r=PROBE_RADIUS, **kw)
    return load_scene(mujoco.MjSpec.from_string(xml), organs={"organ": organ})


def warnings(data) -> dict:
    """MuJoCo warnings raised so far, by name."""
    return {mujoco.mjtWarning(i).name: int(w.number) for i, w in enumerate(data.warning) if w.number}
