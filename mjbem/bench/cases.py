"""Small organs and instrument scenes for the plugin's hard cases, and the BEM reference force.

Shared by the coupling tests (``tests/organ_fixtures.py`` re-exports these names) and the
hard-case matrix (:mod:`mjbem.bench.hardcases`):

- organs: the 10 cm organ-like body (:func:`organ_like_organ`, 492 coarse vertices at
  ``frequency=7``) held at one end or on its bottom, and a thin flap (:func:`plate_organ`, 600
  vertices) a grasper can close on. Both use one particle per coarse vertex, a once-subdivided
  render mesh and the real BEM compliance (cached on disk after the first build);
- scenes: MJCF templates for a mocap probe, a probe on a slide with a position servo, a free
  probe and a two-jaw grasper, loaded around an organ with :func:`mjbem.load_scene`;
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
from mjbem.plugin.scene import load_scene
from mjbem.surfaces.shapes import organ_like

__all__ = [
    "organ_like_organ",
    "plate_organ",
    "top_point",
    "PROBE_RADIUS",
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


def _surfaces(v, f, fixed):
    """Coarse mesh, one particle per coarse vertex, once-subdivided render mesh."""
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
    s = _surfaces(v, f, fixed)
    mat = Material.porcine_liver().replace(young_modulus=young_modulus, **material)
    return Organ(s, mat, fixed=fixed)


@functools.lru_cache(maxsize=2)
def _plate_mesh(size, n_vertices):
    from mjbem.surfaces.build import remesh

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
    s = _surfaces(v, f, fixed)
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
    spec = _with_integrator(mujoco.MjSpec.from_string(xml), integrator)
    return load_scene(spec, organs={"organ": organ})


def grasper_scene(organ, dt, integrator=None):
    """The grasper of ``models/instruments`` beside ``organ`` (see :data:`GRASPER_SCENE`)."""
    spec = mujoco.MjSpec.from_string(GRASPER_SCENE.format(dt=dt, file=GRASPER_FILE))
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

    from mjbem.plugin.coupling import line_interval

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
