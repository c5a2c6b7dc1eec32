"""Small organs, instrument scenes and the BEM reference force: the validation fixtures the
plugin's tests and its hard-case matrix (:mod:`mjbem.reference.hardcases`) share.

- organs: the 10 cm organ-like body (:func:`organ_like_organ`, 492 coarse vertices at
  ``frequency=7``) held at one end or on its bottom, and a thin flap (:func:`plate_organ`, 600
  vertices) a grasper can close on. Both use one particle per coarse vertex, a once-subdivided
  render mesh (:func:`particle_surfaces`) and the real BEM compliance (cached on disk after the
  first build);
- scenes: MJCF templates (:func:`body_scene`: one organ and one body, with or without a joint,
  an actuator, an instrument declaration) for a mocap probe, a probe on a slide with a position
  servo, a free probe, and a two-jaw grasper, loaded around an organ with
  :func:`mjbem.load_scene`;
- the reference: :func:`reference_force`, the force the BEM operator predicts for an
  instrument's pose, from the dense masked compliance and an exact non-negative least-squares
  solve of the contact complementarity problem, independent of the plugin's active set.
"""

from __future__ import annotations

import functools
from types import SimpleNamespace

import mujoco
import numpy as np
import trimesh

from mjbem.surfaces.interp import kernel_map
from mjbem.organ.material import Material
from mjbem.models import MODELS_DIR
from mjbem.organ.organ import Organ
from mjbem.plugin.scene import load_scene, spec_from_string
from mjbem.surfaces.shapes import organ_like

__all__ = [
    "organ_like_organ",
    "plate_organ",
    "top_point",
    "particle_surfaces",
    "PROBE_RADIUS",
    "body_scene",
    "SLIDE_JOINT",
    "MOCAP_PROBE",
    "SLIDE_PROBE",
    "FREE_PROBE",
    "GRASPER_SCENE",
    "GRASPER_FILE",
    "probe_scene",
    "grasper_scene",
    "warnings",
    "dense_masked_compliance",
    "reference_force",
]

# --------------------------------------------------------------------------------------------
# organs
# --------------------------------------------------------------------------------------------


def particle_surfaces(v, f, fixed, centroids: bool = False):
    """Duck-typed ``OrganSurfaces`` of the mesh ``(v, f)``: the coarse mesh, one particle per
    coarse vertex (and, with ``centroids``, one more at each face centroid), a once-subdivided
    render mesh mapped from the particles, ``fixed`` the held vertices."""
    coarse = trimesh.Trimesh(v, f, process=False)
    n = len(v)
    incident = np.empty(n, dtype=np.int64)
    for j in range(3):
        incident[f[:, j]] = np.arange(len(f))
    face = incident
    bary = (f[incident] == np.arange(n)[:, None]).astype(float)
    positions = np.asarray(v, float).copy()
    if centroids:
        face = np.r_[incident, np.arange(len(f))]
        bary = np.r_[bary, np.full((len(f), 3), 1.0 / 3.0)]
        positions = np.einsum("pk,pkj->pj", bary, np.asarray(v, float)[f[face]])
    fine = coarse.subdivide()
    particles = SimpleNamespace(positions=positions, face=face, barycentric=bary)
    return SimpleNamespace(coarse=coarse, fine=fine, particles=particles,
                           render_map=kernel_map(positions, fine.vertices), fixed=fixed)


def organ_like_organ(young_modulus=100e3, frequency=7, held="end", **material):
    """The 10 cm organ-like body (``shapes.organ_like``), held on the quarter of it at -x
    (``held="end"``: a cantilever) or on its bottom (``held="bottom"``: lying on a support).

    Parameters
    ----------
    young_modulus : float
        Pa.
    frequency : int
        Icosphere frequency of ``shapes.organ_like`` (7: 492 coarse vertices).
    held : {"end", "bottom"}
    **material
        Other :class:`mjbem.organ.material.Material` fields over ``Material.porcine_liver()``
        (``poisson_ratio``, ``damping``, ...).
    """
    if held not in ("end", "bottom"):
        raise ValueError(f"held must be 'end' or 'bottom', got {held!r}")
    v, f = organ_like(frequency)
    if held == "end":
        fixed = v[:, 0] < v[:, 0].min() + 0.25 * np.ptp(v[:, 0])
    else:
        fixed = v[:, 2] < v[:, 2].min() + 0.3 * np.ptp(v[:, 2])
    s = particle_surfaces(v, f, fixed)
    mat = Material.porcine_liver().replace(young_modulus=young_modulus, **material)
    return Organ(s, mat, fixed=fixed)


