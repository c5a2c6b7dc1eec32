"""Compiled kernels of the organ coupling (:mod:`mjbem.plugin.coupling`), at module level so that numba's
on-disk cache serves them across processes (kernels defined inside a function and calling each
other are closures, which numba recompiles in every process: ~10 s at the first step).

``mjbem.plugin.coupling._compiled_geometry()`` hands them out; the NumPy functions of
:mod:`mjbem.plugin.coupling` (``line_interval``, ``outward_normal``, ``solve_contacts``' fallback) are
their reference in the tests.
"""

import numpy as np
from numba import njit


@njit(cache=True)
def quad(a, b, c):
    disc = b * b - a * c
    if disc < 0.0 or a <= 1e-300:
        return np.nan, np.nan
    r = np.sqrt(disc)
    return (-b - r) / a, (-b + r) / a

@njit(cache=True)
def slab(w, n, half, lo, hi):
    for k in range(3):
        if abs(n[k]) < 1e-300:
            if abs(w[k]) > half[k]:
                return np.nan, np.nan
            continue
        t1 = (-half[k] - w[k]) / n[k]
        t2 = (half[k] - w[k]) / n[k]
        if t1 > t2:
            t1, t2 = t2, t1
        lo = max(lo, t1)
        hi = min(hi, t2)
    if lo > hi:
        return np.nan, np.nan
    return lo, hi

@njit(cache=True)
def interval1(kind, size, pos, R, px, py, pz, dx, dy, dz):
    """Where the line (p + s d) is inside the geom: (lo, hi), NaN when it misses."""
    ax, ay, az = px - pos[0], py - pos[1], pz - pos[2]
    w0 = ax * R[0, 0] + ay * R[1, 0] + az * R[2, 0]
    w1 = ax * R[0, 1] + ay * R[1, 1] + az * R[2, 1]
    w2 = ax * R[0, 2] + ay * R[1, 2] + az * R[2, 2]
    n0 = dx * R[0, 0] + dy * R[1, 0] + dz * R[2, 0]
    n1 = dx * R[0, 1] + dy * R[1, 1] + dz * R[2, 1]
    n2 = dx * R[0, 2] + dy * R[1, 2] + dz * R[2, 2]
    lo, hi = np.nan, np.nan
    if kind == 2:
        lo, hi = quad(n0 * n0 + n1 * n1 + n2 * n2, n0 * w0 + n1 * w1 + n2 * w2,
                      w0 * w0 + w1 * w1 + w2 * w2 - size[0] ** 2)
    elif kind == 4:
        a_ = (n0 / size[0]) ** 2 + (n1 / size[1]) ** 2 + (n2 / size[2]) ** 2
        b_ = n0 * w0 / size[0] ** 2 + n1 * w1 / size[1] ** 2 + n2 * w2 / size[2] ** 2
        c_ = (w0 / size[0]) ** 2 + (w1 / size[1]) ** 2 + (w2 / size[2]) ** 2 - 1.0
        lo, hi = quad(a_, b_, c_)
    elif kind == 6:
        lo, hi = -np.inf, np.inf
        for k in range(3):
            wk = w0 if k == 0 else (w1 if k == 1 else w2)
            nk = n0 if k == 0 else (n1 if k == 1 else n2)
            if abs(nk) < 1e-300:
                if abs(wk) > size[k]:
                    return np.nan, np.nan
                continue
            t1 = (-size[k] - wk) / nk
            t2 = (size[k] - wk) / nk
            if t1 > t2:
                t1, t2 = t2, t1
            lo = max(lo, t1)
            hi = min(hi, t2)
        if lo > hi:
            return np.nan, np.nan
    else:  # capsule 3, cylinder 5: axis z, radius size[0], half-length size[1]
        r, h = size[0], size[1]
        ax2 = n0 * n0 + n1 * n1
        if ax2 <= 1e-300:
            if w0 * w0 + w1 * w1 <= r * r:
                slo, shi = -np.inf, np.inf
            else:
                slo, shi = np.nan, np.nan
        else:
            slo, shi = quad(ax2, n0 * w0 + n1 * w1, w0 * w0 + w1 * w1 - r * r)
        if slo == slo:
            if abs(n2) < 1e-300:
                if abs(w2) <= h:
                    lo, hi = slo, shi
            else:
                t1 = (-h - w2) / n2
                t2 = (h - w2) / n2
                if t1 > t2:
                    t1, t2 = t2, t1
                lo, hi = max(slo, t1), min(shi, t2)
                if lo > hi:
                    lo, hi = np.nan, np.nan
        if kind == 3:
            for z in (h, -h):
                cl, ch = quad(n0 * n0 + n1 * n1 + n2 * n2, n0 * w0 + n1 * w1 + n2 * (w2 - z),
                              w0 * w0 + w1 * w1 + (w2 - z) ** 2 - r * r)
                if cl == cl:
                    if lo == lo:
                        lo, hi = min(lo, cl), max(hi, ch)
                    else:
                        lo, hi = cl, ch
    return lo, hi

