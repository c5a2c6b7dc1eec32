"""An organ: its material, its spring-damper layer, :class:`Organ`, and the model loader.

- :mod:`~mjbem.organ.material`: :class:`Material` (E, nu, density, spring rates);
- :mod:`~mjbem.organ.springs`: the zero-length spring-damper layer and its exact integrator;
- :mod:`~mjbem.organ.organ`: :class:`Organ` (loads -> BEM targets -> springs -> render mesh);
- :mod:`~mjbem.organ.loads`: where forces land, the nodal-load bookkeeping and the load ->
  particle-target update (with its compiled kernel);
- :mod:`~mjbem.organ.loader`: the organ model folders (``mjbem.models.load``);
- :mod:`~mjbem.organ.anatomy`: the synthetic liver and kidney behind ``models/``.
"""

from mjbem.organ.material import Material
from mjbem.organ.organ import Organ, OrganState
from mjbem.organ.springs import SpringLayer

__all__ = ["Material", "Organ", "OrganState", "SpringLayer"]