@functools.lru_cache(maxsize=2)
def _plate_mesh(size, n_vertices):
    from mjbem.surfaces.remesh import remesh

    box = trimesh.creation.box(extents=size)
    v, f = np.asarray(box.vertices), np.asarray(box.faces)
    for _ in range(5):
        v, f = trimesh.remesh.subdivide(v, f)
    return remesh(v, f, n_vertices)


def plate_organ(young_modulus=100e3, size=(0.10, 0.06, 0.012), n_vertices=600, mask_scale=None,
                **material):
    """A flap (10 x 6 x 1.2 cm, remeshed to 600 vertices) held at its -x fifth: tissue a
    grasper can close on. No pressure mask by default: the mask spreads a load over the
    topological neighbourhood, which on a plate this thin wraps around the edge onto the other
    face and turns a squeeze between the jaws into forces that cancel.

    ``**material``: other :class:`mjbem.organ.material.Material` fields (``poisson_ratio``, ...)."""
    v, f = _plate_mesh(tuple(size), int(n_vertices))
    fixed = v[:, 0] < -0.5 * size[0] + 0.2 * size[0]
    s = particle_surfaces(v, f, fixed)
    mat = Material.porcine_liver().replace(young_modulus=young_modulus, **material)
    return Organ(s, mat, fixed=fixed, mask_scale=mask_scale)


def top_point(organ, x=0.02):
    """A free coarse vertex on the organ's top near ``x`` (index, position)."""
    v = np.asarray(organ.surfaces.coarse.vertices)
    free = np.flatnonzero(~organ.fixed)
    score = v[free, 2] - 10 * np.abs(v[free, 0] - x) - 10 * np.abs(v[free, 1])
    i = int(free[np.argmax(score)])
    return i, v[i]


# --------------------------------------------------------------------------------------------
# scenes
# --------------------------------------------------------------------------------------------

PROBE_RADIUS = 0.0025

def body_scene(body: str, elements, *, mocap: bool = False,
               option: str = ' integrator="implicitfast"', world=(), actuators=(),
               instrument: bool = True) -> str:
    """An MJCF template: the organ ``organ`` at the origin and one body ``body`` at
    ``{x} {y} {z}``, timestep ``{dt}`` (``str.format`` fields, with those the elements use).

    Parameters
    ----------
    body : str
        The body's name (and the instrument's, with ``instrument``).
    elements : sequence of str
        The body's children, one MJCF element each (joint, geoms).
    mocap : bool
        A mocap body (no dofs, posed through ``data.mocap_pos``).
    option : str
        Attributes of ``<option>`` after ``timestep`` (leading space; "" for MuJoCo's defaults).
    world : sequence of str
        Elements of ``<worldbody>`` before the body (lights, a support).
    actuators : sequence of str
        Elements of ``<actuator>`` (none: no such block).
    instrument : bool
        Declare the body an instrument of the organ (``mjbem:instrument:<body>``); otherwise
        it is a free-standing body that meets the organ through MuJoCo's own contacts.
    """
    lines = ["", "<mujoco>", '  <option timestep="{dt}"' + option + "/>", "  <worldbody>"]
    lines += ["    " + e for e in world]
    lines.append(f'    <body name="{body}"' + (' mocap="true"' if mocap else "") + ' pos="{x} {y} {z}">')
    lines += ["      " + e for e in elements]
    lines += ["    </body>", "  </worldbody>"]
    if actuators:
        lines += ["  <actuator>"] + ["    " + e for e in actuators] + ["  </actuator>"]
    lines += ["  <custom>", '    <text name="mjbem:organ:organ" data="pos=0 0 0"/>']
    if instrument:
        lines.append(f'    <text name="mjbem:instrument:{body}" data="body={body}"/>')
    lines += ["  </custom>", "</mujoco>"]
    return "\n".join(lines)


