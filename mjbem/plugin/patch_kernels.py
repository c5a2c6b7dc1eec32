"""Compiled kernels of the sub-element contact correction (:mod:`mjbem.plugin.patch`): the pairs
of a constraint set (distances, directions, taper, the coarse near field read from the hat
table) and the corrected capacitance matrix for given patch radii. At module level, so that
numba's on-disk cache serves them across processes.

Both walk only the pairs closer than the cutoff (the correction is exactly zero beyond it), so
a step's cost grows with the number of touched points times the points within a few elements
of each, not with their square.
"""

import numpy as np
from numba import njit

from mjbem.plugin.kernels import interval1

CURVED = 0          # mjbem.plugin.patch.CURVED: Hertz's pressure; else a flat punch
_SPHERE, _CAPSULE, _ELLIPSOID = 2, 3, 4   # mujoco.mjtGeom: the kinds with an apex row


@njit(cache=True)
def _core(kind, size, pos, R, x0, x1, x2):
    """The nearest point of a curved geom's core to ``x`` (a capsule's axis segment, else its
    centre)."""
    c0, c1, c2 = pos[0], pos[1], pos[2]
    if kind == _CAPSULE:
        s = (x0 - c0) * R[0, 2] + (x1 - c1) * R[1, 2] + (x2 - c2) * R[2, 2]
        s = min(max(s, -size[1]), size[1])
        c0, c1, c2 = c0 + s * R[0, 2], c1 + s * R[1, 2], c2 + s * R[2, 2]
    return c0, c1, c2


#: A body's apex row stays on the last step's point while that lies within this many coarse
#: edges (across the surface normal) of the point nearest the core: where two points are about
#: as near (a probe's shaft sunk through the surface, its axis along the normals) the apex
#: otherwise alternated between them every step, and with it the seat (1.7 mm apart) and the
#: force (0.15 / 0.7 N increments in a steady press 12 mm deep; 0.05 and 0.15 edges still let
#: it switch, by 0.5 and 0.7 N, 0.3 not). The nearest point is within about 0.58 edges of the
#: core; with 0.3 more the true seat stays among the kept point's near triangles
#: (:data:`SEAT_REACH`).
APEX_HYSTERESIS = 0.3
#: The fine triangles a contact point's apex may be seated on: those within this many coarse
#: edges of the point (:func:`mjbem.plugin.points.surface_patches`; 0.75 before the hysteresis).
SEAT_REACH = 0.9


