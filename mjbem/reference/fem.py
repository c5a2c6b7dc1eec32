"""A converged fine FEM reference for the "clamped body with a smooth patch load" benchmark.

The BEM operator (:mod:`mjbem.bem.operator`) is cross-checked against an independent peer: the same
elastostatic problem solved by the finite element method with quadratic tetrahedra.

The benchmark (:class:`ClampPatchProblem`, defined here and nowhere else)
    A smooth closed body: a sphere of radius 0.05 m, or the organ-like bean of
    :func:`mjbem.surfaces.shapes.organ_like` with length 0.1 m. Every surface point with ``x < x_clamp``
    (the leftmost ``clamp_fraction`` = 22 % of the body's x extent) is held, ``u = 0``. The rest
    of the surface carries the traction field ``t(y) = p0 exp(-(|y - c| / w)^2) d``: a Gaussian
    patch of width ``w = 0.2 * size`` and peak ``p0 = 1 kPa`` centred on the surface point ``c``
    of largest x (the far end), with a fixed unit direction ``d`` that pushes inwards there
    (``d . n ~ -0.8``) and shears (all three components non-zero).

The FEM (:func:`reference_displacement`)
    * Surface: a geodesic mesh of the analytic shape (frequency 8), made conforming to the clamp
      curve (no triangle straddles it) and refined towards it by conforming longest-edge
      bisection, to edges of ``h_e = 0.08 size / 2**refinement`` on the curve, growing by 0.5 per
      unit distance from it. New vertices lie on the analytic surface. The clamp edge is a
      stress singularity (displacement ~ r^(1/2)): it dominates the error, which converges at
      first order in ``h_e`` (the rest of the mesh matters little: halving the growth rate
      changes the solution by 5e-5).
    * Volume: TetGen quality mesh (radius-edge ratio 1.5, dihedral angles >= 12 degrees,
      interior tetrahedra no larger than the base surface's triangles) that keeps the surface as
      given; made isoparametric (``MeshTet2``: mid-edge nodes of boundary edges on the analytic
      surface, O(h^3) geometry; the few flat boundary tetrahedra that this would fold keep
      straight edges).
    * Discretization: ``ElementVector(ElementTetP2())``; ``u = 0`` on every boundary node with
      ``x <= x_clamp``; the traction integrated over the curved boundary facets with the field
      evaluated at the quadrature points. Linear fields are reproduced exactly and a smooth
      (Kelvin) solution converges at about h^3 (tests/test_fem_reference.py).
    * Solver: conjugate gradients preconditioned by a two-level p-multigrid (quadratic ->
      linear elements on the same mesh, Chebyshev/block-Jacobi smoothing, the linear coarse
      problem factorized by SuperLU), 20-40 iterations to a 1e-10 residual; SuperLU alone for
      tiny systems.
    * Output: the displacement at arbitrary query points (e.g. the vertices of a BEM mesh of
      the same shape, which lie on the analytic surface, within O(h^3) of the curved FEM
      boundary) is read from the quadratic trace on the nearest curved boundary facet.
    * Optionally (``extrapolate=True``) Richardson extrapolation of two levels, ``2 u_k - u_k-1``.

    The FEM solution is computed for ``E = 1`` and cached on disk with :mod:`mjbem.bem.cache`;
    displacement scales exactly with ``1 / E``.

Limits
    Pure-displacement FEM is not defined at ``nu = 0.5`` (the Lame constant lambda is infinite)
    and locks as ``nu -> 0.5``; quadratic tetrahedra are accurate up to about ``nu = 0.49``. A
    ``ValueError`` is raised for ``nu >= 0.4999``. The mixed Taylor-Hood P2-P1 solver for nu up to
    0.5 is :func:`mjbem.reference.taylor_hood.solve_elasticity_mixed` (the organ reference,
    :mod:`mjbem.reference.organ_patch`, uses it); this clamped benchmark stays displacement-only.

Convergence (``python -m mjbem.reference.fem``): see :func:`convergence_study` and the table
above :data:`DEFAULT_REFINEMENT`.

The BEM side (:func:`bem_vs_fem_error`)
    The continuum problem holds exactly ``x <= x_clamp``. A BEM mesh must conform to the clamp
    curve to solve that problem (the BEM holds vertices, hence whole triangles): on a plain
    geodesic mesh the held region ends up to an edge short of the plane, which makes the BEM
    6-7 % too soft (and erratically so under refinement). On a conforming uniform mesh the BEM
    is too stiff instead, because linear elements resolve the clamp edge's singularity poorly
    on a uniform mesh (6.7 % at 830 vertices, 4.4 % at 1248). ``surface(m, graded=True)``
    conforms and is refined towards the clamp curve, as the FEM's surface is: 2.3 % at 746
    vertices and 1.7 % at 1212 (nu = 0.3; see :data:`BEM_CLAMP_EDGE_RATIO`).

Example
-------
>>> problem = ClampPatchProblem("organ")                                # doctest: +SKIP
>>> v, f = problem.surface(8, graded=True)                              # doctest: +SKIP
>>> u = reference_displacement(problem, 1e5, 0.45, v)                   # doctest: +SKIP
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from functools import cached_property

import numpy as np

from mjbem._optional import require
from mjbem.surfaces.refine import BISECT_SLACK, bisect, edges_of, mean_edge, split_faces
from mjbem.surfaces.shapes import geodesic_sphere, organ_like, organ_map

__all__ = [
    "ClampPatchProblem",
    "FemSolution",
    "solve_fem",
    "fem_solution",
    "reference_displacement",
    "bem_vs_fem_error",
    "convergence_study",
    "DEFAULT_REFINEMENT",
    "NU_MAX",
    "BEM_CLAMP_EDGE_RATIO",
    "BEM_GRADING",
]

#: Clamp-edge refinement level of :func:`reference_displacement` by default: edges of 0.25 mm
#: at the clamp curve of a 10 cm body. The FEM converges at first order in that edge length;
#: ``python -m mjbem.reference.fem`` (relative L2 change at the free vertices of the 1212-vertex
#: BEM mesh from the previous level; 2 shared cores):
#:
#: ======  ====  =====  ==========  =====  ==========  ============  ===========
#: shape   nu    level  unknowns    tets   3 -> 4      4 -> 5        time (s)
#: ======  ====  =====  ==========  =====  ==========  ============  ===========
#: sphere  0.30  5      480 255     120k   2.5e-3      1.4e-3        78-91
#: sphere  0.45  5      480 255     120k   2.7e-3      1.5e-3        117
#: organ   0.30  5      271 875      68k   3.7e-3      1.9e-3        126-152
#: organ   0.45  5      271 875      68k   4.1e-3      2.1e-3        126
#: ======  ====  =====  ==========  =====  ==========  ============  ===========
#:
#: (sphere, nu = 0.3, level 5 -> 6: 7.8e-4.) So level 5 is within about 0.15-0.25 % of the
#: converged displacement; ``extrapolate=True`` (levels 4 and 5) within about 0.05-0.1 %.
#: Peak memory below 3 GB.
DEFAULT_REFINEMENT = 5

#: Largest Poisson ratio the pure-displacement FEM accepts (see the module docstring).
NU_MAX = 0.4999

#: Bumped whenever a change alters the cached FEM numbers.
_METHOD_VERSION = "fem-p2-iso-conforming-3"

#: Frequency of the surface sampled to locate the body's x extent and the load centre.
_EXTENT_FREQUENCY = 32

#: Geodesic frequency of the FEM's base surface mesh (before grading towards the clamp).
_BASE_FREQUENCY = 8
#: Edge length at the clamp curve: ``_CLAMP_EDGE_SIZE * size / 2**refinement``.
_CLAMP_EDGE_SIZE = 0.08
#: Growth of the target edge length per unit distance from the clamp plane.
_GRADING = 0.5
#: A point is on the clamp curve when |x - x_clamp| is below this fraction of the body size.
_ON_CURVE_TOL = 1e-10
#: Smallest acceptable 2 area / longest edge^2 of a FEM surface triangle (equilateral: 0.87).
_MIN_TRIANGLE_QUALITY = 0.05

#: Graded BEM meshes (``ClampPatchProblem.surface(m, graded=True)``): edge length on the clamp
#: curve as a fraction of the base mesh's mean edge, and its growth per unit distance from the
#: clamp plane. Organ, nu = 0.3, relative L2 error against the FEM reference at the free vertices
#: (``python -m mjbem.bench bem``), for base frequencies 4, 5, 6, 7, 8, 11:
#: 415 vertices 4.2 %, 573: 2.9 %, 746: 2.3 %, 966: 1.9 %, 1212: 1.7 %, 2055: 1.2 % (order
#: about 1.6 in the mesh size; 280: 6.0 %, 2395: 1.0 %). Uniform conforming meshes, too stiff:
#: 830 vertices 6.7 %, 1248: 4.4 %, 1730: 3.5 %, 2604: 2.9 %. Uniform meshes held at whole
#: vertices (not conforming), too soft: 812: 6.2 %, 1212: 6.8 %, 1692: 7.0 %, 2562: 3.6 %
#: (erratic: the gap between the held vertices and the clamp plane decides).
BEM_CLAMP_EDGE_RATIO = 0.3
BEM_GRADING = 1.0

#: Largest interior tetrahedron: a regular one whose edge is this times the base surface edge.
_INTERIOR_SIZE = 1.0
#: Curved elements whose Jacobian falls below this fraction of the straight one get straight
#: edges (see :func:`_untangle`).
_MIN_JACOBIAN_RATIO = 0.1
#: TetGen quality switches: radius-edge ratio and minimum dihedral angle (degrees).
_TETGEN_MINRATIO = 1.5
_TETGEN_MINDIHEDRAL = 12.0

#: Quadrature orders: volume stiffness (exact for affine P2) and surface traction.
_INTORDER_VOLUME = 2
_INTORDER_TRACTION = 6

#: Systems with more unknowns than this are solved by p-multigrid PCG instead of SuperLU (which
#: needs ~10 s for 11k quadratic-tetrahedron unknowns here, where PCG needs ~1 s).
_DIRECT_MAX_DOFS = 3_000

#: Relative residual at which PCG stops (far below the discretization error, ~1e-3).
_PCG_RTOL = 1e-10
_PCG_MAXITER = 1000
#: Chebyshev smoother: polynomial degree and the lower end of its interval (fraction of lambda_max).
_CHEBYSHEV_DEGREE = 3
_CHEBYSHEV_LOWER = 1.0 / 15.0


# --------------------------------------------------------------------------------------------
# The benchmark problem
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ClampPatchProblem:
    """Clamped body with a smooth Gaussian patch load: the BEM-vs-FEM benchmark.

    Parameters
    ----------
    shape : {"sphere", "organ"}
        ``"sphere"``: :func:`mjbem.surfaces.shapes.geodesic_sphere` of radius ``size / 2``;
        ``"organ"``: :func:`mjbem.surfaces.shapes.organ_like` of length ``size``.
    size : float
        Length of the body along x (m); 0.1 by default (a 5 cm radius sphere, a 10 cm organ).
    clamp_fraction : float
        Fraction of the body's x extent, from its leftmost point, that is held (``u = 0``).
    width_fraction : float
        Gaussian patch width ``w = width_fraction * size``.
    p0 : float
        Peak traction magnitude (Pa).
    direction : (3,) tuple of float
        Traction direction (normalized on use); the default pushes into the far end of both
        shapes (``d . n ~ -0.8`` there) with a shear component along y and z.
    """

    shape: str = "organ"
    size: float = 0.1
    clamp_fraction: float = 0.22
    width_fraction: float = 0.2
    p0: float = 1.0e3
    direction: tuple[float, float, float] = (-0.8, 0.36, 0.48)

    def __post_init__(self):
        if self.shape not in ("sphere", "organ"):
            raise ValueError(f"shape must be 'sphere' or 'organ', got {self.shape!r}")
        if not (self.size > 0 and 0 < self.clamp_fraction < 1 and self.width_fraction > 0):
            raise ValueError(
                f"need size > 0, 0 < clamp_fraction < 1, width_fraction > 0; got size={self.size}, "
                f"clamp_fraction={self.clamp_fraction}, width_fraction={self.width_fraction}"
            )
        d = np.asarray(self.direction, dtype=float)
        if d.shape != (3,) or not np.all(np.isfinite(d)) or np.linalg.norm(d) == 0:
            raise ValueError(f"direction must be a non-zero 3-vector, got {self.direction!r}")

    # -- geometry ------------------------------------------------------------------------------

    def surface(self, frequency: int, *, conforming: bool = False, graded: bool = False
                ) -> tuple[np.ndarray, np.ndarray]:
        """Closed outward triangle mesh of the body at geodesic ``frequency`` (for the BEM).

        Parameters
        ----------
        frequency : int
            Geodesic frequency (``10 m^2 + 2`` vertices; with ``graded``, that of the base mesh).
        conforming : bool
            Make the mesh conform to the clamp curve (:func:`_conform_to_clamp`: of each edge
            crossing the clamp plane the nearer endpoint is moved onto it, or the edge is split
            there; a few percent more vertices). Then ``clamped(vertices)`` holds exactly the
            triangles inside the clamp. Without it, the held region of a vertex-defined clamp
            ends up to an edge length short of the plane, and the benchmark is sensitive to
            that: moving the clamp plane by 1 mm changes the displacement by 6.5 %.
        graded : bool
            Conforming, and refined towards the clamp curve (:func:`_graded_mesh`, as the FEM's
            surface): the geodesic mesh of ``frequency`` mapped onto the body (mean edge
            ``h0``), bisected to edges of :data:`BEM_CLAMP_EDGE_RATIO` ``h0`` on the clamp curve,
            growing by :data:`BEM_GRADING` per unit distance from it up to ``h0``. The clamp
            edge is a stress singularity (traction ~ r^(-1/2)) that linear elements resolve
            poorly on a uniform mesh; see :data:`BEM_CLAMP_EDGE_RATIO` for the effect, and
            :meth:`graded_frequency` for the frequency that gives a vertex count.

        Returns
        -------
        vertices : (n, 3) float
            Points on the analytic surface (m); ``n = 10 m^2 + 2`` unless ``conforming`` or
            ``graded``.
        faces : (f, 3) int
        """
        if graded:
            unit, faces = geodesic_sphere(frequency)
            h0 = mean_edge(self.surface_map(unit), faces)
            vertices, faces, _ = _graded_mesh(self, frequency, BEM_CLAMP_EDGE_RATIO * h0,
                                              BEM_GRADING)
            return vertices, faces
        if self.shape == "sphere":
            vertices, faces = geodesic_sphere(frequency, 0.5 * self.size)
        else:
            vertices, faces = organ_like(frequency, self.size)
        if not conforming:
            return vertices, faces
        unit = self._preimages(frequency, vertices)
        unit, faces = _conform_to_clamp(self, unit, faces)
        return self.surface_map(unit), faces

    def graded_frequency(self, n_vertices: int) -> int:
        """The base frequency whose ``surface(frequency, graded=True)`` has the vertex count
        nearest ``n_vertices`` (for the organ: 3 -> 280, 6 -> 746, 8 -> 1212, 11 -> 2055)."""
        if not n_vertices >= 12:
            raise ValueError(f"need at least 12 vertices, got {n_vertices}")
        best, best_gap = 1, np.inf
        for frequency in range(1, 200):
            n = len(self.surface(frequency, graded=True)[0])
            if abs(n - n_vertices) < best_gap:
                best, best_gap = frequency, abs(n - n_vertices)
            if n >= n_vertices:
                return best
        return best

    def _preimages(self, frequency: int, vertices: np.ndarray) -> np.ndarray:
        """Unit-sphere points that :meth:`surface_map` takes to ``surface(frequency)``."""
        if self.shape == "sphere":
            return vertices / (0.5 * self.size)
        from mjbem.surfaces import shapes

        unit = shapes.organ_like_parameters(frequency)
        if not np.allclose(self.surface_map(unit), vertices, rtol=0, atol=1e-12 * self.size):
            raise RuntimeError("cannot recover the parameters of organ_like's vertices")
        return unit

    def surface_map(self, unit: np.ndarray) -> np.ndarray:
        """Map points of the unit sphere, ``(m, 3)``, onto the body's analytic surface (m)."""
        unit = np.asarray(unit, dtype=float)
        if self.shape == "sphere":
            return 0.5 * self.size * unit
        return organ_map(unit, self.size)

    @cached_property
    def _extent(self) -> tuple[float, float, np.ndarray]:
        # Sampled on the mapped geodesic sphere (not on self.surface, whose vertex placement
        # may change): the definition of the problem must not.
        vertices = self.surface_map(geodesic_sphere(_EXTENT_FREQUENCY)[0])
        x = vertices[:, 0]
        return float(x.min()), float(x.max()), vertices[np.argmax(x)].copy()

    @property
    def x_clamp(self) -> float:
        """The clamp plane: points with ``x < x_clamp`` are held (m)."""
        x_min, x_max, _ = self._extent
        return x_min + self.clamp_fraction * (x_max - x_min)

    @property
    def centre(self) -> np.ndarray:
        """Load centre ``c``: the surface point of largest x, (3,) float (m)."""
        return self._extent[2].copy()

    @property
    def width(self) -> float:
        """Gaussian width ``w`` of the patch load (m)."""
        return self.width_fraction * self.size

    @property
    def unit_direction(self) -> np.ndarray:
        """The traction direction ``d``, (3,) unit vector."""
        d = np.asarray(self.direction, dtype=float)
        return d / np.linalg.norm(d)

    # -- boundary conditions -------------------------------------------------------------------

    def clamped(self, points: np.ndarray) -> np.ndarray:
        """Which points are held: ``x <= x_clamp`` (to round-off: points put on the clamp curve
        by ``surface(..., conforming=True)`` are held).

        Parameters
        ----------
        points : (m, 3) float

        Returns
        -------
        (m,) bool
        """
        points = np.asarray(points, dtype=float)
        return points[..., 0] <= self.x_clamp + _ON_CURVE_TOL * self.size

    def traction(self, points: np.ndarray) -> np.ndarray:
        """The patch traction ``p0 exp(-(|y - c| / w)^2) d`` at ``points``.

        Parameters
        ----------
        points : (m, 3) float
            Positions (m); any shape ``(..., 3)`` is accepted.

        Returns
        -------
        (m, 3) float
            Traction (Pa). It is defined everywhere; it is only applied outside the clamp.
        """
        points = np.asarray(points, dtype=float)
        r2 = np.sum((points - self.centre) ** 2, axis=-1) / self.width**2
        return (self.p0 * np.exp(-r2))[..., None] * self.unit_direction

    def key(self) -> dict:
        """The problem's parameters, for cache keys and reports."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}


# --------------------------------------------------------------------------------------------
# Meshing: graded surface, TetGen, isoparametric P2 geometry
# --------------------------------------------------------------------------------------------


def _on_clamp_curve(problem: ClampPatchProblem, vertices: np.ndarray) -> np.ndarray:
    """Which points lie on the clamp plane (to round-off)."""
    return np.abs(vertices[:, 0] - problem.x_clamp) <= _ON_CURVE_TOL * problem.size


def _clamp_side(problem: ClampPatchProblem, vertices: np.ndarray) -> np.ndarray:
    """``x - x_clamp``, set to exactly 0 on the clamp curve."""
    g = vertices[:, 0] - problem.x_clamp
    return np.where(_on_clamp_curve(problem, vertices), 0.0, g)


def _project_to_clamp(problem: ClampPatchProblem, unit: np.ndarray) -> np.ndarray:
    """Move unit-sphere preimages so that their surface points lie on the clamp plane.

    Newton's method for ``g(s) = F(s)_x - x_clamp = 0`` along the tangential gradient of ``g``
    on the unit sphere (a small, nearly normal-to-the-curve move on the surface).
    """
    x_clamp, step = problem.x_clamp, 1e-6
    s = np.array(unit, dtype=float)
    for _ in range(30):
        g = problem.surface_map(s)[:, 0] - x_clamp
        if np.all(np.abs(g) <= 0.1 * _ON_CURVE_TOL * problem.size):
            return s
        grad = np.empty_like(s)
        for k in range(3):
            d = np.zeros(3)
            d[k] = step
            grad[:, k] = (problem.surface_map(s + d)[:, 0]
                          - problem.surface_map(s - d)[:, 0]) / (2 * step)
        tangent = grad - np.sum(grad * s, axis=1, keepdims=True) * s
        s = s - (g / np.sum(tangent * tangent, axis=1))[:, None] * tangent
        s /= np.linalg.norm(s, axis=1, keepdims=True)
    raise RuntimeError("could not place surface points on the clamp curve")


def _conform_to_clamp(problem: ClampPatchProblem, unit: np.ndarray, faces: np.ndarray):
    """Make the mesh conform to the clamp curve, so the held region is a union of triangles.

    Of each edge that crosses the clamp plane, an endpoint within a quarter of the edge's length
    of the plane is moved onto it (the nearer one); no triangle gets all three vertices on the
    curve. The edges that still cross are split at the crossing (their triangles into two or
    three). Afterwards no edge crosses the plane.
    """
    vertices = problem.surface_map(unit)
    g = _clamp_side(problem, vertices)
    edges, _ = edges_of(faces)
    ga, gb = g[edges[:, 0]], g[edges[:, 1]]
    length = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)
    crossing = (ga * gb) < 0
    near_a = np.abs(ga) <= np.abs(gb)
    nearer = np.where(near_a, edges[:, 0], edges[:, 1])
    gap = np.minimum(np.abs(ga), np.abs(gb))
    snap = np.zeros(len(unit), dtype=bool)
    snap[nearer[crossing & (gap < 0.25 * length)]] = True
    on_curve = g == 0
    while True:  # never three vertices of one triangle on the curve
        full = np.all((snap | on_curve)[faces], axis=1) & np.any(snap[faces], axis=1)
        if not full.any():
            break
        tri = faces[full]
        moved = np.where(snap[tri], np.abs(g[tri]), -1.0)
        snap[tri[np.arange(len(tri)), np.argmax(moved, axis=1)]] = False
    unit = unit.copy()
    if snap.any():
        unit[snap] = _project_to_clamp(problem, unit[snap])
    # Split what still crosses.
    g = _clamp_side(problem, problem.surface_map(unit))
    ga, gb = g[edges[:, 0]], g[edges[:, 1]]
    cut = np.flatnonzero(ga * gb < 0)
    if len(cut) == 0:
        return unit, faces
    t = (ga[cut] / (ga[cut] - gb[cut]))[:, None]
    start = unit[edges[cut, 0]] * (1 - t) + unit[edges[cut, 1]] * t
    start /= np.linalg.norm(start, axis=1, keepdims=True)
    new_vertex = np.full(len(edges), -1)
    new_vertex[cut] = len(unit) + np.arange(len(cut))
    unit = np.vstack([unit, _project_to_clamp(problem, start)])
    return unit, split_faces(faces, new_vertex, problem.surface_map(unit))


def graded_surface(problem: ClampPatchProblem, refinement: int,
                   base_frequency: int | None = None):
    """The FEM's surface: geodesic, conforming to the clamp curve and refined towards it.

    The base mesh (geodesic frequency ``base_frequency``, mean edge ``h0``) is made conforming to
    the clamp curve (:func:`_conform_to_clamp`), then bisected where its edges exceed the target
    length ``min(h0, h_e + 0.5 d)``, with ``h_e = 0.08 size / 2**refinement`` and ``d`` the
    distance from the clamp plane; midpoints of edges on the curve are put back on the curve,
    and a final pass removes the O(h^2) crossings that the curvature of the surface creates.

    Returns
    -------
    vertices : (n, 3) float
        Points on the analytic surface (m).
    faces : (f, 3) int
        Outward triangles.
    unit : (n, 3) float
        The vertices' preimages on the unit sphere (``problem.surface_map(unit) == vertices``).
    """
    base_frequency = _BASE_FREQUENCY if base_frequency is None else int(base_frequency)
    h_edge = _CLAMP_EDGE_SIZE * problem.size / 2.0 ** int(refinement)
    return _graded_mesh(problem, base_frequency, h_edge, _GRADING)


def _graded_mesh(problem: ClampPatchProblem, base_frequency: int, h_edge: float,
                 grading: float):
    """Geodesic mesh of frequency ``base_frequency``, conforming to the clamp curve, bisected
    towards it to edges of ``h_edge`` (m) there, growing by ``grading`` per unit distance from
    the clamp plane up to the base mesh's mean edge ``h0``. Returns ``(vertices, faces, unit)``
    as :func:`graded_surface`."""
    unit, faces = geodesic_sphere(base_frequency)
    vertices = problem.surface_map(unit)
    h0 = mean_edge(vertices, faces)
    x_clamp = problem.x_clamp
    unit, faces = _conform_to_clamp(problem, unit, faces)
    vertices = problem.surface_map(unit)
    for _ in range(64):
        tri = vertices[faces]
        x = tri[..., 0]
        straddles = (x.min(axis=1) < x_clamp) & (x.max(axis=1) > x_clamp)
        distance = np.where(straddles, 0.0, np.abs(x - x_clamp).min(axis=1))
        target = np.minimum(h0, h_edge + grading * distance)
        longest = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=-1).max(axis=1)
        marked = longest > BISECT_SLACK * target
        if not marked.any():
            break
        on_curve = _on_clamp_curve(problem, vertices)
        n_old = len(unit)
        unit, faces, parents = bisect(unit, faces, vertices, marked)
        new_on_curve = on_curve[parents].all(axis=1)
        if new_on_curve.any():
            idx = n_old + np.flatnonzero(new_on_curve)
            unit[idx] = _project_to_clamp(problem, unit[idx])
        vertices = problem.surface_map(unit)
    unit, faces = _conform_to_clamp(problem, unit, faces)
    vertices = problem.surface_map(unit)
    _check_surface(vertices, faces)
    return vertices, faces, unit


def _check_surface(vertices, faces):
    """Every triangle non-degenerate and outward (normal along the position from the body's
    centroid is not required for non-convex shapes: check against the neighbours instead)."""
    tri = vertices[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area2 = np.linalg.norm(normal, axis=1)
    longest = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=-1).max(axis=1)
    quality = area2 / longest**2  # 2 area / longest^2: sqrt(3)/2 for equilateral
    if not quality.min() >= _MIN_TRIANGLE_QUALITY:  # also catches NaN
        raise RuntimeError(f"FEM surface has a degenerate triangle (quality {quality.min():.3g})")
    volume = np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0
    if volume <= 0:
        raise RuntimeError("FEM surface is inward oriented")
    # Adjacent triangles must not fold over (their normals would point apart).
    edges, face_edges = edges_of(faces)
    order = np.argsort(face_edges.ravel(), kind="stable")
    pairs = order.reshape(-1, 2) // 3
    unit_normal = normal / area2[:, None]
    cos = np.einsum("ij,ij->i", unit_normal[pairs[:, 0]], unit_normal[pairs[:, 1]])
    if not cos.min() > 0.0:
        raise RuntimeError(f"FEM surface folds over (dihedral cosine {cos.min():.3g})")


def _tet_mesh(problem: ClampPatchProblem, refinement: int, base_frequency: int | None = None):
    """Isoparametric quadratic tetrahedral mesh of the body; returns ``(MeshTet2, MeshTet1)``."""
    tetgen = require("tetgen", "fem")
    skfem = require("skfem", "fem")

    base_frequency = _BASE_FREQUENCY if base_frequency is None else int(base_frequency)
    vertices, faces, unit = graded_surface(problem, refinement, base_frequency)
    h0 = mean_edge(*problem.surface(base_frequency))
    tg = tetgen.TetGen(vertices, faces.astype(np.int32))
    nodes, tets, *_ = tg.tetrahedralize(
        quality=True,
        nobisect=True,  # keep the analytic surface vertices and triangles as they are
        minratio=_TETGEN_MINRATIO,
        mindihedral=_TETGEN_MINDIHEDRAL,
        # Interior tetrahedra no larger than a regular one of edge _INTERIOR_SIZE * h0.
        fixedvolume=True,
        maxvolume=(_INTERIOR_SIZE * h0) ** 3 / (6.0 * np.sqrt(2.0)),
    )
    if not np.array_equal(nodes[: len(vertices)], vertices):
        raise RuntimeError("TetGen did not keep the surface vertices first and unchanged")
    mesh1 = skfem.MeshTet(np.ascontiguousarray(nodes.T, dtype=float),
                          np.ascontiguousarray(tets.T, dtype=np.int64))
    boundary = mesh1.boundary_facets()
    if boundary.size != len(faces) or mesh1.facets[:, boundary].max() >= len(vertices):
        raise RuntimeError(
            f"TetGen changed the surface: {boundary.size} boundary facets for {len(faces)} "
            "input triangles"
        )
    mesh2 = skfem.MeshTet2.from_mesh(mesh1)
    # Mid-edge nodes of boundary edges onto the analytic surface, through the preimages.
    nv = mesh1.nvertices
    dofs = np.unique(mesh2.dofs.get_facet_dofs(boundary).flatten())
    edge = dofs[dofs >= nv] - nv
    a, b = mesh1.edges[:, edge]
    mid = unit[a] + unit[b]
    mid /= np.linalg.norm(mid, axis=1, keepdims=True)
    on_curve = _on_clamp_curve(problem, vertices)
    along = on_curve[a] & on_curve[b]  # edges along the clamp curve keep their midpoint on it
    if along.any():
        mid[along] = _project_to_clamp(problem, mid[along])
    doflocs = mesh2.doflocs.copy()
    doflocs[:, nv + edge] = problem.surface_map(mid).T
    return _untangle(skfem, mesh2, mesh1, doflocs, nv + edge), mesh1


def p2_mesh(vertices, faces, interior_edge: float, project=None):
    """Isoparametric quadratic tetrahedral mesh of a closed surface that keeps it as given.

    TetGen quality mesh (radius-edge ratio ``_TETGEN_MINRATIO``, dihedral angles >=
    ``_TETGEN_MINDIHEDRAL``, interior tetrahedra no larger than a regular one of edge
    ``interior_edge``); with ``project`` (``project(points (k, 3)) -> (k, 3)``, onto the true
    surface) the mid-edge nodes of boundary edges are moved onto it (elements this would fold
    keep straight edges, :func:`_untangle`).

    Returns
    -------
    mesh : skfem.MeshTet2
        With ``n_straightened``: moved nodes put back on their chords.
    mesh1 : skfem.MeshTet
        Its linear counterpart (same vertices and tetrahedra; the surface vertices first).
    """
    tetgen = require("tetgen", "fem")
    skfem = require("skfem", "fem")
    vertices = np.asarray(vertices, dtype=float)
    tg = tetgen.TetGen(vertices, np.asarray(faces).astype(np.int32))
    nodes, tets, *_ = tg.tetrahedralize(
        quality=True, nobisect=True, minratio=_TETGEN_MINRATIO, mindihedral=_TETGEN_MINDIHEDRAL,
        fixedvolume=True, maxvolume=float(interior_edge) ** 3 / (6.0 * np.sqrt(2.0)))
    if not np.allclose(nodes[: len(vertices)], vertices, rtol=0, atol=1e-12):
        raise RuntimeError("TetGen did not keep the surface vertices first and unchanged")
    mesh1 = skfem.MeshTet(np.ascontiguousarray(nodes.T, dtype=float),
                          np.ascontiguousarray(tets.T, dtype=np.int64))
    boundary = mesh1.boundary_facets()
    if boundary.size != len(faces) or mesh1.facets[:, boundary].max() >= len(vertices):
        raise RuntimeError(f"TetGen changed the surface: {boundary.size} boundary facets for "
                           f"{len(faces)} input triangles")
    mesh2 = skfem.MeshTet2.from_mesh(mesh1)
    if project is None:
        mesh2.n_straightened = 0
        return mesh2, mesh1
    nv = mesh1.nvertices
    dofs = np.unique(mesh2.dofs.get_facet_dofs(boundary).flatten())
    edge = dofs[dofs >= nv] - nv
    a, b = mesh1.edges[:, edge]
    doflocs = mesh2.doflocs.copy()
    doflocs[:, nv + edge] = np.asarray(project(0.5 * (mesh1.p[:, a] + mesh1.p[:, b]).T)).T
    return _untangle(skfem, mesh2, mesh1, doflocs, nv + edge), mesh1


def _untangle(skfem, mesh2, mesh1, doflocs, moved):
    """The curved mesh, with the moved mid-edge nodes of badly distorted elements put back
    on their chords.

    TetGen may leave flat tetrahedra against the surface (four surface vertices, small height);
    curving their edges onto the surface can fold them (Jacobian <= 0 somewhere). Such an element
    (Jacobian below ``_MIN_JACOBIAN_RATIO`` of its straight one at some sample point) gets
    straight edges; the surface there is the chord, an O(h^2) geometry error on a few facets.
    """
    from skfem.quadrature import get_quadrature
    from skfem.refdom import RefTet

    xq, _ = get_quadrature(RefTet, 4)
    corners = np.array([[0.0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    samples = np.hstack([xq, corners, 0.5 * (corners[:, [0, 0, 0, 1, 1, 2]]
                                             + corners[:, [1, 2, 3, 2, 3, 3]])])
    element = skfem.ElementTetP2()
    # Reference gradients of the ten shape functions at the samples, (10, 3, ns).
    grads = np.stack([element.lbasis(samples, i)[1] for i in range(10)])
    element_dofs = mesh2.dofs.element_dofs  # (10, ne): the mesh's own P2 node numbering

    def jacobians(locs):
        df = np.einsum("kae,abs->kbes", locs[:, element_dofs], grads)  # (3, 3, ne, ns)
        return np.linalg.det(np.moveaxis(df, (0, 1), (-2, -1)))  # (ne, ns)

    straight = jacobians(mesh2.doflocs)
    chord = mesh2.doflocs
    is_moved = np.zeros(doflocs.shape[1], dtype=bool)
    is_moved[moved] = True
    for _ in range(10):
        curved = is_moved[element_dofs].any(axis=0)  # straight elements are left as they are
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = jacobians(doflocs[:, :]) / np.abs(straight).mean(axis=1, keepdims=True)
        bad = np.flatnonzero(curved & ~(ratio.min(axis=1) >= _MIN_JACOBIAN_RATIO))
        if len(bad) == 0:
            mesh = skfem.MeshTet2(doflocs, mesh2.t)
            mesh.n_straightened = int((~is_moved[moved]).sum())
            return mesh
        nodes = np.unique(element_dofs[:, bad])
        nodes = nodes[is_moved[nodes]]
        doflocs[:, nodes] = chord[:, nodes]
        is_moved[nodes] = False
    raise RuntimeError("could not untangle the curved FEM mesh")


# --------------------------------------------------------------------------------------------
# Assembly and solvers
# --------------------------------------------------------------------------------------------


def _stiffness(scalar_basis, vector_basis, lam: float, mu: float, chunk: int = 4000):
    """Elasticity stiffness matrix, vectorized over elements (same result as ``asm`` of
    ``skfem.models.elasticity.linear_elasticity``, several times faster).

    With scalar shape functions ``phi_k`` and ``A_klab = int d_a phi_k d_b phi_l``, the block of
    components ``(c, d)`` is ``mu delta_cd A_klaa + mu A_kldc + lambda A_klcd``.
    """
    import scipy.sparse as sp

    grads = np.stack([scalar_basis.basis[k][0].grad for k in range(scalar_basis.Nbfun)])
    dx = scalar_basis.dx
    element_dofs = vector_basis.element_dofs  # (30, ne), local dof 3k + c
    n_elements, nb, n = dx.shape[0], grads.shape[0], vector_basis.N
    eye = np.eye(3)
    total = None
    for start in range(0, n_elements, chunk):
        e = slice(start, min(start + chunk, n_elements))
        g = grads[:, :, e, :]
        a = np.einsum("kaeq,lbeq,eq->eklab", g, g, dx[e], optimize=True)
        trace = np.einsum("eklaa->ekl", a)
        local = mu * trace[..., None, None] * eye + mu * np.swapaxes(a, -1, -2) + lam * a
        local = local.transpose(0, 1, 3, 2, 4).reshape(-1, 3 * nb, 3 * nb)
        d = element_dofs[:, e].T
        rows = np.broadcast_to(d[:, :, None], local.shape).ravel()
        cols = np.broadcast_to(d[:, None, :], local.shape).ravel()
        part = sp.csr_matrix((local.ravel(), (rows, cols)), shape=(n, n))
        total = part if total is None else total + part
    return total


def _prolongation(mesh1, vector_basis):
    """Linear-element (P1) vector dofs -> quadratic ones: vertices copy, mid-edges average."""
    import scipy.sparse as sp

    nv = mesh1.nvertices
    nodal, edge_dofs, edges = vector_basis.nodal_dofs, vector_basis.edge_dofs, mesh1.edges
    rows, cols, vals = [], [], []
    for k in range(3):
        rows.append(nodal[k])
        cols.append(3 * np.arange(nv) + k)
        vals.append(np.ones(nv))
        for j in range(2):
            rows.append(edge_dofs[k])
            cols.append(3 * edges[j] + k)
            vals.append(np.full(edges.shape[1], 0.5))
    rows, cols, vals = map(np.concatenate, (rows, cols, vals))
    return sp.csr_matrix((vals, (rows, cols)), shape=(vector_basis.N, 3 * nv))


class _TwoLevel:
    """Symmetric two-level p-multigrid preconditioner: Chebyshev(block Jacobi) smoothing on the
    quadratic space, Galerkin coarse problem on the linear space solved by SuperLU."""

    def __init__(self, a, prolong):
        from scipy.sparse.linalg import splu

        self.a = a
        keep = np.flatnonzero(np.asarray(abs(prolong).sum(axis=0)).ravel() > 0)
        self.p = prolong[:, keep].tocsr()
        self.pt = self.p.T.tocsr()
        coarse = (self.pt @ a @ self.p).tocsc()
        # COLAMD: 10x faster to factorize here than MMD_AT_PLUS_A, and faster solves.
        self.lu = splu(coarse, permc_spec="COLAMD")
        self.n_coarse = coarse.shape[0]
        # 3x3 block Jacobi: a node's three components are free or fixed together, so the free
        # unknowns come in consecutive triples.
        n = a.shape[0]
        base = 3 * np.arange(n // 3)
        blocks = np.empty((n // 3, 3, 3))
        for i in range(3):
            for j in range(3):
                blocks[:, i, j] = np.asarray(a[base + i, base + j]).ravel()
        self.block_inverse = np.linalg.inv(blocks)
        x = np.random.default_rng(0).standard_normal(n)
        for _ in range(20):  # power iteration for lambda_max(D^-1 A)
            y = self._jacobi(a @ x)
            lam = np.linalg.norm(y) / np.linalg.norm(x)
            x = y / np.linalg.norm(y)
        self.lmax = 1.1 * lam
        self.lmin = _CHEBYSHEV_LOWER * self.lmax

    def _jacobi(self, r):
        return np.einsum("bij,bj->bi", self.block_inverse, r.reshape(-1, 3)).ravel()

    def _smooth(self, x, b):
        theta, delta = 0.5 * (self.lmax + self.lmin), 0.5 * (self.lmax - self.lmin)
        sigma = theta / delta
        rho = 1.0 / sigma
        r = b - self.a @ x
        d = self._jacobi(r) / theta
        for _ in range(_CHEBYSHEV_DEGREE):
            x = x + d
            r = r - self.a @ d
            rho_next = 1.0 / (2.0 * sigma - rho)
            d = rho_next * rho * d + (2.0 * rho_next / delta) * self._jacobi(r)
            rho = rho_next
        return x

    def __call__(self, b):
        x = self._smooth(np.zeros_like(b), b)
        x = x + self.p @ self.lu.solve(self.pt @ (b - self.a @ x))
        return self._smooth(x, b)


def _pcg_p_multigrid(a, b, vector_basis, mesh1, free):
    from scipy.sparse.linalg import LinearOperator, cg

    preconditioner = _TwoLevel(a, _prolongation(mesh1, vector_basis)[free])
    iterations = [0]

    def count(_):
        iterations[0] += 1

    op = LinearOperator(a.shape, matvec=preconditioner, dtype=float)
    x, info = cg(a, b, rtol=_PCG_RTOL, maxiter=_PCG_MAXITER, M=op, callback=count)
    if info != 0:
        raise RuntimeError(f"FEM PCG did not converge in {iterations[0]} iterations (info={info})")
    return x, iterations[0]


# --------------------------------------------------------------------------------------------
# FEM solve
# --------------------------------------------------------------------------------------------


@dataclass
class FemSolution:
    """The FEM surface displacement for ``E = 1``, as a quadratic field on boundary facets.

    Attributes
    ----------
    facet_points : (nf, 6, 3) float
        The six nodes of each curved boundary facet: three vertices, then the mid-edge nodes of
        edges (0,1), (1,2), (2,0) (m).
    facet_u : (nf, 6, 3) float
        Displacement at those nodes for ``E = 1`` Pa (m); scale by ``1 / E``.
    meta : dict
        Sizes and timings of the solve.
    """

    facet_points: np.ndarray
    facet_u: np.ndarray
    meta: dict = field(default_factory=dict)

    def displacement(self, points: np.ndarray, young_modulus: float = 1.0) -> np.ndarray:
        """Displacement at surface ``points``, ``(m, 3)`` -> ``(m, 3)`` (m), for modulus E."""
        points = np.asarray(points, dtype=float).reshape(-1, 3)
        facet, xi, eta, _ = _locate_on_facets(self.facet_points, points)
        shape = _p2_triangle(xi, eta)  # (m, 6)
        return np.einsum("ma,mak->mk", shape, self.facet_u[facet]) / young_modulus

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Distance from ``points`` to the curved FEM boundary, ``(m,)`` (m)."""
        points = np.asarray(points, dtype=float).reshape(-1, 3)
        return _locate_on_facets(self.facet_points, points)[3]


