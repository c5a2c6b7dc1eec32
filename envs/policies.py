"""Scripted policies for the tasks: baselines, demonstrations, and what the examples run.

Each is a small callable ``policy(env) -> action`` that reads the environment's state through its
public attributes (instrument positions, force sensors, the episode's task) and returns an action
in ``[-1, 1]``. They know the organ's approximate stiffness only through the force they feel.
"""

from __future__ import annotations

import numpy as np

__all__ = ["ScriptedPalpation", "ScriptedTrace", "ScriptedRetraction", "scripted_policy"]


def _toward(delta, max_speed, dt, gain=1.0):
    """Action moving by ``gain * delta`` (m) in one control step, scaled down (direction kept)
    to at most full speed."""
    a = gain * np.asarray(delta, dtype=float) / (max_speed * dt)
    return a / max(1.0, float(np.abs(a).max()))


class ScriptedPalpation:
    """Move above the target, descend, then regulate the force with an integral law.

    Parameters
    ----------
    force_gain : float
        Tip speed (m/s) per newton of force error, divided by the env's ``max_speed``.
    approach_height : float
        Height (m) above the contact point at which the probe stops moving laterally.
    """

    def __init__(self, force_gain: float = 0.01, approach_height: float = 0.004):
        self.force_gain = float(force_gain)
        self.approach_height = float(approach_height)

    def __call__(self, env) -> np.ndarray:
        env = env.unwrapped
        ins = env.instruments[0]
        task = env._task
        tip = ins.position(env.data)
        c, n = task["contact"], task["normal"]
        F = float(np.linalg.norm(env.force()))
        d = c - tip
        lateral = d - np.dot(d, n) * n
        if F <= 0.0 and (np.linalg.norm(lateral) > 1e-3 or np.dot(tip - c, n) > self.approach_height):
            # reach the point above the target, then come down along the normal
            goal = c + n * (self.approach_height if np.linalg.norm(lateral) > 1e-3 else -0.002)
            return _toward(goal - tip, ins.max_speed, env.control_dt, 0.5).astype(np.float32)
        error = task["target_force"] - F              # N: > 0 presses further along -n
        v = -n * self.force_gain * error + lateral / env.control_dt * 0.3
        return np.clip(v / ins.max_speed, -1.0, 1.0).astype(np.float32)


class ScriptedTrace:
    """Follow the path's look-ahead point at a constant speed while regulating the force."""

    def __init__(self, force_gain: float = 0.01, speed: float = 0.5):
        self.force_gain = float(force_gain)
        self.speed = float(speed)

    def __call__(self, env) -> np.ndarray:
        env = env.unwrapped
        ins = env.instruments[0]
        tip = ins.position(env.data)
        F = float(np.linalg.norm(env.force()))
        ahead, tangent, normal = env.path_guidance(tip)
        if not env._started:
            start = env._task["contact"][0]
            d = start - tip
            lateral = d - np.dot(d, normal) * normal
            goal = start + normal * (0.004 if np.linalg.norm(lateral) > 1e-3 else -0.002)
            return _toward(goal - tip, ins.max_speed, env.control_dt, 0.5).astype(np.float32)
        target = env._task["target_force"]
        error = target - F
        lateral = (ahead - tip) - np.dot(ahead - tip, normal) * normal
        along = max(0.0, 1.0 - abs(error) / (0.15 * target))   # move on once the force is right
        v = (-normal * self.force_gain * error + tangent * along * self.speed * ins.max_speed
             + lateral / env.control_dt * 0.2)
        return np.clip(v / ins.max_speed, -1.0, 1.0).astype(np.float32)


class ScriptedRetraction:
    """Advance the open jaws over the liver's edge, close them, and lift while they hold.

    Phases: approach (jaws open) -> close (until the jaws hold tissue, or ``close_steps``) ->
    lift (while holding) -> hold still (once the grasp is lost, or the lift is done).

    Parameters
    ----------
    lift_speed : float
        Lift speed as a fraction of the env's ``max_speed``.
    close_gap : float
        Jaw action while closed (-1: fully closed target; -0.3: a 5 mm gap target, which
        squeezes with about 1000 N/m x the remaining gap).
    max_force : float
        Liver force (N) above which the lift stops.
    contact_force : float
        Liver force (N) at which the approach stops and the jaws close.
    ramp_steps : int
        Steps over which the jaw target goes from open to ``close_gap``.
    """

    def __init__(self, lift_speed: float = 0.5, close_gap: float = -0.3, close_steps: int = 25,
                 max_force: float = 8.0, contact_force: float = 2.0, ramp_steps: int = 10):
        self.contact_force = float(contact_force)
        self.ramp_steps = max(1, int(ramp_steps))
        self.lift_speed = float(lift_speed)
        self.close_gap = float(close_gap)
        self.close_steps = int(close_steps)
        self.max_force = float(max_force)
        self._episode = None

    def __call__(self, env) -> np.ndarray:
        env = env.unwrapped
        if self._episode is not env._task:
            self._episode, self.phase, self._closing, self._lost = env._task, "approach", 0, 0
        ins = env.instruments[0]
        tip = ins.position(env.data)
        a = np.zeros(4, np.float32)
        a[3] = self.close_gap
        F = float(np.linalg.norm(env.force("liver_force")))
        if self.phase == "approach":
            d = env._task["grasp_position"] - tip
            if np.linalg.norm(d) > 5e-4 and not env.grasping() and F < self.contact_force:
                a[:3] = _toward(d, ins.max_speed, env.control_dt, 0.1)
                a[3] = 1.0
            else:
                self.phase = "close"
        elif self.phase == "close":
            self._closing += 1
            ramp = min(1.0, self._closing / self.ramp_steps)      # close gently
            a[3] = 1.0 + ramp * (self.close_gap - 1.0)
            if env.grasping() and ramp >= 1.0:
                self.phase = "lift"
            elif self._closing > self.close_steps + self.ramp_steps:
                self.phase = "hold"
        elif self.phase == "lift":
            self._lost = 0 if env.grasping() else self._lost + 1
            if self._lost > 3 or F > self.max_force:
                self.phase = "hold"
            else:
                a[2] = self.lift_speed
        return a


def scripted_policy(env_id: str):
    """The scripted policy of a registered id."""
    name = env_id.split("/")[-1]
    if name.startswith("Palpation"):
        return ScriptedPalpation()
    if name.startswith("TraceForce"):
        return ScriptedTrace()
    if name.startswith("Retraction"):
        return ScriptedRetraction()
    raise ValueError(f"no scripted policy for {env_id!r}")
