"""Validation of user input at mjbem's public boundary.

A BEM operator assembled on a bad mesh solves without complaint and gives wrong answers: a hole
or one flipped triangle gives 15-300 % error, an inverted mesh sign-reversed displacements (see
``DESIGN.md``). Every check here raises a :class:`ValueError` that names the problem with its
numbers (counts, the first few offending indices, the value received and what was expected).

All checks are vectorized (one sort of the half-edges, sparse connected components); a
5000-face mesh is checked in a few milliseconds.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

from mjbem.checks import check_material  # re-exported: the material check beside the mesh checks
from mjbem.constants import NU_MAX, NU_MIN  # re-exported

__all__ = [
    "AREA_RTOL",
    "MAX_LISTED",
    "MIN_FACES",
    "MIN_VERTICES",
    "NU_MAX",
    "NU_MIN",
    "as_points",
    "check_surface",
    "check_material",
    "check_fixed",
    "held_boundary",
    "signed_volume",
    "organ_surface_arrays",
]

#: A triangle is degenerate when its area is below ``AREA_RTOL * mean_edge_length**2``. A well
#: shaped triangle has area ``~0.43 l^2``; 1e-12 only flags triangles that are numerically flat
#: (collinear corners up to round-off), whose normal and Jacobian are meaningless. Needle
#: triangles above this are accepted: the near-field quadrature copes with them.
AREA_RTOL = 1e-12

#: Smallest closed triangle surface (a tetrahedron).
MIN_VERTICES = 4
MIN_FACES = 4

#: How many offending indices a message lists.
MAX_LISTED = 5


def _listed(indices) -> str:
    """First :data:`MAX_LISTED` entries of ``indices`` as ``"[1, 2, 3, ...]"``."""
    indices = np.asarray(indices).ravel()
    head = ", ".join(str(int(i)) for i in indices[:MAX_LISTED])
    return f"[{head}{', ...' if indices.size > MAX_LISTED else ''}]"


def _plural(count: int, word: str, plural: str | None = None) -> str:
    return f"{count} {word if count == 1 else (plural or word + 's')}"


# --------------------------------------------------------------------------------------------
# points, material, fixed set
# --------------------------------------------------------------------------------------------


def as_points(name: str, array, shape_tail: tuple[int, ...] = (3,)) -> np.ndarray:
    """Check and convert an array of points (or per-point vectors).

    Parameters
    ----------
    name : str
        Name of the argument, used in error messages.
    array : array_like, (n, *shape_tail)
        Real numbers, all finite.
    shape_tail : tuple of int
        Expected trailing shape, ``(3,)`` for points in 3-D.

    Returns
    -------
    points : (n, *shape_tail) float64, C-contiguous
        A copy only where the input was not already float64 and C-contiguous.

    Raises
    ------
    ValueError
        Wrong number of dimensions or trailing shape, non-numeric dtype, or NaN/inf entries
        (the message gives their count and the first row index).
    """
    shape_tail = tuple(int(s) for s in shape_tail)
    arr = np.asarray(array)
    expected = "(n, " + ", ".join(str(s) for s in shape_tail) + ")"
    if arr.dtype == object or not (
        np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)
    ):
        raise ValueError(f"{name} must be a real numeric array of shape {expected}; got dtype {arr.dtype}")
    if arr.ndim != 1 + len(shape_tail) or arr.shape[1:] != shape_tail:
        raise ValueError(f"{name} must have shape {expected}; got shape {arr.shape}")
    arr = np.ascontiguousarray(arr, dtype=np.float64)
    finite = np.isfinite(arr).reshape(arr.shape[0], -1).all(axis=1)
    if not finite.all():
        bad = np.flatnonzero(~finite)
        n_nan = int(np.isnan(arr).sum())
        n_inf = int(np.isinf(arr).sum())
        raise ValueError(
            f"{name} has non-finite values (NaN: {n_nan}, inf: {n_inf}) in "
            f"{_plural(bad.size, 'row')} of {arr.shape[0]}; first rows {_listed(bad)}"
        )
    return arr


def held_boundary(faces, fixed) -> np.ndarray:
    """The vertices on the held region's edge: held vertices on both a held face (its three
    vertices held) and a face that is not held.

    Parameters
    ----------
    faces : (f, 3) int
    fixed : (n,) bool
        Held vertices.

    Returns
    -------
    (n,) bool
        A held vertex without a held face (an isolated pin) is not on the edge.
    """
    faces = np.asarray(faces, dtype=np.int64)
    fixed = np.asarray(fixed, dtype=bool)
    held_face = fixed[faces].all(axis=1)
    on_held = np.zeros(len(fixed), dtype=bool)
    on_held[faces[held_face].ravel()] = True
    on_free = np.zeros(len(fixed), dtype=bool)
    on_free[faces[~held_face].ravel()] = True
    return fixed & on_held & on_free


def check_fixed(fixed, n: int) -> np.ndarray:
    """Check the set of held vertices.

    Parameters
    ----------
    fixed : (n,) bool array_like, or (k,) int array_like
        Boolean mask of the held vertices, or their indices in ``[0, n)`` (repeats allowed).
    n : int
        Number of vertices of the mesh.

    Returns
    -------
    mask : (n,) bool
        True on held vertices.

    Raises
    ------
    ValueError
        Wrong shape or dtype, indices out of range, no vertex held (rigid-body modes), or every
        vertex held (nothing left to deform).
    """
    n = int(n)
    arr = np.asarray(fixed)
    if arr.dtype == np.bool_:
        if arr.shape != (n,):
            raise ValueError(f"fixed as a boolean mask must have shape ({n},); got shape {arr.shape}")
        mask = arr.copy()
    elif arr.size == 0 or np.issubdtype(arr.dtype, np.integer):
        if arr.ndim != 1:
            raise ValueError(f"fixed as vertex indices must be 1-D; got shape {arr.shape}")
        idx = arr.astype(np.int64)
        out = (idx < 0) | (idx >= n)
        if out.any():
            raise ValueError(
                f"fixed has {_plural(int(out.sum()), 'index', 'indices')} outside [0, {n}) "
                f"(at positions {_listed(np.flatnonzero(out))}: values {_listed(idx[out])})"
            )
        mask = np.zeros(n, dtype=bool)
        mask[idx] = True
    else:
        raise ValueError(
            f"fixed must be a boolean mask of shape ({n},) or an integer index array; got dtype {arr.dtype}"
        )
    count = int(mask.sum())
    if count == 0:
        raise ValueError(
            "no vertex is fixed: a body held nowhere has rigid-body modes (six zero-energy "
            "motions: three translations, three rotations), so its compliance does not exist; "
            "hold at least a patch of vertices (e.g. where the organ rests or is attached)"
        )
    if count == n:
        raise ValueError(f"every vertex is fixed ({n} of {n}): nothing is left to deform")
    return mask


# --------------------------------------------------------------------------------------------
# surface mesh
# --------------------------------------------------------------------------------------------


def _as_faces(faces, n: int) -> np.ndarray:
    arr = np.asarray(faces)
    if arr.dtype == np.bool_ or not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"faces must be an integer array of vertex indices, shape (f, 3); got dtype {arr.dtype}")
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"faces must have shape (f, 3) (triangles); got shape {arr.shape}")
    if arr.shape[0] < MIN_FACES:
        raise ValueError(f"a closed surface needs at least {MIN_FACES} faces; got {arr.shape[0]}")
    arr = np.ascontiguousarray(arr, dtype=np.int64)
    out = (arr < 0) | (arr >= n)
    if out.any():
        rows = np.flatnonzero(out.any(axis=1))
        raise ValueError(
            f"faces has {_plural(int(out.sum()), 'vertex index', 'vertex indices')} outside [0, {n}) "
            f"in {_plural(rows.size, 'face')}: first faces {_listed(rows)}, values {_listed(arr[out])}"
        )
    return arr


def _face_problems(vertices: np.ndarray, faces: np.ndarray) -> list[str]:
    """Per-face problems: repeated indices, zero area, duplicates, unused vertices."""
    problems = []
    n = vertices.shape[0]
    a, b, c = faces.T
    repeated = (a == b) | (b == c) | (c == a)
    if repeated.any():
        bad = np.flatnonzero(repeated)
        problems.append(
            f"{_plural(bad.size, 'degenerate triangle')} with a repeated vertex index (faces {_listed(bad)})"
        )
    p0, p1, p2 = vertices[a], vertices[b], vertices[c]
    edge_len = np.linalg.norm(np.stack([p1 - p0, p2 - p1, p0 - p2]), axis=2)
    mean_edge = float(edge_len.mean())
    area = 0.5 * np.linalg.norm(np.cross(p1 - p0, p2 - p0), axis=1)
    flat = (area < AREA_RTOL * mean_edge**2) & ~repeated
    if flat.any():
        bad = np.flatnonzero(flat)
        problems.append(
            f"{_plural(bad.size, 'degenerate triangle')} of (near) zero area (faces {_listed(bad)}; "
            f"smallest area {area[bad].min():.3g} m^2, threshold {AREA_RTOL:g} * mean edge^2 = "
            f"{AREA_RTOL * mean_edge**2:.3g} m^2)"
        )
    rows = np.sort(faces, axis=1)
    key = (rows[:, 0] * n + rows[:, 1]) * n + rows[:, 2] if n < 2_000_000 else None
    if key is None:
        _, first, inverse = np.unique(rows, axis=0, return_index=True, return_inverse=True)
    else:
        _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    inverse = inverse.ravel()
    dup = first[inverse] != np.arange(faces.shape[0])
    if dup.any():
        bad = np.flatnonzero(dup)
        problems.append(
            f"{_plural(bad.size, 'duplicate triangle')} (same three vertices as an earlier face): "
            f"faces {_listed(bad)} repeat faces {_listed(first[inverse[bad]])}"
        )
    used = np.bincount(faces.ravel(), minlength=n) > 0
    if not used.all():
        bad = np.flatnonzero(~used)
        problems.append(
            f"{_plural(bad.size, 'unused vertex', 'unused vertices')} referenced by no face "
            f"(first {_listed(bad)}): they would make the BEM system singular; remove them"
        )
    return problems


def _count_components(n: int, i: np.ndarray, j: np.ndarray) -> tuple[int, np.ndarray]:
    graph = sp.coo_matrix((np.ones(i.size, dtype=np.int8), (i, j)), shape=(n, n)).tocsr()
    return connected_components(graph, directed=False)


def _topology_problems(faces: np.ndarray, n: int) -> list[str]:
    """Edge and vertex topology: holes, non-manifold edges, orientation, non-manifold vertices.

    Works on the ``3 f`` half-edges ``h = 3 face + k`` running from ``faces[face, k]`` to
    ``faces[face, (k + 1) % 3]``, sorted once by (undirected edge, direction).
    """
    problems = []
    nf = faces.shape[0]
    tail = faces.ravel()
    head = faces[:, [1, 2, 0]].ravel()
    lo = np.minimum(tail, head)
    hi = np.maximum(tail, head)
    key = (lo * n + hi) * 2 + (tail > head)
    order = np.argsort(key, kind="stable")
    skey = key[order]
    # Runs of equal undirected edges, and of equal directed edges.
    und = skey >> 1
    und_start = np.flatnonzero(np.r_[True, und[1:] != und[:-1]])
    und_count = np.diff(np.r_[und_start, und.size])

    boundary = und_start[und_count == 1]
    if boundary.size:
        h = order[boundary]
        touched = np.unique(np.r_[lo[h], hi[h]])
        _, labels = _count_components(n, lo[h], hi[h])
        loops = np.unique(labels[touched]).size
        problems.append(
            f"the surface has holes: {_plural(boundary.size, 'boundary edge')} (edges used by "
            f"only one face) forming {_plural(loops, 'hole loop')}; first faces at the rim "
            f"{_listed(np.unique(h // 3))}. The BEM needs a closed surface: fill the holes"
        )
    nonmanifold = und_start[und_count > 2]
    if nonmanifold.size:
        h = order[nonmanifold]
        problems.append(
            f"{_plural(nonmanifold.size, 'non-manifold edge')} (used by more than two faces, up "
            f"to {int(und_count.max())}); first edges (vertex pairs) "
            + ", ".join(f"({lo[k]}, {hi[k]})" for k in h[:MAX_LISTED])
            + f"; faces on them {_listed(np.unique(order[np.repeat(und_count > 2, und_count)] // 3))}"
        )

    # Manifold edges: the two half-edges of each edge shared by exactly two faces.
    pair = und_start[und_count == 2]
    h1, h2 = order[pair], order[pair + 1]
    f1, f2 = h1 // 3, h2 // 3
    same_direction = tail[h1] == tail[h2]
    n_dup_directed = int(same_direction.sum())
    if n_dup_directed:
        # Faces connected through consistently oriented edges form patches; inside each
        # connected piece of the surface the largest patch is taken as right, the rest flipped.
        ok = ~same_direction
        _, piece = _count_components(nf, f1, f2)
        n_patch, patch = _count_components(nf, f1[ok], f2[ok])
        size = np.bincount(patch, minlength=n_patch)
        patch_piece = np.empty(n_patch, dtype=np.int64)
        patch_piece[patch] = piece
        by = np.lexsort((size, patch_piece))  # per piece, largest patch last
        last = np.r_[patch_piece[by][1:] != patch_piece[by][:-1], True]
        best = np.full(piece.max() + 1, -1, dtype=np.int64)
        best[patch_piece[by][last]] = by[last]
        flipped = np.flatnonzero(patch != best[piece])
        problems.append(
            f"inconsistent orientation: {_plural(n_dup_directed, 'directed edge')} used twice "
            "(two neighbouring faces traverse their shared edge in the same direction; face pairs "
            + ", ".join(f"({i}, {j})" for i, j in zip(f1[same_direction][:MAX_LISTED], f2[same_direction]))
            + "); faces "
            f"wound against their neighbours (flipped triangles): {flipped.size} (first "
            f"{_listed(flipped)}); reverse their winding"
        )

    # Non-manifold vertices: corners (face, vertex) around a vertex joined across manifold
    # edges must form a single fan per vertex.
    nxt = 3 * (np.r_[h1, h2] // 3) + (np.r_[h1, h2] % 3 + 1) % 3
    hh = np.r_[h1, h2]
    corner_lo = np.where(tail[hh] == lo[hh], hh, nxt)
    corner_hi = np.where(tail[hh] == lo[hh], nxt, hh)
    m = h1.size
    ci = np.r_[corner_lo[:m], corner_hi[:m]]
    cj = np.r_[corner_lo[m:], corner_hi[m:]]
    # Every vertex has at least one fan: more components than vertices means a vertex has two.
    # Vertices on boundary or non-manifold edges are reported above (their fans are open).
    n_fan_total, fan = _count_components(3 * nf, ci, cj)
    if n_fan_total > n and not (boundary.size or nonmanifold.size):
        fans = np.unique(tail * (3 * nf) + fan)  # distinct (vertex, fan) pairs
        n_fans = np.bincount(fans // (3 * nf), minlength=n)
        bad = np.flatnonzero(n_fans > 1)
        problems.append(
            f"{_plural(bad.size, 'non-manifold vertex', 'non-manifold vertices')} (the faces "
            f"around them form more than one fan, up to {int(n_fans.max())}; first vertices "
            f"{_listed(bad)}): surfaces touch at a point"
        )
    return problems


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Signed volume enclosed by a closed triangle surface (m^3), > 0 when faces point outward.

    Parameters
    ----------
    vertices : (n, 3) float
    faces : (f, 3) int
    """
    p = vertices - vertices.mean(axis=0)  # centring reduces round-off
    p0, p1, p2 = p[faces[:, 0]], p[faces[:, 1]], p[faces[:, 2]]
    return float(np.einsum("ij,ij->", p0, np.cross(p1, p2)) / 6.0)


