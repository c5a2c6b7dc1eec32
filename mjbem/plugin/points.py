"""The organ's contact points: where instruments can press it.

Each point lies on a coarse face, with the face's corners and its barycentric weights: a force
at a point is a nodal load on those corners, and the point's displacement is the blend of
theirs. :meth:`ContactPoints.refined` (vertices, edge midpoints, face centroids) is what the
coupling uses when the organ's first particles are its coarse vertices.
:func:`surface_patches` lists the organ's true (fine) surface around each point, where a curved
tool's patch is centred (:func:`mjbem.plugin.patch_kernels.apexes`).
"""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = ["ContactPoints", "surface_patches"]


@dataclasses.dataclass(frozen=True, eq=False)
class ContactPoints:
    """The organ's contact points: its particles, with their coarse faces and rest normals.

    Attributes
    ----------
    rest : (p, 3) float
        Rest positions (m), organ's world frame.
    normals : (p, 3) float
        Unit outward rest normals (barycentric blend of area-weighted vertex normals).
    corners : (p, 3) int
        Coarse vertices of each point's face.
    weights : (p, 3) float
        Barycentric weights on those vertices.
    """

    rest: np.ndarray
    normals: np.ndarray
    corners: np.ndarray
    weights: np.ndarray

    @classmethod
    def from_mesh(cls, vertices, faces, face, barycentric):
        """Points on a coarse mesh given by face and barycentric coordinates.

        Parameters
        ----------
        vertices : (n, 3) float
        faces : (f, 3) int
        face : (p,) int
        barycentric : (p, 3) float
        """
        vertices = np.asarray(vertices, dtype=float)
        faces = np.asarray(faces, dtype=np.int64)
        face = np.asarray(face, dtype=np.int64)
        w = np.asarray(barycentric, dtype=float)
        tri = vertices[faces]
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # 2 * area * normal
        vn = np.zeros_like(vertices)
        for k in range(3):
            np.add.at(vn, faces[:, k], cross)
        vn /= np.linalg.norm(vn, axis=1, keepdims=True)
        corners = faces[face]
        normals = np.einsum("pk,pkj->pj", w, vn[corners])
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        rest = np.einsum("pk,pkj->pj", w, vertices[corners])
        return cls(rest=rest, normals=normals, corners=corners, weights=w)

    @classmethod
    def refined(cls, vertices, faces):
        """The coarse vertices, the midpoints of the coarse edges and the face centroids.

        About 6 points per coarse vertex, 2x denser than the vertices: instruments narrower
        than the coarse mesh spacing (a 4 mm jaw on a 7 mm liver mesh) still find points to
        press. The first ``n`` points are the vertices, in order.
        """
        faces = np.asarray(faces, dtype=np.int64)
        n, f = len(vertices), len(faces)
        vface = np.empty(n, dtype=np.int64)
        vface[faces.ravel()] = np.repeat(np.arange(f), 3)
        vbary = (faces[vface] == np.arange(n)[:, None]).astype(float)
        edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
        edges, first = np.unique(edges, axis=0, return_index=True)
        eface = first % f
        ebary = 0.5 * ((faces[eface] == edges[:, :1]) | (faces[eface] == edges[:, 1:])).astype(float)
        face = np.r_[vface, eface, np.arange(f)]
        bary = np.r_[vbary, ebary, np.full((f, 3), 1.0 / 3.0)]
        return cls.from_mesh(vertices, faces, face, bary)

    def onto(self, vertices, faces, reach: float):
        """The points moved to their closest points on the surface ``(vertices, faces)`` (the
        organ's fine surface, its true shape) where that lies within ``reach`` (m) and the
        surface faces the same way there (normals within 60 degrees: not the other side of a
        thin part); their faces, weights and normals kept. Returns the moved points and the
        surface's unit normals at them ``(p, 3)`` (the points' own where they did not move).

        The coarse mesh is a chord mesh of the fine surface: its vertices lie off it (the
        remesher keeps the volume: 0.14 mm outside on the shipped liver) and its edge midpoints
        and centroids inside, so a tool met the coarse points up to 0.3 mm early or late. A
        Hertzian press's force goes as the depth to the 1.5: at 0.5 mm that was 44 % of the force
        (``mjbem.reference.contact_fem``, the contact FEM on the fine surface).
        """
        from mjbem.surfaces.projector import Projector

        closest, normals = Projector(np.asarray(vertices, dtype=float), np.asarray(faces)).project(self.rest)
        near = ((np.linalg.norm(closest - self.rest, axis=1) <= reach)
                & (np.einsum("pk,pk->p", normals, self.normals) > 0.5))
        rest = np.where(near[:, None], closest, self.rest)
        return dataclasses.replace(self, rest=rest), np.where(near[:, None], normals, self.normals)

    def __len__(self) -> int:
        return len(self.rest)


def surface_patches(rest, vertices, faces, radius: float):
    """The faces of a surface near each point, as CSR lists of triangles.

    A curved tool's Hertz patch is centred where the tool's core is nearest the organ's true
    surface, up to about a third of a coarse edge from the nearest contact point
    (:func:`mjbem.plugin.patch_kernels.apexes` finds that point on these triangles). Moving the
    contact point across its normal and down by the mean curvature left the centre 0.03 mm
    (1181 coarse vertices) to 0.11 mm (601) off the liver's fine surface at its thin border (the
    surface tilted against the point's normal, curved unequally across and along the border),
    11 % and 31 % of a 0.5 mm press's force against the contact FEM
    (:mod:`mjbem.reference.contact_fem`); a quadratic fit of the fine surface over 12-48 of its
    vertices still missed it by 0.01-0.2 mm (the segmentation's surface is not a quadric at the
    millimetre scale, and the FEM presses that surface).

    Parameters
    ----------
    rest : (p, 3) float
        The points (m).
    vertices : (m, 3) float
    faces : (t, 3) int
        The surface (the organ's fine surface).
    radius : float
        The faces within ``radius`` (m) of each point (and those whose centroid lies within
        ``radius`` plus the largest face's circumradius: none missed).

    Returns
    -------
    ptr : (p + 1,) int
        Point ``i``'s triangles are ``triangles[index[ptr[i]:ptr[i + 1]]]``.
    index : (k,) int
    triangles : (t, 3, 3) float
        The surface's triangles' corners (m).
    """
    from scipy.spatial import cKDTree

    if not radius > 0:
        raise ValueError(f"radius must be positive (m), got {radius!r}")
    triangles = np.ascontiguousarray(np.asarray(vertices, dtype=float)[np.asarray(faces)])
    centroids = triangles.mean(axis=1)
    spread = float(np.linalg.norm(triangles - centroids[:, None, :], axis=2).max())
    near = cKDTree(centroids).query_ball_point(np.asarray(rest, dtype=float), radius + spread)
    counts = np.fromiter((len(x) for x in near), dtype=np.int64, count=len(near))
    ptr = np.r_[0, np.cumsum(counts)].astype(np.int64)
    index = np.fromiter((j for x in near for j in x), dtype=np.int64, count=int(ptr[-1]))
    return ptr, index, triangles
