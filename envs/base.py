"""The shared base of the mjbem tasks: a surgical scene with organs, driven instruments and sensors.

A task (:mod:`mjbem.envs.palpation`, :mod:`~mjbem.envs.retraction`, :mod:`~mjbem.envs.trace`)
is a small subclass of :class:`OrganEnv` that says which scene it loads, which instruments the
action drives, what it samples at reset and how it rewards a step. The base does the rest, the
same way for every task:

Control
    One env step is :attr:`OrganEnv.control_dt` = 20 ms of simulated time (``frame_skip``
    MuJoCo steps of the scene's timestep, each with the organ update of
    :meth:`mjbem.plugin.scene.ScenePlugin.step`). Actions are ``Box(-1, 1)``; each instrument maps
    its slice to SI units (:class:`VelocityInstrument`: tip velocity, m/s;
    :class:`JawInstrument`: jaw gap, m). The velocity is integrated on every MuJoCo substep
    (the instrument moves smoothly) and the instrument is kept inside the task's workspace box.
    Actions outside ``[-1, 1]`` are clipped; a wrong shape or a non-finite value raises
    ``ValueError``.
Observation
    A flat ``float32`` vector (:attr:`OrganEnv.observation_names` names each entry with its
    unit): per instrument its tip position (m, world), orientation quaternion (w x y z) and
    velocity (m/s), for a grasper the jaw gap (m) and its rate (m/s); the organ force sensors
    (N, world: force the organ exerts on the instruments); the task's own entries; with
    ``surface_features=K`` the displacements (m, world) of K fixed surface particles spread
    over the organ. With ``image_observation=True`` the observation is a ``Dict`` with the
    vector under ``"state"`` and an RGB image (uint8, ``image_size`` square) of the task camera
    under ``"pixels"``. Entries are clipped to the bounds of the space.
Reset
    ``reset(seed=...)`` restores MuJoCo and every organ to rest exactly
    (:meth:`mjbem.plugin.scene.ScenePlugin.reset`), then samples the task from the seed: target,
    instrument start, and (``randomize_material=True``) each organ's material within the
    paper's ranges (:class:`MaterialRanges`; Young's modulus rescales the compliance for free,
    the Poisson ratio is kept). The same seed gives the same episode bit for bit.
Rewards
    Each task returns the sum of a few named terms and puts every term in ``info`` as
    ``reward_<name>``; the weights are one small frozen dataclass per task.
Rendering
    ``render_mode="rgb_array"``: an offscreen :class:`mujoco.Renderer` (``width`` x
    ``height``, camera ``camera``, shadows off), the deformed organ meshes uploaded before each
    frame. ``render_mode="human"``: a ``width`` x ``height`` window (:mod:`mjbem.envs.viewer`:
    drawn at up to 60 Hz on a thread that owns GLFW, from a copy of the state made at each
    step; X and GLFW errors are recorded, not fatal); it needs a display and raises
    ``RuntimeError`` at construction where there is none. ``close()`` closes it.
Pickling
    An environment pickles as its constructor arguments and its random generator: the copy is
    a fresh environment (rebuilt, not mid-episode) whose next ``reset()`` continues the same
    random sequence. This is what ``gymnasium.vector.AsyncVectorEnv`` and
    ``copy.deepcopy`` need.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time
from typing import Any, TypedDict

import numpy as np

from mjbem._optional import require

gym = require("gymnasium", "gym")
spaces = gym.spaces

__all__ = [
    "SafetyReward",
    "reward_weights",
    "OrganEnv",
    "OrganEnvOptions",
    "MaterialRanges",
    "VelocityInstrument",
    "JawInstrument",
    "CONTROL_DT",
    "display_available",
]

#: Simulated time of one environment step (s).
CONTROL_DT = 0.02
#: Finite bounds of the observation entries, by kind (SI units).
OBS_BOUNDS = {"pos": 1.0, "quat": 1.0, "vel": 1.0, "gap": 0.05, "force": 200.0, "disp": 0.2,
              "time": 1e3, "misc": 1e3}
#: Largest render / image size accepted (pixels).
MAX_IMAGE_SIZE = 4096


def display_available() -> bool:
    """Whether a window can be opened (MuJoCo's viewer): a display on Linux, always elsewhere."""
    if sys.platform.startswith("linux"):
        return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    return True


# ---------------------------------------------------------------------------------------------
# task variation
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class MaterialRanges:
    """Ranges a task samples each organ's material from at reset (Zhu & Gu 2012, Table 1).

    Attributes
    ----------
    young_modulus : (float, float)
        Pa; paper 100-110 kPa. Free to vary: the compliance is rescaled by ``1 / E``.
    stiffness : (float, float)
        Spring stiffness per unit particle mass (1/s^2); the paper's 0.2-0.6 read in units of
        :data:`mjbem.organ.material.PAPER_TIME_UNIT` (0.1 s): 20-60 1/s^2.
    damping : (float, float)
        Spring damping per unit particle mass (1/s); paper 0.3-0.8: 3-8 1/s.

    The Poisson ratio (paper 0.46-0.5) is not varied: another ratio needs another compliance
    operator (a precompute, and another copy of it per process).
    """

    young_modulus: tuple = (100.0e3, 110.0e3)
    stiffness: tuple = (20.0, 60.0)
    damping: tuple = (3.0, 8.0)

    def __post_init__(self):
        for name in ("young_modulus", "stiffness", "damping"):
            lo, hi = _pair(f"MaterialRanges.{name}", getattr(self, name))
            if not (lo > 0 or (name == "damping" and lo >= 0)):
                raise ValueError(f"MaterialRanges.{name} must be positive, got {(lo, hi)}")
            object.__setattr__(self, name, (lo, hi))

    def sample(self, rng: np.random.Generator, base):
        """``base`` (a :class:`mjbem.Material`) with E, k and d drawn uniformly from the ranges."""
        return base.replace(young_modulus=float(rng.uniform(*self.young_modulus)),
                            stiffness=float(rng.uniform(*self.stiffness)),
                            damping=float(rng.uniform(*self.damping)))


def _pair(name, value):
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a (low, high) pair of numbers, got {value!r}") from None
    if not (np.isfinite(lo) and np.isfinite(hi) and lo <= hi):
        raise ValueError(f"{name} must be finite with low <= high, got {(lo, hi)}")
    return lo, hi


# ---------------------------------------------------------------------------------------------
# instruments
# ---------------------------------------------------------------------------------------------


class VelocityInstrument:
    """An instrument whose tip follows a bounded velocity command (a mocap body).

    Parameters
    ----------
    model : mujoco.MjModel
    body : str
        The instrument's mocap body (its frame origin is the tip: the probe's ball centre, the
        grasper's fixed-jaw hinge).
    max_speed : float
        Tip speed (m/s) per unit action along each axis: action ``a`` in ``[-1, 1]^3`` commands
        ``a * max_speed`` in the world frame.
    workspace : ((3,), (3,)) float
        The box (m, world) the tip is kept in.
    quat : (4,) float
        The instrument's fixed orientation (w x y z).

    Attributes
    ----------
    action_size : int
        3.
    """

    action_size = 3

    def __init__(self, model, body: str, *, max_speed: float, workspace, quat=(1, 0, 0, 0)):
        import mujoco

        self.name = body
        bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, body)
        if bid < 0 or model.body_mocapid[bid] < 0:
            raise ValueError(f"the scene has no mocap body {body!r} for the instrument")
        self.mocap = int(model.body_mocapid[bid])
        self.max_speed = _positive("max_speed", max_speed)
        lo, hi = (np.asarray(w, dtype=float).reshape(3) for w in workspace)
        if not np.all(lo < hi):
            raise ValueError(f"workspace of {body!r} must have low < high, got {lo}, {hi}")
        self.lo, self.hi = lo, hi
        q = np.asarray(quat, dtype=float).reshape(4)
        self.quat = q / np.linalg.norm(q)
        self.command = np.zeros(3)
        self.velocity = np.zeros(3)
        self._start = np.zeros(3)

    def reset(self, data, pos) -> None:
        """Put the tip at ``pos`` (m, clipped to the workspace), at rest."""
        p = np.clip(np.asarray(pos, dtype=float), self.lo, self.hi)
        data.mocap_pos[self.mocap] = p
        data.mocap_quat[self.mocap] = self.quat
        self.command[:] = 0.0
        self.velocity[:] = 0.0
        self._start = p.copy()

    def set_action(self, a) -> None:
        """Command ``a * max_speed`` (m/s) from ``a`` in ``[-1, 1]^3``."""
        self.command = np.asarray(a, dtype=float) * self.max_speed

    def begin(self, data) -> None:
        self._start = data.mocap_pos[self.mocap].copy()

    def substep(self, data, dt: float) -> None:
        p = data.mocap_pos[self.mocap]
        p[:] = np.clip(p + self.command * dt, self.lo, self.hi)

    def end(self, data, elapsed: float) -> None:
        """The velocity actually applied over the step (m/s; zero along a workspace wall)."""
        self.velocity = (data.mocap_pos[self.mocap] - self._start) / elapsed

    def position(self, data) -> np.ndarray:
        return data.mocap_pos[self.mocap].copy()

    def observation(self, data):
        return [(f"{self.name}_pos", data.mocap_pos[self.mocap], "m", "pos"),
                (f"{self.name}_quat", data.mocap_quat[self.mocap], "1", "quat"),
                (f"{self.name}_vel", self.velocity, "m/s", "vel")]

    def observation_sizes(self):
        return [(f"{self.name}_pos", 3, "m", "pos"), (f"{self.name}_quat", 4, "1", "quat"),
                (f"{self.name}_vel", 3, "m/s", "vel")]


