"""The organ's collision surface in MuJoCo: a 2-D flex on the coarse mesh, rewritten each step.

Choice, by measurement (``python -m mjbem.bench.plugin --collision``, 1212-vertex body, one free
ball and one mocap probe in the scene, this machine)::

    representation                           MuJoCo step (us)   non-convex   grows with
    no organ                                     ~4
    2-D flex, vertices in the world body         ~65-80            yes        coarse vertices
      ... of which mj_flex (AABBs, BVH)          ~27-77
    one mocap sphere per coarse vertex         ~1100               yes        coarse vertices

A flex whose vertices all belong to the world body has ``flexvert_xpos = flex_vert``: writing
``model.flex_vert`` moves the surface, and ``mj_flex`` refits the element boxes and the BVH
every step. It collides with MuJoCo geoms as the real (non-convex) triangle surface, element by
element, and its cost depends on the coarse mesh only (the render mesh is a separate,
non-colliding mesh geom). A thousand mocap spheres are 15x slower (broadphase over a thousand
bodies) and leave gaps between spheres. A mesh geom would collide as its convex hull.

Instruments declared to the organ do not collide with this surface (their contacts are solved
exactly by :mod:`mjbem.plugin.coupling`); every other body does, and its MuJoCo contact forces load the
organ through :meth:`FlexSurface.contact_loads` (the paper's explicit loop: fine for light
objects resting on the organ, see the coupling module for why instruments are not done so).

Contact bits (``contype`` / ``conaffinity``): the flex has ``contype = 0`` and
``conaffinity = ORGAN_BIT``; instrument geoms have :data:`ORGAN_BIT` removed from their
``contype`` and :data:`INSTRUMENT_BIT` added, so ``(instrument.contype & flex.conaffinity) == 0``
while instrument - table / instrument - object contacts are unchanged.

Only where something can touch it: the flex costs MuJoCo's step 36-64 us even when nothing
collides with it (``mj_flex`` refits its boxes every step; liver and kidney scenes, this
machine), so a scene gets it only for an organ that another body could reach
(:func:`geoms_reaching`): a geom that collides with it on a moving body (a joint or a mocap
body; MuJoCo does not collide a world-attached flex with static geoms). In the shipped scenes
nothing but the instruments reaches the organs, and they go without.
"""

from __future__ import annotations

import numpy as np

__all__ = ["FlexSurface", "geoms_reaching", "ORGAN_BIT", "INSTRUMENT_BIT", "FLEX_RADIUS",
           "FLEX_GROUP"]

#: The contact bit (MuJoCo's default 1) through which ordinary geoms collide with organs.
ORGAN_BIT = 1
#: The bit instrument geoms use instead of :data:`ORGAN_BIT` for their own contypes.
INSTRUMENT_BIT = 1 << 3
#: Thickness (radius, m) of the flex surface for collision: thin against the organ's size.
FLEX_RADIUS = 5.0e-4
#: Geom group of the flex: hidden by default in MuJoCo's viewer (groups 0-2 are shown); the fine
#: render mesh is what one sees.
FLEX_GROUP = 3


def geoms_reaching(spec) -> list:
    """The geoms (and flexes) of a scene that could touch an organ's collision surface.

    The surface is a rigid flex (all its vertices on the world body), so MuJoCo collides it
    with moving bodies only: a geom counts when its ``contype`` has :data:`ORGAN_BIT` and its
    body moves (a joint, or a mocap body, on its way to the world; instrument geoms have the bit
    removed by then). Another flex counts when it collides with the surface (the organs' own
    are not in the spec yet).

    Parameters
    ----------
    spec : mujoco.MjSpec

    Returns
    -------
    list of str
        Their names (``"unnamed geom of body B"`` / ``"unnamed flex"`` where unnamed).
    """
    out = []
    stack = [(spec.worldbody, False)]
    while stack:
        body, moving = stack.pop()
        moving = moving or bool(body.mocap) or len(body.joints) > 0
        if moving:
            out += [g.name or f"unnamed geom of body {body.name!r}" for g in body.geoms
                    if int(g.contype) & ORGAN_BIT]
        stack.extend((child, moving) for child in body.bodies)
    out += [f.name or "unnamed flex" for f in spec.flexes if int(f.contype) & ORGAN_BIT]
    return out