def _check_material(young_modulus: float | None, poisson_ratio: float) -> None:
    if young_modulus is not None and not (np.isfinite(young_modulus) and young_modulus > 0):
        raise ValueError(f"young_modulus must be a positive finite number (Pa), got {young_modulus}")
    if not np.isfinite(poisson_ratio) or poisson_ratio <= -1.0:
        raise ValueError(f"poisson_ratio must be in (-1, {NU_MAX}), got {poisson_ratio}")
    if poisson_ratio >= NU_MAX:
        raise ValueError(
            f"poisson_ratio={poisson_ratio} >= {NU_MAX}: the pure-displacement FEM reference is "
            "undefined at nu = 0.5 (the Lame constant lambda = E nu / ((1 + nu)(1 - 2 nu)) is "
            "infinite) and locks close to it; the mixed u-p solver for nu up to 0.5 is "
            "mjbem.reference.taylor_hood.solve_elasticity_mixed"
        )


def solve_fem(problem: ClampPatchProblem, poisson_ratio: float,
              refinement: int = DEFAULT_REFINEMENT, *, base_frequency: int | None = None,
              solver: str = "auto", verbose: bool = False) -> FemSolution:
    """Solve the benchmark by P2 FEM for ``E = 1`` (no cache; see :func:`fem_solution`).

    Parameters
    ----------
    problem : ClampPatchProblem
    poisson_ratio : float
        In ``(-1, 0.4999)``.
    refinement : int
        Refinement level at the clamp curve: edges of ``0.08 size / 2**refinement`` there (the
        clamp edge is a stress singularity and dominates the discretization error).
    base_frequency : int, optional
        Geodesic frequency of the base surface mesh (default ``_BASE_FREQUENCY`` = 8).
    solver : {"auto", "direct", "pcg"}
        SuperLU, p-multigrid preconditioned CG, or SuperLU up to ``_DIRECT_MAX_DOFS`` unknowns.
    verbose : bool
        Print sizes and timings.

    Returns
    -------
    FemSolution
    """
    _check_material(None, poisson_ratio)
    t0 = time.perf_counter()
    mesh, mesh1 = _tet_mesh(problem, int(refinement), base_frequency)
    mesh_s = time.perf_counter() - t0
    # Held: boundary dofs with x <= x_clamp (to round-off): the surface mesh conforms to the
    # clamp curve, so these are exactly the dofs of the facets inside the clamp.
    x_hold = problem.x_clamp + _ON_CURVE_TOL * problem.size
    sol = solve_elasticity(
        mesh, mesh1, 1.0, poisson_ratio,
        held=lambda x: x[:, 0] <= x_hold,
        traction=lambda x, n: problem.traction(x),
        solver=solver,
    )
    sol.meta.update(problem=problem.key(), refinement=int(refinement),
                    base_frequency=_BASE_FREQUENCY if base_frequency is None else int(base_frequency),
                    mesh_s=mesh_s,
                    method=_METHOD_VERSION, n_straightened=int(getattr(mesh, "n_straightened", 0)))
    if verbose:
        m = sol.meta
        print(
            f"  FEM {problem.shape} nu={poisson_ratio} refinement={refinement}: "
            f"{m['n_tets']} tets, {m['n_free']} unknowns, mesh {mesh_s:.1f} s, "
            f"assembly {m['assembly_s']:.1f} s, {m['solver']} solve {m['solve_s']:.1f} s"
            + (f" ({m['iterations']} iterations)" if m["iterations"] else ""),
            flush=True,
        )
    return sol


