"""An organ: its material, its spring-damper layer, :class:`Organ`, and the model loader.

- :mod:`~mjbem.organ.material`: :class:`Material` (E, nu, density, spring rates);
- :mod:`~mjbem.organ.springs`: the zero-length spring-damper layer and its exact integrator;
- :mod:`~mjbem.organ.organ`: :class:`Organ` (loads -> BEM targets -> springs -> render mesh);
- :mod:`~mjbem.organ.loads`: where forces land, the nodal-load bookkeeping and the load ->
  particle-target update (with its compiled kernel);
- :mod:`~mjbem.organ.loader`: the organ model folders (``mjbem.models.load``);
- :mod:`~mjbem.organ.anatomy`: the synthetic liver and kidney behind ``models/``.
"""

from mjbem._lazy import lazy_attributes

_LAZY = {"Material": "mjbem.organ.material", "Organ": "mjbem.organ.organ",
         "OrganState": "mjbem.organ.organ", "SpringLayer": "mjbem.organ.springs"}

__all__ = ["Material", "Organ", "OrganState", "SpringLayer"]


# imported on first use, so that importing one module of this package (a compiled kernel for
# the background compile, mjbem.compiling) does not import all of it
__getattr__, __dir__ = lazy_attributes(__name__, _LAZY)
