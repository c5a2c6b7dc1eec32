"""Mixed displacement-pressure FEM (Taylor-Hood P2-P1): linear elasticity up to nu = 0.5.

Pure-displacement finite elements (:func:`mjbem.reference.fem.solve_elasticity`) are undefined
at ``nu = 0.5`` (the Lame constant ``lambda = E nu / ((1 + nu)(1 - 2 nu))`` is infinite) and lock
as ``nu -> 0.5``. The mixed formulation keeps the pressure ``p = -lambda div u`` as a separate
unknown, so that ``sigma = 2 mu eps(u) - p I`` and

    int 2 mu eps(u) : eps(v) dV - int p div v dV = int t . v dS      for all v (u = 0 where held),
    - int q div u dV - int p q / lambda dV       = 0                  for all q,

a symmetric saddle-point system ``[[A, -B^T], [-B, -M / lambda]] [u; p] = [f; 0]`` whose pressure
equation ``div u + p / lambda = 0`` stays well defined at ``1 / lambda = 0`` (nu = 0.5: exact
incompressibility). Quadratic displacements with continuous linear pressures on the same
tetrahedra (Taylor-Hood) are inf-sup stable: no locking, the same O(h^3) surface accuracy as P2
for smooth fields, uniformly in nu (``tests/test_fem_mixed.py``: Kelvin fields at nu = 0.3,
0.49 and 0.5).

For ``nu <= 0`` there is nothing to be incompressible about (``lambda <= 0``) and the pressure
equation degenerates at ``lambda = 0``: :func:`solve_elasticity_mixed` then solves the
displacement-only problem.

Solver
    MINRES with the block-diagonal preconditioner ``diag(P_A, S^-1)``: ``P_A`` one symmetric
    two-level p-multigrid cycle (:class:`mjbem.reference.fem._TwoLevel`, quadratic -> linear
    elements, Chebyshev/block-Jacobi smoothing) on ``A`` (whose Lame lambda is 0: well
    conditioned whatever nu), and ``S = (1 / mu + 1 / lambda) diag(M)`` for the pressure
    Schur complement ``B A^-1 B^T + M / lambda`` (spectrally equivalent for a stable pair).
    Iteration counts are independent of nu and grow slowly with the mesh size.
"""

from __future__ import annotations

import time

import numpy as np

from mjbem._optional import require

__all__ = ["solve_elasticity_mixed", "preconditioned_minres", "MINRES_RTOL"]

#: Relative (preconditioned) residual at which MINRES stops: far below the discretization
#: error (~1e-3): on a sphere at nu = 0.5 the solution then differs from SuperLU's by 1e-8.
MINRES_RTOL = 1e-7
_MINRES_MAXITER = 2000
#: Below this many unknowns the saddle-point system is factorized by SuperLU instead.
_DIRECT_MAX_DOFS = 4_000


def _lame(young_modulus: float, poisson_ratio: float) -> tuple[float, float]:
    """``(1 / lambda, mu)``; ``1 / lambda = 0`` at nu = 0.5."""
    mu = young_modulus / (2.0 * (1.0 + poisson_ratio))
    inv_lambda = (1.0 + poisson_ratio) * (1.0 - 2.0 * poisson_ratio) / (young_modulus * poisson_ratio)
    return inv_lambda, mu


def _check_material(young_modulus, poisson_ratio) -> None:
    if not (np.isfinite(young_modulus) and young_modulus > 0):
        raise ValueError(f"young_modulus must be a positive finite number (Pa), got {young_modulus}")
    if not (np.isfinite(poisson_ratio) and -1.0 < poisson_ratio <= 0.5):
        raise ValueError(f"poisson_ratio must be in (-1, 0.5], got {poisson_ratio}")


def _divergence_matrix(vector_basis, scalar_basis, pressure_basis):
    """``B[j, i] = int psi_j div phi_i dV``: (n_pressure, n_displacement) sparse."""
    import scipy.sparse as sp

    grads = np.stack([scalar_basis.basis[k][0].grad for k in range(scalar_basis.Nbfun)])  # (10,3,e,q)
    psi = np.stack([pressure_basis.basis[j][0].value for j in range(pressure_basis.Nbfun)])  # (4,e,q)
    local = np.einsum("jeq,kceq,eq->ejkc", psi, grads, scalar_basis.dx, optimize=True)
    local = local.reshape(local.shape[0], psi.shape[0], -1)  # (e, 4, 30), column 3k + c
    rows = np.broadcast_to(pressure_basis.element_dofs.T[:, :, None], local.shape).ravel()
    cols = np.broadcast_to(vector_basis.element_dofs.T[:, None, :], local.shape).ravel()
    return sp.csr_matrix((local.ravel(), (rows, cols)),
                         shape=(pressure_basis.N, vector_basis.N))


