"""Compiled kernels of the contact solve (:mod:`mjbem.plugin.solver`, :mod:`mjbem.plugin.coupling`):
the constraints of a step, the capacitance matrix on the organ's operator, the active set and its
projected Gauss-Seidel fallback, and the loads they give. At module level, so that numba's
on-disk cache serves them across processes.
"""

import numpy as np
from numba import njit

from mjbem.constants import TINY
from mjbem.plugin.sort_kernels import stable_order, unique


@njit(cache=True)
def capacitance(unit, position, corners, weights, points, dirs, inv_E, vmark, vslot, stamp):
    """``A = Y X Y^T``: ``X`` the compliance between the constraints' face corners
    (gathered from the float32 unit operator, ``unit[force dof, displacement dof]``), ``Y``
    the map of each constraint onto its corners (barycentric weight times direction)."""
    c = points.shape[0]
    stamp[0] += 1
    st = stamp[0]
    verts = np.empty(3 * c, np.int64)
    ycol = np.empty((c, 3), np.int64)
    nv = 0
    for i in range(c):
        p = points[i]
        for q in range(3):
            if weights[p, q] == 0.0:
                ycol[i, q] = -1
                continue
            v = corners[p, q]
            if vmark[v] != st:
                vmark[v] = st
                vslot[v] = nv
                verts[nv] = v
                nv += 1
            ycol[i, q] = vslot[v]
    # Y: each constraint's entries (row of X, barycentric weight times direction), in the
    # order of its corners and axes; both products below walk them
    yrow = np.empty((c, 9), np.int64)
    yval = np.empty((c, 9))
    ny = np.zeros(c, np.int64)
    for i in range(c):
        p = points[i]
        for q in range(3):
            s = ycol[i, q]
            if s < 0:
                continue
            w = weights[p, q]
            for a in range(3):
                val = w * dirs[i, a]
                if val != 0.0:
                    yrow[i, ny[i]] = 3 * s + a
                    yval[i, ny[i]] = val
                    ny[i] += 1
    d = 3 * nv
    X = np.empty((d, d))
    for b in range(nv):
        pb = 3 * position[verts[b]]
        for be in range(3):
            for a in range(nv):
                pa = 3 * position[verts[a]]
                for al in range(3):
                    X[3 * a + al, 3 * b + be] = unit[pb + be, pa + al] * inv_E
    T = np.zeros((d, c))                      # T = X Y^T
    for j in range(c):
        for k in range(ny[j]):
            col, val = yrow[j, k], yval[j, k]
            for r in range(d):
                T[r, j] += X[r, col] * val
    A = np.zeros((c, c))                      # A = Y T
    for i in range(c):
        for k in range(ny[i]):
            r, val = yrow[i, k], yval[i, k]
            for j in range(c):
                A[i, j] += val * T[r, j]
    return A


@njit(cache=True)
def lu_solve(A, b):
    """``A^-1 b`` by Gaussian elimination with partial pivoting (the few active constraints of a
    step: a hand-written solve compiles in a fraction of the time numba's LAPACK binding takes).
    Returns ``(x, ok)``; ``ok`` is False on an exactly zero pivot."""
    n = b.shape[0]
    M = A.copy()
    x = b.copy()
    for k in range(n):
        p = k
        big = abs(M[k, k])
        for i in range(k + 1, n):
            if abs(M[i, k]) > big:
                big, p = abs(M[i, k]), i
        if big == 0.0:
            return x, False
        if p != k:
            for j in range(n):
                M[k, j], M[p, j] = M[p, j], M[k, j]
            x[k], x[p] = x[p], x[k]
        inv = 1.0 / M[k, k]
        for i in range(k + 1, n):
            f = M[i, k] * inv
            if f != 0.0:
                for j in range(k + 1, n):
                    M[i, j] -= f * M[k, j]
                x[i] -= f * x[k]
    for i in range(n - 1, -1, -1):
        s = x[i]
        for j in range(i + 1, n):
            s -= M[i, j] * x[j]
        x[i] = s / M[i, i]
    return x, True


