"""Teleoperation: a device-neutral interface, pose in and force out.

A *device* is anything with two methods::

    state = device.read()          # DeviceState: where the operator wants the tip, grip, clutch
    device.feedback(force)         # (3,) N, world frame: the force the organ exerts on the tip

so a haptic arm (Phantom / Touch, Falcon, a robot's master console), a keyboard, a mouse or a
script plugs in the same way: write ``read`` from the device's pose and buttons, and send
``feedback`` to its force output (:attr:`Teleoperation.force_scale` scales it; clamp it to
the device's limit there).

:class:`Teleoperation` couples a device to an instrument of an :class:`~mjbem.envs.base.OrganEnv`:
every control step (20 ms) it maps the device position into the world
(``offset + scale * position``), moves the instrument's tip towards it at most at the
instrument's ``max_speed`` (the env's velocity action: the organ contact stays well resolved,
and a device jump cannot teleport the tip into the organ), sets the grasper's jaws from the
grip, steps the environment and returns the force for the device.

Provided devices: :class:`ScriptedDevice` (a trajectory; headless tests and demos) and
:class:`KeyboardDevice` (arrow keys / page keys / space in MuJoCo's viewer).
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Protocol

import numpy as np

__all__ = ["DeviceState", "Device", "ScriptedDevice", "KeyboardDevice", "Teleoperation"]


@dataclasses.dataclass
class DeviceState:
    """What a device reports each control step.

    Attributes
    ----------
    position : (3,) float
        The operator's tip position in the device's own frame (m).
    grip : float
        Jaw opening command, 0 (closed) to 1 (fully open); ignored by instruments without jaws.
    engaged : bool
        Clutch: while False the instrument holds still and moving the device re-indexes it
        (the offset follows), as on a surgical console.
    """

    position: np.ndarray
    grip: float = 1.0
    engaged: bool = True


class Device(Protocol):
    """A teleoperation input: pose in, force out."""

    def read(self) -> DeviceState:
        """The operator's command now."""

    def feedback(self, force: np.ndarray) -> None:
        """Render ``force`` (N, world frame, scaled by the teleoperation) to the operator."""


class ScriptedDevice:
    """A device that replays a trajectory and records the force it is sent.

    Parameters
    ----------
    trajectory : callable
        ``t (s) -> (position (3,) m, grip in [0, 1])``.
    dt : float
        Time (s) between reads (the env's control step).

    Attributes
    ----------
    forces : list of (3,) float
        Every force fed back, in order.
    """

    def __init__(self, trajectory: Callable, dt: float = 0.02):
        if not callable(trajectory):
            raise ValueError("trajectory must be a callable t -> (position, grip)")
        self.trajectory = trajectory
        self.dt = float(dt)
        self.t = 0.0
        self.forces: list = []

    def read(self) -> DeviceState:
        pos, grip = self.trajectory(self.t)
        self.t += self.dt
        return DeviceState(np.asarray(pos, dtype=float), float(grip), True)

    def feedback(self, force) -> None:
        self.forces.append(np.asarray(force, dtype=float).copy())


class KeyboardDevice:
    """Arrow keys move the target in x / y, Page Up / Page Down in z, space toggles the grip,
    C toggles the clutch. Pass :meth:`on_key` as ``key_callback`` of
    ``mujoco.viewer.launch_passive``.

    Parameters
    ----------
    start : (3,) float
        Initial device position (m).
    step : float
        Distance (m) per key press.

    Attributes
    ----------
    force : (3,) float
        The last force fed back (N), for display.
    """

    #: GLFW key codes.
    KEYS = {262: (0, +1), 263: (0, -1), 265: (1, +1), 264: (1, -1), 266: (2, +1), 267: (2, -1)}
    SPACE, KEY_C = 32, 67

    def __init__(self, start=(0.0, 0.0, 0.0), step: float = 0.001):
        self.position = np.asarray(start, dtype=float).copy()
        self.step = float(step)
        self.grip = 1.0
        self.engaged = True
        self.force = np.zeros(3)

    def on_key(self, keycode: int) -> None:
        if keycode in self.KEYS:
            axis, sign = self.KEYS[keycode]
            self.position[axis] += sign * self.step
        elif keycode == self.SPACE:
            self.grip = 0.0 if self.grip > 0.5 else 1.0
        elif keycode == self.KEY_C:
            self.engaged = not self.engaged

    def read(self) -> DeviceState:
        return DeviceState(self.position.copy(), self.grip, self.engaged)

    def feedback(self, force) -> None:
        self.force = np.asarray(force, dtype=float).copy()


class Teleoperation:
    """Drive an environment's instrument from a device (module docs).

    Parameters
    ----------
    env : gymnasium.Env
        An mjbem environment (wrapped or not); its first instrument is driven.
    device : Device
    scale : float
        World metres per device metre (motion scaling; < 1 for fine work).
    offset : (3,) float, optional
        World position (m) of the device origin; default: the tip's position at the first
        :meth:`step` less ``scale`` times the device's position then (the tip does not jump).
    force_scale : float
        Device force per newton of organ force.

    Attributes
    ----------
    last : tuple
        The env's last ``(obs, reward, terminated, truncated, info)``.
    """

    def __init__(self, env, device: Device, *, scale: float = 1.0, offset=None,
                 force_scale: float = 1.0):
        self.env = env
        self.u = env.unwrapped
        self.device = device
        self.scale = float(scale)
        if not (np.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"scale must be > 0, got {scale}")
        self.force_scale = float(force_scale)
        self.offset = None if offset is None else np.asarray(offset, dtype=float).reshape(3)
        self.tool = self.u.instruments[0]
        self.jaws = next((i for i in self.u.instruments[1:] if hasattr(i, "gap_for")), None)
        organ = self.u.organ_names[0]
        self.sensor = f"{organ}_{self.tool.name}_force"
        self.last = None
        self._was_engaged = True

    def force(self) -> np.ndarray:
        """Force (N, world) the organ exerts on the driven instrument."""
        return self.u.data.sensor(self.sensor).data.copy()

    def step(self) -> np.ndarray:
        """Read the device, move the instrument one control step, feed the force back.

        Returns
        -------
        force : (3,) float
            The organ's force on the instrument (N, world), as sent (times ``force_scale``).
        """
        state = self.device.read()
        tip = self.tool.position(self.u.data)
        p = np.asarray(state.position, dtype=float).reshape(3)
        if self.offset is None or (state.engaged and not self._was_engaged):
            self.offset = tip - self.scale * p               # (re)index: no jump
        self._was_engaged = state.engaged
        target = self.offset + self.scale * p if state.engaged else tip
        move = (target - tip) / (self.tool.max_speed * self.u.control_dt)
        move = move / max(1.0, float(np.abs(move).max()))
        action = np.zeros(self.u.action_space.shape, np.float32)
        action[:3] = move
        if self.jaws is not None:
            action[3] = 2.0 * float(np.clip(state.grip, 0.0, 1.0)) - 1.0
        self.last = self.env.step(action)
        force = self.force() * self.force_scale
        self.device.feedback(force)
        return force
