"""Speed against error on the organ benchmark: mjbem's BEM and the alternatives, one table.

Every method solves :class:`mjbem.reference.organ_patch.OrganPatchProblem` (the liver or kidney held as in
its model, a Gaussian patch load) and is scored against the converged fine FEM reference
(:func:`mjbem.reference.organ_patch.reference_displacement`, quadratic tetrahedra; mixed Taylor-Hood from
nu = 0.49): the relative L2 error of the displacement over the free vertices of the method's
coarse surface, and the cost of one runtime update.

Methods (one row per organ, method, coarse resolution and nu)
    ``"mjbem BEM"``
        :meth:`mjbem.bem.operator.Compliance.build` on ``problem.coarse_surface(n)``, the conforming mesh
        graded towards the held region's boundary (:mod:`mjbem.surfaces.conform`), consistent nodal
        forces (:meth:`~mjbem.reference.organ_patch.OrganPatchProblem.nodal_forces`). A step is the sparse
        product over the loaded vertices (``Compliance.free_displacement``): the Gaussian is
        truncated where a vertex's nodal force is below :data:`FORCE_CUTOFF` of the peak one
        (the error is of the truncated load; the change it makes is in the row's ``note``).
    ``"mjbem BEM, vertex-held mesh"``
        The same on the model's plain mesh (``coarse_surface(n, conforming=False)``) at the
        resolution nearest :data:`PLAIN_MESH_RESOLUTION` only: the vertices the rule selects
        (with the mesh's own normals) are held, so the held region's edge lies up to half an
        edge from the true one; shown to make the conforming mesh's effect visible.
    ``"dense product"``
        The naive ``U = M P``: the whole float32 operator times the whole force vector (every
        free vertex, zeros included); same operator, so the error of the untruncated load. Timed
        single-threaded: scipy's CSR mat-vec kernel over all ``3 n_free`` rows of the operator
        (``Compliance.free_displacement`` with every free vertex), because NumPy's
        multi-threaded BLAS ``np.dot`` spreads 0.07-28 ms on 2 busy shared cores.
    ``"sparse FEM"``
        Linear tetrahedra (P1) on a TetGen mesh of the same coarse surface (its surface vertices
        are the BEM's), factorized once by SuperLU; a step is one forward/back substitution.
        Undefined at nu = 0.5 (lambda infinite): NaN there; it locks as nu -> 0.5 (the error is
        reported as measured).

``step_s`` is a median over many repeats on a shared machine: compare within one run.

Reading the errors
    At these resolutions the coarse methods' error is dominated by how the mesh represents the
    held region, not by the BEM's integration (its Kelvin manufactured-solution error on the
    1200-vertex kidney mesh is 6e-4). On the plain mesh, held where the rule selects its
    vertices with the mesh's own normals, the held region's edge lies up to half an edge from
    the true one, differently at each resolution: 5.6-7.8 % (liver) and 15-16 % (kidney) at
    1200 vertices, erratic in n. The conforming mesh (:mod:`mjbem.surfaces.conform`: edges along the
    region's boundary, held = on it or inside by the fine surface's normals, as the FEM decides)
    gives 2.5-4.3 % (liver) and 3.3-4.1 % (kidney) at ~1200 vertices for nu = 0.3-0.5 (measured
    against level 2; 2 shared cores). Below ~800 vertices it still varies by a few percent from
    one remesh to the next (liver, nu = 0.3, 300-500 vertices: 3.4-9.3 %).
"""

from __future__ import annotations

import time

import numpy as np

from mjbem.bench import median_time

__all__ = ["speed_vs_error", "RESOLUTIONS", "QUICK_RESOLUTIONS", "POISSON_RATIOS", "FORCE_CUTOFF",
           "YOUNG_MODULUS", "ROW_KEYS", "PLAIN_MESH_RESOLUTION"]

#: Coarse vertex counts of the full run and of ``quick``.
RESOLUTIONS = (200, 400, 800, 1200, 2500)
QUICK_RESOLUTIONS = (200, 400)
#: The vertex-held (plain) mesh is run at the resolution nearest this.
PLAIN_MESH_RESOLUTION = 1200
POISSON_RATIOS = (0.3, 0.45, 0.49, 0.5)
#: Loaded vertices of a BEM step: nodal force at least this fraction of the largest.
FORCE_CUTOFF = 1e-4
#: Young's modulus of the runs (Pa): the organ models' 100 kPa (errors do not depend on it).
YOUNG_MODULUS = 1.0e5
#: Keys of every row.
ROW_KEYS = ("organ", "method", "n_vertices", "poisson_ratio", "error", "step_s", "precompute_s",
            "memory_mb", "note")
