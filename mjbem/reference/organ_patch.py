"""The organ benchmark: an organ model held as in its ``organ.json``, a smooth patch load.

Every method compared in ``python -m mjbem.bench report`` (the BEM at several coarse
resolutions, a sparse FEM, MuJoCo's flex, the converged fine FEM reference) solves this one
problem, defined here and nowhere else:

* the body: the organ's fine surface (``models/<organ>``), in the organ frame (m);
* held (``u = 0``): every surface point that the model's geometric fixed-region rule selects
  (``organ.json``'s ``fixed.rule``, evaluated with the point's outward normal, see
  :func:`mjbem.surfaces.held.held_points`); a method that holds vertices holds those of its own mesh
  that the rule selects. The coarse BEM meshes (:meth:`OrganPatchProblem.coarse_surface`) are by
  default *conforming* (:mod:`mjbem.surfaces.conform`): their edges follow the region's boundary on the
  fine surface, and the vertices on it or inside (by the fine surface's normals, as the FEM
  decides its held nodes) are held, as ``mjbem.models.load`` builds them; ``conforming=False``
  gives a plain remesh, held where the rule selects its vertices with the mesh's own normals;
* load: the traction ``t(y) = p0 exp(-(|y - c| / w)^2) d`` on the free surface: a Gaussian patch
  of width ``w`` centred on the surface point ``c`` nearest the organ's ``load_target``, with a
  unit direction ``d = -0.8 n_c + 0.6 s`` (``n_c`` the outward normal at ``c``, ``s`` a fixed unit
  tangent there): it pushes in and shears, as an instrument does.

A method with linear triangles turns the traction into nodal forces with
:meth:`OrganPatchProblem.nodal_forces` (consistent load, ``f_i = int t phi_i dA``).

The FEM reference (:func:`reference_displacement`)
    * Surface: the fine model surface remeshed isotropically (:func:`mjbem.surfaces.remesh.remesh`,
      1000 vertices at the default level), then graded towards the held-region boundary (the
      rule's boundary on the fine surface): triangles are bisected (longest edge, conforming)
      down to ``h0 / 2**depth`` there, growing by 0.5 per unit distance; new vertices are
      projected onto the fine surface (:data:`LEVELS`).
    * Volume: TetGen quality mesh keeping that surface; quadratic tetrahedra made
      isoparametric (mid-edge nodes of boundary edges projected onto the fine surface; elements
      this would fold keep straight edges, :func:`mjbem.reference.fem._untangle`).
    * Held: every boundary node (vertex or mid-edge node) that the rule selects, with the
      fine surface's interpolated vertex normal at the node; the traction is integrated over the
      curved facets (:func:`mjbem.reference.fem.solve_elasticity`).
    * ``nu < 0.49``: displacement-only P2 with p-multigrid PCG; ``nu >= 0.49``: Taylor-Hood
      P2-P1 (:mod:`mjbem.reference.taylor_hood`), valid up to and including 0.5.
    * Output: the quadratic surface trace, read at the closest point of each query point (coarse
      BEM vertices lie within ~0.6 mm of it); solved for ``E = 1``, cached with
      :mod:`mjbem.bem.cache`, divided by ``E``.

    The held-region boundary is a stress singularity and dominates the FEM's error, so grading
    pays far more than uniform refinement (liver, nu = 0.3, change of the displacement at the
    free vertices of the 400- and 1200-vertex coarse meshes against level (3000 vertices,
    depth 3), 625k unknowns; 2 shared cores):

    ==================  ==========  =========  ============
    surface (n, depth)  unknowns    time (s)   vs finest
    ==================  ==========  =========  ============
    (1000, 0) level 1      46k         14      4.3 %
    (1000, 1) level 2      72k         20      0.5 %
    (1000, 2) level 3     135k         45      0.3 %
    (2000, 1)             160k         83      0.8 %
    (2000, 2)             253k        158      0.3 %
    (1500, 3) level 4     364k        245      0.14 %
    ==================  ==========  =========  ============
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import cached_property

import numpy as np

__all__ = ["OrganPatchProblem", "LOAD_TARGETS", "LOAD_WIDTHS", "reference_displacement", "fem_solution",
           "solve_organ_fem", "fem_surface", "LEVELS", "DEFAULT_LEVEL", "QUICK_LEVEL", "MIXED_FROM_NU"]

#: Where the patch load sits on each organ (m, organ frame): the surface point nearest this.
#: Liver: the anterior-inferior surface of the right lobe, where the scenes' probe palpates.
#: Kidney: the anterior surface near the convex lateral border.
LOAD_TARGETS = {
    "liver": (-0.06, -0.02, 0.08),
    "kidney": (0.02, 0.0, 0.02),
}

#: Default Gaussian width ``w`` of the patch (m) on each organ: about an instrument's contact
#: (the load's resultant is ~ p0 pi w^2: 1.2 N on the liver, 0.3 N on the kidney at 1 kPa).
LOAD_WIDTHS = {
    "liver": 0.02,
    "kidney": 0.01,
}

# 7-point degree-5 rule on the triangle (Dunavant): barycentric points and weights (sum 1).
_A1, _B1 = 0.059715871789770, 0.470142064105115
_A2, _B2 = 0.797426985353087, 0.101286507323456
_TRI_BARY = np.array([
    [1 / 3, 1 / 3, 1 / 3],
    [_A1, _B1, _B1], [_B1, _A1, _B1], [_B1, _B1, _A1],
    [_A2, _B2, _B2], [_B2, _A2, _B2], [_B2, _B2, _A2],
])
_TRI_W = np.array([0.225] + [0.132394152788506] * 3 + [0.125939180544827] * 3)


@dataclass(frozen=True)
class OrganPatchProblem:
    """An organ held as in its model, with a Gaussian patch load.

    Parameters
    ----------
    organ : str
        ``"liver"`` or ``"kidney"`` (a folder of :data:`mjbem.models.MODELS_DIR`).
    width : float, optional
        Gaussian width ``w`` of the patch (m); default :data:`LOAD_WIDTHS` of the organ (an
        instrument-sized contact patch: 2 cm on the liver, 1 cm on the kidney).
    p0 : float
        Peak traction magnitude (Pa).
    """

    organ: str = "liver"
    width: float | None = None
    p0: float = 1.0e3

    def __post_init__(self):
        if self.organ not in LOAD_TARGETS:
            raise ValueError(f"organ must be one of {sorted(LOAD_TARGETS)}, got {self.organ!r}")
        if self.width is None:
            object.__setattr__(self, "width", LOAD_WIDTHS[self.organ])
        if not (self.width > 0 and np.isfinite(self.width) and np.isfinite(self.p0)):
            raise ValueError(f"need a finite width > 0 and finite p0; got width={self.width}, p0={self.p0}")

    # -- the body --------------------------------------------------------------------------

    @cached_property
    def model(self):
        """The stored organ model (:class:`mjbem.organ.loader.OrganModel`)."""
        from mjbem.organ import loader as models

        return models.load(self.organ)

    @property
    def rule(self) -> list:
        """The model's geometric fixed-region rule (``organ.json``)."""
        return self.model.meta["fixed"]["rule"]

    def fine_surface(self) -> tuple[np.ndarray, np.ndarray]:
        """The organ's fine surface: vertices ``(n, 3)`` (m), outward faces ``(f, 3)``."""
        fine = self.model.surfaces.fine
        return np.asarray(fine.vertices, dtype=float), np.asarray(fine.faces, dtype=np.int64)

    def coarse_surface(self, n_vertices: int | None = None, *, conforming: bool = True):
        """A coarse BEM surface of the organ with about ``n_vertices`` vertices and its held
        vertices, as :func:`mjbem.models.load` gives it to users:
        ``(vertices (n, 3) m, faces (f, 3), fixed (n,) bool)``.

        Parameters
        ----------
        n_vertices : int, optional
            Wanted vertex count; default the stored coarse mesh's.
        conforming : bool
            True (default): the model's mesh, whose edges follow the held region's boundary
            (:func:`mjbem.surfaces.conform.conforming_mesh`, within ~8 % of ``n_vertices``), held
            = on the boundary or inside by the fine surface's normals, as the FEM reference
            decides. False: a plain remesh at that count, held by the rule at its vertices with
            its own normals (``conform_held=False``).
        """
        from mjbem.organ import loader as models

        key = (None if n_vertices is None else int(n_vertices), bool(conforming))
        cache = self.__dict__.setdefault("_coarse_meshes", {})
        if key not in cache:
            m = models.load(self.organ, coarse_vertices=key[0], conform_held=key[1])
            c = m.surfaces.coarse
            cache[key] = (np.asarray(c.vertices, dtype=float), np.asarray(c.faces, dtype=np.int64),
                          np.asarray(m.fixed, dtype=bool))
        v, f, fixed = cache[key]
        return v.copy(), f.copy(), fixed.copy()

    # -- boundary conditions ---------------------------------------------------------------

    def held(self, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """Which surface points are held: ``(m,)`` bool, for points ``(m, 3)`` (m) with their
        outward unit normals ``(m, 3)``."""
        from mjbem.surfaces.held import held_points

        return held_points(points, normals, self.rule)

    def held_vertices(self, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
        """The rule on a triangle mesh's vertices (area-weighted vertex normals): ``(n,)`` bool."""
        from mjbem.surfaces.held import fixed_vertices

        return fixed_vertices(vertices, faces, self.rule)

    @cached_property
    def _frame(self) -> tuple[np.ndarray, np.ndarray]:
        from mjbem.surfaces.quality import vertex_normals

        v, f = self.fine_surface()
        k = int(np.argmin(np.linalg.norm(v - np.asarray(LOAD_TARGETS[self.organ]), axis=1)))
        n = vertex_normals(v, f)[k]
        n = n / np.linalg.norm(n)
        s = np.cross(n, [1.0, 0.0, 0.0])
        if np.linalg.norm(s) < 0.3:
            s = np.cross(n, [0.0, 1.0, 0.0])
        s /= np.linalg.norm(s)
        d = -0.8 * n + 0.6 * s
        return v[k].copy(), d / np.linalg.norm(d)

    @property
    def centre(self) -> np.ndarray:
        """Load centre ``c`` (3,) (m): a vertex of the fine surface."""
        return self._frame[0].copy()

    @property
    def direction(self) -> np.ndarray:
        """Unit traction direction ``d`` (3,)."""
        return self._frame[1].copy()

    def traction(self, points: np.ndarray) -> np.ndarray:
        """The patch traction (Pa) at ``points`` ``(..., 3)`` (m): ``(..., 3)``. Defined
        everywhere; applied only where the surface is not held."""
        points = np.asarray(points, dtype=float)
        r2 = np.sum((points - self.centre) ** 2, axis=-1) / self.width**2
        return (self.p0 * np.exp(-r2))[..., None] * self.direction

    def nodal_forces(self, vertices: np.ndarray, faces: np.ndarray,
                     fixed: np.ndarray | None = None) -> np.ndarray:
        """Consistent nodal forces of the traction on a linear triangle mesh (N).

        ``f_i = sum over faces of int t(y) phi_i(y) dA`` (7-point rule per face, exact to
        degree 5); faces with all three vertices in ``fixed`` carry no load, and the rows of
        ``fixed`` vertices are zeroed (their load goes into the support).

        Parameters
        ----------
        vertices : (n, 3) float
        faces : (f, 3) int
        fixed : (n,) bool, optional
            Held vertices; default: :meth:`held_vertices`.

        Returns
        -------
        (n, 3) float
        """
        v = np.asarray(vertices, dtype=float)
        f = np.asarray(faces, dtype=np.int64)
        fixed = self.held_vertices(v, f) if fixed is None else np.asarray(fixed, dtype=bool)
        tri = v[f]                                                   # (f, 3, 3)
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        points = np.einsum("qa,fak->fqk", _TRI_BARY, tri)            # (f, q, 3)
        t = self.traction(points)                                    # (f, q, 3)
        local = np.einsum("fqk,qa,q,f->fak", t, _TRI_BARY, _TRI_W, area)
        local[fixed[f].all(axis=1)] = 0.0
        forces = np.zeros_like(v)
        np.add.at(forces, f.ravel(), local.reshape(-1, 3))
        forces[fixed] = 0.0
        return forces

    def key(self) -> dict:
        """The problem's parameters, for cache keys and reports."""
        return {**asdict(self), "load_target": list(LOAD_TARGETS[self.organ])}


# ============================================================================================
# The converged fine FEM reference of the organ problem
# ============================================================================================

#: Refinement level of :func:`reference_displacement` by default, and the quick one (tests and
#: ``report --quick``). See :data:`LEVELS` and the convergence table in :func:`reference_displacement`.
DEFAULT_LEVEL = 2
QUICK_LEVEL = 0

#: FEM surface of each level: ``(uniform vertex count, grading depth)``. The fine model surface is
#: remeshed isotropically (:func:`mjbem.surfaces.remesh.remesh`) to the vertex count, then its triangles
#: within reach of the held-region boundary are bisected ``depth`` times (edges down to
#: ``h0 / 2**depth`` there, growing by :data:`_GRADING` per unit distance from it).
LEVELS = {0: (600, 0), 1: (1000, 0), 2: (1000, 1), 3: (1000, 2), 4: (1500, 3)}

#: Poisson ratio from which the mixed (Taylor-Hood) formulation is used.
MIXED_FROM_NU = 0.49

#: Growth of the target edge length per unit distance from the held-region boundary.
_GRADING = 0.5
#: Interior tetrahedra no larger than a regular one of this times the uniform surface edge.
_INTERIOR_SIZE = 1.5

#: Bumped whenever a change alters the cached FEM numbers.
_METHOD_VERSION = "organ-fem-p2-1"


def _held_boundary_points(problem: OrganPatchProblem) -> np.ndarray:
    """Points on the held-region boundary of the fine surface, ``(k, 3)`` (m): midpoints of
    fine edges whose two vertices the rule classifies differently."""
    from mjbem.surfaces.quality import vertex_normals

    v, f = problem.fine_surface()
    n = vertex_normals(v, f)
    n = n / np.linalg.norm(n, axis=1, keepdims=True)
    held = problem.held(v, n)
    edges = np.unique(np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1),
                      axis=0)
    mixed = held[edges[:, 0]] != held[edges[:, 1]]
    return 0.5 * (v[edges[mixed, 0]] + v[edges[mixed, 1]])


def fem_surface(problem: OrganPatchProblem, level: int):
    """The FEM's surface at ``level`` (see :data:`LEVELS`): vertices on the fine model surface.

    Returns
    -------
    vertices : (n, 3) float
        On the fine surface (m).
    faces : (f, 3) int
        Outward triangles.
    h0 : float
        Mean edge of the uniform remesh (m).
    """
    from scipy.spatial import cKDTree

    from mjbem.surfaces.refine import bisect_toward, mean_edge
    from mjbem.surfaces.projector import Projector
    from mjbem.surfaces.remesh import remesh

    n_uniform, depth = LEVELS[int(level)]
    fine_v, fine_f = problem.fine_surface()
    v, f = remesh(fine_v, fine_f, n_uniform)
    h0 = mean_edge(v, f)
    if depth == 0:
        return v, f, h0
    projector = Projector(fine_v, fine_f)
    tree = cKDTree(_held_boundary_points(problem))
    h_edge = h0 / 2.0**depth
    for _ in range(8 * depth):
        refined = bisect_toward(v, f, tree, h0, h_edge, _GRADING, lambda p: projector.project(p)[0])
        if refined is None:
            break
        v, f = refined
    return v, f, h0


def _fem_mesh(problem: OrganPatchProblem, level: int):
    """Isoparametric P2 tetrahedral mesh of the organ: ``(MeshTet2, MeshTet1, info)``; the
    mid-edge nodes of boundary edges are projected onto the fine surface."""
    from mjbem.reference.fem import p2_mesh
    from mjbem.surfaces.projector import Projector

    vertices, faces, h0 = fem_surface(problem, level)
    projector = Projector(*problem.fine_surface())
    mesh, mesh1 = p2_mesh(vertices, faces, _INTERIOR_SIZE * h0, lambda p: projector.project(p)[0])
    info = dict(n_surface_vertices=int(len(vertices)), h0=h0, n_straightened=int(mesh.n_straightened))
    return mesh, mesh1, info


def _held_rule_on_nodes(problem: OrganPatchProblem, mesh, mesh1):
    """``held(x)`` for :func:`mjbem.reference.fem.solve_elasticity`: the rule evaluated at the
    boundary nodes of ``mesh`` with the fine surface's (interpolated vertex) normals there."""
    from scipy.spatial import cKDTree

    from mjbem.surfaces.projector import Projector

    boundary = mesh1.boundary_facets()
    nodes = np.unique(mesh.dofs.get_facet_dofs(boundary).flatten())
    x = mesh.doflocs[:, nodes].T
    fine_v, fine_f = problem.fine_surface()
    _, normals = Projector(fine_v, fine_f).project(x)
    flags = problem.held(x, normals)
    tree = cKDTree(x)
    scale = float(np.ptp(x, axis=0).max())

    def held(points):
        d, i = tree.query(np.asarray(points, dtype=float).reshape(-1, 3))
        if d.max() > 1e-9 * scale:
            raise RuntimeError("held() asked about a point that is not a boundary node")
        return flags[i]

    return held


def solve_organ_fem(problem: OrganPatchProblem, poisson_ratio: float, level: int = DEFAULT_LEVEL,
                    *, verbose: bool = False):
    """Solve the organ problem by FEM for ``E = 1`` (no cache; see :func:`fem_solution`):
    displacement-only P2 (:func:`mjbem.reference.fem.solve_elasticity`) for
    ``nu < MIXED_FROM_NU``, Taylor-Hood P2-P1 (:func:`mjbem.reference.taylor_hood.solve_elasticity_mixed`)
    from there to 0.5.

    Returns
    -------
    mjbem.reference.fem.FemSolution
    """
    import time

    from mjbem.reference import fem as fr

    nu = _checked_nu(poisson_ratio)
    level = _checked_level(level)
    t0 = time.perf_counter()
    mesh, mesh1, info = _fem_mesh(problem, level)
    held = _held_rule_on_nodes(problem, mesh, mesh1)
    mesh_s = time.perf_counter() - t0

    def traction(x, n):
        return problem.traction(x)

    if nu >= MIXED_FROM_NU:
        from mjbem.reference.taylor_hood import solve_elasticity_mixed

        sol = solve_elasticity_mixed(mesh, mesh1, 1.0, nu, held=held, traction=traction)
    else:
        sol = fr.solve_elasticity(mesh, mesh1, 1.0, nu, held=held, traction=traction)
    sol.meta.update(info, problem=problem.key(), level=level, mesh_s=mesh_s,
                    method=_METHOD_VERSION)
    if verbose:
        m = sol.meta
        print(f"  organ FEM {problem.organ} nu={nu} level={level}: {m['n_tets']} tets, "
              f"{m['n_free']} unknowns, mesh {mesh_s:.1f} s, assembly {m['assembly_s']:.1f} s, "
              f"{m['solver']} solve {m['solve_s']:.1f} s ({m['iterations']} iterations)", flush=True)
    return sol


def _checked_nu(poisson_ratio) -> float:
    nu = float(poisson_ratio)
    if not (np.isfinite(nu) and -1.0 < nu <= 0.5):
        raise ValueError(f"poisson_ratio must be in (-1, 0.5], got {poisson_ratio}")
    return nu


def _checked_level(level) -> int:
    if level is None:
        return DEFAULT_LEVEL
    if int(level) not in LEVELS:
        raise ValueError(f"level must be one of {sorted(LEVELS)}, got {level!r}")
    return int(level)


def _cache_key(problem: OrganPatchProblem, nu: float, level: int) -> str:
    from mjbem.bem import cache
    from mjbem.reference import fem
    from mjbem.surfaces.refine import BISECT_SLACK   # the graded bisection's (bisect_toward)

    vertices, faces = problem.fine_surface()
    digest = cache.cache_key(
        "organ-fem-reference", _METHOD_VERSION, problem.organ, float(problem.width),
        float(problem.p0), [float(c) for c in LOAD_TARGETS[problem.organ]], vertices,
        faces, repr(problem.rule), float(nu), int(level), repr(LEVELS[level]),
        MIXED_FROM_NU, _GRADING, BISECT_SLACK, fem._TETGEN_MINRATIO, fem._TETGEN_MINDIHEDRAL,
        _INTERIOR_SIZE)
    return f"organfem-{digest}"


def fem_solution(problem: OrganPatchProblem, poisson_ratio: float, level: int | None = None, *,
                 use_cache: bool = True, verbose: bool = False):
    """The organ FEM solution for ``E = 1`` (:func:`solve_organ_fem`), cached on disk with
    :mod:`mjbem.bem.cache` (``$MJBEM_CACHE_DIR`` or ``~/.cache/mjbem``)."""
    from mjbem.bem import cache
    from mjbem.reference.fem import FemSolution

    nu = _checked_nu(poisson_ratio)
    level = _checked_level(level)
    key = _cache_key(problem, nu, level)
    if use_cache:
        entry = cache.load(key)
        if entry is not None:
            arrays, meta = entry
            return FemSolution(arrays["facet_points"], arrays["facet_u"], meta)
    sol = solve_organ_fem(problem, nu, level, verbose=verbose)
    if use_cache:
        cache.store(key, {"facet_points": sol.facet_points, "facet_u": sol.facet_u}, sol.meta)
    return sol


def reference_displacement(problem: OrganPatchProblem, poisson_ratio: float, points: np.ndarray,
                           young_modulus: float = 1.0, *, level: int | None = None,
                           use_cache: bool = True, verbose: bool = False) -> np.ndarray:
    """The converged fine FEM displacement of ``problem`` at surface ``points``.

    Parameters
    ----------
    problem : OrganPatchProblem
    poisson_ratio : float
        nu in (-1, 0.5]; from :data:`MIXED_FROM_NU` on, the mixed Taylor-Hood formulation.
    points : (m, 3) float
        Query points near the organ surface (m), e.g. coarse BEM vertices: each is read from the
        FEM's quadratic surface trace at its closest point.
    young_modulus : float
        E (Pa); the FEM is solved (and cached) for E = 1 and divided by E.
    level : int, optional
        FEM refinement level (:data:`LEVELS`); default :data:`DEFAULT_LEVEL`,
        :data:`QUICK_LEVEL` for quick runs.

    Returns
    -------
    (m, 3) float
        Displacement (m).

    Notes
    -----
    Convergence, measured (relative L2 change at the free vertices of the coarse meshes; the
    held-region boundary, a stress singularity, makes it about first order in the edge length
    there, so a level's error is about twice its change to the next):

    * liver, nu = 0.3: level 2 (the default) is within 0.5 % of a 625k-unknown solution,
      level 3 within 0.3 % (table in the module docstring);
    * kidney, 1200-vertex coarse mesh: level 2 -> 3 changes by 0.8 % (nu = 0.3) and 1.1 %
      (nu = 0.5, mixed), so level 2 is within about 2 % there;
    * quick levels 0 -> 1 (uniform 600 and 1000 vertices, no grading): 6.0 % (kidney),
      1.3 % (liver) at the stored coarse vertices.

    Cost at the default level (2 shared cores, other jobs running): 75-80k unknowns, 20-45 s
    for displacement-only P2 (20-30 PCG iterations), 47 s for the mixed formulation at nu = 0.5
    (120 MINRES iterations); level 3 (135-180k unknowns) takes 45 s and 190 s, over the 90 s
    budget for the mixed solves.
    """
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3 or not np.all(np.isfinite(points)):
        raise ValueError(f"points must be a finite (m, 3) array, got shape {points.shape}")
    if not (np.isfinite(young_modulus) and young_modulus > 0):
        raise ValueError(f"young_modulus must be a positive finite number (Pa), got {young_modulus}")
    sol = fem_solution(problem, poisson_ratio, level, use_cache=use_cache, verbose=verbose)
    return sol.displacement(points) / float(young_modulus)