def solve_elasticity(mesh, mesh1, young_modulus: float, poisson_ratio: float, *, held,
                     traction, u_held=None, solver: str = "auto",
                     intorder: int | None = None) -> FemSolution:
    """P2 linear elasticity on an (isoparametric) tetrahedral mesh with mixed conditions.

    Parameters
    ----------
    mesh : skfem.MeshTet2
        The quadratic mesh (``mesh1``: its linear counterpart, same vertices and tetrahedra).
    young_modulus, poisson_ratio : float
    held : callable
        ``held(x (m, 3)) -> (m,) bool`` on boundary node locations: those nodes get ``u_held``.
        A boundary facet all of whose six nodes are held carries no traction.
    traction : callable
        ``traction(x (..., 3), n (..., 3)) -> (..., 3)``: the traction (Pa) at quadrature points
        of the other boundary facets, with their outward unit normals.
    u_held : callable, optional
        ``u_held(x (m, 3)) -> (m, 3)``: prescribed displacement of held nodes; 0 by default.
    solver : {"auto", "direct", "pcg"}
    intorder : int, optional
        Volume quadrature order (default ``_INTORDER_VOLUME`` = 2: exact for straight P2
        elements; curved ones need 4 to reproduce linear fields to round-off, 2 gives ~1e-6).

    Returns
    -------
    FemSolution
        Boundary trace of the solution, with sizes and timings in ``meta``.
    """
    _check_material(young_modulus, poisson_ratio)
    if solver not in ("auto", "direct", "pcg"):
        raise ValueError(f"solver must be 'auto', 'direct' or 'pcg', got {solver!r}")
    skfem = require("skfem", "fem")
    from skfem.models.elasticity import lame_parameters

    t0 = time.perf_counter()
    intorder = _INTORDER_VOLUME if intorder is None else int(intorder)
    element = skfem.ElementVector(skfem.ElementTetP2())
    basis = skfem.Basis(mesh, element, intorder=intorder)
    scalar_basis = skfem.Basis(mesh, skfem.ElementTetP2(), intorder=intorder)
    lam, mu = lame_parameters(young_modulus, poisson_ratio)
    stiffness = _stiffness(scalar_basis, basis, lam, mu)

    fixed, u = _held_dofs(basis, held, u_held)
    load = _traction_load(mesh, mesh1, basis, held, traction)
    free = np.setdiff1d(np.arange(basis.N), fixed)
    k_ff = stiffness[free][:, free].tocsr()
    f_f = load[free] - stiffness[free][:, fixed] @ u[fixed]
    del stiffness
    assembly_s = time.perf_counter() - t0

    t0 = time.perf_counter()
    method = solver
    if method == "auto":
        method = "direct" if len(free) <= _DIRECT_MAX_DOFS else "pcg"
    if method == "direct":
        from scipy.sparse.linalg import spsolve

        u_f, iterations = spsolve(k_ff.tocsc(), f_f, permc_spec="MMD_AT_PLUS_A"), 0
    else:
        u_f, iterations = _pcg_p_multigrid(k_ff, f_f, basis, mesh1, free)
    solve_s = time.perf_counter() - t0
    u[free] = u_f
    if not np.all(np.isfinite(u)):
        raise RuntimeError("FEM solve produced non-finite displacements")

    facet_points, facet_u = _boundary_trace(mesh, mesh1, basis, u)
    meta = dict(
        poisson_ratio=float(poisson_ratio), young_modulus=float(young_modulus),
        n_tets=int(mesh.t.shape[1]), n_vertices=int(mesh1.nvertices),
        n_surface_triangles=int(len(facet_points)), n_dofs=int(basis.N), n_free=int(len(free)),
        nnz=int(k_ff.nnz), solver=method, iterations=int(iterations), assembly_s=assembly_s,
        solve_s=solve_s, work=float(load @ u),  # external work f . u (twice the energy if u_held = 0)
    )
    return FemSolution(facet_points, facet_u, meta)


