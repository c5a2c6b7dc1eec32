"""The MuJoCo side: scenes, the organ's collision surface, contact, grasping, wrenches, sensors.

:func:`load_scene` reads an MJCF scene with ``mjbem:organ:NAME`` entries and returns
``(model, data, plugin)``; ``plugin.step()`` is MuJoCo's step and the organs'.

One idea per module, in the order one step uses them (:meth:`OrganCoupling.step
<mjbem.plugin.coupling.OrganCoupling.step>` reads as that data flow):

- :mod:`~mjbem.plugin.scene`: scenes in, the step (``mj_step1``, the couplings, ``mj_step2``),
  sensors and render meshes out; :mod:`~mjbem.plugin.collision`: the organ's flex surface;
- :mod:`~mjbem.plugin.instruments`: the instruments and the check of their inputs;
- :mod:`~mjbem.plugin.interface`: what the coupling uses of an organ (``CoupledOrgan``);
- :mod:`~mjbem.plugin.coupling`: one organ's coupling, the step's data flow;
- :mod:`~mjbem.plugin.points`, :mod:`~mjbem.plugin.geometry`, :mod:`~mjbem.plugin.detection`:
  the contact points, the instruments' geometry, which points they reach and how deep;
- :mod:`~mjbem.plugin.grasp`: the grasp state machine (the jaw stops it writes to the model);
- :mod:`~mjbem.plugin.compliance`, :mod:`~mjbem.plugin.solver`: the organ's operator between
  the touched points and the complementarity solve on it;
- :mod:`~mjbem.plugin.wrenches`: linearly implicit wrenches on instruments with dofs;
- :mod:`~mjbem.plugin.kernels`, :mod:`~mjbem.plugin.solve_kernels`: the compiled kernels.
"""

from mjbem._lazy import lazy_attributes

_LAZY = {"load_scene": "mjbem.plugin.scene", "ScenePlugin": "mjbem.plugin.scene"}

__all__ = ["load_scene", "ScenePlugin"]


# imported on first use, so that importing one module of this package (a compiled kernel for
# the background compile, mjbem.compiling) does not import all of it
__getattr__, __dir__ = lazy_attributes(__name__, _LAZY)
