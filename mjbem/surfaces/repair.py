"""A user's surface mesh: loading (STL, OBJ, PLY or a ``trimesh.Trimesh``), the safe repairs,
or a rejection that names what is wrong.

Safe repairs only: duplicate vertices merged (closer than :data:`MERGE_RTOL` times the
bounding-box diagonal), faces with a repeated vertex and duplicate faces dropped, unused vertices
dropped (:func:`compact`), winding made consistent and outward. Holes, non-manifold edges, a
non-orientable surface and several pieces are rejected with their counts.
"""

from __future__ import annotations

import os

import numpy as np
import scipy.sparse as sp
import trimesh
from scipy.sparse.csgraph import breadth_first_order, connected_components
from scipy.spatial import cKDTree

from mjbem.constants import TINY
from mjbem.surfaces.meshcheck import check_surface, signed_volume

__all__ = ["load_mesh", "repair_mesh", "compact", "half_edges", "MERGE_RTOL"]

#: Duplicate vertices of a user mesh: closer than ``MERGE_RTOL * bounding-box diagonal``.
MERGE_RTOL = 1e-9


def load_mesh(source):
    if isinstance(source, trimesh.Trimesh):
        return np.array(source.vertices, dtype=float), np.array(source.faces, dtype=np.int64)
    if not isinstance(source, (str, os.PathLike)):
        raise ValueError(f"source must be a file path or a trimesh.Trimesh; got {type(source).__name__}")
    path = os.fspath(source)
    if not os.path.isfile(path):
        raise ValueError(f"mesh file not found: {path!r}")
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for unreadable files
        raise ValueError(f"cannot read mesh file {path!r}: {exc}") from exc
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"{path!r} holds no triangle mesh")
    return np.array(mesh.vertices, dtype=float), np.array(mesh.faces, dtype=np.int64)


def compact(v, f):
    """Drop unused vertices (order kept) and renumber the faces."""
    used = np.zeros(v.shape[0], dtype=bool)
    used[f.ravel()] = True
    new = np.cumsum(used) - 1
    return v[used], new[f]


def half_edges(faces):
    """The half-edges of a triangle mesh, paired by edge.

    Half-edge ``h = 3 * face + slot`` runs from ``tail[h] = faces[face, slot]`` to ``head[h]``,
    the next corner; ``key[h] = min * n + max`` names its undirected edge.

    Returns
    -------
    n : int
        ``faces.max() + 1``.
    tail, head, key : (3 f,) int
    order : (3 f,) int
        The half-edges sorted by ``key`` (stable): on a closed manifold ``order[0::2]`` and
        ``order[1::2]`` are the two half-edges of each edge.
    """
    n = int(faces.max()) + 1
    tail = faces.ravel()
    head = faces[:, [1, 2, 0]].ravel()
    key = np.minimum(tail, head) * n + np.maximum(tail, head)
    return n, tail, head, key, np.argsort(key, kind="stable")