def _held_dofs(basis, held, u_held):
    """The held degrees of freedom of a vector P2 basis and their prescribed values.

    Boundary nodes (vertices and mid-edge nodes) are held, all three components together, where
    ``held(locations (m, 3)) -> (m,) bool`` says so; ``u_held(locations) -> (m, 3)`` (or None:
    zero) gives their displacement.

    Returns
    -------
    fixed : (k,) int
        Held dofs.
    u : (basis.N,) float
        Zero except the prescribed values on ``fixed``.
    """
    boundary_dofs = np.unique(basis.get_dofs().flatten())
    node_dofs = boundary_dofs.reshape(-1, 3)  # consecutive component triples
    if not np.all(node_dofs == node_dofs[:, :1] + np.arange(3)):
        raise RuntimeError("unexpected degree-of-freedom layout")
    locations = basis.doflocs[:, node_dofs[:, 0]].T
    is_held = np.asarray(held(locations), dtype=bool)
    u = np.zeros(basis.N)
    if u_held is not None and is_held.any():
        u[node_dofs[is_held]] = np.asarray(u_held(locations[is_held]), dtype=float)
    return node_dofs[is_held].ravel(), u


def _traction_load(mesh, mesh1, basis, held, traction):
    """Load vector of a traction field on the curved boundary facets not entirely held.

    Integrated directly on the six-node facets (quadrature of degree 6 on each, the field
    evaluated at the mapped points, ``n dS = x_xi x x_eta``), which avoids inverting the
    isoparametric element maps.
    """
    points, dofs, opposite = _boundary_facets(mesh, mesh1, basis)
    node_held = np.asarray(held(points.reshape(-1, 3)), dtype=bool).reshape(-1, 6)
    loaded = ~node_held.all(axis=1)  # a facet with any free node carries its traction
    points, dofs, opposite = points[loaded], dofs[loaded], opposite[loaded]
    xq, wq, n, x, normal_area = facet_quadrature(points, opposite)
    area = np.linalg.norm(normal_area, axis=-1)
    t = np.asarray(traction(x, normal_area / area[..., None]), dtype=float)  # (f, q, 3)
    local = np.einsum("fqk,qa,fq,q->fak", t, n, area, wq)  # (f, 6, 3)
    load = np.zeros(basis.N)
    np.add.at(load, dofs.ravel(), local.ravel())
    return load


