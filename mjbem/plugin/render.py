"""The organ's deformed render mesh in MuJoCo: its vertex normals, and its colouring by the
magnitude of its displacement with the colour map a colour bar can show
(:meth:`mjbem.plugin.scene.ScenePlugin.update_render_mesh`, :meth:`~mjbem.plugin.scene.
ScenePlugin.colour_by_displacement`).

Colouring
---------

MuJoCo meshes have no per-vertex colours, but they have texture coordinates: the render mesh
carries one per vertex, a 2-D texture holds the colour map along ``u``, and colouring writes
``u = min(|displacement| / scale, 1)`` per vertex (on the texels' centres) into
``model.mesh_texcoord`` with each render update (the texture coordinates go to the GPU with the
mesh's upload). Off, the geom has no material and its own colour, as before.

The map is viridis (perceptually uniform, readable in grey and by colour-blind viewers), from
its published anchor colours, so that a colour bar drawn with :func:`colour_table` matches the
frames.
"""

from __future__ import annotations

import numpy as np

from mjbem import checks
from mjbem.constants import TINY

__all__ = ["VIRIDIS", "colour_table", "add_colour_map", "DisplacementColours", "MAP_NAME",
           "vertex_normals"]

#: Viridis at u = 0, 1/8, ..., 1 (8-bit RGB).
VIRIDIS = np.array([(68, 1, 84), (71, 44, 122), (59, 81, 139), (44, 113, 142), (33, 144, 141),
                    (39, 173, 129), (92, 200, 99), (170, 220, 50), (253, 231, 37)], float)
#: Name of the texture and material the scene gets (one per scene, shared by its organs).
MAP_NAME = "mjbem_displacement"
#: Texture width: colour-map samples along ``u``.
TEXTURE_WIDTH = 256


def colour_table(n: int = TEXTURE_WIDTH) -> np.ndarray:
    """(n, 3) uint8: the colour map sampled at ``u = 0 ... 1`` (linear between the anchors)."""
    u = np.linspace(0.0, 1.0, int(n))
    at = np.linspace(0.0, 1.0, len(VIRIDIS))
    return np.round(np.stack([np.interp(u, at, VIRIDIS[:, c]) for c in range(3)], axis=1)).astype(np.uint8)


def add_colour_map(spec) -> str:
    """Add the colour-map texture and its material to a :class:`mujoco.MjSpec` (once); returns
    the material's name."""
    import mujoco

    if spec.material(MAP_NAME) is not None:
        return MAP_NAME
    tex = spec.add_texture()
    tex.name = MAP_NAME
    tex.type = mujoco.mjtTexture.mjTEXTURE_2D
    tex.width, tex.height, tex.nchannel = TEXTURE_WIDTH, 2, 3
    tex.data = np.repeat(colour_table()[None], 2, axis=0).tobytes()
    mat = spec.add_material()
    mat.name = MAP_NAME
    mat.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = MAP_NAME
    mat.specular, mat.shininess = 0.3, 0.3
    return MAP_NAME


class DisplacementColours:
    """Per organ: writes the render vertices' displacement as texture coordinates.

    Parameters
    ----------
    model : mujoco.MjModel
    mesh_id, geom_id : int
        The organ's render mesh and its geom (the mesh has one texture coordinate per vertex).
    rest : (r, 3) float
        The render vertices at rest, in the mesh's frame (m).
    """

    def __init__(self, model, mesh_id: int, geom_id: int, rest):
        import mujoco

        self.geom_id = int(geom_id)
        self.rest = np.array(rest, dtype=float)
        self.material = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_MATERIAL, MAP_NAME)
        adr, num = int(model.mesh_texcoordadr[mesh_id]), int(model.mesh_texcoordnum[mesh_id])
        if self.material < 0 or adr < 0 or num != len(self.rest):
            raise ValueError(f"the render mesh needs {len(self.rest)} texture coordinates and the "
                             f"material {MAP_NAME!r}; got {num} and {self.material}")
        self.texcoords = model.mesh_texcoord[adr : adr + num]
        self.scale = None                       # m at the top of the map; None: off
        self._plain = (int(model.geom_matid[geom_id]), model.geom_rgba[geom_id].copy())

    def set_scale(self, model, scale) -> None:
        """Colour by displacement up to ``scale`` (m, the map's top colour), or not (None)."""
        if scale is None:
            model.geom_matid[self.geom_id], model.geom_rgba[self.geom_id] = self._plain
        else:
            scale = checks.positive("scale", scale, "m")
            model.geom_matid[self.geom_id] = self.material
            model.geom_rgba[self.geom_id] = (1.0, 1.0, 1.0, 1.0)     # the texture's own colours
        self.scale = None if scale is None else float(scale)

    def write(self, local) -> None:
        """Texture coordinates for render vertices ``local (r, 3)`` (the mesh's frame, m)."""
        if self.scale is None:
            return
        d = np.linalg.norm(np.asarray(local) - self.rest, axis=1)
        # from the first texel's centre to the last's: the texture repeats, and a coordinate at
        # 0 or 1 would blend the map's two ends
        w = TEXTURE_WIDTH
        self.texcoords[:, 0] = (0.5 + (w - 1) * np.minimum(d / self.scale, 1.0)) / w
        self.texcoords[:, 1] = 0.5


def vertex_normals(model, mesh_id, vertices, cache=None):
    """Per-vertex normals (area-weighted face normals summed at their corners) when the compiler
    stored one normal per vertex, else None. The face -> vertex sum is a sparse product with an
    incidence matrix built once (kept on ``cache``, an organ handle)."""
    import scipy.sparse as sp

    nnum = int(model.mesh_normalnum[mesh_id])
    if nnum != len(vertices):
        return None
    S = getattr(cache, "normal_matrix", None)
    if S is None:
        fadr = int(model.mesh_faceadr[mesh_id])
        fnum = int(model.mesh_facenum[mesh_id])
        faces = np.asarray(model.mesh_face[fadr : fadr + fnum], dtype=np.int64)
        S = sp.csr_matrix((np.ones(3 * fnum), (faces.ravel(), np.repeat(np.arange(fnum), 3))),
                          shape=(nnum, fnum))
        S = (S, faces)
        if cache is not None:
            cache.normal_matrix = S
    incidence, faces = S
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    nrm = incidence @ np.cross(b - a, c - a)
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), TINY)
    return nrm