@njit(cache=True)
def apexes(cand, req, cgeom, mdir, targets, geom_kind, geom_size, gpos, gmat, body_slot, rest,
           normals, ptr, index, triangles, weights, edge, max_depth, previous):
    """The apex rows of the curved patches (:meth:`mjbem.plugin.coupling.OrganCoupling._seat_apexes`).

    Per body's curved patch (sphere, capsule, ellipsoid rows), the row whose point (now at
    ``targets``) lies nearest a curved geom's core across the surface normal there is moved to
    the apex (of the body's geoms, the one whose apex lies deepest; a capsule only where no
    sphere or ellipsoid of the body reaches the organ): the point of the organ's surface near
    it (``ptr, index, triangles``, :func:`mjbem.plugin.points.surface_patches`) nearest the
    core (:func:`_seat`), line through the core, depth from :func:`mjbem.plugin.kernels.interval1`.
    ``previous`` (body slots,) holds each body's apex point of the last step (-1: none): it
    stays the apex row while it lies within :data:`APEX_HYSTERESIS` edges of the nearest
    (:func:`_nearest_row`). Returns ``req``, ``mdir``
    (copies; the apex's depth capped at ``max_depth``, the detector's small-deformation range),
    the rows' rest positions ``(c, 3)`` and the apex row of each body slot (-1: none)."""
    c = cand.shape[0]
    req_out = req.copy()
    m_out = mdir.copy()
    positions = np.empty((c, 3))
    for i in range(c):
        for a in range(3):
            positions[i, a] = rest[cand[i], a]
    nb = 0
    for i in range(c):
        nb = max(nb, body_slot[cgeom[i]] + 1)
    rows = np.full(nb, -1)
    depth = np.full(nb, -np.inf)
    present = np.zeros(nb, dtype=np.bool_)
    for i in range(c):
        present[body_slot[cgeom[i]]] = True
    for j in range(2 * geom_kind.shape[0]):
        # every curved geom of a touching body, those with a point core (sphere, ellipsoid)
        # first: a capsule's seat only where none of them reaches the organ
        g = j % geom_kind.shape[0]
        kind = geom_kind[g]
        first = j < geom_kind.shape[0]
        if kind != _SPHERE and kind != _CAPSULE and kind != _ELLIPSOID:
            continue
        if (kind == _CAPSULE) == first:
            continue
        q = body_slot[g]
        if q >= nb or not present[q] or (not first and rows[q] >= 0):
            continue
        # geom g of body q: its row nearest its core across the surface normal, seated; the
        # body's apex is the geom's whose apex lies deepest (the tool is the union of the
        # body's curved geoms: a probe pushed past its tip's equator meets tip and shaft, and
        # its points change geoms from step to step; the shaft's axis, beside a point below
        # the tip's centre, tilts its line)
        i = _nearest_row(g, q, kind, cand, cgeom, geom_kind, geom_size, gpos, gmat, body_slot,
                         targets, normals, previous[q] if q < previous.shape[0] else -1,
                         APEX_HYSTERESIS * edge)
        if i < 0:
            continue
        p = cand[i]
        if weights[p, 0] == 0.0 and weights[p, 1] == 0.0 and weights[p, 2] == 0.0:
            continue                                   # held
        x0, x1, x2 = _seat(kind, geom_size[g], gpos[g], gmat[g], rest[p], targets[i], ptr, index,
                           triangles, p)
        n0 = x0 + targets[i, 0] - rest[p, 0]
        n1 = x1 + targets[i, 1] - rest[p, 1]
        n2 = x2 + targets[i, 2] - rest[p, 2]
        k0, k1, k2 = _core(kind, geom_size[g], gpos[g], gmat[g], n0, n1, n2)
        m0, m1, m2 = k0 - n0, k1 - n1, k2 - n2
        length = np.sqrt(m0 * m0 + m1 * m1 + m2 * m2)
        if length > 1e-9 * edge:
            m0, m1, m2 = m0 / length, m1 / length, m2 / length
            if m0 * mdir[i, 0] + m1 * mdir[i, 1] + m2 * mdir[i, 2] < 0.0:
                # the tissue is pushed past the core (the core inside the dented surface): the
                # same line through it, pointing out of the organ
                m0, m1, m2 = -m0, -m1, -m2
        else:                 # the core on the dented surface: the row's own line
            m0, m1, m2 = mdir[i, 0], mdir[i, 1], mdir[i, 2]
        lo, hi = interval1(kind, geom_size[g], gpos[g], gmat[g], x0, x1, x2, m0, m1, m2)
        if not (lo < 0.0 and -lo > depth[q]):
            continue          # NaN (the line misses it), the tool not reached, or shallower
        if rows[q] >= 0:      # a shallower geom's apex row goes back to its own line
            r = rows[q]
            req_out[r] = req[r]
            m_out[r, 0], m_out[r, 1], m_out[r, 2] = mdir[r, 0], mdir[r, 1], mdir[r, 2]
            positions[r, 0], positions[r, 1], positions[r, 2] = (rest[cand[r], 0],
                                                                 rest[cand[r], 1],
                                                                 rest[cand[r], 2])
        depth[q] = -lo
        req_out[i] = min(-lo, max_depth)
        m_out[i, 0], m_out[i, 1], m_out[i, 2] = m0, m1, m2
        positions[i, 0], positions[i, 1], positions[i, 2] = x0, x1, x2
        rows[q] = i
    return req_out, m_out, positions, rows


