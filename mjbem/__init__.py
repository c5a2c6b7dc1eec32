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
_LAZY = {
    "Organ": "organ",
    "Material": "organ",
    "SpringLayer": "organ",
    "load_scene": "plugin",
}


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'mjbem' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_LAZY))