@njit(cache=True)
def pinv_solve(A, b, rtol):
    """The minimum-norm least-squares ``A^+ b``, singular values below ``rtol`` of the largest
    dropped: from the eigenvectors of ``A^T A`` (eigenvalues ``sigma^2``)."""
    m, n = A.shape
    S = np.zeros((n, n))                      # A^T A
    Atb = np.zeros(n)                         # A^T b
    for k in range(m):
        for i in range(n):
            Atb[i] += A[k, i] * b[k]
            for j in range(n):
                S[i, j] += A[k, i] * A[k, j]
    w, V = np.linalg.eigh(S)
    cut = rtol * rtol * max(w.max(), TINY)
    y = np.zeros(n)                           # V^T A^T b, scaled by 1 / sigma^2
    for i in range(n):
        if w[i] > cut:
            s = 0.0
            for k in range(n):
                s += V[k, i] * Atb[k]
            y[i] = s / w[i]
    x = np.zeros(n)                           # V y
    for k in range(n):
        for i in range(n):
            x[k] += V[k, i] * y[i]
    return x


@njit(cache=True)
def solve_small(A, b, rtol):
    """``A^-1 b``, or the minimum-norm least-squares answer (singular values below
    ``rtol`` of the largest dropped) when ``A`` is (nearly) singular (:data:`mjbem.plugin.solver.RANK_RTOL`)."""
    x, ok = lu_solve(A, b)
    if ok:
        big = 0.0
        for i in range(x.shape[0]):
            if not np.isfinite(x[i]):
                ok = False
                break
            big = max(big, abs(x[i]))
    if ok:
        bmax = 0.0
        dmin = np.inf
        for i in range(b.shape[0]):
            bmax = max(bmax, abs(b[i]))
            dmin = min(dmin, abs(A[i, i]))
        if big <= 1e3 * (bmax / max(dmin, TINY)):
            return x
    return pinv_solve(A, b, rtol)


@njit(cache=True)
def active_set(A, rhs, uni, active, max_iter, block_iter, tol, rtol):
    """The active-set loop of :func:`solve_contacts`; ``active`` is updated in place.
    Returns z, iterations, and whether it gave up (then PGS finishes)."""
    nc = rhs.shape[0]
    z = np.zeros(nc)
    slack = np.empty(nc)
    it = 0
    while True:
        for i in range(nc):
            z[i] = 0.0
        na = 0
        for i in range(nc):
            if active[i]:
                na += 1
        if na:
            idx = np.empty(na, np.int64)
            r = 0
            for i in range(nc):
                if active[i]:
                    idx[r] = i
                    r += 1
            Aa = np.empty((na, na))
            ba = np.empty(na)
            for r in range(na):
                ba[r] = rhs[idx[r]]
                for s in range(na):
                    Aa[r, s] = A[idx[r], idx[s]]
            za = solve_small(Aa, ba, rtol)
            for r in range(na):
                z[idx[r]] = za[r]
        any_neg = False
        any_viol = False
        zmin, imin = np.inf, -1
        smin, jmin = np.inf, -1
        for i in range(nc):
            s = -rhs[i]
            for j in range(nc):
                s += A[i, j] * z[j]
            slack[i] = s
            if active[i] and uni[i] and z[i] < 0.0:
                any_neg = True
                if z[i] < zmin:
                    zmin, imin = z[i], i
            if not active[i] and s < -tol:
                any_viol = True
                if s < smin:
                    smin, jmin = s, i
        if not any_neg and not any_viol:
            return z, it, False
        it += 1
        if it > max_iter:
            return z, it, True
        if it <= block_iter:      # block pivots first: drop all adhesive, add all penetrating
            for i in range(nc):
                if active[i] and uni[i] and z[i] < 0.0:
                    active[i] = False
            if not any_neg:
                for i in range(nc):
                    if not active[i] and slack[i] < -tol:
                        active[i] = True
        elif any_neg:             # then one change at a time: most adhesive out first
            active[imin] = False
        else:                     # ... else the most penetrating in
            active[jmin] = True