@njit(cache=True)
def _nearest_row(g, q, kind, cand, cgeom, geom_kind, geom_size, gpos, gmat, body_slot, targets,
                 normals, previous, tolerance):
    """The curved row of body slot ``q`` whose point (now at ``targets``) lies nearest the
    core of geom ``g`` across its surface normal (-1: the body has no curved row); the row of
    point ``previous`` (the last step's apex) while it is within ``tolerance`` (m) of that."""
    best = -1
    best_off = np.inf
    kept = -1
    kept_off = np.inf
    for i in range(cand.shape[0]):
        h = cgeom[i]
        if body_slot[h] != q:
            continue
        kh = geom_kind[h]
        if kh != _SPHERE and kh != _CAPSULE and kh != _ELLIPSOID:
            continue
        p = cand[i]
        k0, k1, k2 = _core(kind, geom_size[g], gpos[g], gmat[g], targets[i, 0], targets[i, 1],
                           targets[i, 2])
        w0, w1, w2 = k0 - targets[i, 0], k1 - targets[i, 1], k2 - targets[i, 2]
        wn = w0 * normals[p, 0] + w1 * normals[p, 1] + w2 * normals[p, 2]
        w0, w1, w2 = w0 - wn * normals[p, 0], w1 - wn * normals[p, 1], w2 - wn * normals[p, 2]
        off = np.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
        if off < best_off:
            best_off = off
            best = i
        if p == previous:
            kept, kept_off = i, off
    if kept >= 0 and kept_off <= best_off + tolerance:
        return kept
    return best


@njit(cache=True)
def _closest_on_triangle(p0, p1, p2, t):
    """The point of triangle ``t (3, 3)`` nearest ``p`` (Ericson's regions)."""
    ab0, ab1, ab2 = t[1, 0] - t[0, 0], t[1, 1] - t[0, 1], t[1, 2] - t[0, 2]
    ac0, ac1, ac2 = t[2, 0] - t[0, 0], t[2, 1] - t[0, 1], t[2, 2] - t[0, 2]
    ap0, ap1, ap2 = p0 - t[0, 0], p1 - t[0, 1], p2 - t[0, 2]
    d1 = ab0 * ap0 + ab1 * ap1 + ab2 * ap2
    d2 = ac0 * ap0 + ac1 * ap1 + ac2 * ap2
    if d1 <= 0.0 and d2 <= 0.0:
        return t[0, 0], t[0, 1], t[0, 2]
    bp0, bp1, bp2 = p0 - t[1, 0], p1 - t[1, 1], p2 - t[1, 2]
    d3 = ab0 * bp0 + ab1 * bp1 + ab2 * bp2
    d4 = ac0 * bp0 + ac1 * bp1 + ac2 * bp2
    if d3 >= 0.0 and d4 <= d3:
        return t[1, 0], t[1, 1], t[1, 2]
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        w = d1 / (d1 - d3)
        return t[0, 0] + w * ab0, t[0, 1] + w * ab1, t[0, 2] + w * ab2
    cp0, cp1, cp2 = p0 - t[2, 0], p1 - t[2, 1], p2 - t[2, 2]
    d5 = ab0 * cp0 + ab1 * cp1 + ab2 * cp2
    d6 = ac0 * cp0 + ac1 * cp1 + ac2 * cp2
    if d6 >= 0.0 and d5 <= d6:
        return t[2, 0], t[2, 1], t[2, 2]
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        w = d2 / (d2 - d6)
        return t[0, 0] + w * ac0, t[0, 1] + w * ac1, t[0, 2] + w * ac2
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return (t[1, 0] + w * (t[2, 0] - t[1, 0]), t[1, 1] + w * (t[2, 1] - t[1, 1]),
                t[1, 2] + w * (t[2, 2] - t[1, 2]))
    den = 1.0 / (va + vb + vc)
    v = vb * den
    w = vc * den
    return (t[0, 0] + ab0 * v + ac0 * w, t[0, 1] + ab1 * v + ac1 * w,
            t[0, 2] + ab2 * v + ac2 * w)