def facet_quadrature(points, opposite):
    """The degree-6 rule on six-node boundary facets ``points (f, 6, 3)``: reference points
    ``xq (2, q)`` and weights ``wq (q,)``, the P2 shape functions there ``(q, 6)``, the mapped
    points ``(f, q, 3)`` and ``n dS = x_xi x x_eta (f, q, 3)`` oriented outwards (away from
    ``opposite (f, 3)``, the owning tetrahedron's vertex opposite each facet)."""
    from skfem.quadrature import get_quadrature
    from skfem.refdom import RefTri

    xq, wq = get_quadrature(RefTri, _INTORDER_TRACTION)
    n, dxi, deta = _p2_triangle(xq[0], xq[1], derivatives=True)  # (q, 6)
    x = np.einsum("qa,fak->fqk", n, points)
    normal_area = np.cross(np.einsum("qa,fak->fqk", dxi, points),
                           np.einsum("qa,fak->fqk", deta, points))
    outward = np.sign(np.einsum("fk,fk->f", normal_area[:, 0], _corner_mean(points) - opposite))
    normal_area *= outward[:, None, None]
    return xq, wq, n, x, normal_area


def _corner_mean(points):
    """Centroid of the three corners of six-node facets, ``(f, 3)``."""
    return points[:, :3].mean(axis=1)