class JawInstrument:
    """A grasper's jaw drive: action ``a`` in ``[-1, 1]`` sets the jaw gap target
    ``(a + 1) / 2 * max_gap`` (m) of its position actuator.

    Parameters
    ----------
    model : mujoco.MjModel
    actuator : str
        The position actuator of the moving jaw (its ``ctrlrange`` is the gap range, m).
    """

    action_size = 1

    def __init__(self, model, actuator: str):
        import mujoco

        aid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, actuator)
        if aid < 0:
            raise ValueError(f"the scene has no actuator {actuator!r} for the grasper jaws")
        self.name = actuator
        self.actuator = aid
        self.lo, self.hi = (float(v) for v in model.actuator_ctrlrange[aid])
        joint = int(model.actuator_trnid[aid, 0])
        self.qpos = int(model.jnt_qposadr[joint])
        self.dof = int(model.jnt_dofadr[joint])

    @property
    def max_gap(self) -> float:
        return self.hi

    def gap_for(self, a: float) -> float:
        return self.lo + 0.5 * (float(a) + 1.0) * (self.hi - self.lo)

    def reset(self, data, gap: float) -> None:
        """Jaws at ``gap`` (m), at rest, holding it."""
        g = float(np.clip(gap, self.lo, self.hi))
        data.qpos[self.qpos] = g
        data.qvel[self.dof] = 0.0
        data.ctrl[self.actuator] = g

    def set_action(self, a) -> None:
        self._target = self.gap_for(np.asarray(a).reshape(-1)[0])

    def begin(self, data) -> None:
        data.ctrl[self.actuator] = self._target

    def substep(self, data, dt: float) -> None:
        pass

    def end(self, data, elapsed: float) -> None:
        pass

    def gap(self, data) -> float:
        return float(data.qpos[self.qpos])

    def observation(self, data):
        return [(f"{self.name}_gap", data.qpos[self.qpos : self.qpos + 1], "m", "gap"),
                (f"{self.name}_gap_vel", data.qvel[self.dof : self.dof + 1], "m/s", "vel")]

    def observation_sizes(self):
        return [(f"{self.name}_gap", 1, "m", "gap"), (f"{self.name}_gap_vel", 1, "m/s", "vel")]