@njit(cache=True)
def _seat(kind, size, pos, R, x, target, ptr, index, triangles, p):
    """The point of the organ's surface near contact point ``p`` (its triangles
    ``triangles[index[ptr[p]:ptr[p + 1]]]``, at rest) nearest a curved geom's core: the core
    taken relative to the point (now at ``target``, at rest at ``x``), its nearest point
    renewed for a capsule. Returns the rest position (``x`` when the point lists no
    triangle)."""
    d0, d1, d2 = target[0] - x[0], target[1] - x[1], target[2] - x[2]
    y0, y1, y2 = x[0], x[1], x[2]
    for outer in range(3):
        k0, k1, k2 = _core(kind, size, pos, R, y0 + d0, y1 + d1, y2 + d2)
        k0, k1, k2 = k0 - d0, k1 - d1, k2 - d2                  # the core, at rest
        best = np.inf
        for j in range(ptr[p], ptr[p + 1]):
            c0, c1, c2 = _closest_on_triangle(k0, k1, k2, triangles[index[j]])
            dist = (c0 - k0) ** 2 + (c1 - k1) ** 2 + (c2 - k2) ** 2
            if dist < best:
                best = dist
                y0, y1, y2 = c0, c1, c2
        if kind != _CAPSULE:
            break
    return y0, y1, y2


@njit(cache=True)
def hat_at(ptr, idx, val, k, m):
    """``H(k, x_m)`` from the hat table (CSR, row ``k`` sorted by vertex), 0 beyond its reach."""
    lo, hi = ptr[k], ptr[k + 1]
    while lo < hi:
        mid = (lo + hi) // 2
        if idx[mid] < m:
            lo = mid + 1
        else:
            hi = mid
    if lo < ptr[k + 1] and idx[lo] == m:
        return val[lo]
    return 0.0


@njit(cache=True)
def pairs(points, dirs, rest, normals, corners, weights, ptr, idx, val, edge, cutoff,
          taper_start, tangential, e_star):
    """What the correction of a constraint set needs besides the patch radii.

    Returns ``r (c, c)`` the points' rest distances (m), ``factor (c, c)`` the directions'
    factor times the taper over ``E*`` (m^2/N; zero beyond ``cutoff`` edges and on held
    points) and ``coarse (c, c)`` the coarse near field ``sum_m sum_k w_im w_jk H(k, x_m)``
    (1/m) on the pairs whose factor is not zero."""
    c = points.shape[0]
    r = np.zeros((c, c))
    factor = np.zeros((c, c))
    coarse = np.zeros((c, c))
    cn = np.empty(c)
    held = np.empty(c, np.bool_)
    for i in range(c):
        p = points[i]
        cn[i] = dirs[i, 0] * normals[p, 0] + dirs[i, 1] * normals[p, 1] + dirs[i, 2] * normals[p, 2]
        held[i] = weights[p, 0] == 0.0 and weights[p, 1] == 0.0 and weights[p, 2] == 0.0
    far = cutoff * edge
    for i in range(c):
        pi = points[i]
        for j in range(c):
            pj = points[j]
            d0 = rest[pi, 0] - rest[pj, 0]
            d1 = rest[pi, 1] - rest[pj, 1]
            d2 = rest[pi, 2] - rest[pj, 2]
            rij = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            r[i, j] = rij
            if rij >= far or held[i] or held[j]:
                continue
            t = (rij / edge - taper_start) / (cutoff - taper_start)
            t = min(max(t, 0.0), 1.0)
            taper = 0.5 * (1.0 + np.cos(np.pi * t))
            ee = dirs[i, 0] * dirs[j, 0] + dirs[i, 1] * dirs[j, 1] + dirs[i, 2] * dirs[j, 2]
            nn = cn[i] * cn[j]
            factor[i, j] = (nn + tangential * (ee - nn)) * taper / e_star
            s = 0.0
            for a in range(3):
                wa = weights[pi, a]
                if wa == 0.0:
                    continue
                m = corners[pi, a]
                for b in range(3):
                    wb = weights[pj, b]
                    if wb != 0.0:
                        s += wa * wb * hat_at(ptr, idx, val, corners[pj, b], m)
            coarse[i, j] = s
    return r, factor, coarse


