"""mjbem: real-time deformable organs for MuJoCo scenes (Zhu & Gu 2012 hybrid BEM model)."""

__version__ = "0.1.0"

# Public classes, imported on first use so that ``import mjbem`` stays light.
_LAZY = {
    "Organ": "organ",
    "Material": "material",
    "SpringLayer": "springs",
    "load_scene": "scene",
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