def _probe_geoms(massive: bool):
    """The probe's 2.5 mm (``{r}``) sphere tip and capsule shaft (tip 15 g, shaft 50 g when
    ``massive``)."""
    tip, shaft = (' mass="0.015"', ' mass="0.05"') if massive else ("", "")
    return ['<geom name="tip" type="sphere" size="{r}"' + tip + "/>",
            '<geom name="shaft" type="capsule" size="{r} 0.05" pos="0 0 0.05"' + shaft + "/>"]


SLIDE_JOINT = '<joint name="slide" type="slide" axis="0 0 1"/>'

#: A mocap probe (position-controlled, no dofs) under MuJoCo's default integrator.
MOCAP_PROBE = body_scene("probe", _probe_geoms(False), mocap=True, option="",
                         world=['<light pos="0 0 1"/>'])
#: A 65 g probe on a vertical slide with a position servo (``{kp}``, ``{kv}``).
SLIDE_PROBE = body_scene("probe", [SLIDE_JOINT, *_probe_geoms(True)], actuators=[
    '<position name="press" joint="slide" kp="{kp}" kv="{kv}" ctrlrange="-0.2 0.2"/>'])
#: A free 65 g probe.
FREE_PROBE = body_scene("probe", ["<freejoint/>", *_probe_geoms(True)])

#: The two-jaw grasper of ``models/instruments``, shaft along +x, jaws pointing -x, moving
#: jaw above (the mount frame turns the grasper's +z shaft onto +x).
GRASPER_FILE = MODELS_DIR / "instruments" / "grasper.xml"
GRASPER_SCENE = """
<mujoco>
  <option timestep="{dt}" integrator="implicitfast"/>
  <asset><model name="grasper" file="{file}"/></asset>
  <worldbody>
    <frame name="mount" quat="0 0.70710678 0 0.70710678">
      <attach model="grasper" body="grasper" prefix=""/>
    </frame>
  </worldbody>
  <custom>
    <text name="mjbem:organ:organ" data="pos=0 0 0"/>
  </custom>
</mujoco>"""


def _with_integrator(spec, integrator):
    if integrator is not None:
        names = {k.lower().removeprefix("mjint_"): v for k, v in mujoco.mjtIntegrator.__members__.items()}
        key = str(integrator).lower()
        if key not in names:
            raise ValueError(f"integrator must be one of {sorted(names)}, got {integrator!r}")
        spec.option.integrator = names[key]
    return spec


def probe_scene(organ, template, dt, at, height=0.005, integrator=None, **kw):
    """A scene with ``organ`` and a probe whose tip hovers ``height`` above point ``at``.

    ``integrator``: a MuJoCo integrator name ("euler", "implicitfast", "rk4", ...) replacing
    the template's; ``None`` keeps it. Returns ``(model, data, plugin)``."""
    x, y, z = at
    xml = template.format(dt=dt, x=x, y=y, z=z + PROBE_RADIUS + height, r=PROBE_RADIUS, **kw)
    spec = _with_integrator(spec_from_string(xml), integrator)
    return load_scene(spec, organs={"organ": organ})


def grasper_scene(organ, dt, integrator=None):
    """The grasper of ``models/instruments`` beside ``organ`` (see :data:`GRASPER_SCENE`)."""
    spec = spec_from_string(GRASPER_SCENE.format(dt=dt, file=GRASPER_FILE))
    return load_scene(_with_integrator(spec, integrator), organs={"organ": organ})


def warnings(data) -> dict:
    """MuJoCo warnings raised so far, by name."""
    return {mujoco.mjtWarning(i).name: int(w.number) for i, w in enumerate(data.warning) if w.number}


# --------------------------------------------------------------------------------------------
# the BEM reference
# --------------------------------------------------------------------------------------------


def dense_masked_compliance(organ):
    """``Xi M`` (3n x 3n, m/N): coarse-vertex displacement per nodal force through the pressure
    mask, forces on held vertices going into the support."""
    return organ.compliance.matrix() @ _mask_operator(organ).toarray()