def _merge_vertices(vertices, faces):
    """Merge vertices closer than MERGE_RTOL * diagonal (lowest index kept)."""
    diagonal = float(np.linalg.norm(np.ptp(vertices, axis=0)))
    pairs = cKDTree(vertices).query_pairs(MERGE_RTOL * max(diagonal, TINY), output_type="ndarray")
    if pairs.size == 0:
        return vertices, faces
    n = vertices.shape[0]
    graph = sp.coo_matrix((np.ones(pairs.shape[0]), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    first = np.full(labels.max() + 1, n, dtype=np.int64)
    np.minimum.at(first, labels, np.arange(n))
    return vertices, first[labels][faces]


def _edge_census(faces):
    """Undirected edge usage: (edge keys, counts) and the key helper."""
    n = int(faces.max()) + 1
    tail = faces.ravel()
    head = faces[:, [1, 2, 0]].ravel()
    key = np.minimum(tail, head) * n + np.maximum(tail, head)
    keys, counts = np.unique(key, return_counts=True)
    return keys, counts, n


def repair_mesh(vertices, faces):
    """Safe repairs of a user mesh, or a ValueError naming what is wrong."""
    if vertices.shape[0] < 4 or faces.shape[0] < 4 or faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"not a closed triangle surface: {vertices.shape[0]} vertices, faces of shape {faces.shape}")
    if not np.isfinite(vertices).all():
        bad = int((~np.isfinite(vertices)).any(axis=1).sum())
        raise ValueError(f"the mesh has {bad} vertices with NaN/inf coordinates")
    vertices, faces = _merge_vertices(vertices, faces)
    # Faces with a repeated vertex (collapsed by the merge) and duplicate faces add nothing.
    repeated = (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 2] == faces[:, 0])
    faces = faces[~repeated]
    _, first = np.unique(np.sort(faces, axis=1), axis=0, return_index=True)
    faces = faces[np.sort(first)]
    vertices, faces = compact(vertices, faces)
    keys, counts, n = _edge_census(faces)
    problems = []
    boundary = keys[counts == 1]
    if boundary.size:
        loops = _count_loops(boundary, n)
        problems.append(
            f"the surface has holes: {boundary.size} boundary edge{'s' if boundary.size != 1 else ''} "
            "(used by one face only) in "
            f"{loops} hole loop{'s' if loops != 1 else ''}; close them (the BEM needs a closed surface)"
        )
    nonmanifold = keys[counts > 2]
    if nonmanifold.size:
        problems.append(
            f"{nonmanifold.size} non-manifold edge{'s' if nonmanifold.size != 1 else ''} (shared by "
            f"more than two faces, up to "
            f"{int(counts.max())}); first vertex pairs "
            + ", ".join(f"({k // n}, {k % n})" for k in nonmanifold[:5])
        )
    if problems:
        raise ValueError("cannot use this mesh: " + "; ".join(problems))
    pieces = _count_pieces(faces, vertices.shape[0])
    if pieces > 1:
        raise ValueError(
            f"the mesh has {pieces} separate pieces; an organ is one closed surface (keep one, e.g. "
            "the largest of trimesh.Trimesh.split())"
        )
    faces = _orient_consistently(faces)
    if signed_volume(vertices, faces) < 0.0:
        faces = faces[:, ::-1].copy()
    return check_surface(vertices, faces)


def _count_loops(boundary_keys, n):
    a, b = boundary_keys // n, boundary_keys % n
    nodes = np.unique(np.r_[a, b])
    graph = sp.coo_matrix((np.ones(a.size), (a, b)), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    return int(np.unique(labels[nodes]).size)


def _count_pieces(faces, n):
    e = faces[:, [0, 1, 1, 2]].reshape(-1, 2)
    graph = sp.coo_matrix((np.ones(e.shape[0]), (e[:, 0], e[:, 1])), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    return int(np.unique(labels[faces[:, 0]]).size)


def _orient_consistently(faces):
    """Flip faces so that neighbours traverse their shared edge in opposite directions.

    Breadth-first over the face adjacency (every edge of the closed manifold has two faces),
    from face 0. Raises ValueError for a non-orientable surface or faces joined only at a vertex.
    """
    nf = faces.shape[0]
    n, tail, _, _, order = half_edges(faces)
    h1, h2 = order[0::2], order[1::2]
    f1, f2 = h1 // 3, h2 // 3
    same = tail[h1] == tail[h2]  # both faces run the edge the same way: one of them must flip
    graph = sp.coo_matrix((np.ones(f1.size, dtype=np.int8), (f1, f2)), shape=(nf, nf)).tocsr()
    visit, parent = breadth_first_order(graph, 0, directed=False, return_predecessors=True)
    if visit.size < nf:
        raise ValueError(
            f"{nf - visit.size} of {nf} faces are joined to the rest only at single vertices "
            "(non-manifold vertices); an organ is one closed manifold surface"
        )
    pair = np.minimum(f1, f2) * nf + np.maximum(f1, f2)
    sort = np.argsort(pair, kind="stable")
    child = visit[1:]
    look = np.minimum(child, parent[child]) * nf + np.maximum(child, parent[child])
    relative = same[sort[np.searchsorted(pair[sort], look)]]
    flip = np.zeros(nf, dtype=bool)
    for f, p, r in zip(child.tolist(), parent[child].tolist(), relative.tolist()):
        flip[f] = flip[p] ^ r
    fixed = np.where(flip[:, None], faces[:, ::-1], faces)
    directed = fixed.ravel() * n + fixed[:, [1, 2, 0]].ravel()
    if np.unique(directed).size != directed.size:
        raise ValueError(
            "the surface is not orientable (like a Moebius strip): no consistent outward winding exists"
        )
    return fixed
