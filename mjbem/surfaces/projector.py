"""Closest points on a fixed triangle surface, with its interpolated vertex normals
(:class:`Projector`): the remesher's, the conforming meshes' and the organ's way back onto the
fine surface."""

from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from mjbem.constants import TINY
from mjbem.surfaces.quality import vertex_normals

__all__ = ["Projector", "PROJECTION_CANDIDATES"]

#: Closest-point projection onto the fine surface examines this many nearest fine triangles.
PROJECTION_CANDIDATES = 12


class Projector:
    """Closest points on a fixed triangle surface, with its interpolated vertex normals."""

    def __init__(self, vertices, faces, candidates: int = PROJECTION_CANDIDATES):
        self.faces = np.asarray(faces)
        self.triangles = np.asarray(vertices)[self.faces]
        self.tree = cKDTree(self.triangles.mean(axis=1))
        self.k = min(candidates, self.faces.shape[0])
        self.vertex_normals = vertex_normals(np.asarray(vertices), self.faces)

    def closest(self, points):
        """Closest points (p, 3) on the surface and their triangle ids (p,)."""
        _, idx = self.tree.query(points, k=self.k)
        idx = idx.reshape(points.shape[0], self.k)
        cand = trimesh.triangles.closest_point(
            self.triangles[idx].reshape(-1, 3, 3), np.repeat(points, self.k, axis=0)
        ).reshape(points.shape[0], self.k, 3)
        best = np.argmin(((cand - points[:, None, :]) ** 2).sum(axis=2), axis=1)
        rows = np.arange(points.shape[0])
        return cand[rows, best], idx[rows, best]

    def closest_exact(self, points):
        """:meth:`closest`, exact: every triangle whose centroid lies within the candidates'
        distance plus the largest centroid-to-corner radius is checked (scipy's k-d tree; no
        spatial index from trimesh, which would need rtree)."""
        points = np.asarray(points, dtype=float).reshape(-1, 3)
        best, tri = self.closest(points)
        dist = np.linalg.norm(best - points, axis=1)
        centroids = self.triangles.mean(axis=1)
        reach = float(np.max(np.linalg.norm(self.triangles - centroids[:, None], axis=2)))
        for i, near in enumerate(self.tree.query_ball_point(points, dist + reach + 1e-12)):
            if len(near) <= self.k:
                continue
            near = np.asarray(near)
            cand = trimesh.triangles.closest_point(self.triangles[near],
                                                   np.repeat(points[i:i + 1], len(near), axis=0))
            j = int(np.argmin(((cand - points[i]) ** 2).sum(axis=1)))
            best[i], tri[i] = cand[j], near[j]
        return best, tri

    def project(self, points):
        """Closest points (p, 3) and the surface's unit normals there (p, 3)."""
        closest, tri = self.closest(points)
        bary = trimesh.triangles.points_to_barycentric(self.triangles[tri], closest)
        normal = np.einsum("pk,pki->pi", bary, self.vertex_normals[self.faces[tri]])
        return closest, normal / np.maximum(np.linalg.norm(normal, axis=1), TINY)[:, None]