def _boundary_facets(mesh, mesh1, basis):
    """Six-node boundary facets: node positions ``(f, 6, 3)``, their vector dofs ``(f, 6, 3)``
    (corners, then the mid-nodes of sides 01, 12, 20) and the opposite vertex of the owning
    tetrahedron ``(f, 3)``."""
    nv = mesh1.nvertices
    bf = mesh1.boundary_facets()
    fv = mesh1.facets[:, bf].T  # (nf, 3)
    edges = np.sort(mesh1.edges, axis=0)
    edge_key = edges[0].astype(np.int64) * nv + edges[1]
    order = np.argsort(edge_key)
    sides = np.sort(np.stack([fv, np.roll(fv, -1, axis=1)], axis=-1), axis=-1)
    side_key = sides[..., 0].astype(np.int64) * nv + sides[..., 1]
    side_edge = order[np.clip(np.searchsorted(edge_key[order], side_key), 0, len(order) - 1)]
    if not np.array_equal(edge_key[side_edge], side_key):
        raise RuntimeError("boundary facet edges not found in the mesh")
    dofs = np.concatenate([basis.nodal_dofs[:, fv], basis.edge_dofs[:, side_edge]], axis=-1)
    points = np.concatenate([mesh.doflocs[:, fv], mesh.doflocs[:, nv + side_edge]], axis=-1)
    tet = mesh1.t[:, mesh1.f2t[0, bf]].T  # (nf, 4)
    other = tet[~(tet[:, :, None] == fv[:, None, :]).any(axis=2)]
    if other.shape != (len(bf),):
        raise RuntimeError("could not find the tetrahedra that own the boundary facets")
    return (np.ascontiguousarray(np.moveaxis(points, 0, -1)),
            np.ascontiguousarray(np.moveaxis(dofs, 0, -1)), mesh1.p[:, other].T)


