"""The MuJoCo side: scenes, the organ's collision surface, contact, grasping, wrenches, sensors.

:func:`load_scene` reads an MJCF scene with ``mjbem:organ:NAME`` entries and returns
``(model, data, plugin)``; ``plugin.step()`` is MuJoCo's step and the organs'.
"""

from mjbem.plugin.scene import ScenePlugin, load_scene

__all__ = ["load_scene", "ScenePlugin"]