@njit(cache=True)
def corrected(A0, r, factor, coarse, kind, radius):
    """``A0`` with ``dA = factor (patch_j(r_ij) - coarse)`` added on its leading ``c x c``
    block (``c = len(radius)``, the contact rows; grasp rows after them keep ``A0``):
    ``patch_j`` the half-space displacement per unit force times ``E*`` of Hertz's pressure of
    radius ``radius[j]`` (``kind[j] == CURVED``) or of a flat punch of that radius."""
    A = A0.copy()
    c = radius.shape[0]
    for j in range(c):
        a = radius[j]
        hertz = kind[j] == CURVED
        for i in range(c):
            f = factor[i, j]
            if f == 0.0:
                continue
            rij = r[i, j]
            if hertz:
                if rij <= a:
                    q = rij / a
                    u = 3.0 * (2.0 - q * q) / (8.0 * a)
                else:
                    s = rij / a
                    u = 3.0 / (4.0 * np.pi * a) * ((2.0 - s * s) * np.arcsin(1.0 / s)
                                                   + np.sqrt(s * s - 1.0))
            elif rij <= a:
                u = 0.5 / a
            else:
                u = np.arcsin(a / rij) / (np.pi * a)
            A[i, j] += f * (u - coarse[i, j])
    return A


@njit(cache=True)
def radii(z, group, kind, tool, radius, history, iteration, e_star, min_radius):
    """The patch radii for the next solve of a step's fixed point, from this solve's forces.

    Per patch ``q`` (``group``: the patch of each contact row) its force ``F_q`` (the sum of
    its rows' ``z > 0``) and its count of rows in contact ``N_q``; then per row Hertz's
    ``(3 F R / (4 E*))^(1/3)`` (curved, ``tool`` = R) or the footprint over ``sqrt(N_q)``
    (flat, ``tool`` = its radius), floored at ``min_radius``. The curved patches' forces go
    through a secant step in ``log F`` on the map ``F_used -> F_solved``, whose fixed point is
    the step's answer: Hertz on a half-space has ``log F' = log F / 3 + c`` (rate 1/3, taken
    while there is no secant yet); the body's compliance in series lowers the rate (the
    secant's estimate, clipped to [0, 0.5]); the first solve's forces are taken as they are
    (its radii came from the depths, not from a force).

    ``history (3, patches)``: the logs used for this solve, the previous ones, the previous
    solve's logs (written); ``iteration``: 0 for the step's first solve. Returns the radii
    ``(c,)`` and the largest relative change of a loaded row's radius against ``radius``.
    """
    c = z.shape[0]
    ng = history.shape[1]
    force = np.zeros(ng)
    count = np.zeros(ng)
    for i in range(c):
        if z[i] > 0.0:
            force[group[i]] += z[i]
            count[group[i]] += 1.0
    for q in range(ng):
        if force[q] <= 0.0:
            continue
        g = np.log(force[q])
        if iteration == 0:
            x_next = g
        else:
            x = history[0, q]
            rate = 1.0 / 3.0
            if iteration >= 2:
                dx = x - history[1, q]
                if abs(dx) > 1e-12:
                    rate = min(max((g - history[2, q]) / dx, 0.0), 0.5)
            x_next = (g - rate * x) / (1.0 - rate)
        history[1, q] = history[0, q]
        history[2, q] = g
        history[0, q] = x_next
        force[q] = np.exp(x_next)
    out = np.empty(c)
    change = 0.0
    for i in range(c):
        q = group[i]
        if kind[i] == CURVED:
            a = np.cbrt(3.0 * force[q] * tool[i] / (4.0 * e_star))
        else:
            a = tool[i] / np.sqrt(max(count[q], 1.0))
        a = max(a, min_radius)
        out[i] = a
        if z[i] > 0.0:
            change = max(change, abs(a - radius[i]) / radius[i])
    return out, change


@njit(cache=True)
def _cross(a0, a1, a2, b0, b1, b2):
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


