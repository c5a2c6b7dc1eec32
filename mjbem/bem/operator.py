"""Boundary element method for isotropic linear elastostatics, and the precomputed compliance.

Discretisation
--------------
Vertex collocation with linear triangles: the displacement is continuous and linear over each
face; the traction is linear over each face with one nodal value per vertex, except on the edge
of the held region, where the traction is discontinuous (the clamp reaction is singular there).
A fixed vertex that touches both held faces (all three vertices fixed) and free faces carries
two traction values: the unknown reaction on the held side, and a prescribed value on the free
side (zero for the compliance, whose loads are forces on free vertices). Without this split the
reaction is smeared over the free faces along the clamp edge, which roughly doubles the error
there (see ``shared/DESIGN.md``).

On the held side the reaction is singular as ``r^(-1/2)`` at the edge; on a mesh that follows
the edge the held faces along it carry that singularity in their basis (:mod:`mjbem.bem.clamp`,
``held_edge="singular"``): on the kidney's conforming meshes at 611 / 1191 / 2459 vertices the
error against the organ FEM goes from 5.6 / 4.1 / 2.8 % (linear, split) to 3.5 / 2.2 / 1.2 %.

The split needs a held region whose boundary the mesh follows (a conforming mesh,
:mod:`mjbem.surfaces.conform`). A held set that is a vertex mask on a mesh that does not follow
it has a staircase boundary, and there the split hurts: on the organ-like clamp benchmark at 1212
vertices (``mjbem.reference.fem.ClampPatchProblem``, plain mesh) the error against the FEM is
6.8 % with the split and 1.7 % without; on the liver's own vertex-held mesh at 1200 vertices
6.8 / 5.7 % against 1.8 / 1.8 % (nu 0.3 / 0.49); on the conforming mesh the split halves the
error (1.7 % against 3.4 %). ``held_edge="auto"`` (the default of :func:`solve_mixed` and
:meth:`Compliance.build`) therefore splits, with the singular reaction, only along a smooth
boundary (:func:`held_edge_is_smooth`: its mean turning angle below :data:`SMOOTH_EDGE_TURN`).

Collocating the Somigliana identity at every vertex ``i`` gives ``H u = G t`` with

- ``G[i, j] = integral u*(x_i, y) phi_j(y) dGamma`` and ``H[i, j] = integral p*(x_i, y) phi_j(y)``
  (the paper's eqs. 8 and 9 swap ``u*`` and ``p*``), for linear shape functions ``phi_j``;
- far pairs with the 7-point rule (degree 5), pairs closer than ``NEAR_DISTANCE`` face sizes by
  uniform subdivision of the face, the faces around ``x_i`` by a Duffy transform (``u*`` is
  weakly singular; ``p* phi_j`` for ``j != i`` is too, because ``dr/dn = 0`` on a flat face);
- the diagonal blocks ``H[i, i]``, free term ``c_i`` included, from the rigid-body identity
  ``sum_j H[i, j] = 0``, which holds at edges and corners as well as on smooth points.

The kernels are assembled for a unit shear modulus; the displacements scale with ``1 / mu``.

Mixed problem (James & Pai, ArtDefo): fixed vertices have prescribed displacement and unknown
traction, free vertices prescribed traction and unknown displacement. Reordering the columns
gives ``A x = b`` with ``A[:, j] = H[:, j]`` for free and ``-G[:, j]`` for fixed ``j``.

Compliance
----------
``Xi`` maps nodal forces on free vertices to free-vertex displacements: forces become tractions
through the lumped boundary areas ``a_j = integral phi_j`` (so ``integral t = sum f`` exactly), and
``Xi = (A^-1 G)_{free, free} diag(1 / a)``. It is stored for ``E = 1 Pa`` in float32, transposed,
so that the three rows of a loaded vertex are contiguous and the runtime product reads only the
rows of the vertices that carry force.
"""

from __future__ import annotations

import dataclasses
import time
import warnings

import numpy as np
import scipy.linalg
from scipy import sparse
from scipy.spatial import cKDTree

from mjbem.bem import clamp, integrals, quadrature
from mjbem.bem.kelvin import shear_modulus
from mjbem.checks import check_material
from mjbem.constants import TINY

__all__ = ["solve_mixed", "Compliance", "assemble", "METHOD_VERSION", "HELD_EDGES",
           "held_edge_is_smooth", "SMOOTH_EDGE_TURN"]

