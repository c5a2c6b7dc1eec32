"""Conforming refinement of triangle surfaces: longest-edge bisection and edge splits.

The helpers the conforming BEM meshes (:mod:`mjbem.surfaces.conform`) and the FEM references'
graded surfaces (:mod:`mjbem.reference.fem`, :mod:`mjbem.reference.organ_patch`) share:

- :func:`edges_of`: unique edges and each face's edge indices;
- :func:`bisect`: conforming longest-edge bisection of marked faces;
- :func:`split_faces`: split faces at given points on one or two of their edges;
- :func:`bisect_toward`: one round of graded bisection towards a set of points
  (:data:`BISECT_SLACK`);
- :func:`mean_edge`: a mesh's mean edge length.
"""

from __future__ import annotations

import numpy as np

__all__ = ["BISECT_SLACK", "edges_of", "bisect", "split_faces", "bisect_toward", "mean_edge"]

#: A triangle is bisected while its longest edge exceeds this factor times the target length.
BISECT_SLACK = 1.4


def edges_of(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique edges ``(ne, 2)`` and, per face, the edge index of local edge k = (v_k, v_k+1)."""
    local = np.stack([faces, np.roll(faces, -1, axis=1)], axis=-1)
    edges, inverse = np.unique(np.sort(local, axis=-1).reshape(-1, 2), axis=0, return_inverse=True)
    return edges, inverse.reshape(-1, 3)


def bisect(unit: np.ndarray, faces: np.ndarray, physical: np.ndarray, marked: np.ndarray):
    """Conforming longest-edge bisection of the ``marked`` faces of a closed surface.

    Every marked face has its longest edge split; a face with any split edge also has its
    longest edge split (closure, iterated), and then is divided into 2, 3 or 4 triangles.
    New vertices are edge midpoints on the unit sphere (the caller maps them to the surface).
    Orientation is kept; angles stay bounded below by about half the initial minimum.

    Returns the new ``unit`` and ``faces`` and the parent edge ``(k, 2)`` of each new vertex.
    """
    edges, face_edges = edges_of(faces)
    length = np.linalg.norm(physical[edges[:, 0]] - physical[edges[:, 1]], axis=1)
    # Longest local edge of each face; ties broken by the global edge index (deterministic).
    ranked = length[face_edges] * (1.0 + 1e-9 * face_edges / len(edges))
    longest = np.argmax(ranked, axis=1)
    rows = np.arange(len(faces))
    split = np.zeros(len(edges), dtype=bool)
    split[face_edges[marked, longest[marked]]] = True
    while True:
        need = split[face_edges].any(axis=1) & ~split[face_edges[rows, longest]]
        if not need.any():
            break
        split[face_edges[need, longest[need]]] = True
    new_vertex = np.full(len(edges), -1)
    cut = np.flatnonzero(split)
    new_vertex[cut] = len(unit) + np.arange(len(cut))
    mid = unit[edges[cut, 0]] + unit[edges[cut, 1]]
    unit = np.vstack([unit, mid / np.linalg.norm(mid, axis=1, keepdims=True)])
    # Rotate each face so that its longest edge is (a, b); m, n, p split (a,b), (b,c), (c,a).
    rot = (longest[:, None] + np.arange(3)) % 3
    a, b, c = (faces[rows, rot[:, k]] for k in range(3))
    m, n, p = (new_vertex[face_edges[rows, rot[:, k]]] for k in range(3))
    sm, sn, sp = m >= 0, n >= 0, p >= 0

    def tris(mask, *triples):
        return [np.column_stack(t)[mask] for t in triples]

    out = [faces[~sm]]
    out += tris(sm & ~sn & ~sp, (a, m, c), (m, b, c))
    out += tris(sm & sn & ~sp, (a, m, c), (m, b, n), (m, n, c))
    out += tris(sm & ~sn & sp, (a, m, p), (p, m, c), (m, b, c))
    out += tris(sm & sn & sp, (a, m, p), (p, m, c), (m, b, n), (m, n, c))
    return unit, np.vstack(out), edges[cut]


def split_faces(faces, new_vertex_of_edge, vertices):
    """Split faces with one or two split edges (``new_vertex_of_edge[e] >= 0``, edges as
    :func:`edges_of`) conformingly: into two triangles, or a triangle and a quad cut along its
    shorter diagonal (``vertices`` gives the lengths)."""
    _, face_edges = edges_of(faces)
    mids = new_vertex_of_edge[face_edges]  # (f, 3): vertex on local edge k = (v_k, v_k+1)
    count = (mids >= 0).sum(axis=1)
    if np.any(count == 3):
        raise RuntimeError("a triangle has all three edges split (it crosses the boundary twice)")
    rows = np.arange(len(faces))
    # Rotate so that local edge 0 is split (one split edge) or edges 0 and 2 are (two).
    first = np.where(count == 1, np.argmax(mids >= 0, axis=1),
                     (np.argmin(mids >= 0, axis=1) + 2) % 3)
    rot = (first[:, None] + np.arange(3)) % 3
    a, b, c = (faces[rows, rot[:, k]] for k in range(3))
    m, p = mids[rows, rot[:, 0]], mids[rows, rot[:, 2]]
    out = [faces[count == 0]]
    one, two = count == 1, count == 2
    out += [np.column_stack([a, m, c])[one], np.column_stack([m, b, c])[one]]
    # Quad (m, b, c, p): cut along the shorter diagonal.
    short_mc = (np.linalg.norm(vertices[m] - vertices[c], axis=1)
                <= np.linalg.norm(vertices[b] - vertices[p], axis=1))
    q1, q2 = two & short_mc, two & ~short_mc
    out += [np.column_stack([a, m, p])[two]]
    out += [np.column_stack([m, b, c])[q1], np.column_stack([m, c, p])[q1]]
    out += [np.column_stack([m, b, p])[q2], np.column_stack([p, b, c])[q2]]
    return np.vstack(out)


def bisect_toward(vertices, faces, tree, h_far, h_near, grading, project):
    """One round of conforming longest-edge bisection towards a set of points.

    A triangle is bisected where its longest edge exceeds :data:`BISECT_SLACK` times the target
    size ``min(h_far, h_near + grading * d)``, ``d`` the distance from its centroid (less half
    its longest edge) to the nearest point of ``tree``; new vertices are the edge midpoints
    mapped by ``project`` (onto the true surface).

    Parameters
    ----------
    vertices : (n, 3) float
    faces : (f, 3) int
    tree : scipy.spatial.cKDTree
        The points to refine towards (m).
    h_far, h_near : float
        Target edge far from and at the points (m).
    grading : float
        Growth of the target edge per unit distance.
    project : callable
        ``project(points (k, 3)) -> (k, 3)``.

    Returns
    -------
    (vertices, faces) or None
        The refined mesh (old vertices first), or None when no triangle needs bisecting.
    """
    tri = vertices[faces]
    longest = np.linalg.norm(tri - np.roll(tri, 1, axis=1), axis=-1).max(axis=1)
    distance = np.maximum(tree.query(tri.mean(axis=1))[0] - 0.5 * longest, 0.0)
    marked = longest > BISECT_SLACK * np.minimum(h_far, h_near + grading * distance)
    if not marked.any():
        return None
    n_old = len(vertices)
    _, faces, parents = bisect(vertices, faces, vertices, marked)
    mid = 0.5 * (vertices[parents[:, 0]] + vertices[parents[:, 1]])
    return np.vstack([vertices[:n_old], project(mid)]), faces


def mean_edge(vertices, faces) -> float:
    """Mean edge length (m) over the faces' edges (on a closed mesh each edge counts twice)."""
    e = vertices[faces] - vertices[np.roll(faces, 1, axis=1)]
    return float(np.linalg.norm(e, axis=-1).mean())