@njit(cache=True)
def normal1(kind, size, pos, R, px, py, pz):
    """Outward unit normal (world) at the geom point closest to p; NaN inside."""
    ax, ay, az = px - pos[0], py - pos[1], pz - pos[2]
    w0 = ax * R[0, 0] + ay * R[1, 0] + az * R[2, 0]
    w1 = ax * R[0, 1] + ay * R[1, 1] + az * R[2, 1]
    w2 = ax * R[0, 2] + ay * R[1, 2] + az * R[2, 2]
    inside = False
    if kind == 2:
        g0, g1, g2 = w0, w1, w2
        inside = w0 * w0 + w1 * w1 + w2 * w2 < size[0] ** 2
    elif kind == 3:
        zc = min(max(w2, -size[1]), size[1])
        g0, g1, g2 = w0, w1, w2 - zc
        inside = g0 * g0 + g1 * g1 + g2 * g2 < size[0] ** 2
    elif kind == 4:
        g0, g1, g2 = w0 / size[0] ** 2, w1 / size[1] ** 2, w2 / size[2] ** 2
        inside = (w0 / size[0]) ** 2 + (w1 / size[1]) ** 2 + (w2 / size[2]) ** 2 < 1.0
    elif kind == 6:
        g0 = w0 - min(max(w0, -size[0]), size[0])
        g1 = w1 - min(max(w1, -size[1]), size[1])
        g2 = w2 - min(max(w2, -size[2]), size[2])
        inside = abs(w0) < size[0] and abs(w1) < size[1] and abs(w2) < size[2]
    else:
        rho = np.sqrt(w0 * w0 + w1 * w1)
        sc = size[0] / rho if rho > size[0] else 1.0
        g0, g1 = w0 - w0 * sc, w1 - w1 * sc
        g2 = w2 - min(max(w2, -size[1]), size[1])
        inside = rho < size[0] and abs(w2) < size[1]
    norm = np.sqrt(g0 * g0 + g1 * g1 + g2 * g2)
    if inside or norm < 1e-300:
        return np.nan, np.nan, np.nan
    return ((R[0, 0] * g0 + R[0, 1] * g1 + R[0, 2] * g2) / norm,
            (R[1, 0] * g0 + R[1, 1] * g1 + R[1, 2] * g2) / norm,
            (R[2, 0] * g0 + R[2, 1] * g1 + R[2, 2] * g2) / norm)

@njit(cache=True)
def interval(kind, size, pos, R, points, dirs, lo_out, hi_out):
    for i in range(points.shape[0]):
        lo_out[i], hi_out[i] = interval1(kind, size, pos, R, points[i, 0], points[i, 1],
                                         points[i, 2], dirs[i, 0], dirs[i, 1], dirs[i, 2])

@njit(cache=True)
def normal(kind, size, pos, R, points, out):
    for i in range(points.shape[0]):
        out[i, 0], out[i, 1], out[i, 2] = normal1(kind, size, pos, R, points[i, 0],
                                                  points[i, 1], points[i, 2])

@njit(cache=True)
def winding(vertices, faces, q0, q1, q2):
    """Winding number of a closed triangle mesh around q (1 inside, 0 outside)."""
    total = 0.0
    for f in range(faces.shape[0]):
        i, j, k = faces[f, 0], faces[f, 1], faces[f, 2]
        a0, a1, a2 = vertices[i, 0] - q0, vertices[i, 1] - q1, vertices[i, 2] - q2
        b0, b1, b2 = vertices[j, 0] - q0, vertices[j, 1] - q1, vertices[j, 2] - q2
        c0, c1, c2 = vertices[k, 0] - q0, vertices[k, 1] - q1, vertices[k, 2] - q2
        la = np.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
        lb = np.sqrt(b0 * b0 + b1 * b1 + b2 * b2)
        lc = np.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
        num = a0 * (b1 * c2 - b2 * c1) + a1 * (b2 * c0 - b0 * c2) + a2 * (b0 * c1 - b1 * c0)
        den = (la * lb * lc + (a0 * b0 + a1 * b1 + a2 * b2) * lc
               + (b0 * c0 + b1 * c1 + b2 * c2) * la + (c0 * a0 + c1 * a1 + c2 * a2) * lb)
        total += np.arctan2(num, den)
    return total / (2.0 * np.pi)

