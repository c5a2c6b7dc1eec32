"""``mjbem/Retraction-v0``: grasp the liver's edge and lift it until a target on the kidney is seen.

After Zhu & Gu (2012), Fig. 11: the trainee lifts the liver with a clipper to reach an occluded
target on the kidney beneath. Here the grasper approaches the liver's inferior border from the
inferior side (shaft along -y, jaws pointing +y, jaw gap opening upwards), closes on the border
and lifts; the episode succeeds when the straight line from the ``endoscope`` camera to the
kidney target no longer crosses the (deformed) liver, without a tearing force.

Scene ``models/scenes/kidney.xml``: liver (held at its ligaments) and kidney (held at its
hilum and posterior surface, on its support) as deformable organs, the two-jaw grasper (the
scene's probe stays parked). MuJoCo timestep 5 ms (the jaw actuator), four per 20 ms env step.
The task adds the ``endoscope`` camera, posed from the geometry (:meth:`RetractionEnv._choose_targets`).

Action ``Box(-1, 1, (4,))``
    ``[0:3]`` grasper velocity ``a * max_speed`` (m/s, world); ``[3]`` jaw gap target
    ``(a + 1) / 2 * 15 mm`` (m).
Observation (``float32``, see ``env.observation_names``)
    ``grasper_pos`` (3, m: the fixed jaw's hinge), ``grasper_quat`` (4), ``grasper_vel``
    (3, m/s), ``grasper_open_gap`` (1, m), ``grasper_open_gap_vel`` (1, m/s), ``liver_force``
    and ``kidney_force`` (3 each, N: force each organ exerts on the grasper), ``grasp_point``
    (3, m: the rest position of the border point to grasp), ``target`` (3, m: the kidney
    target), ``grasping`` (1: 1 while the jaws hold liver tissue), ``lift`` (1, m: mean
    upward displacement of the liver's surface around the grasp point), ``visible`` (1).
Reward (``info["reward_<name>"]``, weights :class:`RetractionReward`)
    ``approach`` ``+w (1 - min(e, 5 cm) / 5 cm)`` (``e``: jaw centre to the grasp point; ``+w``
    while the jaws hold tissue); ``lift`` ``+w lift / 1 cm`` while holding; ``visible`` ``+w`` while the
    target is visible; ``safety`` ``-w max(0, F - F_safe) / F_safe``; ``action``
    ``-w mean(a^2)``; ``terminal`` ``-w`` when ``F > tear_force`` (tearing, ends the episode),
    ``success`` ``+w`` when the target has been visible for ``visible_steps`` steps in a row
    (ends the episode). ``F`` is the magnitude of the liver's force on the grasper (N).
Episode
    From the seed: the kidney target (one of the kidney's top vertices near the endoscope's
    aim that the liver hides at rest and a 1-3 mm lift of its border uncovers), the grasp point (the liver's border vertex nearest the target in
    plan view), the grasper start (2-3 cm inferior of the border, jaws open, up to 5 mm aside)
    and the materials. 250 steps (5 s).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mjbem.organ.sites import border_point, fine_surface, grasp_site

from .base import (JawInstrument, OrganEnv, OrganEnvOptions, SafetyReward, VelocityInstrument,
                   _positive, reward_weights)
from .geometry import segment_blocked
from .palpation import MAX_REWARDED_DISTANCE, REWARD_LENGTH

try:
    from typing import Unpack
except ImportError:  # pragma: no cover
    from typing_extensions import Unpack

__all__ = ["RetractionEnv", "RetractionReward"]

#: The endoscope looks at the kidney target from the inferior side, from this distance (m): the
#: liver's inferior border hides the target at rest.
ENDOSCOPE_DISTANCE = 0.25
#: Endoscope elevations (deg) tried when posing it (_choose_targets).
ENDOSCOPE_ELEVATIONS_DEG = (50.0, 55.0, 60.0, 65.0, 70.0, 75.0, 80.0)
#: Kidney vertices considered as targets: within this height (m) of the kidney's top.
TARGET_TOP_BAND = 0.008
#: Grasper orientation: body x (jaw opening) up, body z (shaft) towards -y, jaws towards +y.
GRASPER_QUAT = (0.5, 0.5, -0.5, 0.5)
#: Kidney target candidates: vertices within this distance (m) of the endoscope's aim.
TARGET_RADIUS = 0.015
#: Radius (m) around the grasp point over which the lift is averaged.
LIFT_RADIUS = 0.015
#: Targets kept: those the liver's elastic lift at the border uncovers between these lifts (m).
MIN_LIFT, MAX_LIFT = 0.001, 0.003


@dataclasses.dataclass(frozen=True)
class RetractionReward(SafetyReward):
    """Weights of the retraction reward terms (dimensionless per step).

    Attributes
    ----------
    approach : float
        Closeness of the jaws to the grasp point ``1 - min(e, 5 cm) / 5 cm`` (1 while grasping).
    lift : float
        Per cm of lift while grasping.
    visible : float
        Per step with the target visible.
    success : float
        Bonus when the target has stayed visible (the episode ends).
    """

    approach: float = 1.0
    lift: float = 1.0
    visible: float = 2.0
    success: float = 20.0


class RetractionEnv(OrganEnv):
    """Retract the liver's edge to uncover a target on the kidney (module docs).

    Parameters
    ----------
    safe_force : float
        Force (N) of the liver on the grasper above which ``safety`` penalizes. Default 8 N.
    tear_force : float
        Force (N) that tears the tissue and ends the episode. Default 12 N.
    max_speed : float
        Grasper speed (m/s) per unit action. Default 0.02.
    visible_steps : int
        Consecutive steps the target must stay visible for success. Default 5.
    reward : RetractionReward, optional
    **options
        :class:`~mjbem.envs.base.OrganEnv` options.
    """

    scene_name = "kidney"
    organ_names = ("liver", "kidney")
    default_timestep = 0.005
    default_camera = "endoscope"
    marker_rgba = (0.95, 0.85, 0.1, 1.0)

    def __init__(self, *, safe_force: float = 8.0, tear_force: float = 12.0,
                 max_speed: float = 0.02, visible_steps: int = 5,
                 reward: RetractionReward | None = None, **options: Unpack[OrganEnvOptions]):
        super().__init__(safe_force=safe_force, tear_force=tear_force, max_speed=max_speed,
                         visible_steps=visible_steps, reward=reward, **options)

    def _task_cameras(self):
        # posed after compiling, when the target is known (_choose_targets)
        return [("endoscope", (0.0, -0.3, 0.3), None)]

    def _setup_task(self, *, safe_force, tear_force, max_speed, visible_steps, reward):
        import mujoco

        self.safe_force = _positive("safe_force", safe_force)
        self.tear_force = _positive("tear_force", tear_force)
        if self.safe_force > self.tear_force:
            raise ValueError(f"safe_force must be <= tear_force, got {safe_force}, {tear_force}")
        if isinstance(visible_steps, bool) or not isinstance(visible_steps, (int, np.integer)) \
                or visible_steps < 1:
            raise ValueError(f"visible_steps must be a positive integer, got {visible_steps!r}")
        self.visible_steps = int(visible_steps)
        self.weights = reward_weights(reward, RetractionReward)
        liver_v, liver_f = self.organ_surface("liver")
        self._liver_faces = liver_f
        self._liver_rest = liver_v.copy()
        self._liver_free = ~self.plugin.organs["liver"].organ.fixed
        self._liver_fine = fine_surface(self.plugin, "liver")
        self._jaw_geoms = [mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_GEOM, g)
                           for g in ("grasper_jaw_a", "grasper_jaw_b")]
        self._shapes = {}
        self._choose_targets()

    camera_for_visibility = "endoscope"

    def _endoscope_pos(self, target, elevation_deg):
        e = np.radians(elevation_deg)
        return np.asarray(target) + ENDOSCOPE_DISTANCE * np.array([0.0, -np.cos(e), np.sin(e)])

    def _choose_targets(self) -> None:
        """Kidney targets and the endoscope, from the geometry.

        Candidates are the kidney's top vertices; for each endoscope elevation of
        :data:`ENDOSCOPE_ELEVATIONS_DEG` (looking from the inferior side, from
        :data:`ENDOSCOPE_DISTANCE`), a vertex is valid when the liver hides it at rest and after
        a ``MIN_LIFT`` lift of its border, and a ``MAX_LIFT`` lift uncovers it (the lift shape:
        the liver's elastic response to an upward load at the border). The endoscope aims at
        the valid vertex with most valid neighbours within ``TARGET_RADIUS`` (over all
        elevations); the episode targets are those neighbours still valid for that camera."""
        import mujoco

        from .scenes import set_camera

        h = self.plugin.organs["kidney"]
        kid = self._rest_world["kidney"][: h.organ.n_vertices]
        top = np.flatnonzero(~h.organ.fixed & (kid[:, 2] >= kid[:, 2].max() - TARGET_TOP_BAND))
        best = None
        for elevation in ENDOSCOPE_ELEVATIONS_DEG:
            ok = [int(i) for i in top if self._valid_target(kid[i], self._endoscope_pos(kid[i], elevation))]
            if not ok:
                continue
            pts = kid[ok]
            counts = (np.linalg.norm(pts[:, None] - pts[None], axis=2) <= TARGET_RADIUS).sum(axis=1)
            k = int(np.argmax(counts))
            if best is None or counts[k] > best[0]:
                best = (int(counts[k]), elevation, pts[k], ok)
        if best is None:
            raise ValueError("no kidney vertex is hidden by the liver's border from the inferior "
                             f"side and uncovered by a {MIN_LIFT * 1e3:g}-{MAX_LIFT * 1e3:g} mm lift")
        _, elevation, nominal, ok = best
        camera = self._endoscope_pos(nominal, elevation)
        set_camera(self.model, "endoscope", camera, nominal)
        mujoco.mj_kinematics(self.model, self.data)
        self._camera_pos = camera
        self.endoscope_elevation = float(elevation)
        near = [i for i in ok if np.linalg.norm(kid[i] - nominal) <= TARGET_RADIUS
                and self._valid_target(kid[i], camera)]
        self._targets = (np.asarray(near), kid[near])

    def _lift_shape(self, border):
        """Displacement field (m, world, per m of mean lift around ``border``) of the liver's
        coarse vertices under an upward load at its border point (linear: one BEM product)."""
        key = tuple(border)
        if key not in self._shapes:
            h = self.plugin.organs["liver"]
            v = self._liver_rest
            free = np.flatnonzero(self._liver_free)
            near = free[np.argsort(np.linalg.norm(v[free] - border, axis=1))[:6]]
            load = np.tile(h.coupling.rot.T @ np.array([0.0, 0.0, 1.0 / 6]), (6, 1))
            mask = h.organ.mask                 # the paper's mask spreads it (contact=mask)
            idx, f = mask.spread(near, load) if mask is not None else (near, load)
            u = h.organ.compliance.displacement(f, indices=idx) @ h.coupling.rot.T
            region = np.linalg.norm(v - border, axis=1) <= LIFT_RADIUS
            self._shapes[key] = u / float(u[region, 2].mean())
        return self._shapes[key]

    def _valid_target(self, target, camera) -> bool:
        v, f = self._liver_rest, self._liver_faces
        shape = self._lift_shape(self._border_point(target))
        return (segment_blocked(camera, target, v, f)
                and segment_blocked(camera, target, v + shape * MIN_LIFT, f)
                and not segment_blocked(camera, target, v + shape * MAX_LIFT, f))

    def _make_instruments(self):
        liver = self._rest_world["liver"]
        lo = liver.min(axis=0) - [0.02, 0.06, 0.0]
        hi = liver.max(axis=0) + [0.02, 0.0, 0.08]
        return [VelocityInstrument(self.model, "grasper", max_speed=self._init_kwargs["max_speed"],
                                   workspace=(lo, hi), quat=GRASPER_QUAT),
                JawInstrument(self.model, "grasper_open")]

    def _force_sensor_names(self):
        return ["liver_force", "kidney_force"]

    # -- geometry --------------------------------------------------------------------------------

    def _border_point(self, target):
        """The liver's free point of least y (inferior border) at the target's x, on its fine
        surface (:func:`mjbem.organ.sites.border_point`)."""
        return border_point(self._liver_rest, self._liver_free, target[0], self._liver_fine)

    def _grasp_site(self, target):
        """The border point for a target and the grasper's hinge position to grasp it
        (:func:`mjbem.organ.sites.grasp_site`, jaws fully open)."""
        gap = JawInstrument.gap_for(self.instruments[1], 1.0)
        return grasp_site(self._liver_rest, self._liver_free, target[0], gap, self._liver_fine)

    def lift_needed(self, target=None) -> float:
        """Border lift (m) at which the elastic lift shape uncovers ``target`` (default: the
        episode's) for the endoscope; inf if 2 cm do not."""
        target = self._task["target"] if target is None else np.asarray(target, dtype=float)
        shape = self._lift_shape(self._border_point(target))
        for lift in np.arange(5e-4, 0.02, 5e-4):
            if not segment_blocked(self._camera_pos, target, self._liver_rest + shape * lift,
                                   self._liver_faces):
                return float(lift)
        return float("inf")

    def jaw_centre(self) -> np.ndarray:
        """Middle (m, world) between the two jaws' contact geoms."""
        return self.data.geom_xpos[self._jaw_geoms].mean(axis=0)

    def grasping(self) -> bool:
        """Whether the jaws hold liver tissue."""
        return bool(self.plugin.organs["liver"].coupling.grasps)

    def target_visible(self, vertices=None) -> bool:
        """Whether the segment from the endoscope to the target misses the deformed liver
        (``vertices``: its current coarse surface, m, world; default: read it)."""
        v = self.organ_surface("liver")[0] if vertices is None else vertices
        return not segment_blocked(self._camera_pos, self._task["target"], v, self._liver_faces)

    def lift(self, vertices=None) -> float:
        """Mean upward displacement (m) of the liver's coarse vertices near the grasp point."""
        v = self.organ_surface("liver")[0] if vertices is None else vertices
        return float(np.mean(v[self._lift_idx, 2] - self._liver_rest[self._lift_idx, 2]))

    # -- episode ---------------------------------------------------------------------------------

    def _sample_task(self, rng):
        idx, pts = self._targets
        k = int(rng.integers(len(idx)))
        target = pts[k]
        border, grasp = self._grasp_site(target)
        gap = JawInstrument.gap_for(self.instruments[1], 1.0)
        start = grasp + np.r_[rng.uniform(-0.005, 0.005), -rng.uniform(0.02, 0.03),
                              rng.uniform(-0.003, 0.003)]
        return {"target_vertex": int(idx[k]), "target": target, "grasp_point": border,
                "grasp_position": grasp, "start": {"grasper": start, "grasper_open": gap}}

    def _on_reset(self):
        self._visible_run = 0
        self._closing = False
        self._lift_idx = np.flatnonzero(
            np.linalg.norm(self._liver_rest - self._task["grasp_point"], axis=1) <= LIFT_RADIUS)
        self._mark_target(self._task["target"])
        v, _ = self.organ_surface("liver")
        self._visible, self._lift = self.target_visible(v), self.lift(v)

    def _task_observation_sizes(self):
        return [("grasp_point", 3, "m", "pos"), ("target", 3, "m", "pos"),
                ("grasping", 1, "1", "misc"), ("lift", 1, "m", "disp"), ("visible", 1, "1", "misc")]

    def _task_observation(self):
        t = self._task
        return [("grasp_point", t["grasp_point"]), ("target", t["target"]),
                ("grasping", [float(self.grasping())]), ("lift", [self._lift]),
                ("visible", [float(self._visible)])]

    def _reward(self, action):
        t, w = self._task, self.weights
        F = float(np.linalg.norm(self.force("liver_force")))
        holding = self.grasping()
        e = float(np.linalg.norm(self.jaw_centre() - t["grasp_point"]))
        v, _ = self.organ_surface("liver")
        lift = self._lift = self.lift(v)
        self._visible = self.target_visible(v)
        self._visible_run = self._visible_run + 1 if self._visible else 0
        torn = F > self.tear_force
        success = self._visible_run >= self.visible_steps and not torn
        terms = {
            "approach": w.approach * (1.0 if holding else
                                      1.0 - min(e, MAX_REWARDED_DISTANCE) / MAX_REWARDED_DISTANCE),
            "lift": w.lift * max(lift, 0.0) / REWARD_LENGTH if holding else 0.0,
            "visible": w.visible if self._visible else 0.0,
            "safety": -w.safety * max(0.0, F - self.safe_force) / self.safe_force,
            "action": -w.action * float(np.mean(np.square(action))),
            "terminal": -w.terminal if torn else 0.0,
            "success": w.success if success else 0.0,
        }
        info = {"force": F, "grasping": holding, "lift": lift, "visible": self._visible,
                "jaw_distance": e, "is_success": success, "tissue_damage": torn}
        return terms, torn or success, info

    def _reset_info(self):
        t = self._task
        return {"target": t["target"].copy(), "grasp_point": t["grasp_point"].copy(),
                "visible": self._visible}