@njit(cache=True)
def contacts(A, rhs, uni, warm, has_warm, reg, rtol_c, max_iter, block_iter, rtol):
    """:func:`solve_contacts` up to the stiffness: the regularized matrix, the tolerance,
    the initial active set, the active-set loop and the final projection. Returns z, the
    regularized A, active, iterations, whether the loop gave up, and the tolerance."""
    nc = rhs.shape[0]
    Ar = A.copy()
    if nc:
        s = 0.0
        for i in range(nc):
            s += abs(A[i, i])
        s = reg * (s / nc)
        for i in range(nc):
            Ar[i, i] += s
    big = 0.0
    for i in range(nc):
        big = max(big, abs(rhs[i]))
    tol = rtol_c * max(1e-12, big)
    active = np.empty(nc, np.bool_)
    any_uni = False
    for i in range(nc):
        active[i] = (warm[i] if has_warm else rhs[i] > 0) or not uni[i]
        if uni[i] and active[i]:
            any_uni = True
    if has_warm and not any_uni:
        for i in range(nc):
            active[i] = rhs[i] > 0 or not uni[i]
    z, it, gave_up = active_set(Ar, rhs, uni, active, max_iter, block_iter, tol, rtol)
    if not gave_up:
        for i in range(nc):
            if not active[i]:
                z[i] = 0.0
            elif uni[i] and z[i] < 0.0:
                z[i] = 0.0
    return z, Ar, active, it, gave_up, tol


@njit(cache=True)
def pgs(A, rhs, uni, z, sweeps, tol):
    """Projected Gauss-Seidel on ``A z >= rhs`` (unilateral rows, ``z >= 0``, complementary)
    and ``A z = rhs`` (bilateral rows), from ``z`` (updated in place and returned)."""
    n = len(rhs)
    for _ in range(sweeps):
        change = 0.0
        for i in range(n):
            r = rhs[i]
            for j in range(n):
                r -= A[i, j] * z[j]
            new = z[i] + r / A[i, i]
            if uni[i] and new < 0.0:
                new = 0.0
            d = abs(new - z[i]) * A[i, i]
            if d > change:
                change = d
            z[i] = new
        if change < tol:
            break
    return z