def _boundary_trace(mesh, mesh1, basis, u):
    """Nodes and displacement of the six-node boundary facets, ``(nf, 6, 3)`` each."""
    points, dofs, _ = _boundary_facets(mesh, mesh1, basis)
    return points, np.ascontiguousarray(u[dofs])


def _p2_triangle(xi, eta, derivatives: bool = False):
    """Quadratic Lagrange triangle shape functions (vertices, then mid-sides 01, 12, 20)."""
    l0, l1, l2 = 1.0 - xi - eta, xi, eta
    n = np.stack([l0 * (2 * l0 - 1), l1 * (2 * l1 - 1), l2 * (2 * l2 - 1),
                  4 * l0 * l1, 4 * l1 * l2, 4 * l2 * l0], axis=-1)
    if not derivatives:
        return n
    zero = np.zeros_like(l0)
    dxi = np.stack([1 - 4 * l0, 4 * l1 - 1, zero, 4 * (l0 - l1), 4 * l2, -4 * l2], axis=-1)
    deta = np.stack([1 - 4 * l0, zero, 4 * l2 - 1, -4 * l1, 4 * l1, 4 * (l0 - l2)], axis=-1)
    return n, dxi, deta


def _clamp_to_triangle(xi, eta):
    """Pull reference coordinates back into the triangle (exact enough near it)."""
    xi = np.clip(xi, 0.0, 1.0)
    eta = np.clip(eta, 0.0, 1.0)
    scale = 1.0 / np.maximum(xi + eta, 1.0)
    return xi * scale, eta * scale


def _dot(a, b):
    return np.einsum("...k,...k", a, b)


def _locate_on_facets(facet_points, points, candidates: int = 8, newton_steps: int = 4):
    """Closest point on the curved six-node facets: facet index, (xi, eta) and distance.

    The ``candidates`` facets with the nearest centroids are tried; on each, the closest point
    of the flat triangle of its vertices starts a few Gauss-Newton steps on the curved facet.
    """
    from scipy.spatial import cKDTree

    k = min(candidates, len(facet_points))
    _, cand = cKDTree(facet_points[:, :3].mean(axis=1)).query(points, k=k)
    cand = cand.reshape(len(points), k)
    nodes = facet_points[cand]  # (m, k, 6, 3)
    p = points[:, None, :]
    a = nodes[..., 0, :]
    e1, e2, d = nodes[..., 1, :] - a, nodes[..., 2, :] - a, p - a
    g11, g12, g22 = _dot(e1, e1), _dot(e1, e2), _dot(e2, e2)
    r1, r2 = _dot(e1, d), _dot(e2, d)
    det = g11 * g22 - g12**2
    xi, eta = _clamp_to_triangle((g22 * r1 - g12 * r2) / det, (g11 * r2 - g12 * r1) / det)
    for _ in range(newton_steps):
        n, dxi, deta = _p2_triangle(xi, eta, derivatives=True)
        x = np.einsum("mka,mkaj->mkj", n, nodes)
        j1 = np.einsum("mka,mkaj->mkj", dxi, nodes)
        j2 = np.einsum("mka,mkaj->mkj", deta, nodes)
        r = p - x
        g11, g12, g22 = _dot(j1, j1), _dot(j1, j2), _dot(j2, j2)
        b1, b2 = _dot(j1, r), _dot(j2, r)
        det = g11 * g22 - g12**2
        xi, eta = _clamp_to_triangle(xi + (g22 * b1 - g12 * b2) / det,
                                     eta + (g11 * b2 - g12 * b1) / det)
    x = np.einsum("mka,mkaj->mkj", _p2_triangle(xi, eta), nodes)
    dist = np.linalg.norm(p - x, axis=-1)
    best = np.argmin(dist, axis=1)
    rows = np.arange(len(points))
    return cand[rows, best], xi[rows, best], eta[rows, best], dist[rows, best]


# --------------------------------------------------------------------------------------------
# Cache and public entry points
# --------------------------------------------------------------------------------------------


def _cache_key(problem: ClampPatchProblem, poisson_ratio: float, refinement: int,
               base_frequency: int | None = None) -> str:
    from mjbem.bem import cache

    base_frequency = _BASE_FREQUENCY if base_frequency is None else int(base_frequency)
    p = problem.key()
    digest = cache.cache_key(
        "fem-reference", _METHOD_VERSION, p["shape"], float(p["size"]),
        float(p["clamp_fraction"]), float(p["width_fraction"]), float(p["p0"]),
        [float(v) for v in p["direction"]], float(problem.x_clamp),
        [float(v) for v in problem.centre], float(poisson_ratio), int(refinement),
        base_frequency, _CLAMP_EDGE_SIZE, _GRADING, BISECT_SLACK, _INTERIOR_SIZE,
        _MIN_JACOBIAN_RATIO, _TETGEN_MINRATIO,
        _TETGEN_MINDIHEDRAL,
        _INTORDER_VOLUME, _INTORDER_TRACTION,
    )
    return f"fem-{digest}"


