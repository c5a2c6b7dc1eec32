"""A rigid sphere pressed into an elastic body, by FEM with frictionless unilateral contact: the
numerical reference for the physical contact (issue 11; :mod:`mjbem.plugin.patch`).

The problem (:class:`SpherePress`)
    A rigid sphere of radius ``R`` moves along a unit direction ``p`` (into the body) through a
    point ``s`` of the body's surface: at depth ``d`` its centre is ``c = s - (R - d) p`` (it
    touches ``s`` at ``d = 0``), the same pose a mocap probe takes in
    :func:`mjbem.reference.contact.press_tool`. The body is linear elastic (small strain), held
    (``u = 0``) on part of its surface, free elsewhere; the contact is frictionless. A surface
    point ``x`` lies ahead of the sphere by the gap ``g(x) = w.p - sqrt(R^2 - r^2)`` (``w = x - c``,
    ``r`` its distance from the sphere's axis): the body may not move towards the sphere by more,
    ``-p.u(x) <= g(x)``, and the sphere only pushes. The force on the sphere is along ``-p``
    (small strain: the gap and the pressure are measured along the press direction, as in
    Hertz's theory).

The FEM (:func:`press_forces`)
    * Quadratic tetrahedra (displacement-only P2, isoparametric where the surface is curved), on
      a surface mesh refined towards the contact (edges ``h_contact`` over the largest contact
      patch, growing by 0.5 per unit distance) and, on an organ, towards its held region's
      boundary (:func:`organ_surface`).
    * The contact is the mortar one: the pressure is a P1 field on the surface mesh's vertices
      (its hat functions ``psi_v``), and each vertex carries the weighted gap
      ``int psi_v (g + p.u) dA >= 0`` with its nodal force ``lambda_v >= 0`` and complementarity.
      (A node-by-node condition on P2 nodes does not work: the consistent nodal loads of a
      uniform pressure on a quadratic triangle are zero at its corners, so a corner node's sign
      says nothing.)
    * The contact set by a primal-dual active-set iteration, warm-started from the previous
      depth; each active set's equality-constrained problem by conjugate gradients projected
      onto the constraints' null space, preconditioned by the two-level p-multigrid of
      :mod:`mjbem.reference.fem` (built once for the held body) between two projections.
    * Solved for ``E = 1``: with the depth prescribed, the force is proportional to ``E``.

    Not valid past ``d ~ R`` (the gap is the sphere's front surface only), nor at ``nu >= 0.49``
    (quadratic tetrahedra lock; :data:`mjbem.reference.fem.NU_MAX`).

Validation (``tests/test_contact_fem.py``): on the 12 x 12 x 6 cm block bonded on its bottom face
(nu = 0.45), a 5 mm sphere at d = 0.1 / 0.2 / 0.3 R is 0.5 / 0.2 / 0.1 % off the exact sphere
on a half-space (Segedin; 0.99 / 0.98 / 0.97 of Hertz's paraboloid) times Dimitriadis' layer
factor with 0.8 mm patch edges, 0.4 / 0.1 / 0.2 % with 0.4 mm. On the liver
(:func:`liver_reference`, ``python -m mjbem.reference.contact_fem``) levels 0 and 1 of
:data:`LIVER_LEVELS` agree within 0.8 % (about 100k and 125k unknowns, 1.5-10 min a case on
two shared cores).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

__all__ = ["SpherePress", "press_forces", "block_surface", "organ_surface", "liver_sites", "LIVER_SITES",
           "liver_press", "liver_reference", "LIVER_RADII", "LIVER_DEPTHS", "LIVER_LEVELS"]

#: Growth of the target surface edge per unit distance from the contact patch (and the held
#: region's boundary).
GRADING = 0.5
#: Surface edges under the largest patch of a press, per level (m): a level's edge is the first
#: level's over sqrt(2)^level.
H_CONTACT = 0.0006
#: Primal-dual active-set iterations per depth, at most.
ACTIVE_SET_ITERATIONS = 30
#: Projected CG: relative residual, iterations.
PCG_RTOL = 1e-8
PCG_MAXITER = 3000


@dataclass(frozen=True)
class SpherePress:
    """A rigid sphere of ``radius`` (m) pressed along ``direction`` (unit, into the body)
    through the surface point ``site`` (m)."""

    site: tuple
    direction: tuple
    radius: float

    def __post_init__(self):
        site = np.asarray(self.site, dtype=float)
        direction = np.asarray(self.direction, dtype=float)
        if site.shape != (3,) or direction.shape != (3,) or not np.all(np.isfinite(site)):
            raise ValueError(f"site and direction must be finite 3-vectors, got {self.site!r}, "
                             f"{self.direction!r}")
        norm = float(np.linalg.norm(direction))
        if not np.isfinite(norm) or norm < 1e-12:
            raise ValueError(f"direction must be a non-zero finite 3-vector, got {self.direction!r}")
        if not (np.isfinite(self.radius) and self.radius > 0):
            raise ValueError(f"radius must be positive (m), got {self.radius!r}")
        object.__setattr__(self, "site", tuple(float(c) for c in site))
        object.__setattr__(self, "direction", tuple(float(c) for c in direction / norm))

    def centre(self, depth: float) -> np.ndarray:
        """The sphere's centre at ``depth`` (m)."""
        return np.asarray(self.site) - (self.radius - depth) * np.asarray(self.direction)

    def gap(self, points: np.ndarray, depth: float) -> np.ndarray:
        """How far ``points`` (..., 3) lie ahead of the sphere along the press direction (m);
        beyond its equator the distance to the equator's plane."""
        p = np.asarray(self.direction)
        w = points - self.centre(depth)
        s = w @ p
        r2 = np.einsum("...k,...k->...", w, w) - s * s
        return s - np.sqrt(np.maximum(self.radius**2 - r2, 0.0))

    def patch_radius(self, depth: float) -> float:
        """Hertz's contact radius ``sqrt(R d)`` (m), at most ``R``."""
        return float(min(np.sqrt(self.radius * depth), self.radius))