def _mass_matrix(pressure_basis):
    import scipy.sparse as sp

    psi = np.stack([pressure_basis.basis[j][0].value for j in range(pressure_basis.Nbfun)])
    local = np.einsum("ieq,jeq,eq->eij", psi, psi, pressure_basis.dx)
    d = pressure_basis.element_dofs.T
    rows = np.broadcast_to(d[:, :, None], local.shape).ravel()
    cols = np.broadcast_to(d[:, None, :], local.shape).ravel()
    return sp.csr_matrix((local.ravel(), (rows, cols)), shape=(pressure_basis.N,) * 2)


def solve_elasticity_mixed(mesh, mesh1, young_modulus: float, poisson_ratio: float, *, held,
                           traction, u_held=None, solver: str = "auto", rtol: float = MINRES_RTOL,
                           intorder: int | None = None):
    """Taylor-Hood P2-P1 linear elasticity with mixed boundary conditions, nu in (-1, 0.5].

    Same conventions as :func:`mjbem.reference.fem.solve_elasticity`.

    Parameters
    ----------
    mesh : skfem.MeshTet2
        The (isoparametric) quadratic mesh; ``mesh1`` its linear counterpart.
    young_modulus : float
        E (Pa).
    poisson_ratio : float
        nu in (-1, 0.5]; 0.5 is exactly incompressible.
    held : callable
        ``held(x (m, 3)) -> (m,) bool`` on boundary node locations: those nodes get ``u_held``.
    traction : callable
        ``traction(x (..., 3), n (..., 3)) -> (..., 3)`` (Pa) on the other boundary facets.
    u_held : callable, optional
        Prescribed displacement of held nodes, ``(m, 3) -> (m, 3)``; 0 by default.
    solver : {"auto", "direct", "minres"}
        SuperLU on the whole saddle-point system, preconditioned MINRES, or SuperLU up to
        ``_DIRECT_MAX_DOFS`` unknowns.
    rtol : float
        MINRES stopping tolerance.
    intorder : int, optional
        Volume quadrature order (default 2, exact on straight elements).

    Returns
    -------
    mjbem.reference.fem.FemSolution
        Surface trace of the displacement; ``meta`` also holds ``pressure_range`` (Pa) and
        ``formulation``.
    """
    from mjbem.reference import fem as fr

    _check_material(young_modulus, poisson_ratio)
    if solver not in ("auto", "direct", "minres"):
        raise ValueError(f"solver must be 'auto', 'direct' or 'minres', got {solver!r}")
    if poisson_ratio <= 0.0:
        sol = fr.solve_elasticity(mesh, mesh1, young_modulus, poisson_ratio, held=held,
                                  traction=traction, u_held=u_held, intorder=intorder,
                                  solver="auto" if solver != "direct" else "direct")
        sol.meta["formulation"] = "displacement (nu <= 0)"
        return sol
    skfem = require("skfem", "fem")

    t0 = time.perf_counter()
    intorder = fr._INTORDER_VOLUME if intorder is None else int(intorder)
    basis = skfem.Basis(mesh, skfem.ElementVector(skfem.ElementTetP2()), intorder=intorder)
    scalar_basis = skfem.Basis(mesh, skfem.ElementTetP2(), intorder=intorder)
    pressure_basis = skfem.Basis(mesh, skfem.ElementTetP1(), intorder=intorder)
    inv_lambda, mu = _lame(young_modulus, poisson_ratio)
    a = fr._stiffness(scalar_basis, basis, 0.0, mu)  # 2 mu eps : eps
    b = _divergence_matrix(basis, scalar_basis, pressure_basis)
    m = _mass_matrix(pressure_basis)

    fixed, u = fr._held_dofs(basis, held, u_held)
    load = fr._traction_load(mesh, mesh1, basis, held, traction)
    free = np.setdiff1d(np.arange(basis.N), fixed)
    a_ff = a[free][:, free].tocsr()
    b_f = b[:, free].tocsr()
    rhs_u = load[free] - a[free][:, fixed] @ u[fixed]
    rhs_p = b[:, fixed] @ u[fixed]
    del a
    assembly_s = time.perf_counter() - t0

    import scipy.sparse as sp

    n_u, n_p = len(free), pressure_basis.N
    k = sp.bmat([[a_ff, -b_f.T], [-b_f, -inv_lambda * m]], format="csr")
    rhs = np.concatenate([rhs_u, rhs_p])
    t0 = time.perf_counter()
    method = solver
    if method == "auto":
        method = "direct" if n_u + n_p <= _DIRECT_MAX_DOFS else "minres"
    if method == "direct":
        from scipy.sparse.linalg import spsolve

        x, iterations = spsolve(k.tocsc(), rhs), 0
    else:
        x, iterations = _minres(k, rhs, a_ff, m, n_u, basis, mesh1, free, inv_lambda, mu, rtol)
    solve_s = time.perf_counter() - t0
    u[free] = x[:n_u]
    p = x[n_u:]
    if not (np.all(np.isfinite(u)) and np.all(np.isfinite(p))):
        raise RuntimeError("mixed FEM solve produced non-finite values")
    facet_points, facet_u = fr._boundary_trace(mesh, mesh1, basis, u)
    meta = dict(
        poisson_ratio=float(poisson_ratio), young_modulus=float(young_modulus),
        n_tets=int(mesh.t.shape[1]), n_vertices=int(mesh1.nvertices),
        n_surface_triangles=int(len(facet_points)), n_dofs=int(basis.N + n_p),
        n_free=int(n_u + n_p), n_pressure=int(n_p), nnz=int(k.nnz), solver=method,
        iterations=int(iterations), assembly_s=assembly_s, solve_s=solve_s,
        work=float(load @ u), pressure_range=[float(p.min()), float(p.max())],
        formulation="Taylor-Hood P2-P1",
    )
    return fr.FemSolution(facet_points, facet_u, meta)


