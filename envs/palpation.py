"""``mjbem/Palpation-v0``: bring the probe to a target point on the liver and hold a target force.

Scene ``models/scenes/liver.xml``: the liver held at its ligaments, the 5 mm ball-tipped probe
(vertical, driven by tip velocity; the scene's grasper stays parked). MuJoCo timestep 10 ms (the
probe is kinematic: the organ contact is solved exactly at any step), two per 20 ms env step.

Action ``Box(-1, 1, (3,))``
    Probe tip velocity ``a * max_speed`` (m/s, world x y z; default 2 cm/s per axis).
Observation (``float32``, see ``env.observation_names``)
    ``probe_pos`` (3, m), ``probe_quat`` (4), ``probe_vel`` (3, m/s), ``liver_force`` (3, N:
    the force the liver exerts on the probe), ``target`` (3, m: the target point on the liver's
    rest surface), ``target_force`` (1, N), ``tip_to_target`` (3, m: from the tip centre to
    where it touches the target at rest), plus the optional surface features.
Reward (each term in ``info["reward_<name>"]``, weights :class:`PalpationReward`)
    ``distance`` ``+w (1 - min(e, 5 cm) / 5 cm)`` with ``e`` the tip's distance from touching
    the target; ``force`` ``+w max(0, 1 - |F - F*| / F*)`` (0 without contact); ``safety``
    ``-w max(0, F - F_safe) / F_safe``; ``action`` ``-w mean(a^2)``; ``hold`` ``+w`` while
    within ``position_tolerance`` of the target and ``force_tolerance`` of the force;
    ``terminal`` ``-w`` when ``F > max_force``, which ends the episode (tissue damage). ``F``
    is the magnitude of the sensed force (N). The shaping terms are positive, so ending the
    episode early never pays (what a policy learns first with negative distance penalties).
Episode
    Task from the seed: the target (a free vertex of the liver's upper surface at least
    ``min_fixed_distance`` from its ligaments), the target force (uniform in
    ``target_force``), the probe start (2-4 cm above the target, up to 1.5 cm aside) and the
    material (:class:`~mjbem.envs.base.MaterialRanges`). ``info["is_success"]`` once the
    probe has held the force for ``hold_time`` s in a row. 200 steps (4 s).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .base import (OrganEnv, OrganEnvOptions, SafetyReward, VelocityInstrument, _pair, _positive,
                   reward_weights)

try:  # Python 3.11: typing.Unpack
    from typing import Unpack
except ImportError:  # pragma: no cover
    from typing_extensions import Unpack

__all__ = ["PalpationEnv", "PalpationReward", "PROBE_RADIUS"]

#: Radius (m) of the probe's ball tip (models/instruments/probe.xml).
PROBE_RADIUS = 0.0025
#: Distances are rewarded per this length (m).
REWARD_LENGTH = 0.01
#: Distances above this (m) are not penalized further.
MAX_REWARDED_DISTANCE = 0.05


@dataclasses.dataclass(frozen=True)
class PalpationReward(SafetyReward):
    """Weights of the palpation reward terms (each term is dimensionless per step).

    Attributes
    ----------
    distance : float
        Closeness to the target, ``1 - min(e, 5 cm) / 5 cm``.
    force : float
        Force accuracy, ``max(0, 1 - |F - F*| / F*)``.
    hold : float
        Bonus per step held within tolerance.
    """

    distance: float = 1.0
    force: float = 1.0
    hold: float = 1.0


def contact_targets(env, min_normal_z: float, min_fixed_distance: float):
    """Free coarse vertices of the first organ facing up, far enough from the held region.

    Returns
    -------
    index : (m,) int
        Coarse vertex ids.
    points : (m, 3) float
        Their rest positions (m, world).
    normals : (m, 3) float
        Their outward unit normals (world).
    """
    h = env.plugin.organs[env.organ_names[0]]
    coarse = h.organ.surfaces.coarse
    v = h.coupling.to_world(np.asarray(coarse.vertices, dtype=float))
    nrm = np.asarray(coarse.vertex_normals, dtype=float) @ h.coupling.rot.T
    fixed = h.organ.fixed
    dist = np.min(np.linalg.norm(v[:, None, :] - v[fixed][None, :, :], axis=2), axis=1)
    ok = ~fixed & (nrm[:, 2] >= min_normal_z) & (dist >= min_fixed_distance)
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        raise ValueError("no target vertex satisfies min_normal_z and min_fixed_distance")
    return idx, v[idx], nrm[idx]


def workspace_around(points, margin_xy=0.03, below=0.01, above=0.08):
    """A box (m) around ``points``: ``margin_xy`` aside, ``below`` under, ``above`` over them."""
    lo = points.min(axis=0) - [margin_xy, margin_xy, below]
    hi = points.max(axis=0) + [margin_xy, margin_xy, above]
    return lo, hi


class PalpationEnv(OrganEnv):
    """Palpate the liver: reach a target point and hold a contact force (module docs).

    Parameters
    ----------
    target_force : (float, float)
        Range (N) the episode's target force is drawn from. Default 0.5-1.5 N.
    safe_force : float
        Force (N) above which the ``safety`` term penalizes. Default 2.5 N.
    max_force : float
        Force (N) that ends the episode (tissue damage). Default 4 N.
    max_speed : float
        Tip speed (m/s) per unit action. Default 0.02.
    force_tolerance : float
        Relative force error counted as holding. Default 0.1.
    position_tolerance : float
        Distance (m) from the target counted as on it. Default 3 mm.
    hold_time : float
        Time (s) to hold for success. Default 0.5.
    min_fixed_distance : float
        Least distance (m) of a target from the held region. Default 2 cm.
    reward : PalpationReward, optional
    **options
        :class:`~mjbem.envs.base.OrganEnv` options (render mode, camera, image observation,
        surface features, material randomization, timestep).
    """

    scene_name = "liver"
    organ_names = ("liver",)
    default_timestep = 0.01
    default_camera = "overview"

    def __init__(self, *, target_force=(0.5, 1.5), safe_force: float = 2.5, max_force: float = 4.0,
                 max_speed: float = 0.02, force_tolerance: float = 0.1,
                 position_tolerance: float = 0.003, hold_time: float = 0.5,
                 min_fixed_distance: float = 0.02, reward: PalpationReward | None = None,
                 **options: Unpack[OrganEnvOptions]):
        super().__init__(target_force=target_force, safe_force=safe_force, max_force=max_force,
                         max_speed=max_speed, force_tolerance=force_tolerance,
                         position_tolerance=position_tolerance, hold_time=hold_time,
                         min_fixed_distance=min_fixed_distance, reward=reward, **options)

    def _setup_task(self, *, target_force, safe_force, max_force, max_speed, force_tolerance,
                    position_tolerance, hold_time, min_fixed_distance, reward):
        self.target_force_range = _pair("target_force", target_force)
        if self.target_force_range[0] <= 0:
            raise ValueError(f"target_force must be > 0 N, got {target_force}")
        self.safe_force = _positive("safe_force", safe_force)
        self.max_force = _positive("max_force", max_force)
        if not self.target_force_range[1] < self.safe_force <= self.max_force:
            raise ValueError("need max(target_force) < safe_force <= max_force, got "
                             f"{self.target_force_range}, {self.safe_force}, {self.max_force}")
        self.force_tolerance = _positive("force_tolerance", force_tolerance)
        self.position_tolerance = _positive("position_tolerance", position_tolerance)
        self.hold_time = _positive("hold_time", hold_time)
        self.weights = reward_weights(reward, PalpationReward)
        self._targets = contact_targets(self, 0.8, _positive("min_fixed_distance", min_fixed_distance))

    def _make_instruments(self):
        return [VelocityInstrument(self.model, "probe", max_speed=self._init_kwargs["max_speed"],
                                   workspace=workspace_around(self._rest_world["liver"]))]

    # -- episode ---------------------------------------------------------------------------------

    def _sample_task(self, rng):
        idx, pts, nrm = self._targets
        k = int(rng.integers(len(idx)))
        point, normal = pts[k], nrm[k]
        force = float(rng.uniform(*self.target_force_range))
        contact = point + PROBE_RADIUS * normal
        offset = np.r_[rng.uniform(-0.015, 0.015, 2), rng.uniform(0.02, 0.04)]
        return {"vertex": int(idx[k]), "target": point, "normal": normal, "contact": contact,
                "target_force": force, "start": {"probe": contact + offset}}

    def _on_reset(self):
        self._held = 0
        self._mark_target(self._task["target"])

    def _task_observation_sizes(self):
        return [("target", 3, "m", "pos"), ("target_force", 1, "N", "force"),
                ("tip_to_target", 3, "m", "pos")]

    def _task_observation(self):
        t = self._task
        tip = self.instruments[0].position(self.data)
        return [("target", t["target"]), ("target_force", [t["target_force"]]),
                ("tip_to_target", t["contact"] - tip)]

    def _reward(self, action):
        t, w = self._task, self.weights
        tip = self.instruments[0].position(self.data)
        F = float(np.linalg.norm(self.force()))
        Fs = t["target_force"]
        err = tip - t["contact"]
        e = float(np.linalg.norm(err))
        lateral = float(np.linalg.norm(err - np.dot(err, t["normal"]) * t["normal"]))
        rel = abs(F - Fs) / Fs
        holding = lateral <= self.position_tolerance and rel <= self.force_tolerance
        self._held = self._held + 1 if holding else 0
        over = F > self.max_force
        terms = {
            "distance": w.distance * (1.0 - min(e, MAX_REWARDED_DISTANCE) / MAX_REWARDED_DISTANCE),
            "force": w.force * max(0.0, 1.0 - rel),
            "safety": -w.safety * max(0.0, F - self.safe_force) / self.safe_force,
            "action": -w.action * float(np.mean(np.square(action))),
            "hold": w.hold if holding else 0.0,
            "terminal": -w.terminal if over else 0.0,
        }
        info = {"force": F, "target_force": Fs, "force_error": rel, "distance": e,
                "lateral_distance": lateral, "holding": holding,
                "is_success": self._held * self.control_dt >= self.hold_time - 1e-9,
                "tissue_damage": over}
        return terms, over, info

    def set_target(self, point, force: float | None = None) -> np.ndarray:
        """Move the episode's target to the allowed target vertex nearest to ``point``.

        For scripted data collection (palpating several points in one episode).

        Parameters
        ----------
        point : (3,) float
            A position (m, world), e.g. on the liver's surface.
        force : float, optional
            New target force (N); default: keep the episode's.

        Returns
        -------
        target : (3,) float
            The target point chosen (m, world).
        """
        if self._needs_reset and not self._task:
            raise RuntimeError("call reset() before set_target()")
        idx, pts, nrm = self._targets
        k = int(np.argmin(np.linalg.norm(pts - np.asarray(point, dtype=float).reshape(3), axis=1)))
        t = self._task
        t.update(vertex=int(idx[k]), target=pts[k], normal=nrm[k],
                 contact=pts[k] + PROBE_RADIUS * nrm[k])
        if force is not None:
            f = _positive("force", force)
            if f >= self.max_force:
                raise ValueError(f"force must be below max_force {self.max_force} N, got {f}")
            t["target_force"] = f
        self._held = 0
        self._mark_target(pts[k])
        return pts[k].copy()

    @property
    def target_points(self) -> np.ndarray:
        """(m, 3) the allowed target points (m, world): free upper-surface vertices."""
        return self._targets[1].copy()

    def _reset_info(self):
        t = self._task
        return {"target": t["target"].copy(), "target_force": t["target_force"],
                "young_modulus": t["materials"]["liver"].young_modulus}