def check_surface(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    """Check that ``(vertices, faces)`` is a closed, manifold, outward-oriented triangle mesh.

    Checks run in stages; every problem found in a stage is reported in one message:

    1. shapes, dtypes, NaN/inf, face indices out of range;
    2. degenerate triangles (repeated index or area below ``AREA_RTOL * mean_edge^2``),
       duplicate triangles (same vertex set in any order), unused vertices;
    3. holes (boundary edges and their loops), non-manifold edges (more than two faces),
       inconsistent orientation (a directed edge used twice: flipped triangles),
       non-manifold vertices (more than one fan of faces);
    4. inward orientation (negative signed volume).

    Parameters
    ----------
    vertices : (n, 3) array_like of float
        Vertex positions (m).
    faces : (f, 3) array_like of int
        Triangles, counter-clockwise seen from outside.

    Returns
    -------
    vertices : (n, 3) float64, C-contiguous
    faces : (f, 3) int64, C-contiguous

    Raises
    ------
    ValueError
        Naming each problem with counts and the first offending indices.
    """
    vertices = as_points("vertices", vertices)
    n = vertices.shape[0]
    if n < MIN_VERTICES:
        raise ValueError(f"a closed surface needs at least {MIN_VERTICES} vertices; got {n}")
    faces = _as_faces(faces, n)
    head = f"invalid surface mesh ({n} vertices, {faces.shape[0]} faces): "
    for stage in (lambda: _face_problems(vertices, faces), lambda: _topology_problems(faces, n)):
        problems = stage()
        if problems:
            raise ValueError(head + "; ".join(problems))
    volume = signed_volume(vertices, faces)
    if not volume > 0.0:
        raise ValueError(
            head + f"faces point inward: signed volume {volume:.6g} m^3; reverse the winding "
            "(e.g. faces[:, ::-1])"
        )
    return vertices, faces


def organ_surface_arrays(surfaces):
    """What :class:`mjbem.organ.organ.Organ` needs of an ``OrganSurfaces``-like object
    (duck-typed), checked: ``vertices, faces, positions, face, barycentric, fine, render_map``.

    Expects ``surfaces.coarse`` (``.vertices``, ``.faces``), ``surfaces.particles`` with
    ``.positions (p, 3)``, ``.face (p,)`` and ``.barycentric (p, 3)``, and optionally
    ``surfaces.fine`` and a particle -> render map.
    """
    try:
        coarse = surfaces.coarse
        particles = surfaces.particles
        vertices = np.asarray(coarse.vertices, dtype=float)
        faces = np.asarray(coarse.faces, dtype=np.int64)
        positions = np.asarray(particles.positions, dtype=float)
        face = np.asarray(particles.face, dtype=np.int64)
        bary = np.asarray(particles.barycentric, dtype=float)
    except AttributeError as exc:
        raise TypeError(
            "surfaces must provide .coarse (.vertices, .faces) and .particles (.positions, .face, "
            f".barycentric), like mjbem.surfaces.build.OrganSurfaces; {exc}"
        ) from None
    p = len(positions)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"coarse mesh must be (n, 3) vertices and (f, 3) faces; got "
                         f"{vertices.shape} and {faces.shape}")
    if positions.shape != (p, 3) or face.shape != (p,) or bary.shape != (p, 3):
        raise ValueError(
            f"particles need positions (p, 3), face (p,), barycentric (p, 3); got "
            f"{positions.shape}, {face.shape}, {bary.shape}"
        )
    if p == 0:
        raise ValueError("the organ has no particles")
    if face.min() < 0 or face.max() >= len(faces):
        raise ValueError(f"particle faces must index the {len(faces)} coarse faces; got "
                         f"{face.min()}..{face.max()}")
    fine = getattr(surfaces, "fine", None)
    render_map = None
    for name in ("particles_to_render", "render_map", "kernel_map", "particle_to_fine"):
        render_map = getattr(surfaces, name, None)
        if render_map is not None:
            break
    return vertices, faces, positions, face, bary, fine, render_map