@dataclasses.dataclass(frozen=True)
class SafetyReward:
    """Reward weights every task shares (dimensionless per step); each task's weights extend it.

    Attributes
    ----------
    safety : float
        Per unit relative force above the safe limit, ``(F - F_safe) / F_safe``.
    action : float
        Per unit mean squared action (smoothness).
    terminal : float
        Penalty when the force limit is exceeded (the episode ends).
    """

    safety: float = 2.0
    action: float = 0.05
    terminal: float = 20.0


def reward_weights(reward, kind):
    """The reward weights an environment was given: ``kind()`` for None, else ``reward``
    checked to be a ``kind`` (``ValueError`` otherwise)."""
    if reward is None:
        return kind()
    if not isinstance(reward, kind):
        raise ValueError(f"reward must be a {kind.__name__}, got {reward!r}")
    return reward


def _positive(name, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not (np.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be finite and > 0, got {value!r}")
    return v


def _size(name, value, lo=1, hi=MAX_IMAGE_SIZE) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    if not lo <= int(value) <= hi:
        raise ValueError(f"{name} must lie in [{lo}, {hi}], got {value}")
    return int(value)


# ---------------------------------------------------------------------------------------------
# the base environment
# ---------------------------------------------------------------------------------------------


class OrganEnvOptions(TypedDict, total=False):
    """Keyword arguments every task accepts (see :class:`OrganEnv`)."""

    render_mode: str | None
    width: int
    height: int
    camera: str | None
    image_observation: bool
    image_size: int
    surface_features: int
    randomize_material: bool
    material_ranges: MaterialRanges | None
    timestep: float | None
    scene: str | None


class OrganEnv(gym.Env):
    """Base of the mjbem tasks (module documentation: control, observation, reset, rendering).

    Parameters
    ----------
    render_mode : {None, "rgb_array", "human"}
    width, height : int
        Size (pixels) of ``render()`` frames. Default 480 x 480.
    camera : str, optional
        Camera of ``render()`` and of image observations; default the task's
        (:attr:`default_camera`).
    image_observation : bool
        Add the camera image to the observation (``Dict`` space, key ``"pixels"``).
    image_size : int
        Side (pixels) of the observed image. Default 84.
    surface_features : int
        Number of organ surface particles whose displacement (m, world) is observed (0: none).
    randomize_material : bool
        Sample each organ's material at reset (:class:`MaterialRanges`); otherwise keep the
        scene's materials.
    material_ranges : MaterialRanges, optional
        Default :class:`MaterialRanges()` (the paper's ranges).
    timestep : float, optional
        MuJoCo timestep (s); must divide :data:`CONTROL_DT`. Default the task's.
    scene : str, optional
        Another scene: a name in ``models/scenes`` or an MJCF path, declaring the organs and
        instrument bodies the task drives (default: the task's scene).
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": round(1.0 / CONTROL_DT)}

    #: Subclasses: the scene (``models/scenes/<name>.xml``), the organs, the default timestep and
    #: camera, the colour of the target marker.
    scene_name: str = ""
    marker_rgba: tuple = (0.1, 0.9, 0.2, 0.9)
    organ_names: tuple = ("liver",)
    default_timestep: float = 0.01
    default_camera: str = "overview"
    control_dt: float = CONTROL_DT

    def __init__(self, *, render_mode: str | None = None, width: int = 480, height: int = 480,
                 camera: str | None = None, image_observation: bool = False, image_size: int = 84,
                 surface_features: int = 0, randomize_material: bool = True,
                 material_ranges: MaterialRanges | None = None, timestep: float | None = None,
                 scene: str | None = None, **task_kwargs: Any):
        import mujoco

        from mjbem.plugin.scene import load_scene

        from .scenes import task_spec

        self._init_kwargs = dict(render_mode=render_mode, width=width, height=height, camera=camera,
                                 image_observation=image_observation, image_size=image_size,
                                 surface_features=surface_features,
                                 randomize_material=randomize_material,
                                 material_ranges=material_ranges, timestep=timestep, scene=scene,
                                 **task_kwargs)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or one of {self.metadata['render_modes']}, "
                             f"got {render_mode!r}")
        if render_mode == "human" and not display_available():
            raise RuntimeError(
                "render_mode='human' opens MuJoCo's viewer and needs a display (DISPLAY / "
                "WAYLAND_DISPLAY is not set on this machine); use render_mode='rgb_array' to "
                "render offscreen (MUJOCO_GL=egl or osmesa)")
        if (render_mode == "human" and image_observation
                and os.environ.get("MUJOCO_GL", "glfw").lower() == "glfw"):
            raise ValueError(
                "render_mode='human' with image_observation=True needs an offscreen GL backend "
                "for the images (MUJOCO_GL=egl or osmesa): with MUJOCO_GL=glfw the images would "
                "use GLFW on this thread while the viewer's thread owns it")
        self.render_mode = render_mode
        self.width, self.height = _size("width", width), _size("height", height)
        self.image_observation = bool(image_observation)
        self.image_size = _size("image_size", image_size)
        if material_ranges is not None and not isinstance(material_ranges, MaterialRanges):
            raise ValueError(f"material_ranges must be a MaterialRanges, got {material_ranges!r}")
        self.material_ranges = material_ranges or MaterialRanges()
        self.randomize_material = bool(randomize_material)
        self.timestep = _positive("timestep", self.default_timestep if timestep is None else timestep)
        self.frame_skip = int(round(self.control_dt / self.timestep))
        if self.frame_skip < 1 or abs(self.frame_skip * self.timestep - self.control_dt) > 1e-12:
            raise ValueError(f"timestep must divide the control step {self.control_dt} s, got "
                             f"{self.timestep} s")

        # the scene ---------------------------------------------------------------------------
        spec = task_spec(scene if scene is not None else self.scene_name,
                         cameras=self._task_cameras(), marker_rgba=self.marker_rgba)
        self.model, self.data, self.plugin = load_scene(spec)
        self.model.opt.timestep = self.timestep
        self.model.vis.quality.shadowsize = 0
        missing = [o for o in self.organ_names if o not in self.plugin.organs]
        if missing:
            raise ValueError(f"the scene declares organs {sorted(self.plugin.organs)}, the task "
                             f"needs {list(self.organ_names)}")
        cameras = [self.model.camera(i).name for i in range(self.model.ncam)]
        self.camera = self.default_camera if camera is None else str(camera)
        if self.camera not in cameras:
            raise ValueError(f"camera {self.camera!r} is not in the scene; cameras: {cameras}")
        self._base_materials = {o: self.plugin.organs[o].organ.material for o in self.organ_names}
        self._rest_world = {o: self.plugin.surface(o).copy() for o in self.organ_names}

        # the task ----------------------------------------------------------------------------
        self.instruments = self._make_instruments()
        self._setup_task(**task_kwargs)
        self.force_sensors = self._force_sensor_names()
        for s in self.force_sensors:
            if mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SENSOR, s) < 0:
                raise ValueError(f"the scene has no sensor {s!r}")
        self._surface_idx = self._surface_samples(_size("surface_features", surface_features, 0, 10_000))

        # spaces ------------------------------------------------------------------------------
        n_act = sum(ins.action_size for ins in self.instruments)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(n_act,), dtype=np.float32)
        self._layout = self._observation_layout()
        high = np.concatenate([np.full(n, OBS_BOUNDS[kind]) for _, n, _, kind in self._layout])
        self._obs_high = high.astype(np.float32)
        state = spaces.Box(-self._obs_high, self._obs_high, dtype=np.float32)
        if self.image_observation:
            pixels = spaces.Box(0, 255, (self.image_size, self.image_size, 3), dtype=np.uint8)
            self.observation_space = spaces.Dict({"state": state, "pixels": pixels})
        else:
            self.observation_space = state

        self._renderers: dict = {}
        self._viewer = None
        #: Seconds spent in the last step: ``physics_s`` (the MuJoCo steps with the organ
        #: updates; of which ``mujoco_s`` and ``organs_s``), ``env_s`` (action, reward and
        #: observation), ``render_s`` (the last ``render()``). Not in ``info``: it would make
        #: same-seed episodes differ.
        self.timings = {"physics_s": 0.0, "mujoco_s": 0.0, "organs_s": 0.0, "env_s": 0.0,
                        "render_s": 0.0}
        self._task: dict = {}
        self._steps = 0
        self._needs_reset = True

    # -- subclass hooks --------------------------------------------------------------------------

    def _task_cameras(self) -> list:
        """Cameras the task adds to the scene: ``(name, pos, xyaxes or None)``."""
        return []

    def _make_instruments(self) -> list:
        raise NotImplementedError

    def _setup_task(self, **task_kwargs) -> None:
        if task_kwargs:
            raise TypeError(f"{type(self).__name__} got unexpected keyword arguments {sorted(task_kwargs)}")

    def _force_sensor_names(self) -> list:
        return [f"{o}_force" for o in self.organ_names]

    def _sample_task(self, rng: np.random.Generator) -> dict:
        """The episode's variation; must set ``"start"``: per instrument its start (tip
        position, m, or jaw gap, m)."""
        raise NotImplementedError

    def _task_observation_sizes(self) -> list:
        return []

    def _task_observation(self) -> list:
        return []

    def _reward(self, action) -> tuple:
        """``(terms: dict of name -> float, terminated: bool, info: dict)`` after a step."""
        raise NotImplementedError

    def _on_reset(self) -> None:
        pass

    # -- observation -----------------------------------------------------------------------------

    def _observation_layout(self):
        layout = []
        for ins in self.instruments:
            layout += ins.observation_sizes()
        layout += [(s, 3, "N", "force") for s in self.force_sensors]
        layout += self._task_observation_sizes()
        if len(self._surface_idx):
            layout.append(("surface_displacement", 3 * len(self._surface_idx), "m", "disp"))
        return layout

    @property
    def observation_names(self) -> list:
        """``(name, size, unit)`` of each block of the state vector, in order."""
        return [(name, n, unit) for name, n, unit, _ in self._layout]

    def _state(self) -> np.ndarray:
        parts = []
        for ins in self.instruments:
            parts += [p[1] for p in ins.observation(self.data)]
        parts += [self.data.sensor(s).data for s in self.force_sensors]
        parts += [p[1] for p in self._task_observation()]
        if len(self._surface_idx):
            parts.append(self.surface_displacements().ravel())
        vec = np.concatenate([np.asarray(p, dtype=float).ravel() for p in parts]).astype(np.float32)
        return np.clip(vec, -self._obs_high, self._obs_high)

    def _observation(self):
        state = self._state()
        if not self.image_observation:
            return state
        return {"state": state, "pixels": self._render_camera(self.image_size, self.image_size)}

    def _surface_samples(self, k: int) -> np.ndarray:
        """K free particles of the first organ spread over it (farthest-point sampling from a
        fixed start, the same for every seed)."""
        if k == 0:
            return np.zeros(0, np.int64)
        h = self.plugin.organs[self.organ_names[0]]
        x = np.asarray(h.organ.rest_positions)
        n = h.organ.n_vertices
        free = np.flatnonzero(~h.organ.fixed)
        free = free[free < min(n, len(x))]
        if k > len(free):
            raise ValueError(f"surface_features={k} exceeds the {len(free)} free surface vertices")
        chosen = [int(free[0])]
        d = np.linalg.norm(x[free] - x[chosen[0]], axis=1)
        for _ in range(k - 1):
            j = int(np.argmax(d))
            chosen.append(int(free[j]))
            d = np.minimum(d, np.linalg.norm(x[free] - x[free[j]], axis=1))
        return np.asarray(chosen, np.int64)

    def surface_displacements(self) -> np.ndarray:
        """``(K, 3)`` displacements (m, world) of the observed surface particles."""
        h = self.plugin.organs[self.organ_names[0]]
        i = self._surface_idx
        d = h.organ.particle_positions[i] - h.organ.rest_positions[i]
        return d @ h.coupling.rot.T

    def _mark_target(self, pos) -> None:
        """Move the scene's ``target`` marker site (if it has one) to ``pos`` (m, world)."""
        import mujoco

        sid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, "target")
        if sid >= 0:
            self.model.site_pos[sid] = pos

    def organ_surface(self, organ: str | None = None):
        """Current coarse surface of an organ: ``(vertices (n, 3) m world, faces (f, 3))``."""
        h = self.plugin.organs[organ or self.organ_names[0]]
        n = h.organ.n_vertices
        return self.plugin.surface(h.name)[:n], np.asarray(h.organ.surfaces.coarse.faces)

    def force(self, sensor: str | None = None) -> np.ndarray:
        """A force sensor's reading (N, world): the force the organ exerts on the instruments."""
        return self.data.sensor(sensor or self.force_sensors[0]).data.copy()

    # -- gymnasium API ---------------------------------------------------------------------------

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Restore the scene to rest and start an episode (the task sampled from ``seed``).

        ``options`` is not used (accepted for the Gymnasium API; must be None or empty).
        """
        import mujoco

        super().reset(seed=seed)
        if options:
            raise ValueError(f"{type(self).__name__}.reset takes no options, got {sorted(options)}")
        rng = self.np_random
        materials = {}
        for o in self.organ_names:
            base = self._base_materials[o]
            materials[o] = self.material_ranges.sample(rng, base) if self.randomize_material else base
        task = self._sample_task(rng)
        task["materials"] = materials
        self._task = task
        self.plugin.reset()
        for o, m in materials.items():
            self.plugin.organs[o].organ.material = m
        for ins in self.instruments:
            ins.reset(self.data, task["start"][ins.name])
        mujoco.mj_forward(self.model, self.data)
        for s in self.force_sensors:
            self.data.sensor(s).data[:] = 0.0
        self._steps = 0
        self._needs_reset = False
        self._on_reset()
        obs = self._observation()
        if self.render_mode == "human":
            self.render()
        return obs, self._reset_info()

    def _reset_info(self) -> dict:
        return {}

    def _check_action(self, action) -> np.ndarray:
        a = np.asarray(action, dtype=float)
        if a.shape != self.action_space.shape:
            raise ValueError(f"action must have shape {self.action_space.shape}, got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action must be finite, got {a}")
        return np.clip(a, -1.0, 1.0)

    def step(self, action):
        """Apply ``action`` for :attr:`control_dt` seconds; see the task for the reward."""
        if self._needs_reset:
            raise RuntimeError("call reset() before step()")
        t0 = time.perf_counter()
        a = self._check_action(action)
        k = 0
        for ins in self.instruments:
            ins.set_action(a[k : k + ins.action_size])
            k += ins.action_size
        d = self.data
        for ins in self.instruments:
            ins.begin(d)
        t1 = time.perf_counter()
        mujoco_s = organs_s = 0.0
        for _ in range(self.frame_skip):
            for ins in self.instruments:
                ins.substep(d, self.timestep)
            self.plugin.step()
            mujoco_s += self.plugin.timings["mujoco"]
            organs_s += self.plugin.timings["organs"]
        t2 = time.perf_counter()
        for ins in self.instruments:
            ins.end(d, self.control_dt)
        self._steps += 1
        terms, terminated, info = self._reward(a)
        reward = float(sum(terms.values()))
        for name, value in terms.items():
            info[f"reward_{name}"] = float(value)
        obs = self._observation()
        if terminated:
            self._needs_reset = True
        t3 = time.perf_counter()
        self.timings = {"physics_s": t2 - t1, "mujoco_s": mujoco_s, "organs_s": organs_s,
                        "env_s": (t1 - t0) + (t3 - t2), "render_s": 0.0}
        if self.render_mode == "human":
            self.render()
        return obs, reward, bool(terminated), False, info

    # -- rendering -------------------------------------------------------------------------------

    def _renderer(self, width, height):
        import mujoco

        key = (width, height)
        r = self._renderers.get(key)
        if r is None:
            g = self.model.vis.global_
            g.offwidth, g.offheight = max(int(g.offwidth), width), max(int(g.offheight), height)
            r = mujoco.Renderer(self.model, height, width)
            self._renderers[key] = r
        return r

    def _upload_meshes(self) -> None:
        """Bring every renderer's copy of the organ meshes up to date (the plugin rewrites a
        moved mesh once and uploads it to each GL context that has not had it yet)."""
        for r in self._renderers.values():
            self.plugin.update_render_mesh(r)

    def _render_camera(self, width, height) -> np.ndarray:
        r = self._renderer(width, height)
        self._upload_meshes()
        r.update_scene(self.data, camera=self.camera)
        return r.render().copy()

    def render(self):
        """An RGB frame ``(height, width, 3)`` uint8 (``rgb_array``), or a viewer sync
        (``human``); None without a render mode."""
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array'")
            return None
        t0 = time.perf_counter()
        if self.render_mode == "rgb_array":
            frame = self._render_camera(self.width, self.height)
            self.timings["render_s"] = time.perf_counter() - t0
            return frame
        return self._render_human()

    def _render_human(self):
        """Open the viewer (:class:`mjbem.envs.viewer.Viewer`: its own thread owns GLFW) on the
        first call, then hand it a copy of the state and the deformed meshes. Once the user
        closed the window it stays closed (``render()`` returns None); an error that ended the
        viewer raises ``RuntimeError`` here."""
        from .viewer import OrganSync, Viewer

        if self._viewer is None:
            self._viewer = Viewer(self.model, title=f"mjbem {type(self).__name__}",
                                  width=self.width, height=self.height, camera=self.camera)
            self._viewer_sync = OrganSync(self.plugin, self._viewer)
        v = self._viewer
        if not v.is_running():
            if v.failure is not None:
                raise RuntimeError(f"the viewer stopped: {v.failure!r}") from v.failure
            return None
        # a copy of the state and a snapshot of the organs (cheap); the viewer's thread
        # computes and uploads the deformed meshes
        self._viewer_sync(self.data)
        return None

    @property
    def viewer(self):
        """The ``render_mode="human"`` viewer (:class:`mjbem.envs.viewer.Viewer`), once open."""
        return self._viewer

    def close(self):
        """Free the renderers and close the viewer (idempotent; returns within the viewer's
        close timeout)."""
        for r in self._renderers.values():
            r.close()
        self._renderers = {}
        v, self._viewer = self._viewer, None
        if v is not None:
            v.close()

    # -- pickling --------------------------------------------------------------------------------

    def __getstate__(self):
        rng = getattr(self, "_np_random", None)
        return {"kwargs": self._init_kwargs,
                "rng": None if rng is None else rng.bit_generator.state,
                "seed": getattr(self, "_np_random_seed", None)}

    def __setstate__(self, state):
        self.__init__(**state["kwargs"])
        if state["rng"] is not None:
            rng = np.random.Generator(np.random.PCG64())
            rng.bit_generator.state = state["rng"]
            self._np_random = rng
            self._np_random_seed = state["seed"]
