"""What the MuJoCo side uses of an organ: the coupling's contract with :class:`mjbem.organ.Organ`.

:class:`CoupledOrgan` lists exactly the attributes and methods
:class:`~mjbem.plugin.coupling.OrganCoupling` reads and calls, and :class:`SceneOrgan` what
:func:`~mjbem.plugin.scene.load_scene` adds to that (the collision surface, the render mesh, the
reset). :class:`mjbem.organ.Organ` satisfies both; another organ model can stand in for it by
providing the same names (structural typing: ``isinstance(obj, CoupledOrgan)`` checks that the
names exist, not their types).

The step's calls, in order (:meth:`OrganCoupling.step`): ``particle_targets`` and
``targets_revision`` (contact detection), ``set_load`` or ``clear_forces`` / ``apply_forces``
(loads to the organ), ``step(dt)`` then ``step_timings``, ``place_particles`` (contact particles
on the instruments); ``particle_positions`` and ``revision`` for the collision surface.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

__all__ = ["CoupledOrgan", "SceneOrgan"]


@runtime_checkable
class CoupledOrgan(Protocol):
    """An organ that :class:`~mjbem.plugin.coupling.OrganCoupling` can couple to MuJoCo.

    Geometry and operator (read once, at construction, and when the material changes):

    - ``surfaces``: ``.coarse.vertices`` (n, 3), ``.coarse.faces`` (f, 3), and
      ``.particles.face`` / ``.particles.barycentric`` (where each particle lies on the coarse
      mesh); organ frame, m;
    - ``rest_positions`` (p, 3): the particles at rest (the first ``n`` are the coarse vertices
      when the particles were built from them, ``mjbem.surfaces.build``'s convention);
    - ``material``: its ``young_modulus`` (Pa) scales the operator;
    - ``response``: the operator a step multiplies the load by (the compliance with the mask
      folded in), or None, then ``compliance`` and ``mask`` (``.matrix``) give it.
    """

    surfaces: object
    material: object
    compliance: object
    mask: object

    @property
    def rest_positions(self) -> np.ndarray: ...

    @property
    def response(self): ...

    @property
    def particle_targets(self) -> np.ndarray:
        """(p, 3) elastic targets of the particles (m, organ frame)."""

    @property
    def particle_positions(self) -> np.ndarray:
        """(p, 3) particle positions (m, organ frame)."""

    @property
    def targets_revision(self) -> int:
        """Changes whenever :attr:`particle_targets` change (the broadphase's box is kept while
        it does not)."""

    @property
    def step_timings(self) -> dict:
        """Seconds the last :meth:`step` spent: ``targets`` (the BEM product) and the rest."""

    def set_load(self, vertices, forces) -> None:
        """Replace the load by nodal forces (N) on sorted, distinct coarse vertices."""

    def clear_forces(self) -> None: ...

    def apply_forces(self, forces, *, particles=None, vertices=None, **where) -> None: ...

    def step(self, dt: float) -> None:
        """Advance by ``dt`` (s): the load's targets, then the spring-damper layer."""

    def place_particles(self, particles, positions) -> None:
        """Put particles (the contact ones) at positions (m, organ frame)."""


@runtime_checkable
class SceneOrgan(CoupledOrgan, Protocol):
    """A :class:`CoupledOrgan` in a scene (:func:`~mjbem.plugin.scene.load_scene`): also its
    ``surfaces.fine`` render mesh (None without one)."""

    @property
    def revision(self) -> int:
        """Changes whenever :attr:`particle_positions` change (the flex is rewritten then)."""

    @property
    def has_render_mesh(self) -> bool: ...

    def render_vertices(self) -> np.ndarray:
        """(r, 3) deformed render-mesh vertices (m, organ frame)."""

    def reset(self) -> None: ...
