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
its collision surface where another body can reach it (a flex, :mod:`mjbem.plugin.collision`),
its render mesh (a mesh geom on a static body ``mjbem_NAME``), and 3-D user sensors
``NAME_force`` (force the organ exerts on all its instruments) and ``NAME_INSTRUMENT_force`` (on
each), in newtons, world frame.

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
    Material overrides (SI; see :class:`mjbem.organ.material.Material`); default: the model's preset.
``contact``
    ``patch`` (default: the physical contact, the unmasked operator plus each instrument's own
    contact patch, :mod:`mjbem.plugin.patch`) or ``mask`` (the paper's pressure mask sets the
    loaded area, whatever the tool: for reproducing the paper's figures).
``mask_scale``
    The pressure mask's scale; giving it chooses ``contact=mask`` (default with
    ``contact=mask``: :data:`mjbem.constants.DEFAULT_MASK_SCALE`, 0.02; ``contact=patch``
    takes none).
``coarse_vertices``, ``particle_density``
    Resolution of the physics mesh and particles (default: the model's stored mesh, 1).
``rgba``
    Colour of the render mesh.
``collision_surface``
    ``auto`` (default: the organ gets its flex collision surface only when a geom of a moving
    body other than the instruments collides with organs,
    :func:`mjbem.plugin.collision.geoms_reaching`; the flex costs MuJoCo's step 36-64 us),
    ``on`` or ``off``.

Instrument keys: ``body`` (its root body: every collidable sphere, capsule, ellipsoid, cylinder
or box geom in its subtree touches organs) and, for a grasper, ``jaws`` (its two jaw bodies).

Stepping
--------
``model, data, plugin = mjbem.load_scene(path)``; then ``plugin.step()`` advances MuJoCo and
the organs by one timestep (``mj_step1``, the organ coupling, ``mj_step2``). Users who step
MuJoCo themselves call ``plugin.step()`` instead of ``mj_step``; the organ update needs the
pose between the two halves of the step (to hand instruments with dofs their forces).

Before each step the instruments' inputs are checked: a NaN or infinite ``data.mocap_pos``,
``data.mocap_quat`` or ``data.ctrl`` of an instrument is a ValueError naming it (MuJoCo would
carry it into the contact as no contact at all). An instrument asking an organ for more than the
contact's small-deformation range (:data:`mjbem.plugin.detection.MAX_INDENTATION`) feels the
capped indentation's force, is reported by :meth:`ScenePlugin.overdriven`, and warns once per
episode of it (:class:`mjbem.plugin.coupling.OverdriveWarning`).

``mj_step2`` integrates with Euler whatever the model's integrator is, except the implicit
ones; for an RK4 model (``mjINT_RK4``) the step is ``mj_step1`` (the pose and velocities), the
organ coupling on that state (its ``xfrc_applied``), then a full ``mj_step``: MuJoCo's RK4
integrates the whole step with the coupling's applied wrenches held constant over its four
stages (a zero-order hold, as for any user ``xfrc_applied``; the coupling's wrench is already
linearly implicit over the step, so holding it does not lose its stability). The pose and
velocity stages run twice per step for RK4 models.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import time
import warnings
import weakref
from pathlib import Path

import numpy as np

from mjbem.compiling import precompile
from mjbem.constants import DEFAULT_MASK_SCALE
from mjbem.plugin.collision import INSTRUMENT_BIT, ORGAN_BIT, FlexSurface, geoms_reaching
from mjbem.plugin.render import DisplacementColours, add_colour_map, vertex_normals
from mjbem.plugin.coupling import OrganCoupling
from mjbem.plugin.geometry import check_contact_geom
from mjbem.plugin.instruments import Instrument, InstrumentInputs

__all__ = ["load_scene", "spec_from_file", "spec_from_string", "ScenePlugin", "OrganEntry", "InstrumentEntry",
           "parse_scene", "ORGAN_PREFIX", "INSTRUMENT_PREFIX"]

ORGAN_PREFIX = "mjbem:organ:"
INSTRUMENT_PREFIX = "mjbem:instrument:"
_MATERIAL_KEYS = ("young_modulus", "poisson_ratio", "density", "stiffness", "damping")
_DEFAULT_RGBA = (0.55, 0.18, 0.14, 1.0)
#: Values of the organ key ``collision_surface`` (module docstring).
COLLISION_SURFACES = ("auto", "on", "off")


@dataclasses.dataclass
class OrganEntry:
    """One ``mjbem:organ:`` declaration, parsed."""

    name: str
    model: str | None = None
    pos: tuple = (0.0, 0.0, 0.0)
    quat: tuple = (1.0, 0.0, 0.0, 0.0)
    instruments: tuple | None = None
    material: dict = dataclasses.field(default_factory=dict)
    mask_scale: float | None = None          # None: no mask (contact=patch)
    contact: str | None = None               # None: patch, or mask when mask_scale is given
    coarse_vertices: int | None = None
    particle_density: float = 1.0
    rgba: tuple = _DEFAULT_RGBA
    collision_surface: str = "auto"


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
    known = {"model", "pos", "quat", "euler", "instruments", "mask_scale", "contact", "coarse_vertices",
             "particle_density", "rgba", "collision_surface", *_MATERIAL_KEYS}
    for text in spec.texts:
        # an entry that came in through <attach prefix="P"> is named P + "mjbem:...": its body
        # names carry the same prefix
        cut = text.name.find(INSTRUMENT_PREFIX)
        prefix = text.name[:cut] if cut > 0 else ""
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
            if "contact" in kv:
                if kv["contact"] not in ("mask", "patch"):
                    raise ValueError(f"{text.name}: contact must be mask or patch, got {kv['contact']!r}")
                if kv["contact"] == "patch" and "mask_scale" in kv:
                    raise ValueError(f"{text.name}: contact=patch replaces the pressure mask; "
                                     "drop mask_scale")
                entry.contact = kv["contact"]
            if entry.mask_scale is not None:
                entry.contact = "mask"
            elif entry.contact == "mask":
                entry.mask_scale = DEFAULT_MASK_SCALE
            if "coarse_vertices" in kv:
                entry.coarse_vertices = int(kv["coarse_vertices"])
            if "particle_density" in kv:
                entry.particle_density = _floats(text.name, "particle_density", kv["particle_density"], 1)[0]
            if "rgba" in kv:
                entry.rgba = _floats(text.name, "rgba", kv["rgba"], 4)
            if "collision_surface" in kv:
                if kv["collision_surface"] not in COLLISION_SURFACES:
                    raise ValueError(f"{text.name}: collision_surface must be auto, on or off, "
                                     f"got {kv['collision_surface']!r}")
                entry.collision_surface = kv["collision_surface"]
            organs.append(entry)
        elif cut >= 0:
            name = text.name[cut + len(INSTRUMENT_PREFIX):]
            kv = _pairs(text.name, text.data)
            unknown = set(kv) - {"body", "jaws"}
            if unknown or "body" not in kv:
                raise ValueError(f"{text.name}: needs body=..., optionally jaws=A B; got {sorted(kv)}")
            jaws = tuple(prefix + j for j in kv["jaws"].split()) if "jaws" in kv else None
            if jaws is not None and len(jaws) != 2:
                raise ValueError(f"{text.name}: jaws must name two bodies, got {kv['jaws']!r}")
            instruments[name] = InstrumentEntry(name=name, body=prefix + kv["body"], jaws=jaws)
    return organs, instruments


# --------------------------------------------------------------------------------------------
# building organs
# --------------------------------------------------------------------------------------------


def _material(entry: OrganEntry, model_material: dict | None):
    from mjbem.organ.material import Material

    preset = (model_material or {}).get("preset", "porcine_liver")
    base = getattr(Material, preset, Material.porcine_liver)()
    values = {k: float(model_material[k]) for k in ("young_modulus", "poisson_ratio", "density")
              if model_material and k in model_material}
    values.update(entry.material)
    return base.replace(**values) if values else base


def _build_organ(entry: OrganEntry, base_dir: Path):
    """An :class:`mjbem.organ.organ.Organ` for a declaration (model folder -> surfaces, compliance)."""
    from mjbem.organ import loader as models
    from mjbem.organ.organ import Organ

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

    def __init__(self, entry, organ, coupling, flex, mesh_id, geom_id, sensors):
        self.entry = entry
        self.name = entry.name
        self.organ = organ
        self.coupling = coupling
        self.flex = flex
        self.mesh_id = mesh_id
        self.geom_id = geom_id
        self.sensors = sensors            # (total adr, {instrument: adr})
        self.render_version = {}          # version in the model's mesh (key None)
        self.uploaded = weakref.WeakKeyDictionary()   # GL context -> version uploaded to it
        self.uploaded_by_id = {}
        self.render_transform = None      # organ frame -> render geom frame (M, t)
        self.colours = None               # DisplacementColours of the render mesh
        self.normal_matrix = None         # render faces -> vertices incidence, built once
        self.version = 0                  # bumped when the particles move
        self.synced_revision = None       # organ revision behind the flex
        self.world_buffer = np.zeros((flex.n, 3)) if flex is not None else None
        self.flex_view = None
        self.sensors_loaded = True        # whether the last sensor values written were nonzero
        self.sensor_slots = [sensors[1].get(ins.name, -1) for ins in coupling.instruments]
        self.timings = {"collision surface update": 0.0, "sensors": 0.0}


class ScenePlugin:
    """Organs inside a MuJoCo model: :meth:`step` advances MuJoCo and the organs together.

    Created by :func:`load_scene`.

    Attributes
    ----------
    model : mujoco.MjModel
    data : mujoco.MjData
    organs : dict of str -> _OrganHandle
        Per organ: ``.organ`` (:class:`mjbem.organ.organ.Organ`), ``.coupling``
        (:class:`mjbem.plugin.coupling.OrganCoupling`), ``.flex``
        (:class:`mjbem.plugin.collision.FlexSurface`, or None where nothing else can touch it).
    timings : dict
        Seconds spent in the last :meth:`step`: ``mujoco`` (mj_step1 + mj_step2; for RK4 models
        mj_step1 + mj_step), ``organs``
        (everything else). Per organ, ``organs[name].timings`` holds the ``collision surface
        update`` and ``sensors`` parts, and ``organs[name].coupling.timings`` the rest.
    """

    def __init__(self, model, data, handles):
        self.model = model
        self.data = data
        self.organs = {h.name: h for h in handles}
        self.timings = {"mujoco": 0.0, "organs": 0.0}
        seen = {}
        for h in handles:
            for ins in h.coupling.instruments:
                seen.setdefault(ins.name, ins)
        self._inputs = InstrumentInputs(model, list(seen.values()))
        for h in handles:
            self._sync_surface(h, force=True)

    # -- stepping --------------------------------------------------------------------------------

    def step(self, nstep: int = 1) -> None:
        """Advance MuJoCo and every organ by ``nstep`` timesteps."""
        import mujoco

        m, d = self.model, self.data
        dt = float(m.opt.timestep)
        for _ in range(int(nstep)):
            t0 = time.perf_counter()
            self._inputs.check(d)          # a NaN pose or command is an error, not no contact
            mujoco.mj_step1(m, d)
            t1 = time.perf_counter()
            for h in self.organs.values():
                h.coupling.step(m, d, dt)
            t2 = time.perf_counter()
            if m.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4:
                mujoco.mj_step(m, d)       # mj_step2 would integrate RK4 models with Euler
            else:
                mujoco.mj_step2(m, d)
            t3 = time.perf_counter()
            for h in self.organs.values():
                self._after_step(h)
            t4 = time.perf_counter()
            self.timings = {"mujoco": (t1 - t0) + (t3 - t2), "organs": (t2 - t1) + (t4 - t3)}

    def _after_step(self, h) -> None:
        m, d = self.model, self.data
        clock = time.perf_counter
        t0 = clock()
        # MuJoCo contacts of other bodies with the collision surface load the organ next step.
        if h.flex is not None and (d.ncon or h.coupling.external_forces is not None):
            idx, forces = h.flex.contact_loads(m, d)
            h.coupling.set_external_forces(idx, forces)
        self._sync_surface(h)
        t1 = clock()
        self._write_sensors(h)
        t2 = clock()
        h.timings = {"collision surface update": t1 - t0, "sensors": t2 - t1}

    def _sync_surface(self, h, force=False) -> None:
        """Rewrite the flex when the particles moved (the organ's :attr:`~Organ.revision`)."""
        revision = h.organ.revision
        if not force and revision == h.synced_revision:
            return
        h.synced_revision = revision
        h.version += 1
        if h.flex is None:
            return
        if h.flex_view is None:        # the flex's vertices in the model (a view, kept)
            h.flex_view = h.flex.vertices(self.model)
        n = h.flex.n
        c = h.coupling
        np.matmul(h.organ.particle_positions[:n], c.rot.T, out=h.world_buffer)
        np.add(h.world_buffer, c.pos, out=h.flex_view)

    def _write_sensors(self, h, force=False) -> None:
        total_adr, per = h.sensors
        forces = h.coupling.instrument_forces
        loaded = bool(forces.any())
        if not (force or loaded or h.sensors_loaded):
            return                  # zero now and zero as last written: nothing to write
        h.sensors_loaded = loaded
        sd = self.data.sensordata
        if total_adr >= 0:
            sd[total_adr : total_adr + 3] = forces.sum(axis=0)
        for k, adr in enumerate(h.sensor_slots):
            if adr >= 0:
                sd[adr : adr + 3] = forces[k]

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
            self._write_sensors(h, force=True)

    # -- queries ---------------------------------------------------------------------------------

    def force(self, organ: str, instrument: str | None = None) -> np.ndarray:
        """Force (N, world) the organ exerts on an instrument (or on all of them), last step."""
        h = self.organs[organ]
        f = h.coupling.instrument_forces
        if instrument is None:
            return f.sum(axis=0).copy()
        names = [ins.name for ins in h.coupling.instruments]
        return f[names.index(instrument)].copy()

    def overdriven(self, organ: str, instrument: str | None = None) -> bool:
        """Whether an instrument (or any) asked the organ for more than the contact's
        small-deformation range at the last step (:attr:`OrganCoupling.overdriven`; its force
        is then that of the capped indentation, :data:`mjbem.plugin.detection.MAX_INDENTATION`)."""
        c = self.organs[organ].coupling
        if instrument is None:
            return bool(c.overdriven.any())
        names = [ins.name for ins in c.instruments]
        return bool(c.overdriven[names.index(instrument)])

    def surface(self, organ: str) -> np.ndarray:
        """(p, 3) current particle positions of an organ (m, world)."""
        h = self.organs[organ]
        return h.coupling.to_world(h.organ.particle_positions)

    # -- rendering -------------------------------------------------------------------------------

    def update_render_mesh(self, renderer=None, context=None) -> bool:
        """Write the deformed render meshes into the model (and upload them to ``renderer``'s GL
        context, or ``context``) when an organ moved since the last update.

        Call before ``renderer.update_scene``. Costs nothing for organs that did not move; the
        render mesh is never touched by :meth:`step`. Several renderers (GL contexts) may share
        the model: the model's mesh is rewritten once per change, and each context gets the
        upload it has not had yet (call once per renderer, or pass each ``context``).

        Returns
        -------
        bool
            Whether any mesh was rewritten or uploaded.
        """
        import mujoco

        ctx = context if context is not None else getattr(renderer, "_mjr_context", None)
        changed = False
        for h in self.organs.values():
            if h.mesh_id < 0:
                continue
            if h.render_version.get(None) != h.version:
                self._write_render_mesh(h)
                h.render_version[None] = h.version
                changed = True
            if ctx is not None:
                uploaded = h.uploaded
                try:
                    seen = uploaded.get(ctx)
                except TypeError:                     # a context without weak references
                    uploaded, ctx_key = h.uploaded_by_id, id(ctx)
                    seen = uploaded.get(ctx_key)
                else:
                    ctx_key = ctx
                if seen != h.version:
                    mujoco.mjr_uploadMesh(self.model, ctx, h.mesh_id)
                    uploaded[ctx_key] = h.version
                    changed = True
        return changed

    def _write_render_mesh(self, h) -> None:
        """The organ's deformed render vertices and their normals, into the model's mesh."""
        self._commit_render_mesh(h, *self._render_mesh(h))

    def colour_by_displacement(self, organ: str, scale: float | None = 0.005) -> None:
        """Colour an organ's render mesh by the magnitude of its displacement, from the colour
        map's bottom at rest to its top at ``scale`` (m) and beyond
        (:func:`mjbem.plugin.render.colour_table` draws the matching colour bar); ``None``:
        the organ's own colour again. Takes effect at the next :meth:`update_render_mesh`."""
        h = self.organs[organ]
        if h.colours is None:
            raise ValueError(f"organ {organ!r} has no render mesh to colour")
        h.colours.set_scale(self.model, scale)
        h.render_version.clear()              # rewrite the mesh and upload it again
        h.uploaded.clear()
        h.uploaded_by_id.clear()

    def _render_mesh(self, h, particle_positions=None, shapes=None):
        """Render vertices and normals (or None) of organ ``h`` for particle positions and the
        tools pressing it (:class:`~mjbem.plugin.detection.ToolShapes`; default: now), in the
        mesh geom's frame (the compiler may have re-centred the mesh)."""
        if h.render_transform is None:
            # organ frame -> geom frame: world = x rot^T + pos; local = (world - gpos) Rg
            Rg = self.data.geom_xmat[h.geom_id].reshape(3, 3)
            c = h.coupling
            h.render_transform = (c.rot.T @ Rg, (c.pos - self.data.geom_xpos[h.geom_id]) @ Rg)
        M, t = h.render_transform
        # the tissue under the tools takes their shape
        shapes = h.coupling.detector.tool_shapes() if shapes is None else shapes
        local = shapes.push_out(h.organ.render_vertices(particle_positions)) @ M + t
        return local, vertex_normals(self.model, h.mesh_id, local, h)

    def _commit_render_mesh(self, h, local, normals) -> None:
        m = self.model
        adr = int(m.mesh_vertadr[h.mesh_id])
        m.mesh_vert[adr : adr + len(local)] = local
        if normals is not None:
            nadr = int(m.mesh_normaladr[h.mesh_id])
            m.mesh_normal[nadr : nadr + len(normals)] = normals
        if h.colours is not None:
            h.colours.write(local)

    def render_snapshot(self, versions: dict):
        """The render meshes of the organs that moved since ``versions`` (organ name -> the
        version last handed out; updated here), for a renderer on another thread.

        Takes a copy of their particle positions now (cheap, on the stepping thread) and
        returns a ``job``: called on the rendering thread, it computes the deformed render
        vertices and normals from that copy and returns a ``commit`` that writes them into the
        model (call it under the lock the renderer reads the model with) and returns the mesh
        ids to upload. None when no organ moved.
        """
        items = []
        for h in self.organs.values():
            if h.mesh_id < 0 or versions.get(h.name) == h.version:
                continue
            items.append((h, np.array(h.organ.particle_positions, dtype=float),
                          h.coupling.detector.tool_shapes()))
            versions[h.name] = h.version
        if not items:
            return None

        def job():
            meshes = [(h, *self._render_mesh(h, x, shapes)) for h, x, shapes in items]

            def commit():
                for h, local, normals in meshes:
                    self._commit_render_mesh(h, local, normals)
                return [h.mesh_id for h, _, _ in meshes]
            return commit
        return job


# --------------------------------------------------------------------------------------------
# load_scene
# --------------------------------------------------------------------------------------------

#: MuJoCo warns on every ``<attach prefix="">`` (at parse and again at compile) that the model
#: may not save to XML correctly. The scenes attach their instruments with an empty prefix on
#: purpose (the instruments keep their own names: ``probe``, ``grasper_open``), and a loaded
#: scene is never saved from that spec; so scene loads drop exactly this message.
_EMPTY_PREFIX_WARNING = "Attaching a spec with an empty prefix"


@contextlib.contextmanager
def _no_empty_prefix_warning():
    """MuJoCo's empty-prefix attach warning left out (its C warning handler and the Python
    ``UserWarning`` of the compiler); every other warning passes as before."""
    import mujoco

    previous = mujoco.get_mju_user_warning()

    def handler(message):
        if _EMPTY_PREFIX_WARNING in message:
            return
        if previous is not None:
            previous(message)
        else:                                   # MuJoCo's default handler prints it
            print(f"WARNING: {message}\n", flush=True)

    mujoco.set_mju_user_warning(handler)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=_EMPTY_PREFIX_WARNING)
            yield
    finally:
        mujoco.set_mju_user_warning(previous)


def spec_from_file(path):
    """``mujoco.MjSpec.from_file`` for a scene: without the empty-prefix attach warning."""
    import mujoco

    with _no_empty_prefix_warning():
        return mujoco.MjSpec.from_file(str(path))


def spec_from_string(xml: str):
    """``mujoco.MjSpec.from_string`` for a scene: without the empty-prefix attach warning."""
    import mujoco

    with _no_empty_prefix_warning():
        return mujoco.MjSpec.from_string(xml)


def quiet_compile(spec):
    """``spec.compile()`` without the empty-prefix attach warning."""
    with _no_empty_prefix_warning():
        return spec.compile()


def load_scene(path, *, organs: dict | None = None):
    """Load an MJCF scene with its organs.

    Parameters
    ----------
    path : str or path or mujoco.MjSpec
        The scene file (or a spec already loaded; relative ``model=`` paths are then taken from
        its ``modelfiledir``).
    organs : dict of str -> Organ, optional
        Ready :class:`mjbem.organ.organ.Organ` objects for declared organs (by name), in the organ's
        own frame; they replace the declaration's ``model`` (material keys are then ignored).

    Returns
    -------
    model : mujoco.MjModel
    data : mujoco.MjData
    plugin : ScenePlugin
    """
    import mujoco

    if isinstance(path, mujoco.MjSpec):          # relative model= paths: from its file's folder
        spec, base_dir = path, Path(path.modelfiledir or ".").resolve()
    else:
        path = Path(path)
        spec = spec_from_file(path)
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
        geoms = _subtree_geoms(root, name)
        instrument_geoms[name] = geoms
        for g in geoms:
            g.contype = (int(g.contype) & ~ORGAN_BIT) | INSTRUMENT_BIT
        if ins.jaws is not None:
            for jb in ins.jaws:
                if spec.body(jb) is None:
                    raise ValueError(f"instrument {name!r}: no jaw body {jb!r} in the scene")

    # on a fresh install the step kernels compile in background processes while the organs
    # are built (their BEM precompute); they then load from numba's cache at the first step
    ahead = precompile() if entries else None
    # the organs' collision surfaces, for what else can reach them (instruments cannot)
    touching = tuple(geoms_reaching(spec))
    built = []
    for e in entries:
        organ = given.get(e.name) or _build_organ(e, base_dir)
        R = _rotation(e.quat)
        pos = np.asarray(e.pos, dtype=float)
        coarse = organ.surfaces.coarse
        n = len(coarse.vertices)
        surfaced = _wants_surface(e, touching)
        if surfaced:
            FlexSurface.add_to_spec(spec, f"mjbem_{e.name}_surface",
                                    np.asarray(coarse.vertices) @ R.T + pos,
                                    np.asarray(coarse.faces), rgba=e.rgba)
        has_render = organ.has_render_mesh
        fine = organ.surfaces.fine if has_render else None
        body = spec.worldbody.add_body()
        body.name = f"mjbem_{e.name}"
        body.pos = list(pos)
        body.quat = list(e.quat)
        if has_render:
            mesh = spec.add_mesh()
            mesh.name = f"mjbem_{e.name}_render"
            mesh.uservert = np.asarray(fine.vertices, dtype=float).ravel().tolist()
            mesh.userface = np.asarray(fine.faces, dtype=np.int64).ravel().tolist()
            mesh.usertexcoord = np.tile([0.0, 0.5], len(fine.vertices)).tolist()  # colouring
            add_colour_map(spec)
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
        built.append((e, organ, R, pos, names, has_render, n, surfaced))

    if ahead is not None:
        ahead.wait()
    model = quiet_compile(spec)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    handles = []
    for e, organ, R, pos, names, has_render, n, surfaced in built:
        instruments = []
        for nm in names:
            ie = instrument_entries[nm]
            gids = [int(g.id) for g in instrument_geoms[nm]]
            jaws = None
            if ie.jaws is not None:
                jaws = tuple(int(spec.body(b).id) for b in ie.jaws)
            instruments.append(Instrument(name=nm, geoms=np.asarray(gids, np.int64), jaws=jaws,
                                          root=int(spec.body(ie.body).id)))
        coupling = OrganCoupling(organ, model, instruments, pos=pos, rot=R, contact=e.contact)
        flex = None
        if surfaced:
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
        handles.append(_OrganHandle(e, organ, coupling, flex, mesh_id, geom_id, (int(total), per)))
        if has_render:
            adr = int(model.mesh_vertadr[mesh_id])
            handles[-1].colours = DisplacementColours(
                model, mesh_id, geom_id, model.mesh_vert[adr : adr + int(model.mesh_vertnum[mesh_id])])
    plugin = ScenePlugin(model, data, handles)
    return model, data, plugin


def _wants_surface(entry, touching) -> bool:
    """Whether the organ gets its flex collision surface: ``collision_surface=auto`` (the
    default) when another body's geom can reach it (``touching``), ``on`` / ``off`` always /
    never."""
    if entry.collision_surface == "auto":
        return bool(touching)
    return entry.collision_surface == "on"


def _subtree_geoms(root, instrument):
    """Collidable geoms in a spec body's subtree: the instrument's contact geoms. A collidable
    geom the organ contact cannot handle (a mesh, a plane) is a ValueError naming it."""
    out = []
    stack = [root]
    while stack:
        b = stack.pop()
        for g in b.geoms:
            if int(g.contype) or int(g.conaffinity):
                check_contact_geom(g.name or f"unnamed geom of body {b.name!r}", int(g.type),
                                   instrument)
                out.append(g)
        stack.extend(b.bodies)
    return out