# --------------------------------------------------------------------------------------------
# surfaces
# --------------------------------------------------------------------------------------------


def _graded(vertices, faces, targets, h_far, h_near, project):
    """Conforming bisection of ``(vertices, faces)`` towards the points ``targets`` (m) to edges
    ``h_near`` there, growing by :data:`GRADING` per unit distance up to ``h_far``."""
    from scipy.spatial import cKDTree

    from mjbem.surfaces.refine import bisect_toward

    tree = cKDTree(np.asarray(targets, dtype=float))
    for _ in range(64):
        refined = bisect_toward(vertices, faces, tree, h_far, h_near, GRADING, project)
        if refined is None:
            return vertices, faces
        vertices, faces = refined
    raise RuntimeError("the graded bisection did not finish in 64 rounds")


def _patch_points(press: SpherePress, depth: float, spacing: float) -> np.ndarray:
    """Points ``spacing`` apart on the disc of 1.25 Hertz radii at ``depth`` around the site,
    across the press direction: where the surface mesh must resolve the contact (m)."""
    p = np.asarray(press.direction)
    e1 = np.cross(p, [1.0, 0.0, 0.0] if abs(p[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(p, e1)
    reach = 1.25 * press.patch_radius(depth)
    grid = np.arange(-reach, reach + 0.5 * spacing, spacing)
    a, b = np.meshgrid(grid, grid)
    inside = a**2 + b**2 <= reach**2
    return np.asarray(press.site) + a[inside][:, None] * e1 + b[inside][:, None] * e2


def block_surface(size, press: SpherePress, max_depth: float, h_contact: float, h_far: float):
    """A box ``size`` (m, centred on the origin) meshed for a press: ``(vertices, faces)``."""
    import trimesh

    from mjbem.surfaces.remesh import remesh

    box = trimesh.creation.box(extents=size)
    v, f = np.asarray(box.vertices, dtype=float), np.asarray(box.faces)
    area = float(np.prod(size[:2]) * 2 + 2 * size[2] * (size[0] + size[1]))
    n = max(int(area / (0.43 * h_far**2) / 2), 200)
    for _ in range(6):
        v, f = trimesh.remesh.subdivide(v, f)
    v, f = remesh(v, f, n)
    # Snap the remesh back onto the box (its vertices lie on it to round-off; midpoints of
    # edges between two faces of a flat box stay on them).
    half = 0.5 * np.asarray(size)
    v = np.clip(v, -half, half)
    disc = _patch_points(press, max_depth, 0.5 * h_contact)
    return _graded(v, f, disc, h_far, h_contact, lambda x: x)


def organ_surface(problem, press: SpherePress, max_depth: float, h_contact: float,
                  n_uniform: int = 1000, held_depth: int = 1):
    """An organ's fine surface remeshed for a press: ``n_uniform`` vertices, bisected towards the
    held region's boundary (``held_depth`` halvings, as
    :func:`mjbem.reference.organ_patch.fem_surface`) and towards the contact (``h_contact``).

    ``problem``: a :class:`mjbem.reference.organ_patch.OrganPatchProblem` (the body and its held
    rule). Returns ``(vertices, faces, h0)``, ``h0`` the uniform remesh's mean edge (m)."""
    from mjbem.reference.organ_patch import _held_boundary_points
    from mjbem.surfaces.projector import Projector
    from mjbem.surfaces.refine import mean_edge
    from mjbem.surfaces.remesh import remesh

    fine_v, fine_f = problem.fine_surface()
    projector = Projector(fine_v, fine_f)

    def project(x):
        return projector.project(x)[0]

    v, f = remesh(fine_v, fine_f, int(n_uniform))
    h0 = mean_edge(v, f)
    if held_depth:
        v, f = _graded(v, f, _held_boundary_points(problem), h0, h0 / 2.0**held_depth, project)
    v, f = _graded(v, f, _patch_points(press, max_depth, 0.5 * h_contact), h0, h_contact, project)
    return v, f, h0


# --------------------------------------------------------------------------------------------
# the contact solve
# --------------------------------------------------------------------------------------------


class _Mortar:
    """The weighted gaps of the candidate facets: ``B`` (vertex rows, free-dof columns) with
    ``(B u)_v = int psi_v (-p.u) dA / int psi_v dA`` and the quadrature to weigh the gap."""

    def __init__(self, mesh, mesh1, basis, free, press: SpherePress, max_depth: float):
        import scipy.sparse as sp

        from mjbem.reference import fem

        points, dofs, opposite = fem._boundary_facets(mesh, mesh1, basis)
        xq, wq, n, x, normal_area = fem.facet_quadrature(points, opposite)
        psi = np.stack([1.0 - xq[0] - xq[1], xq[0], xq[1]], axis=1)  # (q, 3): the P1 hats
        p = np.asarray(press.direction)
        # Candidates: facets facing the sphere with a point it can reach by max_depth (with slack).
        facing = np.einsum("fqk,k->fq", normal_area, p).min(axis=1) < 0
        reach = press.gap(x, max_depth).min(axis=1) < 0.5 * max_depth + 1e-4
        keep = np.flatnonzero(facing & reach)
        if len(keep) == 0:
            raise ValueError("the sphere reaches no surface facing it: check site and direction")
        x, points, dofs = x[keep], points[keep], dofs[keep]
        weight = np.linalg.norm(normal_area[keep], axis=-1) * wq  # (f, q): dA
        corner_dofs = dofs[:, :3, 0]  # a vertex is named by its first dof
        vertex, slot = np.unique(corner_dofs, return_inverse=True)
        slot = slot.reshape(corner_dofs.shape)
        self.n_vertices = len(vertex)
        area = np.zeros(self.n_vertices)
        np.add.at(area, slot, np.einsum("qa,fq->fa", psi, weight))
        self.area = area  # int psi_v dA (m^2)
        # B: rows vertices, columns dofs: int psi_a N_b (-p_k) dA / area_v.
        local = -np.einsum("qa,qb,fq,k->fabk", psi, n, weight, p)  # (f, 3, 6, 3)
        rows = np.broadcast_to(slot[:, :, None, None], local.shape).ravel()
        cols = np.broadcast_to(dofs[:, None, :, :], local.shape).ravel()
        position = np.full(basis.N, -1)
        position[free] = np.arange(len(free))
        cols = position[cols]
        if (cols < 0).any() and np.abs(local.ravel()[cols < 0]).max() > 0:
            raise ValueError("the sphere reaches held surface: the contact needs free dofs")
        ok = cols >= 0
        b = sp.csr_matrix((local.ravel()[ok], (rows[ok], cols[ok])),
                          shape=(self.n_vertices, len(free)))
        self.b = sp.diags(1.0 / area) @ b
        self._x, self._psi_w, self._slot, self._press = x, np.einsum("qa,fq->fqa", psi, weight), slot, press

    def gap(self, depth: float) -> np.ndarray:
        """The weighted gap of each vertex at ``depth`` with the body at rest (m)."""
        g = self._press.gap(self._x, depth)  # (f, q)
        out = np.zeros(self.n_vertices)
        np.add.at(out, self._slot, np.einsum("fq,fqa->fa", g, self._psi_w))
        return out / self.area


class _ProjectedCG:
    """CG for ``K u = 0`` subject to ``B_A u = g_A``, projected onto ``null(B_A)``."""

    def __init__(self, k, precondition):
        self.k, self.precondition = k, precondition
        #: a floor for the residual's reference norm (the first solve of a depth sets it, so
        #: that warm-started solves do not chase a tiny initial residual)
        self.scale = 0.0

    def solve(self, b_active, g_active, u0):
        from scipy.sparse.linalg import splu

        lu = splu((b_active @ b_active.T).tocsc())
        bt = b_active.T.tocsr()

        def project(v):
            return v - bt @ lu.solve(b_active @ v)

        u = u0 + bt @ lu.solve(g_active - b_active @ u0)  # feasible
        r = project(-(self.k @ u))
        z = project(self.precondition(r))
        d = z.copy()
        rz = float(r @ z)
        r0 = np.linalg.norm(r)
        iterations = 0
        while iterations < PCG_MAXITER and np.linalg.norm(r) > PCG_RTOL * max(r0, self.scale):
            kd = self.k @ d
            alpha = rz / float(d @ kd)
            u += alpha * d
            r -= alpha * project(kd)
            z = project(self.precondition(r))
            rz_next = float(r @ z)
            d = z + (rz_next / rz) * d
            rz = rz_next
            iterations += 1
        if iterations >= PCG_MAXITER:
            raise RuntimeError(f"projected CG did not converge in {PCG_MAXITER} iterations")
        force = -lu.solve(b_active @ (self.k @ u))  # lambda_v: the sphere's push on vertex v (N)
        return u, force, iterations


def press_forces(mesh, mesh1, poisson_ratio: float, held, press: SpherePress, depths, *,
                 verbose: int = 0):
    """Forces (N, for ``E = 1`` Pa) of ``press`` at each of ``depths`` (m, increasing) on the
    P2 mesh ``(mesh, mesh1)`` held where ``held(x (m, 3)) -> (m,) bool`` says (boundary nodes);
    ``verbose``: 1 a line per depth, 2 also per active-set sweep.

    Returns
    -------
    forces : (len(depths),) float
        The sphere's push on the body along ``press.direction`` (N per Pa of ``E``).
    info : dict
        Sizes, iterations, timings, the contact patch's equivalent radius per depth (m).
    """
    import skfem
    from skfem.models.elasticity import lame_parameters

    from mjbem.reference import fem

    fem._check_material(1.0, poisson_ratio)
    depths = np.asarray(depths, dtype=float)
    if depths.ndim != 1 or not np.all(np.isfinite(depths)) or np.any(depths <= 0) \
            or np.any(np.diff(depths) <= 0):
        raise ValueError(f"depths must be positive and increasing (m), got {depths}")
    if depths[-1] >= press.radius:
        raise ValueError(f"depths must stay below the sphere's radius {press.radius} m (the gap "
                         f"is its front surface), got {depths[-1]}")
    t0 = time.perf_counter()
    basis = skfem.Basis(mesh, skfem.ElementVector(skfem.ElementTetP2()), intorder=fem._INTORDER_VOLUME)
    scalar = skfem.Basis(mesh, skfem.ElementTetP2(), intorder=fem._INTORDER_VOLUME)
    lam, mu = lame_parameters(1.0, poisson_ratio)
    stiffness = fem._stiffness(scalar, basis, lam, mu)
    fixed, _ = fem._held_dofs(basis, held, None)
    free = np.setdiff1d(np.arange(basis.N), fixed)
    k = stiffness[free][:, free].tocsr()
    del stiffness
    mortar = _Mortar(mesh, mesh1, basis, free, press, float(depths[-1]))
    preconditioner = fem._TwoLevel(k, fem._prolongation(mesh1, basis)[free])
    solver = _ProjectedCG(k, preconditioner)
    setup_s = time.perf_counter() - t0
    # E* h (N/m per Pa): weighs a vertex's violation (m) against its force in the update.
    stiffness_scale = 1.0 / (1.0 - poisson_ratio**2) * np.sqrt(mortar.area.mean())
    u = np.zeros(len(free))
    active = np.zeros(mortar.n_vertices, dtype=bool)
    forces, radii, sweeps, iterations = [], [], [], 0
    t0 = time.perf_counter()
    for depth in depths:
        gap = mortar.gap(float(depth))
        # Start from where the sphere overlaps the body by more than half the depth: Hertz's
        # patch on a half-space (the whole overlap is twice its area).
        active |= gap < -0.5 * depth
        lam_v = np.zeros(mortar.n_vertices)
        solver.scale = 0.0
        for sweep in range(ACTIVE_SET_ITERATIONS):
            idx = np.flatnonzero(active)
            u, lam_a, its = solver.solve(mortar.b[idx], gap[idx], u)
            solver.scale = solver.scale or 1e-3 * np.linalg.norm(k @ u)
            iterations += its
            lam_v[:] = 0.0
            lam_v[idx] = lam_a
            violation = mortar.b @ u - gap  # > 0: the body moves into the sphere
            update = lam_v + stiffness_scale * violation > 0
            if verbose > 1:
                print(f"      sweep {sweep}: {its} CG, active {int(active.sum())} -> {int(update.sum())}, "
                      f"min force {lam_a.min():.3e}, max violation {violation[~active].max(initial=0):.3e}, "
                      f"F {lam_a.sum():.4e}", flush=True)
            if np.array_equal(update, active):
                break
            active = update
        else:
            raise RuntimeError(f"the contact set did not settle in {ACTIVE_SET_ITERATIONS} "
                               f"sweeps at depth {depth}")
        sweeps.append(sweep + 1)
        forces.append(float(lam_v.sum()))
        radii.append(float(np.sqrt(mortar.area[active].sum() / np.pi)))
        if verbose:
            print(f"    d {depth * 1e3:.2f} mm: F/E {forces[-1]:.4e} m^2, patch radius "
                  f"{radii[-1] * 1e3:.2f} mm, {int(active.sum())} vertices, {sweep + 1} sweeps, "
                  f"{time.perf_counter() - t0:.0f} s", flush=True)
    info = dict(n_tets=int(mesh.t.shape[1]), n_free=int(len(free)),
                n_contact_vertices=int(mortar.n_vertices), setup_s=setup_s,
                solve_s=time.perf_counter() - t0, cg_iterations=int(iterations),
                sweeps=sweeps, patch_radius=radii)
    return np.asarray(forces), info


# --------------------------------------------------------------------------------------------
# the liver reference
# --------------------------------------------------------------------------------------------

#: The sphere radii (m) and depths (m) of the liver reference (issue 11): depths to 3 mm, below
#: 0.8 R (a 2.5 mm ball pressed 3 mm is buried past its equator: the gap of its front surface no
#: longer describes the contact, and a probe's shaft would take over).
LIVER_RADII = (0.0025, 0.01)
LIVER_DEPTHS = {0.0025: (0.0005, 0.001, 0.002), 0.01: (0.0005, 0.001, 0.002, 0.003)}

#: Contact-patch edge of each level, as a fraction of the smallest Hertz radius
#: ``sqrt(R d_min)`` of the press: level 0 a third, each level sqrt(2) finer.
LIVER_LEVELS = {0: 1 / 3, 1: 1 / (3 * np.sqrt(2)), 2: 1 / 6}
DEFAULT_LIVER_LEVEL = 1

#: The two press sites on the liver (organ frame, m) and their press directions (unit): the
#: right lobe's dome (the highest coarse vertex with x < -3 cm, :func:`mjbem.reference.contact.dome`),
#: and a point near the lobe's thin inferior border on its anterior surface (about 3 cm thick
#: there, the surface tilted 45 degrees from anterior). Each was a coarse vertex of the model of
#: 2026-12-17 projected onto the fine surface, pressed along the fine surface's inward normal
#: there. They are fixed here, so that the stored table (which the fine surface, the held rule
#: and these define) holds while the coarse mesh changes.
LIVER_SITES = {
    "dome": ((-0.05421231907519115, -0.01358068236339631, 0.06921924506370884),
             (-0.014622505601815576, 0.006546822375295837, -0.9998716524868135)),
    "border": ((-0.05422776319234622, -0.059074864002109186, 0.04941336518259248),
               (0.16945171256379882, 0.7040847699764091, -0.6896018806503234)),
}

#: Bumped whenever a change alters the cached reference numbers.
_METHOD_VERSION = "contact-fem-mortar-1"


def liver_sites() -> dict:
    """The two press sites on the liver, ``{"dome": (site (3,), direction (3,)), "border": ...}``
    (:data:`LIVER_SITES`, as arrays)."""
    return {name: (np.array(point), np.array(direction)) for name, (point, direction) in LIVER_SITES.items()}


def liver_press(site: str, radius: float, level: int = DEFAULT_LIVER_LEVEL, *,
                use_cache: bool = True, compute: bool = True, verbose: bool = False) -> dict | None:
    """The liver's contact FEM for a sphere of ``radius`` at ``site`` ("dome" or "border"):
    its forces (N, the model's ``E``) at :data:`LIVER_DEPTHS`, cached on disk with
    :mod:`mjbem.bem.cache`.

    Returns
    -------
    dict
        ``depths`` (m), ``forces`` (N), ``patch_radius`` (m), the press (``site``,
        ``direction``), and the mesh's sizes and timings; None when ``compute`` is False and
        the cache has no answer.
    """
    from mjbem.bem import cache
    from mjbem.reference import fem
    from mjbem.reference.organ_patch import OrganPatchProblem, _held_rule_on_nodes

    sites = liver_sites()
    if site not in sites:
        raise ValueError(f"site must be one of {sorted(sites)}, got {site!r}")
    if radius not in LIVER_DEPTHS:
        raise ValueError(f"radius must be one of {sorted(LIVER_DEPTHS)} (m), got {radius!r}")
    if level not in LIVER_LEVELS:
        raise ValueError(f"level must be one of {sorted(LIVER_LEVELS)}, got {level!r}")
    problem = OrganPatchProblem("liver")
    material = problem.model.meta["material"]
    E, nu = float(material["young_modulus"]), float(material["poisson_ratio"])
    point, direction = sites[site]
    press = SpherePress(point, direction, radius)
    depths = np.asarray(LIVER_DEPTHS[radius])
    h_contact = LIVER_LEVELS[level] * press.patch_radius(float(depths[0]))
    fine_v, fine_f = problem.fine_surface()
    key = "contactfem-" + cache.cache_key(
        "liver-contact-fem", _METHOD_VERSION, fine_v, fine_f, repr(problem.rule), nu,
        press.site, press.direction, radius, depths, h_contact, GRADING,
        fem._TETGEN_MINRATIO, fem._TETGEN_MINDIHEDRAL, PCG_RTOL)
    if use_cache:
        entry = cache.load(key)
        if entry is not None:
            return dict(entry[1], forces=list(entry[0]["forces"] * E))
    if not compute:
        return None
    t0 = time.perf_counter()
    v, f, h0 = organ_surface(problem, press, float(depths[-1]), h_contact)
    from mjbem.surfaces.projector import Projector

    projector = Projector(fine_v, fine_f)
    mesh, mesh1 = fem.p2_mesh(v, f, 1.5 * h0, lambda x: projector.project(x)[0])
    mesh_s = time.perf_counter() - t0
    if verbose:
        print(f"  liver {site} R {radius * 1e3:g} mm level {level}: {len(v)} surface vertices, "
              f"{mesh.t.shape[1]} tets, mesh {mesh_s:.0f} s", flush=True)
    held = _held_rule_on_nodes(problem, mesh, mesh1)
    forces, info = press_forces(mesh, mesh1, nu, held, press, depths, verbose=verbose)
    meta = dict(info, site=site, radius=radius, level=level, h_contact=h_contact,
                depths=[float(d) for d in depths], press_site=list(press.site),
                direction=list(press.direction), poisson_ratio=nu, n_surface_vertices=int(len(v)),
                mesh_s=mesh_s, method=_METHOD_VERSION)
    if use_cache:
        cache.store(key, {"forces": forces}, meta)
    return dict(meta, forces=list(forces * E))


def liver_reference(levels=(DEFAULT_LIVER_LEVEL,), *, verbose: bool = False) -> list[dict]:
    """:func:`liver_press` for both sites and :data:`LIVER_RADII` at each of ``levels``."""
    return [liver_press(site, R, level, verbose=verbose)
            for level in levels for site in ("dome", "border") for R in LIVER_RADII]


#: The liver reference as computed by ``python -m mjbem.reference.contact_fem --write`` (levels 0
#: and 1 of every site and radius; the figures, sizes and timings of the run), read by
#: ``python -m mjbem.bench contact`` and the tests.
REFERENCE_FILE = "liver_contact_fem.json"


def stored_reference() -> dict:
    """The stored liver reference (:data:`REFERENCE_FILE`): ``{"cases": [...], ...}``."""
    import json
    from pathlib import Path

    return json.loads((Path(__file__).with_name(REFERENCE_FILE)).read_text())


def _main(argv=None) -> int:
    import argparse
    import json
    from pathlib import Path

    parser = argparse.ArgumentParser(
        prog="python -m mjbem.reference.contact_fem",
        description="The liver's contact FEM (a rigid sphere, frictionless unilateral contact) at "
                    "the dome and near the inferior border, for the sphere radii and depths of "
                    "issue 11; prints the forces and the change between levels.")
    parser.add_argument("--levels", type=int, nargs="+", default=[0, DEFAULT_LIVER_LEVEL])
    parser.add_argument("--write", action="store_true",
                        help=f"store the result in mjbem/reference/{REFERENCE_FILE}")
    parser.add_argument("--no-cache", action="store_true")
    parser.add_argument("--cached", action="store_true",
                        help="levels after the first only where the cache has them")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    cases = []
    for level in args.levels:
        for site in ("dome", "border"):
            for R in LIVER_RADII:
                case = liver_press(site, R, level, use_cache=not args.no_cache, verbose=True,
                                   compute=not (args.cached and level != args.levels[0]))
                if case is None:
                    print(f"level {level} {site:6s} R {R * 1e3:4g} mm: not in the cache")
                    continue
                cases.append(case)
                forces = "  ".join(f"d {d * 1e3:g} mm {F:.4f} N" for d, F in
                                   zip(case["depths"], case["forces"]))
                print(f"level {level} {site:6s} R {R * 1e3:4g} mm: {forces}  ({case['n_free']} "
                      f"unknowns, {case['setup_s'] + case['solve_s'] + case['mesh_s']:.0f} s)",
                      flush=True)
    levels = sorted(set(args.levels))
    if len(levels) > 1:
        print(f"change of the force from level {levels[-2]} to {levels[-1]}:")
        for site in ("dome", "border"):
            for R in LIVER_RADII:
                a, b = (next((c for c in cases if c["site"] == site and c["radius"] == R
                              and c["level"] == lv), None) for lv in levels[-2:])
                if a is None or b is None:
                    continue
                change = np.asarray(b["forces"]) / np.asarray(a["forces"]) - 1.0
                print(f"  {site:6s} R {R * 1e3:4g} mm: " + "  ".join(f"{c * 100:+.2f} %" for c in change))
    print(f"({time.perf_counter() - start:.0f} s)")
    if args.write:
        path = Path(__file__).with_name(REFERENCE_FILE)
        path.write_text(json.dumps({"command": "python -m mjbem.reference.contact_fem --write",
                                    "levels": levels, "cases": cases}, indent=1) + "\n")
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