@njit(cache=True)
def assemble(cand, req, cgeom, mdir, u_c, gp, gbody, gtarget, u_g, rest, geom_body,
             body_dofs, dir_geom, coarse, tcorners, tweights, xipos, opos, orot):
    """The constraints of one step: unilateral contacts (``e = -m``) then three bilateral
    rows per grasped point; their owners (sorted bodies), the rigid-motion rates ``G`` when
    an owner has dofs, and the warm start (points in contact at the last step).

    Returns points (r,) int, e (r, 3), rhs (r,), unilateral (r,) bool, owners (o,) int,
    G (r, 6 o) (empty unless dynamic), dynamic bool, warm (r,) bool."""
    nc = cand.shape[0]
    ngp = gp.shape[0]
    mrow = nc + 3 * ngp
    bodies = np.empty(nc + ngp, np.int64)
    for i in range(nc):
        bodies[i] = geom_body[cgeom[i]]
    for i in range(ngp):
        bodies[nc + i] = gbody[i]
    owners = unique(bodies)
    dynamic = False
    for o in owners:
        if body_dofs[o]:
            dynamic = True
    points = np.empty(mrow, np.int64)
    e = np.zeros((mrow, 3))
    rhs = np.empty(mrow)
    uni = np.zeros(mrow, np.bool_)
    own = np.empty(mrow, np.int64)
    warm = np.ones(mrow, np.bool_)
    for i in range(nc):
        points[i] = cand[i]
        s = req[i]
        for a in range(3):
            e[i, a] = -mdir[i, a]
            s += mdir[i, a] * u_c[i, a]
        rhs[i] = s
        uni[i] = True
        own[i] = np.searchsorted(owners, bodies[i])
        warm[i] = dir_geom[cand[i]] >= 0
    for r in range(ngp):
        o = np.searchsorted(owners, gbody[r])
        for a in range(3):
            i = nc + 3 * r + a
            points[i] = gp[r]
            e[i, a] = 1.0
            rhs[i] = gtarget[r, a] - rest[gp[r], a] - u_g[r, a]
            own[i] = o
    nb = owners.shape[0]
    G = np.zeros((mrow, 6 * nb if dynamic else 0))
    if dynamic:
        com = np.empty((nb, 3))
        for k in range(nb):
            for a in range(3):
                s = 0.0
                for b in range(3):
                    s += (xipos[owners[k], b] - opos[b]) * orot[b, a]
                com[k, a] = s
        for i in range(mrow):
            if i < nc:
                j = cand[i]
                t = np.zeros(3)
                for q in range(3):
                    wq = tweights[j, q]
                    if wq != 0.0:
                        for a in range(3):
                            t[a] += wq * coarse[tcorners[j, q], a]
            else:
                t = gtarget[(i - nc) // 3].copy()
            o = own[i]
            r0, r1, r2 = t[0] - com[o, 0], t[1] - com[o, 1], t[2] - com[o, 2]
            e0, e1, e2 = e[i, 0], e[i, 1], e[i, 2]
            G[i, 6 * o + 0], G[i, 6 * o + 1], G[i, 6 * o + 2] = e0, e1, e2
            G[i, 6 * o + 3] = r1 * e2 - r2 * e1
            G[i, 6 * o + 4] = r2 * e0 - r0 * e2
            G[i, 6 * o + 5] = r0 * e1 - r1 * e0
    return points, e, rhs, uni, owners, G, dynamic, warm


@njit(cache=True)
def loads(cand, cgeom, mdir, gp, gbody, ginstr, z, geom_body, geom_instrument, owners,
          corners, weights, n_instruments):
    """Forces on the organ per loaded point (sorted) and their owners, the nodal split onto
    their face corners, and the force on each instrument (organ frame).

    Returns points (k,) int, forces (k, 3), owner (k,) int (index into ``owners``), vertices
    (v,) int (sorted, distinct), nodal (v, 3), instrument (n_instruments, 3)."""
    nc = cand.shape[0]
    ngp = gp.shape[0]
    tot = nc + ngp
    pts = np.empty(tot, np.int64)
    F = np.zeros((tot, 3))
    body = np.empty(tot, np.int64)
    ins = np.empty(tot, np.int64)
    keep = np.zeros(tot, np.bool_)
    for i in range(nc):
        pts[i] = cand[i]
        for a in range(3):
            F[i, a] = -z[i] * mdir[i, a]
        body[i] = geom_body[cgeom[i]]
        ins[i] = geom_instrument[cgeom[i]]
    for r in range(ngp):
        i = nc + r
        pts[i] = gp[r]
        for a in range(3):
            F[i, a] = z[nc + 3 * r + a]
        body[i] = gbody[r]
        ins[i] = ginstr[r]
    for i in range(tot):
        keep[i] = F[i, 0] != 0.0 or F[i, 1] != 0.0 or F[i, 2] != 0.0
    k = 0
    for i in range(tot):
        if keep[i]:
            k += 1
    sel = np.empty(k, np.int64)               # the loaded points ...
    r = 0
    for i in range(tot):
        if keep[i]:
            sel[r] = i
            r += 1
    if ngp:                                   # ... by point (grasped ones after contacts)
        keys = np.empty(k, np.int64)
        for r in range(k):
            keys[r] = pts[sel[r]]
        order = stable_order(keys)
        for r in range(k):
            keys[r] = sel[order[r]]
        sel = keys
    f_pts = np.empty(k, np.int64)
    f_org = np.empty((k, 3))
    for r in range(k):
        f_pts[r] = pts[sel[r]]
        for a in range(3):
            f_org[r, a] = F[sel[r], a]
    f_owner = np.empty(k, np.int64)
    nodes = np.empty(3 * k, np.int64)
    nodal = np.empty((3 * k, 3))
    instrument = np.zeros((n_instruments, 3))
    for r in range(k):
        i = sel[r]
        f_owner[r] = np.searchsorted(owners, body[i])
        p = pts[i]
        for q in range(3):
            nodes[3 * r + q] = corners[p, q]
            for a in range(3):
                nodal[3 * r + q, a] = weights[p, q] * F[i, a]
        for a in range(3):
            instrument[ins[i], a] -= F[i, a]
    # the nodal load on distinct vertices, summed in the order of the points
    verts = unique(nodes)
    load = np.zeros((verts.shape[0], 3))
    for r in range(3 * k):
        s = np.searchsorted(verts, nodes[r])
        for a in range(3):
            load[s, a] += nodal[r, a]
    return f_pts, f_org, f_owner, verts, load, instrument