def fem_solution(problem: ClampPatchProblem, poisson_ratio: float,
                 refinement: int = DEFAULT_REFINEMENT, *, base_frequency: int | None = None,
                 use_cache: bool = True, verbose: bool = False) -> FemSolution:
    """The FEM solution of ``problem`` for ``E = 1`` (see :func:`solve_fem`), cached on disk
    with :mod:`mjbem.bem.cache` (``$MJBEM_CACHE_DIR`` or ``~/.cache/mjbem``)."""
    from mjbem.bem import cache

    _check_material(None, poisson_ratio)
    key = _cache_key(problem, poisson_ratio, refinement, base_frequency)
    if use_cache:
        entry = cache.load(key)
        if entry is not None:
            arrays, meta = entry
            return FemSolution(arrays["facet_points"], arrays["facet_u"], meta)
    sol = solve_fem(problem, poisson_ratio, refinement, base_frequency=base_frequency,
                    verbose=verbose)
    if use_cache:
        cache.store(key, {"facet_points": sol.facet_points, "facet_u": sol.facet_u}, sol.meta)
    return sol


def reference_displacement(problem: ClampPatchProblem, young_modulus: float, poisson_ratio: float,
                           points: np.ndarray, *, refinement: int = DEFAULT_REFINEMENT,
                           extrapolate: bool = False, base_frequency: int | None = None,
                           use_cache: bool = True, verbose: bool = False) -> np.ndarray:
    """FEM reference displacement of ``problem`` at surface ``points``.

    Parameters
    ----------
    problem : ClampPatchProblem
    young_modulus : float
        E (Pa), > 0. The solution is computed (and cached) for E = 1 and divided by E.
    poisson_ratio : float
        nu in (-1, 0.4999); see the module docstring for nu = 0.5.
    points : (m, 3) float
        Query points on the analytic surface (m), e.g. BEM mesh vertices from
        ``problem.surface(frequency)``.
    refinement : int
        Clamp-edge refinement level (edges of ``0.08 size / 2**refinement`` at the clamp curve);
        :data:`DEFAULT_REFINEMENT` is within about 0.2 % of the converged displacement.
    extrapolate : bool
        Richardson-extrapolate levels ``refinement - 1`` and ``refinement`` with the observed
        first-order convergence (``2 u_k - u_(k-1)``): about 4x more accurate, twice the cost.
    base_frequency : int, optional
        Geodesic frequency of the FEM's base surface (default 8).
    use_cache : bool
        Read and write the on-disk cache.

    Returns
    -------
    (m, 3) float
        Displacement (m).
    """
    _check_material(young_modulus, poisson_ratio)
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3 or not np.all(np.isfinite(points)):
        raise ValueError(f"points must be a finite (m, 3) array, got shape {points.shape}")
    kwargs = dict(base_frequency=base_frequency, use_cache=use_cache, verbose=verbose)
    u = fem_solution(problem, poisson_ratio, refinement, **kwargs).displacement(points)
    if extrapolate:
        coarse = fem_solution(problem, poisson_ratio, refinement - 1, **kwargs)
        u = 2.0 * u - coarse.displacement(points)
    return u / young_modulus


def relative_l2(u, reference, mask=None) -> float:
    """``|u - reference| / |reference|`` over the rows selected by ``mask`` (all by default)."""
    u, reference = np.asarray(u), np.asarray(reference)
    if mask is not None:
        u, reference = u[mask], reference[mask]
    return float(np.linalg.norm(u - reference) / np.linalg.norm(reference))


def bem_vs_fem_error(problem: ClampPatchProblem, frequency: int, young_modulus: float,
                     poisson_ratio: float, *, refinement: int = DEFAULT_REFINEMENT,
                     extrapolate: bool = False, conforming: bool = False,
                     graded: bool = False, held_edge: str = "auto") -> float:
    """Relative L2 error of the BEM surface displacement against the FEM reference.

    The BEM (:func:`mjbem.bem.operator.solve_mixed`) is solved on ``problem.surface(frequency,
    conforming=conforming, graded=graded)`` with ``fixed = problem.clamped(vertices)``,
    ``u_fixed = 0`` and ``t_free = problem.traction`` at the vertices; the error is
    ``|u_bem - u_fem| / |u_fem|`` over the free vertices. The graded mesh solves the same
    continuum problem as the FEM (the held region is exactly ``x <= x_clamp``) and resolves the
    clamp edge; on a plain mesh the held region ends short of the clamp plane. ``held_edge``:
    the BEM's treatment of the held region's edge (:func:`mjbem.bem.operator.solve_mixed`).
    """
    from mjbem.bem import operator as bem

    vertices, faces = problem.surface(frequency, conforming=conforming, graded=graded)
    fixed = problem.clamped(vertices)
    u_bem, _ = bem.solve_mixed(vertices, faces, fixed, np.zeros_like(vertices),
                               problem.traction(vertices), young_modulus, poisson_ratio,
                               held_edge=held_edge)
    u_fem = reference_displacement(problem, young_modulus, poisson_ratio, vertices,
                                   refinement=refinement, extrapolate=extrapolate)
    return relative_l2(u_bem, u_fem, ~fixed)


# --------------------------------------------------------------------------------------------
# Convergence study: python -m mjbem.reference.fem
# --------------------------------------------------------------------------------------------


def convergence_study(shapes=("sphere", "organ"), poisson_ratios=(0.3, 0.45),
                      refinements=(3, 4, 5), query_frequencies=(9, 11),
                      use_cache: bool = True) -> list[dict]:
    """How the surface displacement changes with the FEM refinement.

    For each shape, nu and refinement level: sizes, times, and the relative L2 change of the
    displacement at the free vertices of the BEM meshes ``problem.surface(m)`` for ``m`` in
    ``query_frequencies``, from the previous level; with three or more levels also the change
    between successive Richardson extrapolations ``2 u_k - u_(k-1)``.
    """
    rows = []
    for shape in shapes:
        problem = ClampPatchProblem(shape)
        queries = {}
        for m in query_frequencies:
            vertices, _ = problem.surface(m)
            queries[m] = (vertices, ~problem.clamped(vertices))
        for nu in poisson_ratios:
            u = []
            for i, level in enumerate(refinements):
                sol = fem_solution(problem, nu, level, use_cache=use_cache, verbose=True)
                u.append({m: sol.displacement(v) for m, (v, _) in queries.items()})
                meta = sol.meta
                row = dict(shape=shape, nu=nu, refinement=level, n_tets=meta["n_tets"],
                           n_free=meta["n_free"], iterations=meta["iterations"],
                           time_s=meta["mesh_s"] + meta["assembly_s"] + meta["solve_s"])
                for m, (_, free) in queries.items():
                    row[f"change_{m}"] = (relative_l2(u[-2][m], u[-1][m], free) if i else None)
                rows.append(row)
            # Richardson: change between the extrapolations of successive pairs.
            for j in range(1, len(refinements) - 1):
                for m, (_, free) in queries.items():
                    a = 2.0 * u[j][m] - u[j - 1][m]
                    b = 2.0 * u[j + 1][m] - u[j][m]
                    rows[-len(refinements) + j + 1][f"richardson_change_{m}"] = relative_l2(a, b, free)
    return rows


def _main(argv=None) -> None:
    import argparse

    parser = argparse.ArgumentParser(
        description="Convergence of the FEM reference of the clamped-body patch-load benchmark.")
    parser.add_argument("--shapes", nargs="+", default=["sphere", "organ"])
    parser.add_argument("--nu", nargs="+", type=float, default=[0.3, 0.45])
    parser.add_argument("--refinements", nargs="+", type=int, default=[3, 4, 5])
    parser.add_argument("--query-frequencies", nargs="+", type=int, default=[9, 11])
    parser.add_argument("--no-cache", action="store_true")
    args = parser.parse_args(argv)
    rows = convergence_study(args.shapes, args.nu, args.refinements, args.query_frequencies,
                             use_cache=not args.no_cache)
    qs = args.query_frequencies
    print("\nRelative L2 change of the surface displacement at the free vertices of the BEM "
          "meshes of frequency " + ", ".join(map(str, qs)) + " from the previous level "
          "(and between successive Richardson extrapolations 2 u_k - u_k-1)")
    head = f"{'shape':7s} {'nu':>5s} {'level':>5s} {'tets':>8s} {'unknowns':>9s} {'time s':>7s}"
    head += "".join(f" {'chg m=' + str(m):>10s}" for m in qs)
    head += "".join(f" {'rich m=' + str(m):>10s}" for m in qs)
    print(head)
    for r in rows:
        line = (f"{r['shape']:7s} {r['nu']:5.2f} {r['refinement']:5d} {r['n_tets']:8d} "
                f"{r['n_free']:9d} {r['time_s']:7.1f}")
        for m in qs:
            c = r[f"change_{m}"]
            line += f" {'' if c is None else f'{c:.2e}':>10s}"
        for m in qs:
            c = r.get(f"richardson_change_{m}")
            line += f" {'' if c is None else f'{c:.2e}':>10s}"
        print(line)


if __name__ == "__main__":
    _main()