def _mask_operator(organ):
    """``M`` (3n x 3n, sparse): nodal forces -> masked nodal forces, held columns zeroed."""
    import scipy.sparse as sp

    n = organ.n_vertices
    M = sp.identity(n, format="csr") if organ.mask is None else sp.csr_matrix(organ.mask.matrix)
    M = M @ sp.diags((~np.asarray(organ.fixed)).astype(float))
    return sp.kron(M, sp.identity(3), format="csr")


def reference_force(organ, points, geom_boxes, directions, Xi=None):
    """Force (N, organ frame) the BEM predicts on an instrument at its current pose.

    Each contact point ``p`` (rest position ``r_p``, on a coarse face with barycentric weights
    ``w_p``) is pushed along its direction ``m_p`` (unit, towards the instrument); the
    instrument occupies ``[lo_p, hi_p]`` of the line ``r_p + s m_p``, so the point must move by
    at least ``-lo_p`` along ``-m_p``. With ``W_pq = m_p . (B Xi M B^T)_pq m_q`` (barycentric
    map ``B``, dense BEM compliance ``Xi``, pressure mask ``M``) the contact problem
    ``W lam >= g, lam >= 0, lam . (W lam - g) = 0`` (``g = -lo``) is the minimum of
    ``lam W lam / 2 - g lam`` over ``lam >= 0``, solved exactly by non-negative least squares
    on the Cholesky factor (Lawson-Hanson: a different algorithm from the plugin's active set).

    Parameters
    ----------
    organ : mjbem.organ.organ.Organ
    points : ContactPoints-like
        ``.rest (p, 3)``, ``.corners (p, 3)``, ``.weights (p, 3)`` (organ frame, m).
    geom_boxes : list of (type, size, pos, mat)
        The instrument's geoms (MuJoCo type id, size (3,), position (3,) and rotation (9,) or
        (3, 3), organ frame).
    directions : dict int -> (3,) float
        Candidate points and their push directions.
    Xi : (3n, 3n) float, optional
        ``organ.compliance.matrix()`` (m/N), reused across calls.

    Returns
    -------
    force : (3,) float
        Force on the instrument (N): ``sum lam_p m_p``.
    """
    from scipy.optimize import nnls

    from mjbem.plugin.geometry import line_interval

    if not directions:
        return np.zeros(3)
    S = np.array(sorted(directions), dtype=np.int64)
    m = np.array([directions[int(i)] for i in S], dtype=float)
    rest = np.asarray(points.rest)[S]
    lo_all = np.full(len(S), np.inf)
    for kind, size, pos, mat in geom_boxes:
        lo, _ = line_interval(int(kind), np.asarray(size), np.asarray(pos),
                              np.asarray(mat).reshape(3, 3), rest, m)
        ok = np.isfinite(lo)
        lo_all[ok] = np.minimum(lo_all[ok], lo[ok])
    keep = np.isfinite(lo_all) & (lo_all < 0)           # lines the instrument reaches past rest
    S, m, g = S[keep], m[keep], -lo_all[keep]
    corners = np.asarray(points.corners)[S]
    weights = np.where(organ.fixed[corners], 0.0, np.asarray(points.weights)[S])
    free = weights.sum(axis=1) > 0                        # points on held faces take no force
    S, m, g, corners, weights = S[free], m[free], g[free], corners[free], weights[free]
    if not len(S):
        return np.zeros(3)
    # Bm: (k, 3n) rows m_p^T B_p over the coarse dofs
    n = organ.n_vertices
    Bm = np.zeros((len(S), 3 * n))
    for c in range(3):
        for a in range(3):
            np.add.at(Bm, (np.arange(len(S)), 3 * corners[:, c] + a), weights[:, c] * m[:, a])
    Xi = organ.compliance.matrix() if Xi is None else Xi
    W = (Bm @ Xi) @ np.asarray(_mask_operator(organ) @ Bm.T)
    W = 0.5 * (W + W.T) + 1e-12 * np.trace(W) / len(W) * np.eye(len(W))
    L = np.linalg.cholesky(W)
    # |L^T lam - L^-1 g|^2 = lam W lam - 2 g lam + const
    lam, _ = nnls(L.T, np.linalg.solve(L, g), maxiter=50 * len(S))
    return (lam[:, None] * m).sum(axis=0)
