"""MuJoCo's own deformable on the organ benchmark: a tetrahedral flex, same organ, same load.

The alternative a MuJoCo user would pick for a deformable organ is a volumetric ``flexcomp``
with continuum elasticity. This module builds one for :class:`mjbem.reference.organ_patch.OrganPatchProblem`,
runs it to its steady state under the patch load (:func:`flex_static`) and bisects its largest
stable timestep (:func:`stable_timestep`): the alternative method's model, which the tests check
against the same mesh solved as linear FEM. The benchmark tables over it (speed against error,
the hard-case matrix, the stable timesteps) are :mod:`mjbem.bench.flex`.

The model (:func:`flex_xml`)
    * Mesh: TetGen (``-pq1.5/10 -Y``: quality tetrahedra, the surface kept as given) of
      ``problem.coarse_surface(n)``, so the flex has the same surface vertices as a BEM mesh
      of that resolution and the surface displacement is read at exactly those points.
    * ``<flexcomp type="direct" dim="3" dof="full">``: three world-axis slide joints per free
      vertex, one body each; the vertices the problem holds are ``<pin>``-ned (attached to the
      world). Mass: the organ's density times the tetrahedral volume, spread evenly over the
      points (flexcomp's own rule). Collisions off, gravity off.
    * ``<elasticity young= poisson= damping=>``: MuJoCo's Saint Venant-Kirchhoff linear
      tetrahedra (small strains here: ~1 %, so effectively linear P1 FEM). ``damping`` is
      Rayleigh (stiffness-proportional, s). MuJoCo 4 forbids joint damping on flex vertex bodies,
      so this is the only damping available to reach a steady state. ``<edge equality>`` is not
      used: it makes edges rigid, which is not an elastic organ.
    * Load: the problem's consistent nodal forces on the free surface vertices, written to
      ``xfrc_applied`` of their bodies.

MuJoCo 4.0.1 facts that shape the comparison (measured here, and in its changelog)
    * ``poisson`` must be in ``[0, 0.5)``: ``nu = 0.5`` is a compile error. Rows at 0.5 run
      :data:`NU_NEAR_INCOMPRESSIBLE` = 0.4999 instead and say so; linear tetrahedra lock there.
    * Flex elasticity is rejected under ``implicit`` and ``implicitfast`` (compile error: "flex
      elasticity is no longer integrated implicitly ..."). It runs under ``Euler`` / ``RK4``
      (elasticity and its Rayleigh damping explicit: stable below ~``2 / omega_max``, and the
      damping explicit too, so the settle is slow) and under the new ``discrete`` integrator
      (implicit in position: ``M + h D + h^2 K``; Newton solver), MuJoCo's recommended way and
      the default here.
    * Under ``discrete`` the ``M + K`` solve is iterative (block preconditioner): once
      ``(h beta + h^2) K`` dominates ``M`` (larger meshes, nu -> 0.5, stiffer E, larger h)
      MuJoCo warns ``mjWARN_INERTIA`` ("Flex stiffness is too ill-conditioned for the
      effective-metric block preconditioner ...") every step; the state stays bounded and still
      settles to the same answer. Runs report both: ``stable`` (no warning) and ``bounded``.
    * Joint damping on flex vertex bodies is a compile error; a flex compiled with zero damping
      cannot be given damping later (``mj_step``: "flexedge_J_rownnz too small").

Steady state (:func:`settle`)
    The damping is tuned for the fastest settle the integrator allows: under ``discrete``,
    ``beta = 1 / omega_1`` (the lowest mode at damping ratio 1/2; ``2 / omega_1`` settles no
    faster and makes MuJoCo's solve warn sooner); under explicit integrators the
    explicit-damping limit ``h beta omega_max^2 < 2`` caps it. ``omega_1`` (Rayleigh quotient of
    the static shape) and ``omega_max`` come from the same mesh's linear P1 stiffness
    (assembled here, :func:`p1_static`), which also gives the steady state the flex must reach
    (``p1_error``: ~1 %, the Saint Venant-Kirchhoff nonlinearity at ~1 % strain). A run stops
    when the velocity times ``max(h, 1 / omega_1)`` and the move over the last half period
    ``pi / omega_1`` are both below ``rtol`` of the deformation, or at a cap on simulated time,
    steps or wall time.

Run ``python -m mjbem.bench flex [--quick]`` for the tables (:mod:`mjbem.bench.flex`).
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass

import numpy as np

__all__ = [
    "FlexMesh", "flex_mesh", "flex_xml", "p1_static", "settle", "flex_static", "stable_timestep",
    "NU_NEAR_INCOMPRESSIBLE", "DEFAULT_TIMESTEP", "RTOL", "QUICK_RTOL", "STABLE_BRACKET",
    "DIVERGENCE_FACTOR",
]

#: The Poisson ratio run in place of 0.5, which MuJoCo rejects (``[0, 0.5)``).
NU_NEAR_INCOMPRESSIBLE = 0.4999
#: Default timestep (s): the scenes' (``models/scenes/*.xml``).
DEFAULT_TIMESTEP = 2e-3
#: Relative motion left at "steady state" (see :func:`settle`); quick mode uses QUICK_RTOL.
RTOL = 1e-3
QUICK_RTOL = 1e-2
#: Bisection bracket for the largest stable timestep (s).
STABLE_BRACKET = (1e-5, 1e-2)
#: A run is called divergent when its largest displacement exceeds this multiple of the linear
#: static answer (a stable damped run overshoots by at most a factor ~2).
DIVERGENCE_FACTOR = 10.0

_INTEGRATORS = {"Euler": "Euler", "RK4": "RK4", "implicit": "implicit",
                "implicitfast": "implicitfast", "discrete": "discrete"}


# -- the mesh ------------------------------------------------------------------------------

@dataclass(frozen=True)
class FlexMesh:
    """A tetrahedral mesh of the organ whose first ``n_surface`` nodes are the coarse surface.

    Attributes
    ----------
    nodes : (N, 3) float
        Node positions (m); ``nodes[:n_surface]`` are the coarse surface vertices, in order.
    tets : (T, 4) int
        Tetrahedra (positive volume).
    faces : (f, 3) int
        The coarse surface triangles (indices into the first ``n_surface`` nodes).
    held : (n_surface,) bool
        Surface vertices the problem holds (pinned in the flex).
    forces : (n_surface, 3) float
        Consistent nodal forces of the patch load (N); zero on held vertices.
    tetgen_s : float
        Wall seconds TetGen took (the flex's own precompute, beside the MJCF compile).
    """

    nodes: np.ndarray
    tets: np.ndarray
    faces: np.ndarray
    held: np.ndarray
    forces: np.ndarray
    tetgen_s: float = float("nan")

    @property
    def n_surface(self) -> int:
        return int(self.held.shape[0])

    @property
    def volume(self) -> float:
        """Total tetrahedral volume (m^3)."""
        return float(_tet_volumes(self.nodes, self.tets).sum())


def _tet_volumes(nodes, tets):
    x = nodes[tets]
    return np.einsum("ti,ti->t", np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]), x[:, 3] - x[:, 0]) / 6.0


@functools.lru_cache(maxsize=16)
def _cached_mesh(organ: str, width: float, p0: float, n_vertices: int) -> FlexMesh:
    import tetgen

    from mjbem.reference.organ_patch import OrganPatchProblem

    problem = OrganPatchProblem(organ, width=width, p0=p0)
    v, f, held = problem.coarse_surface(n_vertices)
    start = time.perf_counter()
    nodes, tets = tetgen.TetGen(v, f).tetrahedralize(
        order=1, minratio=1.5, mindihedral=10.0, nobisect=True, quiet=True)[:2]
    nodes = np.asarray(nodes, dtype=float)
    tets = np.asarray(tets, dtype=np.int64)
    if nodes.shape[0] < v.shape[0] or np.abs(nodes[: v.shape[0]] - v).max() > 1e-12:
        raise RuntimeError("TetGen did not keep the surface vertices first and unchanged")
    vol = _tet_volumes(nodes, tets)
    tets[vol < 0] = tets[vol < 0][:, [0, 2, 1, 3]]
    tetgen_s = time.perf_counter() - start
    forces = problem.nodal_forces(v, f, held)
    return FlexMesh(nodes, tets, f, held, forces, tetgen_s)


def flex_mesh(problem, n_vertices: int) -> FlexMesh:
    """The tetrahedral flex mesh of ``problem.coarse_surface(n_vertices)`` (cached per process).

    Parameters
    ----------
    problem : mjbem.reference.organ_patch.OrganPatchProblem
    n_vertices : int
        About this many surface vertices (as the BEM mesh compared with).
    """
    if int(n_vertices) < 20:
        raise ValueError(f"n_vertices must be >= 20, got {n_vertices}")
    return _cached_mesh(problem.organ, float(problem.width), float(problem.p0), int(n_vertices))


def _density(problem) -> float:
    return float(problem.model.meta.get("material", {}).get("density", 1050.0))


# -- the MJCF ------------------------------------------------------------------------------

def flex_xml(mesh: FlexMesh, young_modulus: float, poisson_ratio: float, *, timestep: float,
             integrator: str = "discrete", damping: float = 0.0, mass: float = 1.0,
             solver: str = "Newton") -> str:
    """The MJCF of the organ as one tetrahedral ``flexcomp`` (see the module docstring).

    Parameters
    ----------
    mesh : FlexMesh
    young_modulus, poisson_ratio : float
        Pa, and dimensionless (MuJoCo accepts ``[0, 0.5)``; the compiler checks).
    timestep : float
        s.
    integrator : str
        ``Euler``, ``RK4``, ``implicit``, ``implicitfast`` or ``discrete``.
    damping : float
        Rayleigh stiffness-proportional damping (s). Compile with ``damping > 0`` to change
        ``model.flex_damping`` later: with 0, MuJoCo 4.0.1 skips the flex edge Jacobian and a
        later non-zero damping fails in ``mj_step`` ("flexedge_J_rownnz too small").
    mass : float
        Total mass (kg), spread evenly over the points by flexcomp.
    solver : str
        ``Newton`` (fast for world-axis slide vertices) or ``CG``.
    """
    if integrator not in _INTEGRATORS:
        raise ValueError(f"integrator must be one of {sorted(_INTEGRATORS)}, got {integrator!r}")
    if not (timestep > 0 and young_modulus > 0 and damping >= 0 and mass > 0):
        raise ValueError("need timestep > 0, young_modulus > 0, damping >= 0 and mass > 0")
    points = " ".join(f"{x:.10g}" for x in mesh.nodes.ravel())
    elements = " ".join(map(str, mesh.tets.ravel()))
    pins = " ".join(map(str, np.flatnonzero(mesh.held)))
    pin = f'\n      <pin id="{pins}"/>' if pins else ""
    return f"""<mujoco model="flex organ">
  <option timestep="{timestep:.10g}" integrator="{_INTEGRATORS[integrator]}" solver="{solver}" gravity="0 0 0"/>
  <worldbody>
    <flexcomp name="organ" type="direct" dim="3" dof="full" radius="0.0005" mass="{mass:.10g}"
              point="{points}" element="{elements}">
      <elasticity young="{young_modulus:.10g}" poisson="{poisson_ratio:.10g}" damping="{damping:.10g}"/>
      <contact contype="0" conaffinity="0" selfcollide="none"/>{pin}
    </flexcomp>
  </worldbody>
</mujoco>"""


# -- the same mesh as linear P1 FEM: the flex's own small-strain steady state --------------

def _p1_stiffness(nodes, tets, young_modulus, poisson_ratio):
    """Linear-elastic P1 stiffness (3N x 3N, CSR; dof ``3 i + k``)."""
    import scipy.sparse as sp

    lam = young_modulus * poisson_ratio / ((1 + poisson_ratio) * (1 - 2 * poisson_ratio))
    mu = young_modulus / (2 * (1 + poisson_ratio))
    x = nodes[tets]
    d = np.stack([x[:, 1] - x[:, 0], x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]], axis=2)  # columns
    inv = np.linalg.inv(d)                                   # rows: grad of lambda_1..3
    g = np.concatenate([-inv.sum(axis=1, keepdims=True), inv], axis=1)          # (T, 4, 3)
    vol = np.abs(np.linalg.det(d)) / 6.0
    gg = np.einsum("tak,tbk->tab", g, g)
    eye = np.eye(3)
    ke = (lam * np.einsum("tai,tbj->taibj", g, g)
          + mu * (gg[:, :, None, :, None] * eye[None, None, :, None, :]
                  + np.einsum("taj,tbi->taibj", g, g))) * vol[:, None, None, None, None]
    dof = (3 * tets[:, :, None] + np.arange(3)).reshape(-1, 12)
    rows = np.repeat(dof, 12, axis=1).ravel()
    cols = np.tile(dof, (1, 12)).ravel()
    n = 3 * nodes.shape[0]
    return sp.csr_matrix((ke.reshape(-1), (rows, cols)), shape=(n, n))


@dataclass(frozen=True)
class _Linear:
    displacement: np.ndarray   # (N, 3) m
    omega_1: float             # rad/s, Rayleigh quotient of the static shape (>= lowest mode)
    omega_max: float           # rad/s, highest mode with the flexcomp's uniform point masses


def p1_static(mesh: FlexMesh, young_modulus: float, poisson_ratio: float, *,
              point_mass: float | None = None):
    """The same mesh as linear P1 FEM: static displacement and the natural-frequency range.

    Parameters
    ----------
    mesh : FlexMesh
    young_modulus, poisson_ratio : float
        Pa; ``poisson_ratio < 0.5``.
    point_mass : float, optional
        Mass of each point (kg; flexcomp spreads its mass evenly). Needed for the frequencies.

    Returns
    -------
    displacement : (N, 3) float
        The linear static solution (m) under ``mesh.forces``, held nodes fixed: the steady
        state the flex reaches for small strains.
    omega_1, omega_max : float
        rad/s (``nan`` without ``point_mass``).
    """
    import scipy.sparse.linalg as spla

    if not 0 <= poisson_ratio < 0.5:
        raise ValueError(f"poisson_ratio must be in [0, 0.5) for P1, got {poisson_ratio}")
    k = _p1_stiffness(mesh.nodes, mesh.tets, young_modulus, poisson_ratio)
    n = mesh.nodes.shape[0]
    fixed = np.zeros(n, dtype=bool)
    fixed[: mesh.n_surface] = mesh.held
    free = np.repeat(~fixed, 3)
    f = np.zeros((n, 3))
    f[: mesh.n_surface] = mesh.forces
    kff = k[free][:, free].tocsc()
    u = np.zeros(3 * n)
    u[free] = spla.spsolve(kff, f.ravel()[free])
    omega_1 = omega_max = float("nan")
    if point_mass is not None:
        omega_1 = float(np.sqrt(f.ravel() @ u / (point_mass * (u @ u))))
        top = spla.eigsh(kff, k=1, which="LA", tol=1e-3, return_eigenvectors=False)[0]
        omega_max = float(np.sqrt(top / point_mass))
    return _Linear(u.reshape(n, 3), omega_1, omega_max)


# -- running MuJoCo ------------------------------------------------------------------------

def _warnings(data) -> dict:
    import mujoco

    out = {}
    for name, w in mujoco.mjtWarning.__members__.items():
        if name == "mjNWARNING":
            continue
        count = int(data.warning[int(w)].number)
        if count:
            out[name] = count
    return out


def _compile(xml: str):
    """``(model, data, error)``: the model and data, or ``None, None, message``."""
    import mujoco

    try:
        model = mujoco.MjModel.from_xml_string(xml)
    except ValueError as exc:
        return None, None, str(exc).splitlines()[0]
    return model, mujoco.MjData(model), None


def _apply_load(model, data, mesh: FlexMesh, scale: float = 1.0) -> None:
    body = np.asarray(model.flex_vertbodyid[: mesh.n_surface])
    data.xfrc_applied[:] = 0.0
    free = ~mesh.held
    data.xfrc_applied[body[free], :3] = scale * mesh.forces[free]


def _displacement(model, data, mesh: FlexMesh) -> np.ndarray:
    return np.asarray(data.flexvert_xpos[: mesh.nodes.shape[0]]) - mesh.nodes


class _CaptureWarnings:
    """Collect MuJoCo's warning texts instead of printing them (restores the previous handler)."""

    def __enter__(self):
        import mujoco

        self.texts = []
        self._previous = mujoco.get_mju_user_warning()
        mujoco.set_mju_user_warning(lambda msg: self.texts.append(str(msg).strip()))
        return self

    def __exit__(self, *exc):
        import mujoco

        mujoco.set_mju_user_warning(self._previous)
        return False


def settle(model, data, mesh: FlexMesh, *, omega_1: float, u_scale: float, rtol: float = RTOL,
           max_time: float | None = None, max_steps: int = 20000, max_wall: float = 60.0,
           chunk: int | None = None, stop_on_warning: bool = False, track=None) -> dict:
    """Step a loaded flex to steady state.

    Stop test, at every check (each ``chunk`` steps): both ``|v| max(h, 1/omega_1)`` and the
    move over the last half period ``pi / omega_1`` (at least two checks; so that a turning
    point of an oscillation does not pass) are below ``rtol |u|`` (Euclidean norms over all
    nodes, like the relative L2 error).

    Parameters
    ----------
    model, data : mujoco.MjModel, mujoco.MjData
        Reset, with the load applied.
    mesh : FlexMesh
    omega_1 : float
        Lowest natural frequency estimate (rad/s): the check interval and the default time cap.
    u_scale : float
        Expected largest displacement (m): divergence is ``max |u| > DIVERGENCE_FACTOR u_scale``.
    rtol : float
        Relative motion left at steady state.
    max_time : float, optional
        Cap on simulated time (s); default ``60 / omega_1``.
    max_steps, max_wall : int, float
        Caps on steps and on wall-clock seconds.
    chunk : int, optional
        Steps between checks (``mj_step(..., nstep=chunk)``); default ~``0.2 / (omega_1 h)``,
        1 to 50.
    stop_on_warning : bool
        Stop at the first MuJoCo warning (short stability runs) instead of running on.
    track : (reference, mask), optional
        Record the relative L2 error of the surface displacement against ``reference``
        ``(n_surface, 3)`` at the ``mask`` vertices at every check (``history``).

    Returns
    -------
    dict
        ``settled``; ``stable`` (finite, bounded and no MuJoCo warning); ``bounded`` (finite and
        bounded, warnings or not); ``steps``, ``sim_time`` (s), ``step_s`` (wall s per step,
        MuJoCo only), ``nan_count``, ``warnings`` (counts by kind), ``warning_text`` (the first
        one), ``max_displacement`` (m), ``history`` (list of ``(steps, error)`` with
        ``track``), ``note``.
    """
    import mujoco

    history = []
    h = float(model.opt.timestep)
    max_time = 60.0 / omega_1 if max_time is None else max_time
    if chunk is None:
        chunk = int(np.clip(round(0.2 / (omega_1 * h)), 1, 50))
    limit = max(chunk, int(min(max_steps, np.ceil(max_time / h))))
    quiet_steps = max(2 * chunk, int(np.ceil(np.pi / (omega_1 * h))))
    horizon = max(h, 1.0 / omega_1)
    steps, wall, note = 0, 0.0, ""
    settled, bounded = False, True
    umax, past = 0.0, []
    with _CaptureWarnings() as captured:
        while steps < limit:
            n = min(chunk, limit - steps)
            start = time.perf_counter()
            try:
                mujoco.mj_step(model, data, nstep=n)
            except mujoco.FatalError as exc:
                bounded, note = False, f"MuJoCo error: {exc}"
                break
            wall += time.perf_counter() - start
            steps += n
            qvel = np.asarray(data.qvel)
            u = _displacement(model, data, mesh)
            if not (np.all(np.isfinite(qvel)) and np.all(np.isfinite(u))):
                bounded, note = False, "non-finite state"
                break
            warn = _warnings(data)
            if "mjWARN_BADQACC" in warn:
                bounded, note = False, "diverged: MuJoCo warned mjWARN_BADQACC and reset the state"
                break
            if warn and stop_on_warning:
                break
            umax = float(np.linalg.norm(u, axis=1).max())
            if track is not None:
                history.append((steps, _relative_l2(u[: mesh.n_surface], track[0], track[1])))
            if umax > DIVERGENCE_FACTOR * u_scale:
                bounded, note = False, f"diverged (max |u| = {umax:.3g} m)"
                break
            unorm = float(np.linalg.norm(u))
            vnorm = float(np.linalg.norm(qvel))
            # the state a window (half a period) ago: the motion over the window must be small
            past.append((steps, u.copy()))
            while len(past) > 1 and past[1][0] <= steps - quiet_steps:
                past.pop(0)
            moved = np.inf
            if past[0][0] <= steps - quiet_steps:
                moved = float(np.linalg.norm(u - past[0][1]))
            if vnorm * horizon < rtol * unorm and moved < rtol * unorm:
                settled = True
                break
            if wall > max_wall:
                note = f"wall-clock cap {max_wall:g} s"
                break
    warn = _warnings(data)
    text = captured.texts[0].splitlines()[0] if captured.texts else ""
    if warn and text:
        note = "; ".join(filter(None, [note, f"MuJoCo warned: {text}"]))
    if bounded and not settled and not note.startswith("wall"):
        note = "; ".join(filter(None, [note, f"not settled within {steps} steps ({steps * h:.3g} s simulated)"]))
    nan_count = int(np.count_nonzero(~np.isfinite(np.asarray(data.qpos))))
    return {"settled": settled and bounded, "stable": bounded and not warn, "bounded": bounded,
            "steps": steps, "sim_time": steps * h, "step_s": wall / max(steps, 1),
            "nan_count": nan_count, "warnings": warn, "warning_text": text,
            "max_displacement": umax, "history": history, "note": note}


def _damping_for(integrator: str, lin: _Linear, timestep: float) -> float:
    """Rayleigh damping (s) for a fast settle that the integrator keeps stable."""
    beta = 1.0 / lin.omega_1
    if integrator in ("Euler", "RK4"):
        # explicit damping: h beta omega_max^2 < 2 (keep a factor 2 margin)
        beta = min(beta, 1.0 / (timestep * lin.omega_max**2))
    return beta


def _settle_time(lin: _Linear, damping: float) -> float:
    """Simulated-time cap (s): 40 decay times of the slowest mode (``ln 1e3 ~ 7`` would do for
    one mode; the mix of modes settles slower in practice).
    With Rayleigh damping ``beta`` the lowest mode decays at ``beta omega_1^2 / 2`` while its
    damping ratio is below 1, and no faster than ``omega_1 / 2`` beyond."""
    rate = min(0.5 * damping * lin.omega_1**2, 0.5 * lin.omega_1) if damping > 0 else 0.0
    return 40.0 / rate if rate > 0 else 60.0 / lin.omega_1


def _reference(problem, poisson_ratio, points, young_modulus, quick=False):
    """The converged FEM reference at ``points`` (m), or ``None`` where it is not available
    (quick: the reference's quick level)."""
    try:
        from mjbem.reference import organ_patch as fem_organ
        reference_displacement = fem_organ.reference_displacement
    except (ImportError, AttributeError):
        return None
    kw = {"level": fem_organ.QUICK_LEVEL} if quick and hasattr(fem_organ, "QUICK_LEVEL") else {}
    return np.asarray(reference_displacement(problem, poisson_ratio, points, young_modulus, **kw),
                      dtype=float)


def _relative_l2(u, ref, mask) -> float:
    return float(np.linalg.norm(u[mask] - ref[mask]) / np.linalg.norm(ref[mask]))


# -- the static deformation ----------------------------------------------------------------

def flex_static(problem, n_vertices: int, young_modulus: float, poisson_ratio: float, *,
                timestep: float | None = None, integrator: str = "discrete",
                quick: bool = False, find_stable: bool = True, reference=True) -> dict:
    """MuJoCo flex of the organ under the patch load, run to steady state.

    Parameters
    ----------
    problem : mjbem.reference.organ_patch.OrganPatchProblem
    n_vertices : int
        Surface vertices (about; as ``problem.coarse_surface(n_vertices)``).
    young_modulus : float
        Pa.
    poisson_ratio : float
        In ``[0, 0.5]``. MuJoCo rejects 0.5: :data:`NU_NEAR_INCOMPRESSIBLE` is run instead
        (said in ``note``); the reference is still taken at 0.5.
    timestep : float, optional
        s. Default: 2 ms under ``discrete``; under explicit integrators 0.8 x ``2 / omega_max``
        capped at 2 ms.
    integrator : str
        ``discrete`` (default: MuJoCo 4's only implicit integrator for flex elasticity),
        ``Euler`` or ``RK4``. ``implicit`` / ``implicitfast`` are rejected by MuJoCo 4.0.1:
        the result then carries the compile error and no displacement.
    quick : bool
        Looser steady-state test (1 %), shorter caps.
    find_stable : bool
        Also bisect the largest stable timestep (:func:`stable_timestep`, same model).
    reference : bool or (n, 3) array
        Compare with :func:`mjbem.reference.organ_patch.reference_displacement` (True), with the given
        reference displacement at the surface vertices, or not at all (False).

    Returns
    -------
    dict
        ``displacement`` ``(n, 3)`` (m, at the coarse surface vertices, nan if it did not run),
        ``error`` (relative L2 at the free vertices vs the FEM reference; nan without one),
        ``p1_error`` (vs the same mesh solved as linear P1 FEM: what is left of the steady state
        and the small-strain nonlinearity), ``step_s`` (wall s per MuJoCo step), ``timestep``,
        ``steps`` (to steady state), ``sim_time`` (s), ``settled``, ``stable``,
        ``stable_timestep`` (s, largest stable found, no MuJoCo warning; ``1e-2``: the whole
        bracket), ``bounded_timestep`` (s, largest with a finite, bounded state even where MuJoCo
        warns; differs under ``discrete``), ``bounded`` (this run: finite and bounded; the
        displacement and errors are reported for bounded runs, ``stable`` says if it warned),
        ``precompute_s`` (TetGen + compile), ``compile_s``, ``memory_mb``, ``warnings``,
        ``n_vertices``, ``n_nodes``, ``n_tets``, ``nv``, ``mujoco_poisson``, ``damping``,
        ``omega_1``, ``omega_max``, ``error_history`` (``(steps, error)`` at each check while
        it ran: how many steps a given error takes), ``note``.
    """
    if not 0 <= poisson_ratio <= 0.5:
        raise ValueError(f"poisson_ratio must be in [0, 0.5], got {poisson_ratio}")
    if not young_modulus > 0:
        raise ValueError(f"young_modulus must be > 0, got {young_modulus}")
    notes = []
    mesh = flex_mesh(problem, n_vertices)
    nu_mj = poisson_ratio
    if poisson_ratio >= 0.5:
        nu_mj = NU_NEAR_INCOMPRESSIBLE
        notes.append(f"MuJoCo rejects nu=0.5 ('Poisson ratio must be in [0, 0.5)'): ran nu={nu_mj}")
    mass = _density(problem) * mesh.volume
    point_mass = mass / mesh.nodes.shape[0]
    lin = p1_static(mesh, young_modulus, nu_mj, point_mass=point_mass)
    u_scale = float(np.linalg.norm(lin.displacement, axis=1).max())
    if timestep is None:
        timestep = DEFAULT_TIMESTEP
        if integrator in ("Euler", "RK4"):
            timestep = min(timestep, 0.8 * 2.0 / lin.omega_max)
    damping = _damping_for(integrator, lin, timestep)
    n = mesh.n_surface
    out = {"n_vertices": n, "n_nodes": int(mesh.nodes.shape[0]), "n_tets": int(mesh.tets.shape[0]),
           "young_modulus": float(young_modulus), "poisson_ratio": float(poisson_ratio),
           "mujoco_poisson": float(nu_mj), "integrator": integrator, "timestep": float(timestep),
           "damping": damping, "omega_1": lin.omega_1, "omega_max": lin.omega_max,
           "displacement": np.full((n, 3), np.nan), "error": float("nan"), "p1_error": float("nan"),
           "step_s": float("nan"), "steps": 0, "sim_time": 0.0, "settled": False, "stable": False,
           "stable_timestep": float("nan"), "bounded_timestep": float("nan"), "bounded": False,
           "compile_s": float("nan"), "precompute_s": float("nan"),
           "memory_mb": float("nan"), "warnings": {}, "nv": 0, "error_history": []}
    xml = flex_xml(mesh, young_modulus, nu_mj, timestep=timestep, integrator=integrator,
                   damping=damping, mass=mass)
    t1 = time.perf_counter()
    model, data, error = _compile(xml)
    out["compile_s"] = time.perf_counter() - t1
    out["precompute_s"] = mesh.tetgen_s + out["compile_s"]
    if model is None:
        out["note"] = "; ".join(notes + [f"rejected by MuJoCo: {error}"])
        return out
    out["nv"] = int(model.nv)
    free_surface = ~mesh.held
    ref = None
    if reference is not False:
        ref = _reference(problem, poisson_ratio, mesh.nodes[:n], young_modulus, quick) if reference is True \
            else np.asarray(reference, dtype=float)
        if ref is None:
            notes.append("no FEM reference available (mjbem.reference.organ_patch.reference_displacement)")
    _apply_load(model, data, mesh)
    caps = dict(max_steps=3000, max_wall=15.0) if quick else dict(max_steps=50000, max_wall=120.0)
    run = settle(model, data, mesh, omega_1=lin.omega_1, u_scale=u_scale,
                 rtol=QUICK_RTOL if quick else RTOL, max_time=_settle_time(lin, damping),
                 track=None if ref is None else (ref, free_surface), **caps)
    out["error_history"] = run["history"]
    out["memory_mb"] = (model.nbuffer + data.nbuffer + data.maxuse_arena) / 2**20
    u = _displacement(model, data, mesh)
    out.update({k: run[k] for k in ("step_s", "steps", "sim_time", "settled", "stable", "bounded",
                                    "warnings")})
    if run["note"]:
        notes.append(run["note"])
    if run["bounded"]:
        out["displacement"] = u[:n].copy()
        out["p1_error"] = _relative_l2(u[:n], lin.displacement[:n], free_surface)
        if ref is not None:
            out["error"] = _relative_l2(u[:n], ref, free_surface)
    if find_stable:
        out["stable_timestep"] = stable_timestep(model, data, mesh, lin, integrator=integrator,
                                                 quick=quick)
        out["bounded_timestep"] = out["stable_timestep"] if integrator != "discrete" else \
            stable_timestep(model, data, mesh, lin, integrator=integrator, quick=quick,
                            allow_warnings=True)
    out["note"] = "; ".join(notes)
    return out


# -- stability -----------------------------------------------------------------------------

def _stable_at(model, data, mesh, lin, timestep, integrator, steps, allow_warnings=False) -> bool:
    import mujoco

    mujoco.mj_resetData(model, data)
    model.opt.timestep = timestep
    model.flex_damping[:] = _damping_for(integrator, lin, timestep)
    _apply_load(model, data, mesh)
    u_scale = float(np.linalg.norm(lin.displacement, axis=1).max())
    run = settle(model, data, mesh, omega_1=lin.omega_1, u_scale=u_scale, rtol=0.0,
                 max_time=np.inf, max_steps=steps, max_wall=20.0, chunk=max(1, steps // 10),
                 stop_on_warning=not allow_warnings)
    return run["bounded"] if allow_warnings else run["stable"]


def stable_timestep(model, data, mesh: FlexMesh, lin, *, integrator: str, quick: bool = False,
                    bracket=STABLE_BRACKET, steps: int | None = None,
                    allow_warnings: bool = False) -> float:
    """Largest stable timestep (s) of a compiled flex under the patch load, by bisection.

    A short run (``steps`` steps, damping re-tuned to each timestep as in :func:`flex_static`)
    is unstable when the state goes non-finite, MuJoCo warns (it resets a diverging state), or
    the displacement exceeds :data:`DIVERGENCE_FACTOR` times the linear answer
    (``allow_warnings``: only non-finite or diverging runs count). Bisection in
    ``log h`` over ``bracket`` to a ratio of 1.15 (quick: 1.5). Returns ``bracket[1]`` when the
    whole bracket is stable and ``bracket[0] / 2`` when none of it is. The model's timestep and
    damping are restored.
    """
    if not np.all(model.flex_damping > 0):
        raise ValueError("compile the flex with damping > 0 (see flex_xml) to bisect its timestep")
    h0, d0 = float(model.opt.timestep), model.flex_damping.copy()
    if steps is None:   # an implicit step warns at once when h is too large; explicit ones grow
        steps = 40 if integrator == "discrete" else (60 if quick else 200)
    lo, hi = bracket
    try:
        if _stable_at(model, data, mesh, lin, hi, integrator, steps, allow_warnings):
            return float(hi)
        if not _stable_at(model, data, mesh, lin, lo, integrator, steps, allow_warnings):
            return float(lo / 2)
        ratio = 1.5 if quick else 1.15
        while hi / lo > ratio:
            mid = float(np.sqrt(lo * hi))
            if _stable_at(model, data, mesh, lin, mid, integrator, steps, allow_warnings):
                lo = mid
            else:
                hi = mid
        return float(lo)
    finally:
        import mujoco

        model.opt.timestep = h0
        model.flex_damping[:] = d0
        mujoco.mj_resetData(model, data)