#: Bumped whenever the discretisation changes: part of the cache key of precomputed operators.
METHOD_VERSION = "vertex-collocation-linear-split-edge/1"
#: Treatments of the held region's edge: ``singular`` (split, and the reaction singular as
#: ``r^(-1/2)`` on the held faces along it: :mod:`mjbem.bem.clamp`), ``split`` (two linear
#: tractions at its vertices), ``plain`` (one), ``auto`` (``singular`` where the edge is smooth,
#: :func:`held_edge_is_smooth`, ``plain`` elsewhere).
HELD_EDGES = ("auto", "singular", "split", "plain")
#: Mean turning angle (degrees) of the held region's boundary below which it counts as smooth:
#: measured 4-5 deg on meshes that conform to a held plane, 40-60 deg on vertex masks (staircase
#: boundaries: the shipped liver 40, the kidney 48, the clamp benchmark's plain mesh 41).
SMOOTH_EDGE_TURN = 20.0
#: Bumped whenever what a cache entry holds changes (array names, layout): also in the key.
STORAGE_VERSION = 2

#: A face is "near" a collocation point closer than this many face diameters: subdivided there.
#: The 7-point rule's error on a face at distance d of diameter h is about (h / d)^6 relative;
#: at d = 2 h that is ~1e-4 of a near entry, and the entries that matter most are nearer.
NEAR_DISTANCE = 2.0
#: Each level of uniform subdivision halves the sub-faces; a sub-face of diameter h / 2^L sees the
#: point at distance d >= SUBDIVISION_TARGET * h / 2^L.
SUBDIVISION_TARGET = 4.0
#: Cap on subdivision levels (7 * 4^6 = 28672 points on the nearest faces of needle meshes).
MAX_LEVEL = 6
#: Gauss-Legendre order per direction of the Duffy rule on the faces around a collocation point.
DUFFY_ORDER = 8
#: Collocation points per chunk of the far-field assembly (memory ~ 18 * 8 B * Q * chunk).
CHUNK_BYTES = 96e6


# --------------------------------------------------------------------------------------------
# Geometry and traction nodes
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Surface:
    vertices: np.ndarray  # (n, 3)
    faces: np.ndarray  # (f, 3)
    normals: np.ndarray  # (f, 3) unit outward
    areas: np.ndarray  # (f,)
    diameters: np.ndarray  # (f,) longest edge

    @classmethod
    def of(cls, vertices, faces):
        tri = vertices[faces]
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        twice_area = np.linalg.norm(cross, axis=1)
        edges = tri - np.roll(tri, -1, axis=1)
        return cls(
            vertices=vertices,
            faces=faces,
            normals=cross / twice_area[:, None],
            areas=twice_area / 2,
            diameters=np.linalg.norm(edges, axis=2).max(axis=1),
        )

    @property
    def n(self) -> int:
        return len(self.vertices)


def held_edge_is_smooth(vertices, faces, fixed) -> bool:
    """Whether the held region's boundary is a smooth path on the mesh (a mesh that conforms to
    it) rather than a staircase (a vertex mask on a mesh that does not): the mean angle between
    successive edges along the boundary of the held faces is below :data:`SMOOTH_EDGE_TURN`.
    True when there are no held faces (nothing to split)."""
    vertices = np.asarray(vertices, dtype=float)
    faces = np.asarray(faces, dtype=np.int64)
    fixed = np.asarray(fixed, dtype=bool)
    held = fixed[faces].all(axis=1)
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    on_held = np.tile(held, 3)
    n = len(vertices)
    code = directed[:, 0] * n + directed[:, 1]
    held_code = set(code[on_held].tolist())
    # the held faces' edges whose twin is not on a held face: the boundary, oriented
    boundary = [(a, b) for (a, b), c in zip(directed[on_held].tolist(), code[on_held].tolist())
                if b * n + a not in held_code]
    following = dict(boundary)
    turns = []
    for a, b in boundary:
        c = following.get(b)
        if c is None:
            continue
        u, w = vertices[b] - vertices[a], vertices[c] - vertices[b]
        cos = float(u @ w) / max(float(np.linalg.norm(u) * np.linalg.norm(w)), TINY)
        turns.append(np.degrees(np.arccos(min(1.0, max(-1.0, cos)))))
    return not turns or float(np.mean(turns)) < SMOOTH_EDGE_TURN


def _edge_mode(vertices, faces, fixed, held_edge: str) -> str:
    """The held edge's treatment, ``auto`` resolved: ``"singular"``, ``"split"`` or ``"plain"``."""
    if held_edge not in HELD_EDGES:
        raise ValueError(f"held_edge must be one of {HELD_EDGES}; got {held_edge!r}")
    if held_edge == "auto":
        return "singular" if held_edge_is_smooth(vertices, faces, fixed) else "plain"
    return held_edge


