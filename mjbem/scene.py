"""Scenes: MJCF files with organs declared in them, loaded into MuJoCo with what each organ needs.

Declaring an organ
------------------
An organ is one ``<text>`` entry of the scene's ``<custom>`` section, named ``mjbem:organ:NAME``;
its ``data`` holds ``key=value`` pairs separated by ``;``::

    <custom>
      <text name="mjbem:organ:liver"
            data="model=../liver; pos=0 0 0.12; euler=0 0 0; instruments=probe grasper"/>
      <text name="mjbem:instrument:probe" data="body=probe"/>
      <text name="mjbem:instrument:grasper" data="body=grasper; jaws=grasper_jaw_a grasper_jaw_b"/>
    </custom>

Plain MuJoCo loads such a file unchanged (``<custom>`` text is inert); :func:`load_scene` reads
the entries and adds each organ to the model with :class:`mujoco.MjSpec` before compiling:
its collision surface (a flex, :mod:`mjbem.collision`), its render mesh (a mesh geom on a
static body ``mjbem_NAME``), and 3-D user sensors ``NAME_force`` (force the organ exerts on all
its instruments) and ``NAME_INSTRUMENT_force`` (on each), in newtons, world frame.

Organ keys (all but ``model`` optional):

``model``
    The organ model folder (``models/<organ>/`` with ``organ.json``), relative to the scene
    file, or an organ name under the package's ``models/``.
``pos``, ``quat`` / ``euler``
    Placement of the organ frame in the world (m; quaternion w x y z, or Euler angles in degrees
    about x, y, z, intrinsic, MuJoCo's default).
``instruments``
    Names of ``mjbem:instrument:`` entries that touch this organ (default: all of them).
``young_modulus``, ``poisson_ratio``, ``density``, ``stiffness``, ``damping``
    Material overrides (SI; see :class:`mjbem.material.Material`); default: the model's preset.
``mask_scale``
    The pressure mask's scale (default 0.02).
``coarse_vertices``, ``particle_density``
    Resolution of the physics mesh and particles (default: the model's stored mesh, 1).
``rgba``
    Colour of the render mesh.

Instrument keys: ``body`` (its root body: every collidable sphere, capsule, ellipsoid, cylinder
or box geom in its subtree touches organs) and, for a grasper, ``jaws`` (its two jaw bodies).

Stepping
--------
``model, data, plugin = mjbem.load_scene(path)``; then ``plugin.step()`` advances MuJoCo and
the organs by one timestep (``mj_step1``, the organ coupling, ``mj_step2``). Users who step
MuJoCo themselves call ``plugin.step()`` instead of ``mj_step``; the organ update needs the
pose between the two halves of the step (to hand instruments with dofs their forces).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from .collision import INSTRUMENT_BIT, ORGAN_BIT, FlexSurface
from .coupling import SUPPORTED_GEOMS, Instrument, OrganCoupling

__all__ = ["load_scene", "ScenePlugin", "OrganEntry", "InstrumentEntry", "parse_scene",
           "ORGAN_PREFIX", "INSTRUMENT_PREFIX"]

ORGAN_PREFIX = "mjbem:organ:"
INSTRUMENT_PREFIX = "mjbem:instrument:"
_MATERIAL_KEYS = ("young_modulus", "poisson_ratio", "density", "stiffness", "damping")
_DEFAULT_RGBA = (0.55, 0.18, 0.14, 1.0)


@dataclasses.dataclass
class OrganEntry:
    """One ``mjbem:organ:`` declaration, parsed."""

    name: str
    model: str | None = None
    pos: tuple = (0.0, 0.0, 0.0)
    quat: tuple = (1.0, 0.0, 0.0, 0.0)
    instruments: tuple | None = None
    material: dict = dataclasses.field(default_factory=dict)
    mask_scale: float = 0.02
    coarse_vertices: int | None = None
    particle_density: float = 1.0
    rgba: tuple = _DEFAULT_RGBA


@dataclasses.dataclass
class InstrumentEntry:
    """One ``mjbem:instrument:`` declaration, parsed."""

    name: str
    body: str
    jaws: tuple | None = None


def _pairs(name: str, text: str) -> dict:
    out = {}
    for item in text.replace("\n", ";").split(";"):
        item = item.strip()
        if not item:
            continue
        if "=" not in item:
            raise ValueError(f"{name}: expected key=value, got {item!r}")
        key, value = item.split("=", 1)
        out[key.strip()] = value.strip()
    return out


def _floats(name, key, value, n):
    try:
        vals = tuple(float(x) for x in value.split())
    except ValueError:
        raise ValueError(f"{name}: {key} must be {n} numbers, got {value!r}") from None
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise ValueError(f"{name}: {key} must be {n} finite numbers, got {value!r}")
    return vals


def _euler_quat(deg):
    import mujoco

    q = np.zeros(4)
    mujoco.mju_euler2Quat(q, np.radians(deg), "xyz")
    return tuple(q)


def parse_scene(spec):
    """The organ and instrument declarations of a :class:`mujoco.MjSpec`.

    Returns
    -------
    organs : list of OrganEntry
    instruments : dict of str -> InstrumentEntry
    """
    organs, instruments = [], {}
    known = {"model", "pos", "quat", "euler", "instruments", "mask_scale", "coarse_vertices",
             "particle_density", "rgba", *_MATERIAL_KEYS}
    for text in spec.texts:
        if text.name.startswith(ORGAN_PREFIX):
            name = text.name[len(ORGAN_PREFIX):]
            kv = _pairs(text.name, text.data)
            unknown = set(kv) - known
            if unknown:
                raise ValueError(f"{text.name}: unknown keys {sorted(unknown)}; known: {sorted(known)}")
            entry = OrganEntry(name=name, model=kv.get("model"))
            if "pos" in kv:
                entry.pos = _floats(text.name, "pos", kv["pos"], 3)
            if "quat" in kv and "euler" in kv:
                raise ValueError(f"{text.name}: give quat or euler, not both")
            if "quat" in kv:
                q = np.asarray(_floats(text.name, "quat", kv["quat"], 4))
                entry.quat = tuple(q / np.linalg.norm(q))
            if "euler" in kv:
                entry.quat = _euler_quat(_floats(text.name, "euler", kv["euler"], 3))
            if "instruments" in kv:
                entry.instruments = tuple(kv["instruments"].split())
            for key in _MATERIAL_KEYS:
                if key in kv:
                    entry.material[key] = _floats(text.name, key, kv[key], 1)[0]
            if "mask_scale" in kv:
                entry.mask_scale = _floats(text.name, "mask_scale", kv["mask_scale"], 1)[0]
            if "coarse_vertices" in kv:
                entry.coarse_vertices = int(kv["coarse_vertices"])
            if "particle_density" in kv:
                entry.particle_density = _floats(text.name, "particle_density", kv["particle_density"], 1)[0]
            if "rgba" in kv:
                entry.rgba = _floats(text.name, "rgba", kv["rgba"], 4)
            organs.append(entry)
        elif text.name.startswith(INSTRUMENT_PREFIX):
            name = text.name[len(INSTRUMENT_PREFIX):]
            kv = _pairs(text.name, text.data)
            unknown = set(kv) - {"body", "jaws"}
            if unknown or "body" not in kv:
                raise ValueError(f"{text.name}: needs body=..., optionally jaws=A B; got {sorted(kv)}")
            jaws = tuple(kv["jaws"].split()) if "jaws" in kv else None
            if jaws is not None and len(jaws) != 2:
                raise ValueError(f"{text.name}: jaws must name two bodies, got {kv['jaws']!r}")
            instruments[name] = InstrumentEntry(name=name, body=kv["body"], jaws=jaws)
    return organs, instruments


# --------------------------------------------------------------------------------------------
# building organs
# --------------------------------------------------------------------------------------------


def _material(entry: OrganEntry, model_material: dict | None):
    from .material import Material

    preset = (model_material or {}).get("preset", "porcine_liver")
    base = getattr(Material, preset, Material.porcine_liver)()
    values = {k: float(model_material[k]) for k in ("young_modulus", "poisson_ratio", "density")
              if model_material and k in model_material}
    values.update(entry.material)
    return base.replace(**values) if values else base


def _build_organ(entry: OrganEntry, base_dir: Path):
    """An :class:`mjbem.organ.Organ` for a declaration (model folder -> surfaces, compliance)."""
    from . import models
    from .organ import Organ

    if entry.model is None:
        raise ValueError(f"organ {entry.name!r} names no model (model=...) and none was given "
                         "to load_scene(organs=...)")
    folder = Path(entry.model)
    if not folder.is_absolute():
        candidate = (base_dir / folder).resolve()
        folder = candidate if (candidate / "organ.json").is_file() else folder
    om = models.load(folder, coarse_vertices=entry.coarse_vertices,
                     particle_density=entry.particle_density)
    material = _material(entry, om.material)
    return Organ(om.surfaces, material, fixed=om.fixed, mask_scale=entry.mask_scale)


def _rotation(quat):
    import mujoco

    R = np.zeros(9)
    mujoco.mju_quat2Mat(R, np.asarray(quat, dtype=float))
    return R.reshape(3, 3)


# --------------------------------------------------------------------------------------------
# the plugin
# --------------------------------------------------------------------------------------------


class _OrganHandle:
    """What the plugin keeps per organ."""

    def __init__(self, entry, organ, coupling, flex, mesh_id, geom_id, sensors, rest_fine):
        self.entry = entry
        self.name = entry.name
        self.organ = organ
        self.coupling = coupling
        self.flex = flex
        self.mesh_id = mesh_id
        self.geom_id = geom_id
        self.sensors = sensors            # (total adr, {instrument: adr})
        self.rest_fine = rest_fine
        self.render_version = -1          # version last uploaded
        self.version = 0                  # bumped when the particles move
        self._last_x = None


class ScenePlugin:
    """Organs inside a MuJoCo model: :meth:`step` advances MuJoCo and the organs together.

    Created by :func:`load_scene`.

    Attributes
    ----------
    model : mujoco.MjModel
    data : mujoco.MjData
    organs : dict of str -> _OrganHandle
        Per organ: ``.organ`` (:class:`mjbem.organ.Organ`), ``.coupling``
        (:class:`mjbem.coupling.OrganCoupling`), ``.flex`` (:class:`mjbem.collision.FlexSurface`).
    timings : dict
        Seconds spent in the last :meth:`step`: ``mujoco`` (mj_step1 + mj_step2), ``organs``
        (everything else).
    """

    def __init__(self, model, data, handles):
        self.model = model
        self.data = data
        self.organs = {h.name: h for h in handles}
        self.timings = {"mujoco": 0.0, "organs": 0.0}
        for h in handles:
            self._sync_surface(h, force=True)

    # -- stepping --------------------------------------------------------------------------------

    def step(self, nstep: int = 1) -> None:
        """Advance MuJoCo and every organ by ``nstep`` timesteps."""
        import time

        import mujoco

        m, d = self.model, self.data
        dt = float(m.opt.timestep)
        for _ in range(int(nstep)):
            t0 = time.perf_counter()
            mujoco.mj_step1(m, d)
            t1 = time.perf_counter()
            for h in self.organs.values():
                h.coupling.step(m, d, dt)
            t2 = time.perf_counter()
            mujoco.mj_step2(m, d)
            t3 = time.perf_counter()
            for h in self.organs.values():
                self._after_step(h)
            t4 = time.perf_counter()
            self.timings = {"mujoco": (t1 - t0) + (t3 - t2), "organs": (t2 - t1) + (t4 - t3)}

    def _after_step(self, h) -> None:
        m, d = self.model, self.data
        # MuJoCo contacts of other bodies with the collision surface load the organ next step.
        idx, forces = h.flex.contact_loads(m, d)
        h.coupling.set_external_forces(idx, forces)
        self._sync_surface(h)
        self._write_sensors(h)

    def _sync_surface(self, h, force=False) -> None:
        """Rewrite the flex when the particles moved."""
        x = h.organ.particle_positions
        n = h.flex.n
        if not force and h._last_x is not None and np.array_equal(h._last_x, x[:n]):
            return
        h._last_x = x[:n].copy()
        h.flex.update(self.model, h.coupling.to_world(x[:n]))
        h.version += 1

    def _write_sensors(self, h) -> None:
        total_adr, per = h.sensors
        forces = h.coupling.instrument_forces
        if total_adr >= 0:
            self.data.sensordata[total_adr : total_adr + 3] = forces.sum(axis=0)
        for k, ins in enumerate(h.coupling.instruments):
            adr = per.get(ins.name, -1)
            if adr >= 0:
                self.data.sensordata[adr : adr + 3] = forces[k]

    def reset(self, keyframe: int | None = None) -> None:
        """Reset MuJoCo (``mj_resetData`` or a keyframe) and every organ to rest, exactly."""
        import mujoco

        m, d = self.model, self.data
        if keyframe is None:
            mujoco.mj_resetData(m, d)
        else:
            mujoco.mj_resetDataKeyframe(m, d, int(keyframe))
        for h in self.organs.values():
            h.coupling.reset(m)
            h.organ.reset()
            self._sync_surface(h, force=True)
        mujoco.mj_forward(m, d)
        for h in self.organs.values():
            self._write_sensors(h)

    # -- queries ---------------------------------------------------------------------------------

    def force(self, organ: str, instrument: str | None = None) -> np.ndarray:
        """Force (N, world) the organ exerts on an instrument (or on all of them), last step."""
        h = self.organs[organ]
        f = h.coupling.instrument_forces
        if instrument is None:
            return f.sum(axis=0).copy()
        names = [ins.name for ins in h.coupling.instruments]
        return f[names.index(instrument)].copy()

    def surface(self, organ: str) -> np.ndarray:
        """(p, 3) current particle positions of an organ (m, world)."""
        h = self.organs[organ]
        return h.coupling.to_world(h.organ.particle_positions)

    # -- rendering -------------------------------------------------------------------------------

    def update_render_mesh(self, renderer=None, context=None) -> bool:
        """Write the deformed render meshes into the model (and upload them to ``renderer``'s GL
        context, or ``context``) when an organ moved since the last upload.

        Call before ``renderer.update_scene``. Costs nothing for organs that did not move; the
        render mesh is never touched by :meth:`step`.

        Returns
        -------
        bool
            Whether any mesh was updated.
        """
        import mujoco

        ctx = context if context is not None else getattr(renderer, "_mjr_context", None)
        changed = False
        for h in self.organs.values():
            if h.mesh_id < 0 or h.render_version == h.version:
                continue
            world = h.coupling.to_world(h.organ.render_vertices())
            adr = int(self.model.mesh_vertadr[h.mesh_id])
            n = int(self.model.mesh_vertnum[h.mesh_id])
            R = self.data.geom_xmat[h.geom_id].reshape(3, 3)
            local = (world - self.data.geom_xpos[h.geom_id]) @ R
            self.model.mesh_vert[adr : adr + n] = local
            _update_normals(self.model, h.mesh_id, local)
            if ctx is not None:
                mujoco.mjr_uploadMesh(self.model, ctx, h.mesh_id)
            h.render_version = h.version
            changed = True
        return changed


def _update_normals(model, mesh_id, vertices) -> None:
    """Recompute per-vertex normals when the compiler stored one normal per vertex."""
    nadr = int(model.mesh_normaladr[mesh_id])
    nnum = int(model.mesh_normalnum[mesh_id])
    if nnum != len(vertices):
        return
    fadr = int(model.mesh_faceadr[mesh_id])
    fnum = int(model.mesh_facenum[mesh_id])
    faces = model.mesh_face[fadr : fadr + fnum]
    tri = vertices[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    nrm = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(nrm, faces[:, k], cross)
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-300)
    model.mesh_normal[nadr : nadr + nnum] = nrm


# --------------------------------------------------------------------------------------------
# load_scene
# --------------------------------------------------------------------------------------------


def load_scene(path, *, organs: dict | None = None):
    """Load an MJCF scene with its organs.

    Parameters
    ----------
    path : str or path or mujoco.MjSpec
        The scene file (or a spec already loaded).
    organs : dict of str -> Organ, optional
        Ready :class:`mjbem.organ.Organ` objects for declared organs (by name), in the organ's
        own frame; they replace the declaration's ``model`` (material keys are then ignored).

    Returns
    -------
    model : mujoco.MjModel
    data : mujoco.MjData
    plugin : ScenePlugin
    """
    import mujoco

    if isinstance(path, mujoco.MjSpec):
        spec, base_dir = path, Path.cwd()
    else:
        path = Path(path)
        spec = mujoco.MjSpec.from_file(str(path))
        base_dir = path.resolve().parent
    entries, instrument_entries = parse_scene(spec)
    given = dict(organs or {})
    unknown = set(given) - {e.name for e in entries}
    if unknown:
        raise ValueError(f"organs {sorted(unknown)} are not declared in the scene "
                         f"(declared: {[e.name for e in entries]})")

    # instruments: their contact geoms stop colliding with organ surfaces
    instrument_geoms = {}
    for name, ins in instrument_entries.items():
        root = spec.body(ins.body)
        if root is None:
            raise ValueError(f"instrument {name!r}: no body {ins.body!r} in the scene")
        geoms = _subtree_geoms(root)
        instrument_geoms[name] = geoms
        for g in geoms:
            g.contype = (int(g.contype) & ~ORGAN_BIT) | INSTRUMENT_BIT
        if ins.jaws is not None:
            for jb in ins.jaws:
                if spec.body(jb) is None:
                    raise ValueError(f"instrument {name!r}: no jaw body {jb!r} in the scene")

    built = []
    for e in entries:
        organ = given.get(e.name) or _build_organ(e, base_dir)
        R = _rotation(e.quat)
        pos = np.asarray(e.pos, dtype=float)
        coarse = organ.surfaces.coarse
        n = len(coarse.vertices)
        FlexSurface.add_to_spec(spec, f"mjbem_{e.name}_surface",
                                np.asarray(coarse.vertices) @ R.T + pos, np.asarray(coarse.faces),
                                rgba=e.rgba)
        fine = getattr(organ.surfaces, "fine", None)
        has_render = fine is not None and getattr(organ, "_render_map", None) is not None
        body = spec.worldbody.add_body()
        body.name = f"mjbem_{e.name}"
        body.pos = list(pos)
        body.quat = list(e.quat)
        if has_render:
            mesh = spec.add_mesh()
            mesh.name = f"mjbem_{e.name}_render"
            mesh.uservert = np.asarray(fine.vertices, dtype=float).ravel().tolist()
            mesh.userface = np.asarray(fine.faces, dtype=np.int64).ravel().tolist()
            geom = body.add_geom()
            geom.name = f"mjbem_{e.name}_render"
            geom.type = mujoco.mjtGeom.mjGEOM_MESH
            geom.meshname = mesh.name
            geom.contype = 0
            geom.conaffinity = 0
            geom.rgba = list(e.rgba)
            geom.group = 1
            geom.mass = 0.0
            geom.density = 0.0
        names = e.instruments if e.instruments is not None else tuple(instrument_entries)
        for nm in names:
            if nm not in instrument_entries:
                raise ValueError(f"organ {e.name!r}: unknown instrument {nm!r}; declared: "
                                 f"{sorted(instrument_entries)}")
        for suffix in [""] + [f"_{nm}" for nm in names]:
            s = spec.add_sensor()
            s.name = f"{e.name}{suffix}_force"
            s.type = mujoco.mjtSensor.mjSENS_USER
            s.dim = 3
            s.needstage = mujoco.mjtStage.mjSTAGE_ACC
            s.datatype = mujoco.mjtDataType.mjDATATYPE_REAL
        built.append((e, organ, R, pos, names, has_render, n))

    model = spec.compile()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    handles = []
    for e, organ, R, pos, names, has_render, n in built:
        instruments = []
        for nm in names:
            ie = instrument_entries[nm]
            gids = [int(g.id) for g in instrument_geoms[nm]]
            jaws = None
            if ie.jaws is not None:
                jaws = tuple(int(spec.body(b).id) for b in ie.jaws)
            instruments.append(Instrument(name=nm, geoms=np.asarray(gids, np.int64), jaws=jaws,
                                          root=int(spec.body(ie.body).id)))
        coupling = OrganCoupling(organ, model, instruments, pos=pos, rot=R)
        flex = FlexSurface(model, f"mjbem_{e.name}_surface")
        if flex.n != n:
            raise RuntimeError(f"flex of {e.name} has {flex.n} vertices, expected {n}")
        mesh_id = geom_id = -1
        if has_render:
            mesh_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MESH, f"mjbem_{e.name}_render")
            geom_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"mjbem_{e.name}_render")
            if int(model.mesh_vertnum[mesh_id]) != len(organ.surfaces.fine.vertices):
                raise RuntimeError("the compiler changed the render mesh's vertices")
        total = model.sensor_adr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR, f"{e.name}_force")]
        per = {nm: int(model.sensor_adr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SENSOR,
                                                          f"{e.name}_{nm}_force")]) for nm in names}
        handles.append(_OrganHandle(e, organ, coupling, flex, mesh_id, geom_id, (int(total), per),
                                    None))
    plugin = ScenePlugin(model, data, handles)
    return model, data, plugin


def _subtree_geoms(root):
    """Collidable primitive geoms in a spec body's subtree."""
    out = []
    stack = [root]
    while stack:
        b = stack.pop()
        for g in b.geoms:
            if int(g.type) in SUPPORTED_GEOMS and (int(g.contype) or int(g.conaffinity)):
                out.append(g)
        stack.extend(b.bodies)
    return out
