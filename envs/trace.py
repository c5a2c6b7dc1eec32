"""``mjbem/TraceForce-v0``: trace a path over the liver with the probe at a constant contact force.

The task of surface scanning (ultrasound or force-map palpation, marking a resection line): the
probe must follow a path drawn on the liver's upper surface from start to end while pressing
with a constant force.

Scene ``models/scenes/liver.xml`` (as :mod:`mjbem.envs.palpation`), timestep 10 ms, 20 ms per
env step.

Action ``Box(-1, 1, (3,))``
    Probe tip velocity ``a * max_speed`` (m/s, world; default 2 cm/s per axis).
Observation (``float32``, see ``env.observation_names``)
    ``probe_pos`` (3, m), ``probe_quat`` (4), ``probe_vel`` (3, m/s), ``liver_force`` (3, N),
    ``path_ahead`` (3, m: the path point ``look_ahead`` past the point closest to the tip,
    where the tip centre would touch it), ``path_tangent`` (3: unit direction of the path
    there), ``target_force`` (1, N), ``progress`` (1: arc length reached / path length, 0-1).
Reward (``info["reward_<name>"]``, weights :class:`TraceForceReward`)
    ``tracking`` ``+w (1 - min(e, 5 cm) / 5 cm)`` (``e``: the tip centre's distance from the
    path's contact line); ``force`` ``+w max(0, 1 - |F - F*| / F*)`` once the probe has
    reached the path's start; ``progress`` ``+w`` per cm of new progress made in contact within
    ``force_tolerance``; ``safety`` ``-w max(0, F - F_safe) / F_safe``; ``action``
    ``-w mean(a^2)``; ``terminal`` ``-w`` when ``F > max_force`` (ends the episode).
Episode
    From the seed: a straight path (in plan view) of ``path_length`` over the liver's upper
    surface, away from the ligaments, dropped onto the rest surface; the target force; the
    probe start above the path's start; the material. Ends with success when the progress
    reaches 1 (``info["is_success"]``), or on excessive force. 400 steps (8 s).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from mjbem.constants import TINY

from .base import (OrganEnv, OrganEnvOptions, SafetyReward, VelocityInstrument, _pair, _positive,
                   reward_weights)
from .geometry import drop_onto_surface, polyline_closest
from .palpation import (MAX_REWARDED_DISTANCE, PROBE_RADIUS, REWARD_LENGTH, contact_targets,
                        workspace_around)

try:
    from typing import Unpack
except ImportError:  # pragma: no cover
    from typing_extensions import Unpack

__all__ = ["TraceForceEnv", "TraceForceReward"]

#: Spacing (m) of the path's polyline vertices.
PATH_SPACING = 0.002
#: Attempts at drawing a path that stays on the free upper surface.
PATH_ATTEMPTS = 200


@dataclasses.dataclass(frozen=True)
class TraceForceReward(SafetyReward):
    """Weights of the trace reward terms (dimensionless per step).

    Attributes
    ----------
    tracking : float
        Closeness to the path, ``1 - min(e, 5 cm) / 5 cm``.
    force : float
        Force accuracy ``max(0, 1 - |F - F*| / F*)`` (after reaching the path).
    progress : float
        Per cm of new progress made at the right force.
    """

    tracking: float = 1.0
    force: float = 1.0
    progress: float = 5.0


class TraceForceEnv(OrganEnv):
    """Trace a path over the liver at a constant force (module docs).

    Parameters
    ----------
    path_length : float
        Plan-view length (m) of the path. Default 4 cm.
    target_force : (float, float)
        Range (N) of the target force. Default 0.5-1.5 N.
    safe_force, max_force : float
        N; defaults 2.5 and 4.
    max_speed : float
        m/s per unit action; default 0.02.
    force_tolerance : float
        Relative force error within which progress counts. Default 0.2.
    look_ahead : float
        Distance (m) along the path of the observed ``path_ahead`` point. Default 5 mm.
    reward : TraceForceReward, optional
    **options
        :class:`~mjbem.envs.base.OrganEnv` options.
    """

    scene_name = "liver"
    organ_names = ("liver",)
    default_timestep = 0.01
    default_camera = "overview"

    def __init__(self, *, path_length: float = 0.04, target_force=(0.5, 1.5),
                 safe_force: float = 2.5, max_force: float = 4.0, max_speed: float = 0.02,
                 force_tolerance: float = 0.2, look_ahead: float = 0.005,
                 reward: TraceForceReward | None = None, **options: Unpack[OrganEnvOptions]):
        super().__init__(path_length=path_length, target_force=target_force, safe_force=safe_force,
                         max_force=max_force, max_speed=max_speed, force_tolerance=force_tolerance,
                         look_ahead=look_ahead, reward=reward, **options)

    def _setup_task(self, *, path_length, target_force, safe_force, max_force, max_speed,
                    force_tolerance, look_ahead, reward):
        self.path_length = _positive("path_length", path_length)
        if self.path_length > 0.15:
            raise ValueError(f"path_length must be at most 0.15 m (the liver's top), got {path_length}")
        self.target_force_range = _pair("target_force", target_force)
        if self.target_force_range[0] <= 0:
            raise ValueError(f"target_force must be > 0 N, got {target_force}")
        self.safe_force = _positive("safe_force", safe_force)
        self.max_force = _positive("max_force", max_force)
        if not self.target_force_range[1] < self.safe_force <= self.max_force:
            raise ValueError("need max(target_force) < safe_force <= max_force")
        self.force_tolerance = _positive("force_tolerance", force_tolerance)
        self.look_ahead = _positive("look_ahead", look_ahead)
        self.weights = reward_weights(reward, TraceForceReward)
        idx, pts, nrm = contact_targets(self, 0.7, 0.015)
        self._allowed = set(idx.tolist())
        self._starts = (idx, pts)
        h = self.plugin.organs["liver"]
        self._rest_vertices = h.coupling.to_world(np.asarray(h.organ.surfaces.coarse.vertices, float))
        self._faces = np.asarray(h.organ.surfaces.coarse.faces)
        self._normals = np.asarray(h.organ.surfaces.coarse.vertex_normals, float) @ h.coupling.rot.T

    def _make_instruments(self):
        return [VelocityInstrument(self.model, "probe", max_speed=self._init_kwargs["max_speed"],
                                   workspace=workspace_around(self._rest_world["liver"]))]

    # -- the path --------------------------------------------------------------------------------

    def _draw_path(self, rng):
        idx, pts = self._starts
        v, f, nrm = self._rest_vertices, self._faces, self._normals
        n = max(2, int(round(self.path_length / PATH_SPACING)) + 1)
        for _ in range(PATH_ATTEMPTS):
            start = pts[int(rng.integers(len(idx)))]
            ang = rng.uniform(0, 2 * np.pi)
            xy = start[:2] + np.outer(np.linspace(0, self.path_length, n), [np.cos(ang), np.sin(ang)])
            p = drop_onto_surface(xy, v, f, top=float(v[:, 2].max()) + 0.05)
            if not np.all(np.isfinite(p)):
                continue
            near = np.argmin(np.linalg.norm(p[:, None] - v[None], axis=2), axis=1)
            if not all(int(k) in self._allowed for k in near):
                continue
            normals = nrm[near] / np.linalg.norm(nrm[near], axis=1, keepdims=True)
            return p, normals
        raise RuntimeError(f"no path of {self.path_length} m fits the liver's free upper surface")

    def _sample_task(self, rng):
        surface, normals = self._draw_path(rng)
        contact = surface + PROBE_RADIUS * normals
        force = float(rng.uniform(*self.target_force_range))
        seg = np.linalg.norm(np.diff(contact, axis=0), axis=1)
        start = contact[0] + np.r_[rng.uniform(-0.01, 0.01, 2), rng.uniform(0.015, 0.03)]
        return {"path": surface, "normals": normals, "contact": contact, "length": float(seg.sum()),
                "target_force": force, "start": {"probe": start}}

    def path_guidance(self, tip):
        """``(ahead (3,) m, tangent (3,), normal (3,))`` for a tip position: the contact-line
        point ``look_ahead`` beyond the closest one, the path direction and surface normal there."""
        t = self._task
        _, arc, _, tangent = polyline_closest(t["contact"], tip)
        s = min(arc + self.look_ahead, t["length"])
        cum = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(t["contact"], axis=0), axis=1))]
        k = int(np.clip(np.searchsorted(cum, s) - 1, 0, len(cum) - 2))
        w = (s - cum[k]) / max(cum[k + 1] - cum[k], TINY)
        ahead = (1 - w) * t["contact"][k] + w * t["contact"][k + 1]
        normal = t["normals"][k]
        return ahead, tangent, normal

    def progress(self) -> float:
        """Fraction of the path traced so far (0-1)."""
        return self._progress / self._task["length"]

    # -- episode ---------------------------------------------------------------------------------

    def _on_reset(self):
        self._progress = 0.0
        self._started = False

    def _task_observation_sizes(self):
        return [("path_ahead", 3, "m", "pos"), ("path_tangent", 3, "1", "pos"),
                ("target_force", 1, "N", "force"), ("progress", 1, "1", "misc")]

    def _task_observation(self):
        tip = self.instruments[0].position(self.data)
        ahead, tangent, _ = self.path_guidance(tip)
        return [("path_ahead", ahead), ("path_tangent", tangent),
                ("target_force", [self._task["target_force"]]), ("progress", [self.progress()])]

    def _reward(self, action):
        t, w = self._task, self.weights
        tip = self.instruments[0].position(self.data)
        F = float(np.linalg.norm(self.force()))
        Fs = t["target_force"]
        e, arc, _, _ = polyline_closest(t["contact"], tip)
        rel = abs(F - Fs) / Fs
        if F > 0 and e < 0.005 and arc < 0.005:
            self._started = True
        gained = 0.0
        if self._started and F > 0 and rel <= self.force_tolerance and e < 0.005 and arc > self._progress:
            gained = arc - self._progress
            self._progress = arc
        over = F > self.max_force
        done = self._progress >= t["length"] - 1e-3
        if done:
            self._progress = t["length"]
        terms = {
            "tracking": w.tracking * (1.0 - min(e, MAX_REWARDED_DISTANCE) / MAX_REWARDED_DISTANCE),
            "force": w.force * max(0.0, 1.0 - rel) if self._started else 0.0,
            "progress": w.progress * gained / REWARD_LENGTH,
            "safety": -w.safety * max(0.0, F - self.safe_force) / self.safe_force,
            "action": -w.action * float(np.mean(np.square(action))),
            "terminal": -w.terminal if over else 0.0,
        }
        info = {"force": F, "target_force": Fs, "force_error": rel, "path_distance": e,
                "progress": self.progress(), "is_success": bool(done and not over),
                "tissue_damage": over}
        return terms, over or done, info

    def _reset_info(self):
        t = self._task
        return {"path_start": t["path"][0].copy(), "path_end": t["path"][-1].copy(),
                "target_force": t["target_force"]}
