"""Teleoperate the palpation probe (or the grasper) in MuJoCo's viewer, with the force shown live.

The control input goes through :mod:`mjbem.envs.teleop`'s device-neutral interface: a device
``read()``s the operator's tip position (and grip, and clutch), the teleoperation moves the
instrument there (speed-limited) and sends the organ's force back with ``feedback(force)``. A
haptic device plugs in by implementing those two methods.

In the viewer: arrow keys move the probe in x / y (1 mm a press), Page Up / Page Down in z,
space toggles the grasper's jaws (``--env mjbem/Retraction-v0``), C toggles the clutch. The
force on the instrument is shown in the viewer's corner and printed.

Usage::

    python examples/teleop.py                     # viewer (needs a display)
    python examples/teleop.py --headless --steps 200   # a scripted device, no window
    python examples/teleop.py --quick             # headless, 120 steps
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
    os.environ.setdefault("MUJOCO_GL", "egl")

import mjbem.envs  # noqa: E402
from mjbem.envs.teleop import KeyboardDevice, ScriptedDevice, Teleoperation  # noqa: E402


def press_and_circle(goal, radius: float = 0.002, period: float = 2.0, reach: float = 2.0):
    """A scripted device trajectory (device frame, m, origin where the tip starts): to ``goal``
    in ``reach`` seconds, then circles of ``radius`` around it."""
    goal = np.asarray(goal, dtype=float)

    def trajectory(t):
        s = min(t / reach, 1.0)
        c = max(t - reach, 0.0)
        w = 2 * np.pi / period
        return goal * s + np.array([radius * np.sin(w * c), radius * (1 - np.cos(w * c)), 0.0]), 1.0
    return trajectory


class TeleopExample:
    """An environment, a device and the teleoperation between them.

    Parameters
    ----------
    env_id : str
    device : Device
    seed : int
    scale : float
        Motion scaling (world m per device m).
    """

    def __init__(self, env_id: str, device, seed: int = 0, scale: float = 1.0):
        self.env = mjbem.envs.make(env_id, max_episode_steps=10**9)
        self.env.reset(seed=seed)
        self.device = device
        self.teleop = Teleoperation(self.env, device, scale=scale)
        self.forces: list = []

    def step(self) -> np.ndarray:
        force = self.teleop.step()
        self.forces.append(force)
        if self.teleop.last[2]:                    # terminated (force limit): start again
            self.env.reset()
            self.teleop.offset = None
        return force

    def render(self, viewer) -> None:
        """Sync the viewer with the deformed organ and show the force."""
        u = self.env.unwrapped
        if u.plugin.update_render_mesh(None):
            for h in u.plugin.organs.values():
                if h.mesh_id >= 0:
                    viewer.update_mesh(h.mesh_id)
        f = self.forces[-1] if self.forces else np.zeros(3)
        if hasattr(viewer, "set_texts"):
            viewer.set_texts((None, None, "force on the instrument",
                              f"|F| {np.linalg.norm(f):.3f} N  ({f[0]:+.2f}, {f[1]:+.2f}, {f[2]:+.2f})"))
        viewer.sync()


def run_viewer(env_id: str, seed: int) -> None:
    import mujoco.viewer

    device = KeyboardDevice()
    example = TeleopExample(env_id, device, seed)
    u = example.env.unwrapped
    with mujoco.viewer.launch_passive(u.model, u.data, key_callback=device.on_key) as viewer:
        while viewer.is_running():
            start = time.perf_counter()
            with viewer.lock():
                force = example.step()
            example.render(viewer)
            print(f"\r|F| = {np.linalg.norm(force):6.3f} N", end="", flush=True)
            time.sleep(max(0.0, u.control_dt - (time.perf_counter() - start)))


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="mjbem/Palpation-v0", choices=sorted(mjbem.envs.ENVIRONMENTS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--headless", action="store_true", help="scripted device, no viewer")
    parser.add_argument("--steps", type=int, default=300, help="headless: steps to run")
    parser.add_argument("--quick", action="store_true", help="headless, 120 steps")
    args = parser.parse_args(argv)
    if not (args.headless or args.quick):
        if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY") or sys.platform != "linux"):
            parser.error("the viewer needs a display; use --headless for a scripted device")
        run_viewer(args.env, args.seed)
        return {}
    steps = 120 if args.quick else args.steps
    device = ScriptedDevice(lambda t: (np.zeros(3), 1.0))
    example = TeleopExample(args.env, device, args.seed)
    u = example.env.unwrapped
    task = u._task
    press = task.get("contact", task.get("grasp_position"))
    # to the contact point, 0.3 mm deeper (about 0.6 N on the liver)
    goal = press - u.instruments[0].position(u.data) - 0.0003 * task.get("normal", np.zeros(3))
    device.trajectory = press_and_circle(goal, reach=min(2.0, 0.5 * steps * u.control_dt))
    for _ in range(steps):
        example.step()
    F = np.linalg.norm(np.asarray(device.forces), axis=1)
    print(f"teleoperated {steps} steps with a scripted device: force fed back on "
          f"{int((F > 0).sum())} steps, max {F.max():.3f} N, last {F[-1]:.3f} N")
    return {"forces": np.asarray(device.forces), "steps": steps}


if __name__ == "__main__":
    main(sys.argv[1:])
