"""Teleoperate the palpation probe (or the grasper) in a viewer at 1 kHz, with the force shown live.

The control input goes through :mod:`mjbem.envs.teleop`'s device-neutral interface: a device
``read()``s the operator's tip position (and grip, and clutch), the teleoperation moves the
instrument there (speed-limited) and sends the organ's force back with ``feedback(force)``. A
haptic device plugs in by implementing those two methods.

In the viewer, a physics loop (:class:`mjbem.envs.teleop.HapticLoop`) runs at 1 kHz in its own
thread (``timestep=0.001``) and the window (:class:`mjbem.envs.viewer.Viewer`) draws at up to
60 Hz in another. Arrow keys move the probe in x / y (1 mm a press), Page Up / Page Down in z,
Ctrl + left drag in x / y, Ctrl + right drag in z (other drags move the camera), space toggles
the grasper's jaws (``--env mjbem/Retraction-v0``), C toggles the clutch, Escape quits. The
force on the instrument and the loop's rate are shown in the corner and printed.

Usage::

    python examples/teleop.py                     # viewer (needs a display)
    python examples/teleop.py --seconds 5         # viewer, closes after 5 s, prints the loop's stats
    python examples/teleop.py --realtime          # headless: scripted device, 1 kHz loop, offscreen view
    python examples/teleop.py --headless --steps 200   # a scripted device at the env's 50 Hz, no window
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
from mjbem.envs.teleop import HapticLoop, KeyboardDevice, ScriptedDevice, Teleoperation  # noqa: E402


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


def press_goal(u):
    """Device-frame goal (m) of the scripted press: the task's contact point, 0.3 mm deeper
    (about 0.6 N on the liver), from where the tip is now."""
    task = u._task
    press = task.get("contact", task.get("grasp_position"))
    return press - u.instruments[0].position(u.data) - 0.0003 * task.get("normal", np.zeros(3))


def run_viewer(env_id: str, seed: int, seconds: float | None = None, rate: float = 1000.0) -> dict:
    """Keyboard / mouse teleoperation in the viewer: the physics loop at ``rate`` in one
    thread, the window in another; ``seconds``: close after that long. Returns the loop's
    :meth:`~mjbem.envs.teleop.HapticLoop.stats`."""
    from mjbem.envs.viewer import Viewer

    env = mjbem.envs.make(env_id, timestep=1.0 / rate, max_episode_steps=10**9)
    env.reset(seed=seed)
    u = env.unwrapped
    device = KeyboardDevice()
    viewer = Viewer(u.model, title=f"mjbem teleop: {env_id}", camera=u.camera, fps=60,
                    key_callback=device.on_key, mouse_callback=device.on_mouse)
    loop = HapticLoop(env, device, rate=rate, view=viewer, force_limit=10.0)
    loop.start()
    t0 = time.monotonic()
    st = loop.stats()
    try:
        while viewer.is_running() and loop.running and (seconds is None or time.monotonic() - t0 < seconds):
            time.sleep(0.1)
            st = loop.stats(window=2000)
            f = device.force
            viewer.set_overlay(
                (None, "force on the instrument\nloop", f"|F| {np.linalg.norm(f):.3f} N  "
                 f"({f[0]:+.2f}, {f[1]:+.2f}, {f[2]:+.2f})\n{st['achieved_hz']:.0f} Hz, period "
                 f"error p99 {st['period_error_us']['p99']:.0f} us"))
            print(f"\r|F| = {np.linalg.norm(f):6.3f} N   loop {st['achieved_hz']:6.0f} Hz",
                  end="", flush=True)
    finally:
        st = loop.stop()
        viewer.close()
        env.close()
    print("\n" + HapticLoop.format_stats(st))
    return st


def run_realtime(env_id: str, seed: int, seconds: float, rate: float = 1000.0) -> dict:
    """A scripted device through the real-time loop at ``rate``, an offscreen view at 30 Hz in
    another thread (none where no offscreen GL is available); returns forces and stats."""
    from mjbem.envs.viewer import OffscreenView

    env = mjbem.envs.make(env_id, timestep=1.0 / rate, max_episode_steps=10**9)
    env.reset(seed=seed)
    u = env.unwrapped
    device = ScriptedDevice(press_and_circle(press_goal(u), reach=min(2.0, 0.5 * seconds)),
                            dt=1.0 / rate)
    try:
        view = OffscreenView(u.model, width=320, height=240, fps=30, camera=u.camera)
    except RuntimeError as e:                        # no offscreen GL here: the loop alone
        print(f"no offscreen view ({e}); running the loop alone")
        view = None
    loop = HapticLoop(env, device, rate=rate, view=view)
    try:
        st = loop.start(duration=seconds).join(timeout=60 + 20 * seconds)
    finally:
        loop.stop()
        if view is not None:
            view.close()
        env.close()
    print(HapticLoop.format_stats(st))
    return {"forces": np.asarray(device.forces), "stats": st}


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="mjbem/Palpation-v0", choices=sorted(mjbem.envs.ENVIRONMENTS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--headless", action="store_true", help="scripted device, no viewer")
    parser.add_argument("--steps", type=int, default=300, help="headless: steps to run")
    parser.add_argument("--quick", action="store_true", help="headless, 120 steps")
    parser.add_argument("--realtime", action="store_true",
                        help="headless: a scripted device through the 1 kHz loop")
    parser.add_argument("--seconds", type=float, default=None,
                        help="viewer / --realtime: run this long (default: until closed; 2 s)")
    parser.add_argument("--rate", type=float, default=1000.0, help="physics loop rate (Hz)")
    args = parser.parse_args(argv)
    if args.realtime:
        return run_realtime(args.env, args.seed, args.seconds or 2.0, args.rate)
    if not (args.headless or args.quick):
        if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY") or sys.platform != "linux"):
            parser.error("the viewer needs a display; use --headless for a scripted device")
        return {"stats": run_viewer(args.env, args.seed, args.seconds, args.rate)}
    steps = 120 if args.quick else args.steps
    device = ScriptedDevice(lambda t: (np.zeros(3), 1.0))
    example = TeleopExample(args.env, device, args.seed)
    u = example.env.unwrapped
    goal = press_goal(u)
    device.trajectory = press_and_circle(goal, reach=min(2.0, 0.5 * steps * u.control_dt))
    for _ in range(steps):
        example.step()
    F = np.linalg.norm(np.asarray(device.forces), axis=1)
    print(f"teleoperated {steps} steps with a scripted device: force fed back on "
          f"{int((F > 0).sum())} steps, max {F.max():.3f} N, last {F[-1]:.3f} N")
    return {"forces": np.asarray(device.forces), "steps": steps}


if __name__ == "__main__":
    main(sys.argv[1:])