def _edge_discretisation(faces, fixed, mode: str):
    """``(corner_node, edge, singular_corners)`` of a resolved held-edge treatment: the traction
    nodes (:func:`traction_nodes`) and the held faces along the edge whose traction is singular
    (:func:`mjbem.bem.clamp.edge_faces`; None unless ``mode == "singular"``)."""
    corner_node, edge = traction_nodes(faces, fixed, mode != "plain")
    singular = clamp.edge_faces(faces, fixed) if mode == "singular" else None
    return corner_node, edge, singular


def traction_nodes(faces: np.ndarray, fixed: np.ndarray, split: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Traction node of every face corner, with the traction split at the held region's edge.

    Parameters
    ----------
    faces : (f, 3) int
    fixed : (n,) bool
    split : bool
        Split the edge (False: one traction per vertex, ``edge`` empty).

    Returns
    -------
    corner_node : (f, 3) int
        Node of each corner: the vertex itself, or ``n + e`` for the free-side value of edge
        vertex ``edge[e]`` on a face that is not held (not all three vertices fixed).
    edge : (m,) int
        Fixed vertices that carry a second, free-side traction value.
    """
    from mjbem.surfaces.meshcheck import held_boundary

    n = len(fixed)
    if not split:
        return faces.copy(), np.zeros(0, np.int64)
    # Free-side corners: an edge vertex (fixed, with held faces to carry its reaction) on a face
    # that is not held. A fixed vertex without any held face (an isolated pin) keeps one
    # traction on all its faces.
    boundary = held_boundary(faces, fixed)
    split = boundary[faces] & ~fixed[faces].all(axis=1)[:, None]
    edge = np.flatnonzero(boundary)
    corner_node = faces.copy()
    corner_node[split] = n + np.searchsorted(edge, faces[split])
    return corner_node, edge


def lumped_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``a_j = integral phi_j dGamma``: a third of the area of the faces around each vertex (m^2)."""
    areas = _Surface.of(vertices, faces).areas
    return np.bincount(faces.ravel(), np.repeat(areas / 3, 3), minlength=len(vertices))


# --------------------------------------------------------------------------------------------
# Assembly
# --------------------------------------------------------------------------------------------


def assemble(
    vertices: np.ndarray,
    faces: np.ndarray,
    poisson_ratio: float,
    corner_node: np.ndarray | None = None,
    progress=None,
    singular_corners: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The BEM matrices ``H`` and ``G`` for a unit shear modulus.

    Parameters
    ----------
    vertices : (n, 3) float
        Closed, outward-oriented surface (m); assumed validated.
    faces : (f, 3) int
    poisson_ratio : float
    corner_node : (f, 3) int, optional
        Traction node of each face corner (:func:`traction_nodes`); default the corner's vertex.
    progress : callable(k), optional
        Called with the number of collocation points done, as assembly proceeds.
    singular_corners : (k, 3) int, optional
        Held faces along the held region's edge whose traction is singular there
        (:func:`mjbem.bem.clamp.edge_faces`); their corners' columns of ``G`` integrate that
        basis (:func:`mjbem.bem.clamp.add_singular_traction`).

    Returns
    -------
    H : (3 n, 3 n) float
        Traction-kernel matrix acting on vertex displacements, diagonal blocks from the
        rigid-body identity. Row ``3 i + l``: collocation point ``i``, force direction ``l``.
    G : (3 m, 3 m') float
        Displacement-kernel matrix acting on nodal tractions (``m' = corner_node.max() + 1``),
        for ``mu = 1 Pa`` (m).
    """
    surface = _Surface.of(vertices, faces)
    if corner_node is None:
        corner_node = faces
    n_nodes = int(corner_node.max()) + 1
    n = surface.n
    H = np.zeros((3 * n, 3 * n))
    G = np.zeros((3 * n, 3 * n_nodes))
    near = _near_pairs(surface)
    _assemble_far(surface, corner_node, poisson_ratio, near, H, G, progress)
    _add_near(surface, corner_node, poisson_ratio, near, H, G)
    _add_singular(surface, corner_node, poisson_ratio, H, G)
    if singular_corners is not None:
        clamp.add_singular_traction(vertices, singular_corners, poisson_ratio, G)
    _rigid_body_diagonal(H)
    return H, G


def _assemble_far(surface, corner_node, nu, near, H, G, progress):
    """Every (collocation point, face) pair with the 7-point rule, except the near and singular
    pairs, which :func:`_add_near` and :func:`_add_singular` integrate."""
    points, weights = quadrature.dunavant7()
    faces, n = surface.faces, surface.n
    y = np.einsum("qa,fak->fqk", points, surface.vertices[faces])
    w = surface.areas[:, None, None] * weights[None, :, None] * points[None, :, :]
    skip_point = np.concatenate([near[0], faces.ravel()])
    skip_face = np.concatenate([near[1], np.repeat(np.arange(len(faces)), 3)])
    order = np.argsort(skip_point, kind="stable")
    skip_ptr = np.searchsorted(skip_point[order], np.arange(n + 1))
    skip_face = skip_face[order]
    # Rows in blocks, so that progress can be shown; each block runs in parallel.
    block = max(1, n // 20)
    for start in range(0, n, block):
        stop = min(n, start + block)
        integrals.far_field(
            surface.vertices[start:stop], faces, corner_node, surface.normals, y, w, nu,
            skip_ptr[start : stop + 1] - skip_ptr[start],
            skip_face[skip_ptr[start] : skip_ptr[stop]],
            H[3 * start : 3 * stop], G[3 * start : 3 * stop],
        )
        if progress is not None:
            progress(stop - start)


def _near_pairs(surface):
    """(point, face) pairs closer than ``NEAR_DISTANCE`` face diameters, the point not on the face.

    Returns
    -------
    point, face : (p,) int
    distance : (p,) float
        Distance from the point to the (flat) face (m).
    """
    faces, vertices = surface.faces, surface.vertices
    centroid = vertices[faces].mean(axis=1)
    radius = np.linalg.norm(vertices[faces] - centroid[:, None], axis=2).max(axis=1)
    tree = cKDTree(vertices)
    candidates = tree.query_ball_point(centroid, NEAR_DISTANCE * surface.diameters + radius)
    counts = np.fromiter((len(c) for c in candidates), int, len(candidates))
    face = np.repeat(np.arange(len(faces)), counts)
    point = np.fromiter((i for c in candidates for i in c), int, counts.sum())
    keep = (faces[face] != point[:, None]).all(axis=1)
    face, point = face[keep], point[keep]
    distance = _point_triangle_distance(vertices[point], vertices[faces[face]])
    keep = distance < NEAR_DISTANCE * surface.diameters[face]
    return point[keep], face[keep], distance[keep]


def _point_triangle_distance(p, tri):
    """Euclidean distance from points ``p`` (m, 3) to triangles ``tri`` (m, 3, 3)."""
    import trimesh

    closest = trimesh.triangles.closest_point(tri, p)
    return np.linalg.norm(closest - p, axis=1)


def _add_near(surface, corner_node, nu, near, H, G):
    """Near pairs by uniform subdivision, grouped by level."""
    point, face, distance = near
    ratio = surface.diameters[face] / np.maximum(distance, TINY)
    level = np.clip(np.ceil(np.log2(SUBDIVISION_TARGET * ratio / NEAR_DISTANCE)), 1, MAX_LEVEL)
    for L in np.unique(level).astype(int):
        sel = level == L
        bary, weights = quadrature.subdivided(L)
        _integrate_pairs(surface, corner_node, nu, point[sel], face[sel], bary, weights, H, G)


def _add_singular(surface, corner_node, nu, H, G):
    """The faces around each collocation point, with the Duffy rule at that corner."""
    faces = surface.faces
    face = np.repeat(np.arange(len(faces)), 3)
    corner = np.tile(np.arange(3), len(faces))
    point = faces.ravel()
    bary, weights = quadrature.duffy(DUFFY_ORDER)
    _integrate_pairs(
        surface, corner_node, nu, point, face, bary, weights, H, G, singular_corner=corner
    )


def _integrate_pairs(surface, corner_node, nu, point, face, bary, weights, H, G,
                     singular_corner=None):
    """Add ``integral K phi_a`` over ``face`` seen from ``point`` for each pair to H and G.

    With ``singular_corner``, the rule's first barycentric coordinate belongs to that corner of the
    face (the collocation point); the traction kernel's contribution to that corner's own column
    is left out (a principal value, supplied by the rigid-body identity).
    """
    faces = surface.faces[face]
    nodes = corner_node[face]
    if singular_corner is not None:
        faces = quadrature.rotate_to_corner(faces, singular_corner)
        nodes = quadrature.rotate_to_corner(nodes, singular_corner)
    integrals.pair_integrals(
        surface.vertices, faces, nodes, surface.normals, surface.areas, point, face,
        bary, weights, nu, singular_corner is not None, H, G,
    )


def _rigid_body_diagonal(H):
    """``H[i, i] = -sum_{j != i} H[i, j]``: a rigid translation produces no traction."""
    n = H.shape[0] // 3
    blocks = H.reshape(n, 3, n, 3)
    idx = np.arange(n)
    blocks[idx, :, idx, :] = 0.0
    blocks[idx, :, idx, :] = -blocks.sum(axis=2)


# --------------------------------------------------------------------------------------------
# Mixed boundary value problem
# --------------------------------------------------------------------------------------------


def _validated(vertices, faces, fixed, young_modulus, poisson_ratio):
    from mjbem.surfaces.meshcheck import check_fixed, check_surface

    vertices, faces = check_surface(vertices, faces)
    young_modulus, poisson_ratio = check_material(young_modulus, poisson_ratio)
    fixed = check_fixed(fixed, len(vertices))
    return vertices, faces, fixed, young_modulus, poisson_ratio


def _mixed_matrix(H, G, fixed):
    """``A[:, j] = H[:, j]`` for free vertices, ``-G[:, j]`` for fixed ones (3 n, 3 n)."""
    n = len(fixed)
    dof_fixed = np.repeat(fixed, 3)
    A = H.copy()
    A[:, dof_fixed] = -G[:, : 3 * n][:, dof_fixed]
    return A


def solve_mixed(vertices, faces, fixed, u_fixed, t_free, young_modulus, poisson_ratio, *,
                held_edge: str = "auto"):
    """Solve the mixed elastostatic boundary value problem on a closed surface.

    Parameters
    ----------
    vertices : (n, 3) float
        Closed, manifold, outward-oriented surface (m).
    faces : (f, 3) int
    fixed : (n,) bool
        Vertices with prescribed displacement; at least one, not all.
    u_fixed : (n, 3) float
        Prescribed displacement (m); only the fixed rows are read.
    t_free : (n, 3) float
        Prescribed nodal traction (Pa), linear over each face; the free rows are read, and the
        rows of fixed vertices on the edge of the held region (fixed vertices that also belong
        to faces with a free vertex), where they are the traction on the free side of the edge:
        the traction is discontinuous there, the reaction on the held side is solved for.
        Non-finite values in those edge rows are read as zero.
    young_modulus : float
        Young's modulus E > 0 (Pa).
    poisson_ratio : float
        Poisson ratio in (-1, 0.5]; 0.5 (incompressible) included.
    held_edge : {"auto", "singular", "split", "plain"}
        The held region's edge (module docstring): split, with the singular reaction, where it
        is smooth (default).

    Returns
    -------
    u : (n, 3) float
        Displacement (m): ``u_fixed`` on fixed rows, the solution on free rows.
    t : (n, 3) float
        Traction (Pa): the reaction (held side) on fixed rows, ``t_free`` on free rows. With the
        singular edge these are the nodal coefficients of :mod:`mjbem.bem.clamp`'s basis on the
        faces along the edge (the traction there is ``sum t_j phi_j / sqrt(phi_c)``).
    """
    from mjbem.surfaces.meshcheck import as_points

    vertices, faces, fixed, E, nu = _validated(vertices, faces, fixed, young_modulus, poisson_ratio)
    n = len(vertices)
    u_fixed = _rows(as_points, "u_fixed", u_fixed, n, fixed)
    t_given = np.asarray(t_free, dtype=float)
    t_free = _rows(as_points, "t_free", t_free, n, ~fixed)
    mode = _edge_mode(vertices, faces, fixed, held_edge)
    corner_node, edge, singular = _edge_discretisation(faces, fixed, mode)
    t_edge = np.nan_to_num(t_given[edge], nan=0.0, posinf=0.0, neginf=0.0)
    H, G = assemble(vertices, faces, nu, corner_node, singular_corners=singular)
    mu = shear_modulus(E, nu)
    # With G for mu = 1 the unknowns are u and t / mu.
    tau = np.zeros((n + len(edge), 3))
    tau[:n][~fixed] = t_free[~fixed] / mu
    tau[n:] = t_edge / mu
    u = np.where(fixed[:, None], u_fixed, 0.0)
    rhs = G @ tau.ravel() - H @ u.ravel()
    x = scipy.linalg.solve(_mixed_matrix(H, G, fixed), rhs, check_finite=False).reshape(n, 3)
    u = np.where(fixed[:, None], u_fixed, x)
    t = np.where(fixed[:, None], x * mu, t_free)
    return u, t


def _rows(as_points, name, array, n, rows):
    """Validate the rows of an (n, 3) array that are read; the others may hold anything."""
    array = np.asarray(array, dtype=float)
    if array.shape != (n, 3):
        raise ValueError(f"{name} must have shape ({n}, 3) (one row per vertex); got {array.shape}")
    out = np.zeros((n, 3))
    out[rows] = as_points(name, array[rows])
    return out


# --------------------------------------------------------------------------------------------
# Precomputed compliance
# --------------------------------------------------------------------------------------------

try:  # The row-gathering product y = sum_r f_r X[r]; scipy's kernel behind csr @ dense.
    from scipy.sparse._sparsetools import csr_matvecs as _csr_matvecs
except ImportError:  # pragma: no cover - private API moved: fall back to the public one
    _csr_matvecs = None


class Compliance:
    """Precomputed map from nodal forces on free vertices to displacements of the free vertices.

    Built by :meth:`build`; ``E`` enters as ``1 / E`` only, so :meth:`with_young_modulus` is free.

    Attributes
    ----------
    vertices : (n, 3) float
    faces : (f, 3) int
    fixed : (n,) bool
    free : (n_free,) int
        Indices of the free vertices, in the order of the operator's rows.
    young_modulus, poisson_ratio : float
    timings : dict or None
        Precompute wall-clock seconds (``assembly_s``, ``solve_s``); None when loaded from cache.
    """

    def __init__(self, vertices, faces, fixed, unit_transposed, young_modulus, poisson_ratio):
        self.vertices = vertices
        self.faces = faces
        self.fixed = fixed
        self.free = np.flatnonzero(~fixed)
        self._position = np.full(len(fixed), -1, dtype=np.int64)
        self._position[self.free] = np.arange(len(self.free))
        self._unit = unit_transposed  # (3 n_free, 3 n_free) float32, rows = force dofs, E = 1 Pa
        self._unit_flat = unit_transposed.reshape(-1)
        self.young_modulus = float(young_modulus)
        self.poisson_ratio = float(poisson_ratio)
        #: Precompute timings (``assembly_s``, ``solve_s``), or None when loaded from the cache.
        self.timings = None
        #: Key of the operator in the on-disk cache (None when built without it).
        self.cache_key = None

    @property
    def unit_operator(self) -> np.ndarray:
        """The stored operator for ``E = 1 Pa``, transposed: ``(3 n_free, 3 n_free)`` float32.

        Row ``3 k + a`` holds the displacements (m per N, in the order of :attr:`free`) caused by
        a unit force along axis ``a`` on free vertex ``free[k]``; divide by ``E`` for this
        material. Read-only view of the (possibly memory-mapped) array; do not modify.
        """
        return self._unit

    # -- construction ------------------------------------------------------------------------

    @classmethod
    def build(cls, vertices, faces, fixed, young_modulus, poisson_ratio, *, cache=True,
              held_edge: str = "auto"):
        """Assemble and invert the BEM system (or load it from the cache).

        Parameters
        ----------
        vertices : (n, 3) float
            Closed, manifold, outward-oriented surface (m).
        faces : (f, 3) int
        fixed : (n,) bool
            Held vertices (zero displacement, unknown reaction).
        young_modulus : float
            E (Pa).
        poisson_ratio : float
            In (-1, 0.5].
        cache : bool
            Load from and store to the on-disk cache (:mod:`mjbem.bem.cache`); the key covers the
            mesh, the fixed set, ``nu``, the held edge's treatment and :data:`METHOD_VERSION`,
            not ``E``.
        held_edge : {"auto", "singular", "split", "plain"}
            The held region's edge (module docstring): split, with the singular reaction, where
            it is smooth (default).

        Returns
        -------
        Compliance
        """
        vertices, faces, fixed, E, nu = _validated(vertices, faces, fixed, young_modulus, poisson_ratio)
        mode = _edge_mode(vertices, faces, fixed, held_edge)
        key = None
        if cache:
            from mjbem.bem import cache as disk

            # split operators keep their keys
            edge = {"split": (), "plain": ("plain held edge",),
                    "singular": ("singular held edge", clamp.VERSION)}[mode]
            key = disk.cache_key("compliance", METHOD_VERSION, STORAGE_VERSION, vertices, faces, fixed,
                                 float(nu), *edge)
        unit, timings = _cached(key, lambda: _unit_compliance(vertices, faces, fixed, nu, mode),
                                {"n": len(vertices), "nu": float(nu), "held_edge": mode})
        compliance = cls(vertices, faces, fixed, unit, E, nu)
        compliance.timings = timings
        compliance.cache_key = key
        return compliance

    def with_young_modulus(self, young_modulus: float) -> "Compliance":
        """The same operator for another Young's modulus (shares memory; no recomputation)."""
        E, _ = check_material(young_modulus, self.poisson_ratio)
        other = Compliance(self.vertices, self.faces, self.fixed, self._unit, E, self.poisson_ratio)
        other.cache_key = self.cache_key
        return other

    def masked(self, spread, *, cache=True) -> "Compliance":
        """This compliance after a linear force-spreading map, composed once.

        ``masked(S).displacement(f)`` equals ``displacement(S @ f)`` (to float32 rounding) for
        nodal forces ``f`` on free vertices: the pressure mask's spreading (``PressureMask.matrix``)
        folded into the operator. A step then reads the rows of the vertices that the contact
        forces land on, not those of the whole mask support (3 instead of ~36 vertices for a
        point force at mask scale 0.02 on 1200 vertices).

        Parameters
        ----------
        spread : (n, n) sparse or dense
            Column ``j`` spreads a unit force at vertex ``j`` over the vertices (columns sum to 1
            for a force-conserving mask). Whatever lands on fixed vertices goes into the support.

        cache : bool
            Keep the composite in the on-disk cache beside this operator (when this one came from
            the cache), memory-mapped, so that processes with the same organ share one copy.

        Returns
        -------
        Compliance
            Same mesh, fixed set and material; costs one operator's memory.
        """
        n = len(self.fixed)
        S = sparse.csr_matrix(spread, dtype=float)
        if S.shape != (n, n):
            raise ValueError(f"spread must have shape ({n}, {n}); got {S.shape}")
        key = None
        if cache and self.cache_key is not None:
            from mjbem.bem import cache as disk

            key = disk.cache_key("masked", self.cache_key, S.indptr, S.indices, S.data)
        unit, _ = _cached(key, lambda: (self._compose(S), None), {"base": self.cache_key})
        composite = Compliance(self.vertices, self.faces, self.fixed, unit, self.young_modulus,
                               self.poisson_ratio)
        composite.cache_key = key
        return composite

    def _compose(self, S):
        """``XiT_m[j] = sum_i S[i, j] XiT[i]`` over free vertices ``i, j`` (3-row blocks)."""
        St = S[self.free][:, self.free].T.tocsr()
        rows = self._unit.reshape(len(self.free), -1)
        unit = np.empty(rows.shape, dtype=np.float32)
        chunk = max(1, rows.shape[1] // 8)
        for start in range(0, rows.shape[1], chunk):
            unit[:, start : start + chunk] = St @ rows[:, start : start + chunk]
        return unit.reshape(self._unit.shape)

    # -- runtime -------------------------------------------------------------------------------

    @property
    def nbytes(self) -> int:
        """Memory of the operator (bytes)."""
        return self._unit.nbytes

    def displacement(self, forces, indices=None) -> np.ndarray:
        """Displacements caused by nodal forces.

        Parameters
        ----------
        forces : (n, 3) float, or (k, 3) float with ``indices``
            Nodal forces (N). Forces on fixed vertices go straight into the support.
        indices : (k,) int, optional
            Sparse form: the vertices carrying ``forces`` (repeats add up). The cost grows with
            ``k``, not with the size of the organ.

        Returns
        -------
        (n, 3) float
            Displacement (m), zero on fixed vertices.
        """
        n = len(self.fixed)
        forces = np.asarray(forces, dtype=float)
        if indices is None:
            if forces.shape != (n, 3):
                raise ValueError(f"forces must have shape ({n}, 3); got {forces.shape}")
            indices = np.flatnonzero(np.any(forces != 0, axis=1))
            forces = forces[indices]
        else:
            indices = np.asarray(indices)
            if indices.ndim != 1 or forces.shape != (len(indices), 3):
                raise ValueError(
                    f"sparse forces need indices (k,) and forces (k, 3); got {indices.shape} "
                    f"and {forces.shape}"
                )
            if indices.size and (indices.min() < -n or indices.max() >= n):
                raise ValueError(f"force indices must be in [0, {n}); got {indices.min()}..{indices.max()}")
        if not np.isfinite(forces).all():
            bad = indices[~np.isfinite(forces).all(axis=1)]
            raise ValueError(f"forces must be finite; got NaN or inf at vertices {bad[:5].tolist()}")
        u = np.zeros((n, 3))
        u[self.free] = self.free_displacement(indices, forces).reshape(-1, 3)
        return u

    def _loaded_rows(self, indices, forces):
        """The operator rows of the free loaded vertices (int32) and their forces over ``E``
        (float32), in the same order: what a product with the operator reads (loads on held
        vertices go into the support)."""
        position = self._position[indices]
        loaded = position >= 0
        rows = (3 * position[loaded, None] + np.arange(3)).astype(np.int32).ravel()
        data = (np.asarray(forces)[loaded] * (1.0 / self.young_modulus)).astype(np.float32).ravel()
        return rows, data

    def free_displacement(self, indices, forces) -> np.ndarray:
        """Fast path without checks: ``(3 n_free,)`` float32 displacements of the free vertices.

        Parameters
        ----------
        indices : (k,) int
            Loaded vertices (any, fixed ones are ignored).
        forces : (k, 3) float
            Their forces (N).
        """
        rows, data = self._loaded_rows(indices, forces)
        m = self._unit.shape[1]
        if _csr_matvecs is None:  # pragma: no cover
            return data @ self._unit[rows]
        out = np.zeros(m, dtype=np.float32)
        _csr_matvecs(1, self._unit.shape[0], m, np.array([0, len(rows)], np.int32), rows, data,
                     self._unit_flat, out)
        return out

    def displacement_at(self, vertices, indices, forces) -> np.ndarray:
        """Fast path without checks: displacements (m) at ``vertices (v,)`` only, caused by
        nodal ``forces (k, 3)`` (N) on ``indices (k,)``: the operator's rows of the loaded
        vertices, read at the columns of ``vertices`` (the cost grows with ``k v``, not with
        the organ). ``(v, 3)`` float, zero on fixed vertices (and for loads on them)."""
        rows, data = self._loaded_rows(indices, forces)
        at = self._position[np.asarray(vertices, dtype=np.int64)]
        free = at >= 0
        cols = (3 * at[free, None] + np.arange(3)).ravel()
        u = np.zeros((len(at), 3))
        u[free] = (data @ self._unit[np.ix_(rows, cols)]).reshape(-1, 3)
        return u

    def matrix(self) -> np.ndarray:
        """The compliance in vertex order, ``(3 n, 3 n)`` float64, ``u = matrix @ f`` (m/N).

        Rows and columns of fixed vertices are zero.
        """
        n = len(self.fixed)
        dof = (3 * self.free[:, None] + np.arange(3)).ravel()
        out = np.zeros((3 * n, 3 * n))
        out[np.ix_(dof, dof)] = self._unit.T.astype(float) / self.young_modulus
        return out


def _cached(key, compute, meta):
    """The operator under ``key`` in the on-disk cache, memory-mapped (read-only, shared between
    processes), or ``compute()``'d, stored and mapped. ``key`` None: compute, no cache.

    Returns ``(unit, timings)``; timings are None on a cache hit.
    """
    if key is None:
        return compute()
    from mjbem.bem import cache as disk

    hit = disk.load(key, mmap=True)
    if hit is not None and "unit" in hit[0]:
        return hit[0]["unit"], None
    if hit is not None:
        warnings.warn(f"cache entry {key} holds {sorted(hit[0])}, not 'unit': recomputing",
                      disk.CacheWarning, stacklevel=3)
    unit, timings = compute()
    disk.store(key, {"unit": unit}, meta)
    hit = disk.load(key, mmap=True)
    return (hit[0]["unit"] if hit is not None else unit), timings


def _unit_compliance(vertices, faces, fixed, nu, mode="split"):
    """``Xi^T`` for E = 1 Pa and the precompute timings.

    Returns
    -------
    unit : (3 n_free, 3 n_free) float32
        Row ``3 j + b``: displacements of the free vertices for a unit force along ``b`` at free
        vertex ``j``.
    timings : dict
        ``assembly_s`` (H and G) and ``solve_s`` (LU factorisation and the solve for the free
        vertices' columns), wall-clock seconds.
    """
    from mjbem.progress import Progress

    n = len(vertices)
    corner_node, _, singular = _edge_discretisation(faces, fixed, mode)
    with Progress("BEM precompute", n + 2) as bar:
        start = time.perf_counter()
        H, G = assemble(vertices, faces, nu, corner_node, progress=bar.advance,
                        singular_corners=singular)
        assembled = time.perf_counter()
        free = ~fixed
        dof_free = np.repeat(free, 3)
        A = _mixed_matrix(H, G, fixed)
        rhs = G[:, : 3 * n][:, dof_free]
        del H, G
        lu = scipy.linalg.lu_factor(A, overwrite_a=True, check_finite=False)
        bar.advance()
        X = scipy.linalg.lu_solve(lu, rhs, overwrite_b=True, check_finite=False)[dof_free]
        bar.advance()
        solved = time.perf_counter()
    # X maps tau = t / mu on free vertices to u: divide by mu(E = 1) and by the lumped areas.
    mu = shear_modulus(1.0, nu)
    area = np.repeat(lumped_areas(vertices, faces)[free], 3)
    unit = np.ascontiguousarray((X / (mu * area[None, :])).T, dtype=np.float32)
    return unit, {"assembly_s": assembled - start, "solve_s": solved - assembled}