def _minres(k, rhs, a_ff, m, n_u, basis, mesh1, free, inv_lambda, mu, rtol):
    """Block-diagonally preconditioned MINRES on the saddle-point system."""
    from mjbem.reference import fem as fr

    cycle = fr._TwoLevel(a_ff, fr._prolongation(mesh1, basis)[free])
    schur_diag = (1.0 / mu + inv_lambda) * np.asarray(m.diagonal())

    def precondition(r):
        return np.concatenate([cycle(r[:n_u]), r[n_u:] / schur_diag])

    x, iterations = preconditioned_minres(k, rhs, precondition, rtol=rtol, maxiter=_MINRES_MAXITER)
    return x, iterations


def preconditioned_minres(a, b, precondition, *, rtol: float, maxiter: int):
    """MINRES for a symmetric (indefinite) ``a`` with a symmetric positive definite
    preconditioner ``precondition(r) ~ P^-1 r`` (Elman, Silvester & Wathen, *Finite Elements and
    Fast Iterative Solvers*, 2nd ed., Algorithm 4.1), from ``x = 0``.

    Stops when the residual in the ``P^-1`` norm, ``|r|_(P^-1) = sqrt(r . P^-1 r)``, falls below
    ``rtol`` times that of ``b`` (scipy's ``minres`` tests a backward error relative to
    ``|A| |x|`` instead, which on this badly scaled block system stopped at a true residual
    of 2e-5 for ``rtol = 1e-9``).

    Returns
    -------
    x : (n,) float
    iterations : int
    """
    x = np.zeros_like(b)
    v_old = np.zeros_like(b)
    v = b.copy()
    z = precondition(v)
    gamma = np.sqrt(z @ v)
    gamma_old = 1.0
    eta = gamma1 = gamma
    s_old = s = 0.0
    c_old = c = 1.0
    w_old = np.zeros_like(b)
    w = np.zeros_like(b)
    for j in range(1, maxiter + 1):
        z = z / gamma
        az = a @ z
        delta = az @ z
        v_new = az - (delta / gamma) * v - (gamma / gamma_old) * v_old
        z_new = precondition(v_new)
        gamma_new = np.sqrt(max(z_new @ v_new, 0.0))
        alpha0 = c * delta - c_old * s * gamma
        alpha1 = np.hypot(alpha0, gamma_new)
        alpha2 = s * delta + c_old * c * gamma
        alpha3 = s_old * gamma
        c_old, c = c, alpha0 / alpha1
        s_old, s = s, gamma_new / alpha1
        w_old, w = w, (z - alpha3 * w_old - alpha2 * w) / alpha1
        x = x + (c * eta) * w
        eta = -s * eta
        if abs(eta) <= rtol * gamma1 or gamma_new == 0.0:
            return x, j
        v_old, v = v, v_new
        z, gamma_old, gamma = z_new, gamma, gamma_new
    raise RuntimeError(f"mixed FEM MINRES did not converge in {maxiter} iterations "
                       f"(residual {abs(eta) / gamma1:.1e} of the initial one)")