@njit(cache=True)
def detect(geoms, kinds, sizes, halves, xpos, xmat, opos, orot, has_prev, prev_pos, prev_mat,
           coarse, recompute, bounds, coarse_rest, grid_lo, grid_h, grid_dims, grid_start,
           grid_verts,
           vp_indptr, vp_indices, tcorners, tweights, rest, normals, held,
           dirs, dir_geom, warm, touching, inside_geom, edge_max, margin, onset_tol,
           rest_v, rest_f, mark, slot, stamp, vbuf, pbuf, b_p, b_lo, b_un, b_m, b_g,
           gpos, gmat, clear, clear_pose, clear_margin, slot_body):
    """Contact detection for all instrument geoms at once (one compiled call per step).

    Per geom: its pose in the organ frame (written to ``gpos``, ``gmat``), a world-box test
    against the coarse targets, the broadphase on the coarse targets (the geom's oriented box
    grown by the slack), the points on those vertices' faces plus those it holds, their
    directions (kept ones, else minus the geom's outward normal at its last pose, else now,
    else the rest normal; a new point whose direction is against its rest normal is dropped
    unless this is the geom's first contact), the interval of their lines ``rest + s m`` in
    the geom, the margin and held-region filters, and the onset test (a geom that starts
    touching from inside the organ is flagged in ``inside_geom``). Then the points of all
    geoms, each with its deepest geom, sorted by point.

    Returns cand (c,) int, req (c,), cgeom (c,) int, un (c,), m (c, 3), held_contacts int.
    """
    ng = geoms.shape[0]
    n = coarse.shape[0]
    moved = np.zeros(ng)
    for k in range(ng):
        g = geoms[k]
        for a in range(3):
            s = 0.0
            for b in range(3):
                s += (xpos[g, b] - opos[b]) * orot[b, a]
            gpos[k, a] = s
        for i in range(3):
            for j in range(3):
                s = 0.0
                for b in range(3):
                    s += orot[b, i] * xmat[g, 3 * b + j]
                gmat[k, i, j] = s
        if has_prev:
            d = 0.0
            for a in range(3):
                d += (gpos[k, a] - prev_pos[k, a]) ** 2
            moved[k] = np.sqrt(d)
    # the targets' box, and how far any target is from its rest point (max norm): the
    # broadphase looks the vertices up in a grid of their rest points
    # (kept in ``bounds`` = [lo, hi, umax] while the targets are unchanged)
    if recompute:
        for a in range(3):
            bounds[a] = np.inf
            bounds[3 + a] = -np.inf
        umax = 0.0
        for v in range(n):
            for a in range(3):
                x = coarse[v, a]
                if x < bounds[a]:
                    bounds[a] = x
                if x > bounds[3 + a]:
                    bounds[3 + a] = x
                d = abs(x - coarse_rest[v, a])
                if d > umax:
                    umax = d
        bounds[6] = umax
    blo = bounds[0:3]
    bhi = bounds[3:6]
    umax = bounds[6]
    near = np.zeros(ng, np.bool_)
    for k in range(ng):
        slack = margin + moved[k] + edge_max
        ok = True
        for a in range(3):
            ext = 0.0
            for b in range(3):
                ext += abs(gmat[k, a, b]) * halves[k, b]
            if gpos[k, a] + ext + slack < blo[a] or gpos[k, a] - ext - slack > bhi[a]:
                ok = False
        near[k] = ok
    for i in range(warm.shape[0]):
        near[dir_geom[warm[i]]] = True

    count = 0
    held_contacts = 0
    for k in range(ng):
        if not near[k]:
            touching[k] = False
            inside_geom[k] = False
            continue
        kind = kinds[k]
        size = sizes[k]
        pos = gpos[k]
        R = gmat[k]
        slack = margin + moved[k] + edge_max
        nf = 0
        for i in range(warm.shape[0]):
            if dir_geom[warm[i]] == k:
                nf += 1
        # clear: at its last broadphase every target was E = clear_pose[k, 12] or more
        # outside the geom's box (along one of its axes), E beyond the slack then; the
        # targets have not changed since, and no point of the box grown by the slack has
        # moved by more than what is left (a point l of the box moves by at most
        # |dc| + |dR| |l|): no target is within the slack now, nothing to look for
        if clear[k] and not recompute and nf == 0:
            dc = 0.0
            dr = 0.0
            for a in range(3):
                dc += (pos[a] - clear_pose[k, a]) ** 2
                for b in range(3):
                    dr += (R[a, b] - clear_pose[k, 3 + 3 * a + b]) ** 2
            E = clear_pose[k, 12]
            rho = 0.0
            for a in range(3):
                rho += (halves[k, a] + E) ** 2
            if np.sqrt(dc) + np.sqrt(dr) * np.sqrt(rho) + slack < E:
                touching[k] = False
                inside_geom[k] = False
                continue
        clear[k] = False
        outer = slack + clear_margin
        emin = outer
        nv = 0
        best = np.inf
        # grid cells that the geom's box (organ-aligned, grown by the slack, the clear margin
        # and the largest displacement) overlaps, then the exact oriented-box test on the
        # targets
        lo_c = np.empty(3, np.int64)
        hi_c = np.empty(3, np.int64)
        for a in range(3):
            ext = outer + umax
            for b in range(3):
                ext += abs(R[a, b]) * halves[k, b]
            lo_c[a] = max(int(np.floor((pos[a] - ext - grid_lo[a]) / grid_h)), 0)
            hi_c[a] = min(int(np.floor((pos[a] + ext - grid_lo[a]) / grid_h)), grid_dims[a] - 1)
        for cx in range(lo_c[0], hi_c[0] + 1):
          for cy in range(lo_c[1], hi_c[1] + 1):
            for cz in range(lo_c[2], hi_c[2] + 1):
              cell = (cx * grid_dims[1] + cy) * grid_dims[2] + cz
              for gi in range(grid_start[cell], grid_start[cell + 1]):
                v = grid_verts[gi]
                inbox = True
                within = True
                d2 = 0.0
                exmax = -np.inf
                for a in range(3):
                    x = 0.0
                    for b in range(3):
                        x += (coarse[v, b] - pos[b]) * R[b, a]
                    ex = abs(x) - halves[k, a]
                    if ex > outer:
                        within = False
                        inbox = False
                        break
                    if ex > slack:
                        inbox = False
                    if ex > exmax:
                        exmax = ex
                    if ex > 0.0:
                        d2 += ex * ex
                if within and exmax < emin:
                    emin = exmax
                if inbox:
                    vbuf[nv] = v
                    nv += 1
                    if d2 < best:
                        best = d2
        if nf == 0 and emin > slack:
            clear[k] = True
            for a in range(3):
                clear_pose[k, a] = pos[a]
                for b in range(3):
                    clear_pose[k, 3 + 3 * a + b] = R[a, b]
            clear_pose[k, 12] = emin
        vbuf[:nv] = np.sort(vbuf[:nv])      # vertex order, as a plain scan would give
        if nf == 0 and (nv == 0 or np.sqrt(best) > slack):
            touching[k] = False
            inside_geom[k] = False
            continue
        stamp[0] += 1
        st = stamp[0]
        npt = 0
        for i in range(nv):
            v = vbuf[i]
            for q in range(vp_indptr[v], vp_indptr[v + 1]):
                j = vp_indices[q]
                if mark[j] != st:
                    mark[j] = st
                    pbuf[npt] = j
                    npt += 1
        for i in range(warm.shape[0]):
            j = warm[i]
            if dir_geom[j] == k and mark[j] != st:
                mark[j] = st
                pbuf[npt] = j
                npt += 1
        first_contact = not touching[k]
        c0 = count
        any_pen = False
        any_was = False
        jmax = -1
        pmax = -np.inf
        # a point not in contact is kept only when the geom is less than the margin along
        # its line beyond its current displacement: lo - un < margin, with lo at least the
        # rest point's distance to the geom's box and un at most sqrt(3) umax. Points
        # farther than that need no normal and no interval.
        reach = margin + np.sqrt(3.0) * umax + 1e-9
        for i in range(npt):
            j = pbuf[i]
            # a point keeps its direction for the geoms of the body it is in contact with
            # (a probe's tip and shaft): against another body (the other jaw) it is a new
            # point, with that geom's normal. Along the kept line the other body may lie
            # on the far side of the point, and its interval would ask for a push right
            # through it (measured: 14 mm through the far jaw, 14 N on a 2 N grasp).
            was = dir_geom[j] >= 0 and slot_body[dir_geom[j]] == slot_body[k]
            if not was:
                dd = 0.0
                for a in range(3):
                    x = 0.0
                    for b in range(3):
                        x += (rest[j, b] - pos[b]) * R[b, a]
                    ex = abs(x) - halves[k, a]
                    if ex > 0.0:
                        dd += ex * ex
                if dd >= reach * reach:
                    continue
            t0 = t1 = t2 = 0.0
            for q in range(3):
                wq = tweights[j, q]
                if wq != 0.0:
                    v = tcorners[j, q]
                    t0 += wq * coarse[v, 0]
                    t1 += wq * coarse[v, 1]
                    t2 += wq * coarse[v, 2]
            if was:
                m0, m1, m2 = dirs[j, 0], dirs[j, 1], dirs[j, 2]
            else:
                d0 = np.nan
                d1 = d2_ = 0.0
                if has_prev:
                    d0, d1, d2_ = normal1(kind, size, prev_pos[k], prev_mat[k], t0, t1, t2)
                if d0 != d0:
                    d0, d1, d2_ = normal1(kind, size, pos, R, t0, t1, t2)
                if d0 == d0:
                    m0, m1, m2 = -d0, -d1, -d2_
                else:
                    m0, m1, m2 = normals[j, 0], normals[j, 1], normals[j, 2]
                if not first_contact:
                    if m0 * normals[j, 0] + m1 * normals[j, 1] + m2 * normals[j, 2] <= 0.0:
                        continue
            lo, hi = interval1(kind, size, pos, R, rest[j, 0], rest[j, 1], rest[j, 2],
                               m0, m1, m2)
            if lo != lo:
                continue
            un = (t0 - rest[j, 0]) * m0 + (t1 - rest[j, 1]) * m1 + (t2 - rest[j, 2]) * m2
            if not (lo - un < margin or was):
                continue
            if held[j]:
                if lo < un:
                    held_contacts += 1
                continue
            b_p[count] = j
            b_lo[count] = lo
            b_un[count] = un
            b_m[count, 0], b_m[count, 1], b_m[count, 2] = m0, m1, m2
            b_g[count] = k
            pen = un - lo
            if pen > 0.0:
                any_pen = True
            if was:
                any_was = True
            if pen > pmax:
                pmax = pen
                jmax = count
            count += 1
        # in contact: penetrating, or holding points from the last step (a resolved contact
        # has pen = 0 to rounding, which must not look like a new onset every step)
        now = any_pen or (touching[k] and any_was)
        if now and not touching[k]:
            j = b_p[jmax]
            m0, m1, m2 = b_m[jmax, 0], b_m[jmax, 1], b_m[jmax, 2]
            if m0 * normals[j, 0] + m1 * normals[j, 1] + m2 * normals[j, 2] < 0.0:
                inside_geom[k] = True          # it touches the surface from the inner side
            elif pmax <= onset_tol:
                inside_geom[k] = False
            else:
                lo = b_lo[jmax]
                q0, q1, q2 = rest[j, 0] + lo * m0, rest[j, 1] + lo * m1, rest[j, 2] + lo * m2
                if has_prev:
                    plo, phi = interval1(kind, size, prev_pos[k], prev_mat[k], rest[j, 0],
                                         rest[j, 1], rest[j, 2], m0, m1, m2)
                    if plo == plo:
                        q0, q1, q2 = (rest[j, 0] + plo * m0, rest[j, 1] + plo * m1,
                                      rest[j, 2] + plo * m2)
                    else:
                        q0, q1, q2 = prev_pos[k, 0], prev_pos[k, 1], prev_pos[k, 2]
                inside_geom[k] = winding(rest_v, rest_f, q0, q1, q2) > 0.5
        if not now:
            inside_geom[k] = False
        touching[k] = now
        if inside_geom[k]:
            count = c0

    # all geoms' points, sorted, each with its deepest geom (first geom on ties)
    stamp[0] += 1
    st = stamp[0]
    nout = 0
    for i in range(count):
        j = b_p[i]
        if mark[j] != st:
            mark[j] = st
            slot[j] = i
            pbuf[nout] = j
            nout += 1
        elif b_lo[i] < b_lo[slot[j]]:
            slot[j] = i
    cand = np.sort(pbuf[:nout])
    req = np.empty(nout)
    cgeom = np.empty(nout, np.int64)
    un = np.empty(nout)
    m = np.empty((nout, 3))
    for r in range(nout):
        i = slot[cand[r]]
        req[r] = -b_lo[i]
        cgeom[r] = b_g[i]
        un[r] = b_un[i]
        m[r, 0], m[r, 1], m[r, 2] = b_m[i, 0], b_m[i, 1], b_m[i, 2]
    return cand, req, cgeom, un, m, held_contacts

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
    d = 3 * nv
    X = np.empty((d, d))
    for b in range(nv):
        pb = 3 * position[verts[b]]
        for be in range(3):
            for a in range(nv):
                pa = 3 * position[verts[a]]
                for al in range(3):
                    X[3 * a + al, 3 * b + be] = unit[pb + be, pa + al] * inv_E
    T = np.zeros((d, c))
    for j in range(c):
        p = points[j]
        for q in range(3):
            s = ycol[j, q]
            if s < 0:
                continue
            w = weights[p, q]
            for be in range(3):
                val = w * dirs[j, be]
                if val == 0.0:
                    continue
                col = 3 * s + be
                for r in range(d):
                    T[r, j] += X[r, col] * val
    A = np.zeros((c, c))
    for i in range(c):
        p = points[i]
        for q in range(3):
            s = ycol[i, q]
            if s < 0:
                continue
            w = weights[p, q]
            for al in range(3):
                val = w * dirs[i, al]
                if val == 0.0:
                    continue
                r = 3 * s + al
                for j in range(c):
                    A[i, j] += val * T[r, j]
    return A

