"""mjbem: real-time deformable organs for MuJoCo scenes (Zhu & Gu 2012 hybrid BEM model)."""

__version__ = "0.1.0"
