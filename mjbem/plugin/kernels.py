"""Compiled kernels of the contact geometry and detection (:mod:`mjbem.plugin.geometry`,
:mod:`mjbem.plugin.detection`), at module level so that numba's on-disk cache serves them across
processes (kernels defined inside a function and calling each other are closures, which numba
recompiles in every process: ~10 s at the first step).

Where a line along a point's direction enters and leaves a primitive geom (``interval1``), the
geom's outward normal at the point closest to a point (``normal1``), the winding number of the
rest surface (the onset test), and :func:`detect`, the whole per-step detection in one call. Their
NumPy reference is ``tests/plugin_reference.py``.
"""

import numpy as np
from numba import njit

from mjbem.constants import TINY
from mjbem.plugin.sort_kernels import sort_prefix


@njit(cache=True)
def quad(a, b, c):
    """Roots ``lo <= hi`` of ``a s^2 + 2 b s + c = 0`` (NaN, NaN where none)."""
    disc = b * b - a * c
    if disc < 0.0 or a <= TINY:
        return np.nan, np.nan
    r = np.sqrt(disc)
    return (-b - r) / a, (-b + r) / a


@njit(cache=True)
def slab(w, n, half, lo, hi):
    """Interval of ``s`` within ``[lo, hi]`` where ``|w + s n| <= half`` on every axis (NaN, NaN
    where empty)."""
    for k in range(3):
        if abs(n[k]) < TINY:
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
        lo, hi = slab((w0, w1, w2), (n0, n1, n2), size, -np.inf, np.inf)
    else:  # capsule 3, cylinder 5: axis z, radius size[0], half-length size[1]
        r, h = size[0], size[1]
        ax2 = n0 * n0 + n1 * n1
        if ax2 <= TINY:
            if w0 * w0 + w1 * w1 <= r * r:
                slo, shi = -np.inf, np.inf
            else:
                slo, shi = np.nan, np.nan
        else:
            slo, shi = quad(ax2, n0 * w0 + n1 * w1, w0 * w0 + w1 * w1 - r * r)
        if slo == slo:
            if abs(n2) < TINY:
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
    if inside or norm < TINY:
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
def detect(geom_table, poses, frame, history, targets, grid, points, state, surface, scratch, limits):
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

    The arguments, grouped (all arrays, organ frame unless said; :mod:`mjbem.plugin.detection`
    builds them):

    - ``geom_table = (ids, kinds, sizes, halves, bodies)``: the instrument geoms (MuJoCo ids,
      ``mjtGeom`` types, sizes, half extents of their boxes, their bodies);
    - ``poses = (geom_xpos, geom_xmat)``: MuJoCo's, world frame;
    - ``frame = (pos, rot)``: the organ frame in the world;
    - ``history = (has_prev, prev_pos, prev_mat, gpos, gmat)``: the geoms' last poses in, this
      step's written to ``gpos``, ``gmat``;
    - ``targets = (coarse, recompute, bounds)``: the coarse targets, whether they changed, and
      their box and largest displacement ``[lo, hi, umax]`` (updated when they did);
    - ``grid = (rest, lo, h, dims, start, verts)``: the rest grid of the broadphase;
    - ``points = (vp_indptr, vp_indices, tcorners, tweights, rest, normals, held, offset)``:
      vertex -> point incidence, how a point's target follows from the coarse targets, the
      points' rest positions and normals, the points on the held region, and each point's rest
      less the blend of its corners' rest targets (the points lie on the organ's true surface,
      :meth:`mjbem.plugin.points.ContactPoints.onto`);
    - ``state = (dirs, dir_geom, warm, touching, inside_geom, overdriven, clear, clear_pose)``:
      frozen directions and their geoms, the points in contact at the last step, per geom
      whether it touches, started inside, asks for more than ``max_indent`` (written), and is
      known to be clear of the organ (and from where);
    - ``surface = (vertices, faces)``: the coarse rest surface (winding number);
    - ``scratch = (mark, slot, stamp, vbuf, pbuf, b_p, b_lo, b_un, b_m, b_g)``: buffers;
    - ``limits = (edge_max, margin, onset_tol, clear_margin, max_indent)`` (m).

    Returns cand (c,) int, req (c,) (at most ``max_indent``), cgeom (c,) int, un (c,),
    m (c, 3), held_contacts int, and the deepest indentation asked beyond ``max_indent`` (0.0
    when none).
    """
    geoms, kinds, sizes, halves, slot_body = geom_table
    xpos, xmat = poses
    opos, orot = frame
    has_prev, prev_pos, prev_mat, gpos, gmat = history
    coarse, recompute, bounds = targets
    coarse_rest, grid_lo, grid_h, grid_dims, grid_start, grid_verts = grid
    vp_indptr, vp_indices, tcorners, tweights, rest, normals, held, offset = points
    dirs, dir_geom, warm, touching, inside_geom, overdriven, clear, clear_pose = state
    rest_v, rest_f = surface
    mark, slot, stamp, vbuf, pbuf, b_p, b_lo, b_un, b_m, b_g = scratch
    edge_max, margin, onset_tol, clear_margin, max_indent = limits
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
        sort_prefix(vbuf, nv)               # vertex order, as a plain scan would give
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
        flat = kind == 5 or kind == 6         # cylinder, box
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
            # the point now: its rest position (on the organ's true surface) moved by the
            # blend of its corners' displacements (offset: rest less the corners' rest blend)
            t0, t1, t2 = offset[j, 0], offset[j, 1], offset[j, 2]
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
                elif not first_contact and flat:
                    # its target inside a flat geom (cylinder, box) at both poses, yet not in
                    # contact: the geom met it from a side the filter below drops (a thin jaw
                    # pressing the tissue edge-on); along the rest normal its line asked for
                    # 4.5 mm through the jaw, 1 N in one step. It stays out, as it was. (A
                    # curved tool's rim points, pulled inside by the dent beside them, take
                    # the rest normal: a 3 mm press lost four fifths of its force without it)
                    continue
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
            # a new point of a touching flat geom already beyond the geom's far side along its
            # line (the geom lies behind it: a line from a rest position that the tissue's
            # displacement has carried past a thin jaw asks for a push back through the jaw;
            # measured before the rule above took the case that showed it: 4.5 mm, 1.2 N in
            # one step): not a contact from this side. A kept point
            # stays (no tunnelling); a geom's first contact keeps them all for the onset test;
            # curved geoms keep them (a probe teleported 10 cm into the liver is flagged as
            # overdriven through such points of its shaft, instead of sitting inside silently)
            if not was and not first_contact and flat and un > hi:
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
    cand = pbuf[:nout].copy()
    sort_prefix(cand, nout)
    req = np.empty(nout)
    cgeom = np.empty(nout, np.int64)
    un = np.empty(nout)
    m = np.empty((nout, 3))
    # past the small-deformation range: the point is pushed max_indent deep, its geom flagged
    deepest = 0.0
    for k in range(ng):
        overdriven[k] = False
    for r in range(nout):
        i = slot[cand[r]]
        d = -b_lo[i]
        if d > max_indent:
            overdriven[b_g[i]] = True
            deepest = max(deepest, d)
            d = max_indent
        req[r] = d
        cgeom[r] = b_g[i]
        un[r] = b_un[i]
        m[r, 0], m[r, 1], m[r, 2] = b_m[i, 0], b_m[i, 1], b_m[i, 2]
    return cand, req, cgeom, un, m, held_contacts, deepest