@njit(cache=True)
def solve_small(A, b, rtol):
    """``A^-1 b``, or the minimum-norm least-squares answer (singular values below
    ``rtol`` of the largest dropped) when ``A`` is (nearly) singular (see ``_solve``)."""
    ok = True
    try:
        x = np.linalg.solve(A, b)
    except Exception:  # singular
        ok = False
        x = np.zeros_like(b)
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
        if big <= 1e3 * (bmax / max(dmin, 1e-300)):
            return x
    return np.linalg.lstsq(A, b, rtol)[0]

@njit(cache=True)
def active_set(A, rhs, uni, active, max_iter, block_iter, tol, rtol):
    """The active-set loop of :func:`solve_contacts`; ``active`` is updated in place.
    Returns z, iterations, and whether it gave up (then PGS finishes)."""
    nc = rhs.shape[0]
    z = np.zeros(nc)
    slack = np.empty(nc)
    it = 0
    while True:
        z[:] = 0.0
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
def assemble(cand, req, cgeom, mdir, u_c, gp, gbody, gtarget, u_g, rest, geom_body,
             body_dofs, dir_geom, coarse, tcorners, tweights, xipos, opos, orot):
    """The constraints of one step: unilateral contacts (``e = -m``) then three bilateral
    rows per grasped point; their owners (sorted bodies), the rigid-motion rates ``G`` when
    an owner has dofs, and the warm start (points in contact at the last step)."""
    nc = cand.shape[0]
    ngp = gp.shape[0]
    mrow = nc + 3 * ngp
    bodies = np.empty(nc + ngp, np.int64)
    for i in range(nc):
        bodies[i] = geom_body[cgeom[i]]
    for i in range(ngp):
        bodies[nc + i] = gbody[i]
    owners = np.unique(bodies)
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
    return points, e, rhs, uni, owners, own, G, dynamic, warm

@njit(cache=True)
def loads(cand, cgeom, mdir, gp, gbody, ginstr, z, geom_body, geom_instrument, owners,
          corners, weights, n_instruments):
    """Forces on the organ per loaded point (sorted), their owners and instruments, the
    nodal split onto their face corners, and the force on each instrument (organ frame)."""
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
    sel = np.flatnonzero(keep)
    if ngp:
        sel = sel[np.argsort(pts[sel], kind="mergesort")]
    k = sel.shape[0]
    f_pts = pts[sel]
    f_org = F[sel]
    f_owner = np.empty(k, np.int64)
    f_instr = ins[sel]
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
    verts = np.unique(nodes)
    load = np.zeros((verts.shape[0], 3))
    for r in range(3 * k):
        s = np.searchsorted(verts, nodes[r])
        for a in range(3):
            load[s, a] += nodal[r, a]
    return f_pts, f_org, f_owner, f_instr, verts, load, instrument