#: Repeats of the timed step.
_REPEATS = 200
_FEM_REPEATS = 50
_DENSE_REPEATS = 100


def _row(organ, method, n, nu, error=np.nan, step_s=np.nan, precompute_s=np.nan,
         memory_mb=np.nan, note=""):
    return dict(organ=organ, method=method, n_vertices=int(n), poisson_ratio=float(nu),
                error=float(error), step_s=float(step_s), precompute_s=float(precompute_s),
                memory_mb=float(memory_mb), note=note)


def _bem_rows(problem, vertices, faces, fixed, forces, reference, nu, *, method="mjbem BEM",
              with_dense=True):
    from mjbem.bem.operator import Compliance
    from mjbem.reference.fem import relative_l2

    organ, n = problem.organ, len(vertices)
    start = time.perf_counter()
    compliance = Compliance.build(vertices, faces, fixed, YOUNG_MODULUS, nu)
    build_s = time.perf_counter() - start
    if compliance.timings is not None:
        precompute_s = sum(compliance.timings.values())
        cache_note = ""
    else:
        precompute_s = build_s
        cache_note = "; operator from the disk cache (precompute_s: load time)"
    memory_mb = compliance.nbytes / 1e6
    free = ~fixed
    magnitude = np.linalg.norm(forces, axis=1)
    loaded = np.flatnonzero(magnitude >= FORCE_CUTOFF * magnitude.max())
    f_loaded = forces[loaded]
    u_trunc = compliance.displacement(f_loaded, loaded)
    u_full = compliance.displacement(forces)
    error = relative_l2(u_trunc, reference, free)
    error_full = relative_l2(u_full, reference, free)
    change = relative_l2(u_trunc, u_full, free)
    compliance.free_displacement(loaded, f_loaded)  # warm up
    step_s = median_time(lambda: compliance.free_displacement(loaded, f_loaded), _REPEATS)
    rows = [_row(organ, method, n, nu, error, step_s, precompute_s, memory_mb,
                 f"{len(loaded)} loaded vertices (force >= {FORCE_CUTOFF:g} of peak; truncation "
                 f"changes u by {change:.1e}){cache_note}")]
    if not with_dense:
        return rows
    unit = compliance.unit_operator
    every = compliance.free
    f_every = np.ascontiguousarray(forces[every])
    compliance.free_displacement(every, f_every)  # warm up (and page in a memory-mapped operator)
    dense_s = median_time(lambda: compliance.free_displacement(every, f_every), _DENSE_REPEATS)
    rows.append(_row(organ, "dense product", n, nu, error_full, dense_s, precompute_s, memory_mb,
                     f"float32 ({unit.shape[0]} x {unit.shape[1]}) times the whole force vector "
                     f"(single-threaded CSR kernel over every row)" + cache_note))
    return rows


def _p1_fem(vertices, faces, fixed, nu):
    """P1 tetrahedral FEM of the coarse surface: ``(solve, n_tets, nbytes, precompute_s)``;
    ``solve(forces (n, 3)) -> (n, 3)`` displacement of the surface vertices for E = YOUNG_MODULUS."""
    import scipy.sparse.linalg as spla
    import skfem
    import tetgen
    from skfem.models.elasticity import lame_parameters, linear_elasticity

    start = time.perf_counter()
    tg = tetgen.TetGen(vertices, faces.astype(np.int32))
    nodes, tets, *_ = tg.tetrahedralize(quality=True, nobisect=True, minratio=1.5,
                                        mindihedral=12.0)
    n = len(vertices)
    if not np.allclose(nodes[:n], vertices, rtol=0, atol=1e-12):
        raise RuntimeError("TetGen did not keep the surface vertices first")
    mesh = skfem.MeshTet(np.ascontiguousarray(nodes.T), np.ascontiguousarray(tets.T, dtype=np.int64))
    basis = skfem.Basis(mesh, skfem.ElementVector(skfem.ElementTetP1()))
    lam, mu = lame_parameters(YOUNG_MODULUS, nu)
    k = skfem.asm(linear_elasticity(lam, mu), basis).tocsr()
    dof = basis.nodal_dofs  # (3, n_nodes)
    held = dof[:, np.flatnonzero(fixed)].ravel()
    free = np.setdiff1d(np.arange(basis.N), held)
    lu = spla.splu(k[free][:, free].tocsc(), permc_spec="COLAMD")
    precompute_s = time.perf_counter() - start
    surface = dof[:, :n].T  # (n, 3) dofs of the surface vertices
    where = np.full(basis.N, -1)
    where[free] = np.arange(len(free))
    b = np.zeros(len(free))
    load_rows = where[surface[~fixed]].ravel()

    def rhs(forces):
        b[:] = 0.0
        b[load_rows] = forces[~fixed].ravel()
        return b

    def solve(forces):
        x = lu.solve(rhs(forces))
        u = np.zeros((n, 3))
        u[~fixed] = x[load_rows].reshape(-1, 3)
        return u

    nbytes = (lu.L.nnz + lu.U.nnz) * 12
    return solve, lu, rhs, int(mesh.t.shape[1]), nbytes, precompute_s


