"""The task scenes: the project's scenes (``models/scenes/*.xml``) with what a task adds.

A task loads one of the project's scenes (``liver``: the liver held at its ligaments with the
probe and the grasper; ``kidney``: the same liver over the kidney on its support, Zhu & Gu's
Fig. 11) or a user's MJCF file, and adds to it with :class:`mujoco.MjSpec` before
:func:`mjbem.load_scene` compiles it: its cameras (poses set after compiling, when they depend
on the organs), a ``target`` marker site, and rendering settings for speed (no shadows, no
multisampling, no reflections: 480 x 480 frames about 2x faster on a CPU renderer). Organ ``model=`` paths relative to the scene file are made absolute, so the
edited spec loads from anywhere.
"""

from __future__ import annotations

import re
from pathlib import Path

__all__ = ["scene_path", "task_spec", "TARGET_SITE"]

#: Name of the task's marker site (moved to the episode's target at reset).
TARGET_SITE = "target"


def scene_path(scene) -> Path:
    """The MJCF file of a scene name (``"liver"``, ``"kidney"``: ``models/scenes/<name>.xml``)
    or of a path.

    Raises
    ------
    ValueError
        For an unknown name or a missing file.
    """
    from mjbem.models import MODELS_DIR

    folder = MODELS_DIR / "scenes"
    path = Path(scene)
    if path.suffix != ".xml":
        path = folder / f"{scene}.xml"
        if not path.is_file():
            known = sorted(p.stem for p in folder.glob("*.xml"))
            raise ValueError(f"unknown scene {scene!r}: give an MJCF path or one of {known} "
                             f"(in {folder})")
    if not path.is_file():
        raise ValueError(f"scene file {str(path)!r} does not exist")
    return path.resolve()


_MODEL_KEY = re.compile(r"(^|;)(\s*model\s*=\s*)([^;]+)")


def task_spec(scene, *, cameras=(), marker_rgba=(0.1, 0.9, 0.2, 0.9), marker_size=0.002):
    """A spec of ``scene`` with the task's cameras and marker added.

    Parameters
    ----------
    scene : str or path
        See :func:`scene_path`.
    cameras : sequence of (name, pos (3,), xyaxes (6,) or None)
        Cameras to add to the world body (m; ``xyaxes`` as in MJCF, None: looking down).
        Cameras the scene already has are kept as they are.
    marker_rgba : (4,) float
    marker_size : float
        Radius (m) of the target marker (group 2, non-colliding).

    Returns
    -------
    mujoco.MjSpec
    """
    import mujoco
    import numpy as np

    from mjbem.plugin.scene import spec_from_file

    path = scene_path(scene)
    spec = spec_from_file(path)        # MuJoCo's empty-prefix attach warning left out
    for text in spec.texts:
        if not text.name.startswith("mjbem:organ:"):
            continue

        def absolute(m):
            value = m.group(3).strip()
            folder = (path.parent / value).resolve()
            return m.group(1) + m.group(2) + (str(folder) if (folder / "organ.json").is_file() else value)

        text.data = _MODEL_KEY.sub(absolute, text.data)
    existing = {c.name for c in spec.cameras}
    for name, pos, xyaxes in cameras:
        if name in existing:
            continue
        cam = spec.worldbody.add_camera()
        cam.name = name
        cam.pos = list(np.asarray(pos, dtype=float))
        if xyaxes is not None:
            x, y = np.asarray(xyaxes[:3], float), np.asarray(xyaxes[3:], float)
            R = np.column_stack([x / np.linalg.norm(x), y / np.linalg.norm(y), np.cross(x, y) /
                                 np.linalg.norm(np.cross(x, y))])
            q = np.zeros(4)
            mujoco.mju_mat2Quat(q, R.ravel())
            cam.quat = list(q)
    if TARGET_SITE not in {s.name for s in spec.sites}:
        site = spec.worldbody.add_site()
        site.name = TARGET_SITE
        site.pos = [0.0, 0.0, -1.0]
        site.size = [marker_size, 0.0, 0.0]
        site.rgba = list(marker_rgba)
        site.group = 2
    spec.visual.quality.shadowsize = 0
    spec.visual.quality.offsamples = 0
    for material in spec.materials:   # a reflective floor draws the scene twice
        material.reflectance = 0.0
    return spec


def set_camera(model, name: str, pos, target, up=(0.0, 0.0, 1.0)) -> None:
    """Point a world camera of a compiled model from ``pos`` at ``target`` (m, world)."""
    import mujoco
    import numpy as np

    cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, name)
    if cid < 0:
        raise ValueError(f"no camera {name!r}")
    z = np.asarray(pos, float) - np.asarray(target, float)
    z /= np.linalg.norm(z)
    x = np.cross(np.asarray(up, float), z)
    if np.linalg.norm(x) < 1e-9:
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.column_stack([x, y, z]).ravel())
    model.cam_pos[cid] = pos
    model.cam_quat[cid] = q