class FlexSurface:
    """A world-attached 2-D flex that follows the organ's coarse surface.

    Parameters
    ----------
    model : mujoco.MjModel
    name : str
        The flex's name (as added by :meth:`add_to_spec`).
    """

    def __init__(self, model, name: str):
        import mujoco

        self.name = name
        self.id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_FLEX, name)
        if self.id < 0:
            raise ValueError(f"no flex named {name!r} in the model")
        self.vertadr = int(model.flex_vertadr[self.id])
        self.n = int(model.flex_vertnum[self.id])
        self.elemadr = int(model.flex_elemadr[self.id])
        dataadr = int(model.flex_elemdataadr[self.id])
        nelem = int(model.flex_elemnum[self.id])
        self.faces = np.asarray(model.flex_elem[dataadr : dataadr + 3 * nelem]).reshape(nelem, 3).copy()

    @staticmethod
    def add_to_spec(spec, name: str, vertices, faces, *, radius: float = FLEX_RADIUS,
                    rgba=(0.8, 0.4, 0.4, 1.0), friction=(0.5, 0.005, 0.0001)):
        """Add the flex to a :class:`mujoco.MjSpec` (vertices in world coordinates, m)."""
        flex = spec.add_flex()
        flex.name = name
        flex.dim = 2
        flex.vertbody = ["world"]
        flex.vert = np.asarray(vertices, dtype=float).ravel().tolist()
        flex.elem = np.asarray(faces, dtype=np.int64).ravel().tolist()
        flex.radius = float(radius)
        flex.contype = 0
        flex.conaffinity = ORGAN_BIT
        flex.selfcollide = 0
        flex.group = FLEX_GROUP
        flex.rgba = list(rgba)
        flex.friction = list(friction)
        return flex

    def update(self, model, vertices) -> None:
        """Move the surface: ``vertices (n, 3)`` world coordinates (m)."""
        model.flex_vert[self.vertadr : self.vertadr + self.n] = vertices

    def vertices(self, model) -> np.ndarray:
        """(n, 3) current surface vertices (m), world."""
        return model.flex_vert[self.vertadr : self.vertadr + self.n]

    def contact_loads(self, model, data):
        """Forces that MuJoCo contacts put on the surface, split onto its vertices.

        Returns
        -------
        vertices : (k,) int
            Flex vertices (= coarse vertices) carrying force.
        forces : (k, 3) float
            Forces on the organ (N), world frame.
        """
        import mujoco

        ncon = data.ncon
        if ncon == 0:
            return np.zeros(0, np.int64), np.zeros((0, 3))
        flex = data.contact.flex[:ncon]
        rows = np.flatnonzero((flex == self.id).any(axis=1))
        if rows.size == 0:
            return np.zeros(0, np.int64), np.zeros((0, 3))
        idx, out = [], []
        f6 = np.zeros(6)
        verts = self.vertices(model)
        for i in rows:
            con = data.contact[i]
            if con.efc_address < 0:
                continue
            mujoco.mj_contactForce(model, data, int(i), f6)
            frame = np.asarray(con.frame).reshape(3, 3)
            force = frame.T @ f6[:3]        # on the second object, world frame
            side = 1 if con.flex[1] == self.id else 0
            if side == 0:
                force = -force
            elem = int(con.elem[side])
            if elem < 0:
                continue
            tri = self.faces[elem]
            w = _barycentric(verts[tri], np.asarray(con.pos))
            idx.append(tri)
            out.append(w[:, None] * force[None, :])
        if not idx:
            return np.zeros(0, np.int64), np.zeros((0, 3))
        return np.concatenate(idx).astype(np.int64), np.concatenate(out)


def _barycentric(tri, p):
    """Clipped barycentric coordinates of ``p`` projected on triangle ``tri (3, 3)``."""
    a, b, c = tri
    v0, v1, v2 = b - a, c - a, p - a
    d00, d01, d11 = v0 @ v0, v0 @ v1, v1 @ v1
    d20, d21 = v2 @ v0, v2 @ v1
    den = d00 * d11 - d01 * d01
    if den <= 0:
        return np.full(3, 1.0 / 3.0)
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    bary = np.clip(np.array([1.0 - v - w, v, w]), 0.0, None)
    return bary / bary.sum()