@njit(cache=True)
def hat_rows(vertices, faces, star_ptr, star_faces, loaded, near_ptr, near_idx, gx, gw, tiny):
    """The hat table's values: for each vertex ``k = loaded[r]`` and each vertex
    ``m = near_idx[near_ptr[r]:near_ptr[r + 1]]``, ``H(k, x_m)`` (1/m), the half-space
    displacement ``E* u_z / F`` at ``x_m`` of the hat traction of a unit nodal force at ``k``
    (:func:`mjbem.bem.halfspace.hat_normal`, the same quadrature: each of ``k``'s star
    triangles cut into three at the
    target's projection, ``len(gx)^2`` Duffy points each, ``gx, gw`` the Gauss points on
    [0, 1]). ``star_faces[star_ptr[k]:star_ptr[k + 1]]``: the faces around ``k``."""
    out = np.zeros(near_idx.shape[0])
    ng = gx.shape[0]
    P = np.empty((3, 3))
    for r in range(loaded.shape[0]):
        k = loaded[r]
        area = 0.0
        for q in range(star_ptr[k], star_ptr[k + 1]):
            f = star_faces[q]
            corner = 0
            for c in range(3):
                P[c] = vertices[faces[f, c]]
                if faces[f, c] == k:
                    corner = c
            n0, n1, n2 = _cross(P[1, 0] - P[0, 0], P[1, 1] - P[0, 1], P[1, 2] - P[0, 2],
                                P[2, 0] - P[0, 0], P[2, 1] - P[0, 1], P[2, 2] - P[0, 2])
            twice = np.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
            area += twice / 6.0
            s = max(twice, tiny)
            n0, n1, n2 = n0 / s, n1 / s, n2 / s
            ia, ib = (corner + 1) % 3, (corner + 2) % 3
            hc0, hc1, hc2 = _cross(n0, n1, n2, P[ib, 0] - P[ia, 0], P[ib, 1] - P[ia, 1],
                                   P[ib, 2] - P[ia, 2])
            for t in range(near_ptr[r], near_ptr[r + 1]):
                m = near_idx[t]
                x0, x1, x2 = vertices[m, 0], vertices[m, 1], vertices[m, 2]
                h = (x0 - P[0, 0]) * n0 + (x1 - P[0, 1]) * n1 + (x2 - P[0, 2]) * n2
                a0, a1, a2 = x0 - h * n0, x1 - h * n1, x2 - h * n2          # the apex
                # phi(xi) = hcross . (xi - ha) / twice, xi = apex + u d
                pa = ((a0 - P[ia, 0]) * hc0 + (a1 - P[ia, 1]) * hc1 + (a2 - P[ia, 2]) * hc2) / twice
                total = 0.0
                for e in range(3):
                    ie, je = (e + 1) % 3, (e + 2) % 3
                    b0, b1, b2 = P[ie, 0] - a0, P[ie, 1] - a1, P[ie, 2] - a2      # b - apex
                    c0, c1, c2 = P[je, 0] - P[ie, 0], P[je, 1] - P[ie, 1], P[je, 2] - P[ie, 2]
                    s0, s1, s2 = _cross(b0, b1, b2, b0 + c0, b1 + c1, b2 + c2)
                    signed = s0 * n0 + s1 * n1 + s2 * n2
                    if not abs(signed) > 1e-14 * twice:
                        continue
                    for j in range(ng):
                        v = gx[j]
                        d0, d1, d2 = b0 + v * c0, b1 + v * c1, b2 + v * c2
                        dd = d0 * d0 + d1 * d1 + d2 * d2
                        pd = (d0 * hc0 + d1 * hc1 + d2 * hc2) / twice
                        for i in range(ng):
                            u = gx[i]
                            dist = np.sqrt(u * u * dd + h * h)
                            phi = pa + u * pd
                            if dist > tiny:
                                val = phi * u * signed / dist
                            else:
                                val = phi * abs(signed) / max(np.sqrt(dd), tiny)
                            total += gw[i] * gw[j] * val
                out[t] += total
        for t in range(near_ptr[r], near_ptr[r + 1]):
            out[t] /= np.pi * area
    return out