def _sparse_fem_row(problem, vertices, faces, fixed, forces, reference, nu):
    from mjbem.reference.fem import relative_l2

    organ, n = problem.organ, len(vertices)
    if nu >= 0.5:
        return _row(organ, "sparse FEM", n, nu,
                    note="P1 displacement FEM undefined at nu = 0.5 (lambda infinite)")
    solve, lu, rhs, n_tets, nbytes, precompute_s = _p1_fem(vertices, faces, fixed, nu)
    u = solve(forces)
    error = relative_l2(u, reference, ~fixed)
    b = rhs(forces).copy()
    lu.solve(b)
    step_s = median_time(lambda: lu.solve(b), _FEM_REPEATS)
    note = f"P1, {n_tets} tets, SuperLU factors reused (step = back-substitution)"
    if nu >= 0.45:
        note += "; linear tetrahedra lock as nu -> 0.5"
    return _row(organ, "sparse FEM", n, nu, error, step_s, precompute_s, nbytes / 1e6, note)


def speed_vs_error(quick: bool = False, organs=("liver", "kidney"), resolutions=None,
                   poisson_ratios=POISSON_RATIOS, *, level: int | None = None,
                   verbose: bool = False) -> list[dict]:
    """Error against the FEM reference and time per step, per organ, method, resolution and nu.

    Parameters
    ----------
    quick : bool
        Two small resolutions (:data:`QUICK_RESOLUTIONS`) and the quick FEM reference level.
    organs : sequence of str
        Organ models (``"liver"``, ``"kidney"``).
    resolutions : sequence of int, optional
        Coarse vertex counts; default :data:`RESOLUTIONS` (or the quick ones).
    poisson_ratios : sequence of float
        In (-1, 0.5].
    level : int, optional
        FEM reference level; default :data:`mjbem.reference.organ_patch.DEFAULT_LEVEL`
        (``QUICK_LEVEL`` when ``quick``).

    Returns
    -------
    list of dict
        Rows with the keys :data:`ROW_KEYS`: ``error`` (relative L2 over the free coarse
        vertices; NaN with a ``note`` where a method cannot run), ``step_s`` (s),
        ``precompute_s`` (s), ``memory_mb`` (MB).
    """
    from mjbem.reference import organ_patch as fem_organ

    if resolutions is None:
        resolutions = QUICK_RESOLUTIONS if quick else RESOLUTIONS
    if level is None:
        level = fem_organ.QUICK_LEVEL if quick else fem_organ.DEFAULT_LEVEL
    for nu in poisson_ratios:
        if not (-1.0 < float(nu) <= 0.5):
            raise ValueError(f"poisson ratios must be in (-1, 0.5], got {nu}")
    rows = []
    plain_n = min(resolutions, key=lambda n: abs(int(n) - PLAIN_MESH_RESOLUTION))
    for organ in organs:
        problem = fem_organ.OrganPatchProblem(organ)
        for n in resolutions:
            vertices, faces, fixed = problem.coarse_surface(int(n))
            forces = problem.nodal_forces(vertices, faces, fixed)
            plain = None
            if n == plain_n:
                pv, pf, pfixed = problem.coarse_surface(int(n), conforming=False)
                plain = pv, pf, pfixed, problem.nodal_forces(pv, pf, pfixed)
            for nu in poisson_ratios:
                reference = fem_organ.reference_displacement(problem, nu, vertices, YOUNG_MODULUS,
                                                             level=level, verbose=verbose)
                new = _bem_rows(problem, vertices, faces, fixed, forces, reference, nu)
                new.append(_sparse_fem_row(problem, vertices, faces, fixed, forces, reference, nu))
                if plain is not None:
                    pv, pf, pfixed, pforces = plain
                    pref = fem_organ.reference_displacement(problem, nu, pv, YOUNG_MODULUS,
                                                            level=level)
                    new += _bem_rows(problem, pv, pf, pfixed, pforces, pref, nu,
                                     method="mjbem BEM, vertex-held mesh", with_dense=False)
                if verbose:
                    for r in new:
                        print(f"{r['organ']:7s} {r['method']:28s} {r['n_vertices']:5d} "
                              f"{r['poisson_ratio']:.2f} error {r['error']:.4f} "
                              f"step {r['step_s'] * 1e6:9.1f} us", flush=True)
                rows += new
    return rows
