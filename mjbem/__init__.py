"""mjbem: real-time deformable organs for MuJoCo scenes (Zhu & Gu 2012 hybrid BEM model).

The house, one part of the step per subpackage:

- :mod:`mjbem.surfaces`: an organ's meshes (volumes and meshes in, repair, remeshing, particles,
  the maps between them, conforming meshes, checks);
- :mod:`mjbem.bem`: the boundary element core (kernels, quadrature, operator, compliance);
- :mod:`mjbem.organ`: material, springs, :class:`Organ`, the model loader (``mjbem.models``);
- :mod:`mjbem.plugin`: the MuJoCo side (scenes, collision surface, contact, grasp, wrenches);
- :mod:`mjbem.envs`: Gymnasium environments; :mod:`mjbem.episode`: the main job;
- :mod:`mjbem.reference` and :mod:`mjbem.bench`: validation and benchmarks, never imported by
  the runtime.
"""

__version__ = "0.1.0"

# Public classes, imported on first use so that ``import mjbem`` stays light.
from mjbem._lazy import lazy_attributes  # noqa: E402

_LAZY = {
    "Organ": "mjbem.organ",
    "Material": "mjbem.organ",
    "SpringLayer": "mjbem.organ",
    "load_scene": "mjbem.plugin",
}

__getattr__, __dir__ = lazy_attributes(__name__, _LAZY)
