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

At haptic rates, :class:`HapticLoop` couples a device to the scene below the env's control
step: one physics tick per device sample (1 kHz with ``timestep=0.001``), in a thread of its
own that owns the simulation's ``MjData`` while it runs. Each tick reads the device, moves the
tip towards the device's position (speed-limited as above), advances MuJoCo and the organs one
tick and feeds the force back. A view (:class:`mjbem.envs.viewer.Viewer`, a window, or
:class:`~mjbem.envs.viewer.OffscreenView`) draws at 30-60 Hz on another thread from copies the
physics thread hands it (:meth:`~mjbem.envs.viewer.Viewer.sync`, under the view's lock): no
frame mixes two states, and the view never touches the live data. :meth:`HapticLoop.stats`
reports the rate achieved and its jitter.

Provided devices: :class:`ScriptedDevice` (a trajectory; headless tests and demos: stepped by
simulated time, so a threaded real-time run and a direct run see the same poses) and
:class:`KeyboardDevice` (keys and Ctrl + mouse drags in the viewer).
"""

from __future__ import annotations

import dataclasses
import sys
import threading
import time
from typing import Callable, Protocol

import numpy as np

from .viewer import OrganSync

__all__ = ["DeviceState", "Device", "ScriptedDevice", "KeyboardDevice", "KeyboardMouseDevice",
           "Teleoperation", "HapticLoop"]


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

    Its clock is simulated time: each :meth:`read` advances it by ``dt``, whatever the wall
    clock did, so two runs of the same trajectory see the same poses (with
    :class:`HapticLoop`, ``dt`` is the loop's period: the device is stepped in lockstep).

    Attributes
    ----------
    forces : list of (3,) float
        Every force fed back, in order.
    poses : list of (3,) float
        Every position read, in order.
    """

    def __init__(self, trajectory: Callable, dt: float = 0.02):
        if not callable(trajectory):
            raise ValueError("trajectory must be a callable t -> (position, grip)")
        self.trajectory = trajectory
        self.dt = float(dt)
        self.t = 0.0
        self.forces: list = []
        self.poses: list = []

    def read(self) -> DeviceState:
        pos, grip = self.trajectory(self.t)
        self.t += self.dt
        p = np.asarray(pos, dtype=float)
        self.poses.append(p.copy())
        return DeviceState(p, float(grip), True)

    def feedback(self, force) -> None:
        self.forces.append(np.asarray(force, dtype=float).copy())


class KeyboardDevice:
    """Keyboard and mouse in the viewer (:class:`mjbem.envs.viewer.Viewer`). Arrow keys move the
    target in x / y, Page Up / Page Down in z, space toggles the grip, C toggles the clutch;
    Ctrl + left drag moves it in x / y, Ctrl + right drag in z (other drags move the camera).
    Pass :meth:`on_key` as the viewer's ``key_callback`` and :meth:`on_mouse` as its
    ``mouse_callback``. The callbacks run on the viewer's thread and :meth:`read` on the
    physics thread: a lock keeps each read whole.

    Parameters
    ----------
    start : (3,) float
        Initial device position (m).
    step : float
        Distance (m) per key press.
    mouse_step : float
        Distance (m) per pixel dragged.

    Attributes
    ----------
    force : (3,) float
        The last force fed back (N), for display.
    """

    #: GLFW key codes.
    KEYS = {262: (0, +1), 263: (0, -1), 265: (1, +1), 264: (1, -1), 266: (2, +1), 267: (2, -1)}
    SPACE, KEY_C = 32, 67
    MOD_CONTROL = 0x0002

    def __init__(self, start=(0.0, 0.0, 0.0), step: float = 0.001, mouse_step: float = 1e-4):
        self.position = np.asarray(start, dtype=float).copy()
        self.step = float(step)
        self.mouse_step = float(mouse_step)
        self.grip = 1.0
        self.engaged = True
        self.force = np.zeros(3)
        self._lock = threading.Lock()

    def on_key(self, keycode: int) -> None:
        with self._lock:
            if keycode in self.KEYS:
                axis, sign = self.KEYS[keycode]
                self.position[axis] += sign * self.step
            elif keycode == self.SPACE:
                self.grip = 0.0 if self.grip > 0.5 else 1.0
            elif keycode == self.KEY_C:
                self.engaged = not self.engaged

    def on_mouse(self, dx: float, dy: float, button: int, mods: int) -> bool:
        """A drag of ``(dx, dy)`` pixels with ``button`` (0 left, 1 right); True when it was
        the device's (Ctrl held)."""
        if not mods & self.MOD_CONTROL:
            return False
        with self._lock:
            if button == 0:
                self.position[0] += self.mouse_step * dx
                self.position[1] -= self.mouse_step * dy
            elif button == 1:
                self.position[2] -= self.mouse_step * dy
        return True

    def read(self) -> DeviceState:
        with self._lock:
            return DeviceState(self.position.copy(), self.grip, self.engaged)

    def feedback(self, force) -> None:
        self.force = np.asarray(force, dtype=float).copy()


#: The keyboard device also takes the mouse.
KeyboardMouseDevice = KeyboardDevice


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


class HapticLoop:
    """A device driving an instrument at the physics rate, in a thread that owns the simulation
    (module docs).

    Parameters
    ----------
    env : gymnasium.Env
        An mjbem environment (wrapped or not), reset, whose ``timestep`` divides the period
        ``1 / rate`` (``timestep=0.001`` for 1 kHz). Its first instrument is driven, a grasper's
        jaws follow the grip. While the loop runs the loop owns ``env.unwrapped.data``: do not
        step, reset or render the env from another thread (use ``view``).
    device : Device
        Read once per tick (on the physics thread); fed the force after it.
    rate : float
        Ticks per second (Hz). Default 1000.
    scale, offset, force_scale
        As :class:`Teleoperation`.
    force_limit : float, optional
        Largest force magnitude fed back (N, after ``force_scale``): the device's limit.
    view : Viewer or OffscreenView, optional
        Handed a copy of the state (and the deformed meshes) ``view_hz`` times a second by the
        physics thread; it draws on its own thread. Not closed by the loop.
    view_hz : float, optional
        Default: the view's ``fps``.
    realtime : bool
        Pace ticks by the wall clock (deadline ``start + k / rate``; a loop more than
        ``max_lag`` behind restarts its schedule rather than racing to catch up). False: as fast
        as possible (the same ticks: results do not depend on pacing).
    max_lag : float
        Seconds.

    Notes
    -----
    One tick: ``device.read()``; the tip moves towards ``offset + scale * position`` by at most
    ``max_speed / rate`` (the same speed limit as :class:`Teleoperation`) and stays in the
    workspace; the jaws' target follows the grip; MuJoCo and the organs advance
    ``1 / rate`` s (:meth:`mjbem.plugin.scene.ScenePlugin.step`); the force on the tip is fed
    back. The env's own step bookkeeping (reward, episode end) does not run.

    While the loop runs in real time, Python's thread switch interval is lowered to 0.2 ms (it
    is restored after): with the default 5 ms a render thread holding the interpreter could
    delay a tick by up to 5 ms.
    """

    def __init__(self, env, device: Device, *, rate: float = 1000.0, scale: float = 1.0,
                 offset=None, force_scale: float = 1.0, force_limit: float | None = None,
                 view=None, view_hz: float | None = None, realtime: bool = True,
                 max_lag: float = 0.05):
        self.env = env
        self.u = u = env.unwrapped
        self.device = device
        self.rate = float(rate)
        if not (np.isfinite(self.rate) and self.rate > 0):
            raise ValueError(f"rate must be > 0, got {rate}")
        self.period = 1.0 / self.rate
        self.substeps = int(round(self.period / u.timestep))
        if self.substeps < 1 or abs(self.substeps * u.timestep - self.period) > 1e-9 * self.period + 1e-15:
            raise ValueError(f"the env's timestep {u.timestep} s must divide the loop's period "
                             f"{self.period} s (make the env with timestep={self.period})")
        self.scale = float(scale)
        if not (np.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"scale must be > 0, got {scale}")
        self.force_scale = float(force_scale)
        self.force_limit = None if force_limit is None else float(force_limit)
        self.offset = None if offset is None else np.asarray(offset, dtype=float).reshape(3)
        self.tool = u.instruments[0]
        if not hasattr(self.tool, "mocap"):
            raise ValueError("the env's first instrument must be a VelocityInstrument")
        self.jaws = next((i for i in u.instruments[1:] if hasattr(i, "gap_for")), None)
        self._sensor = u.data.sensor(f"{u.organ_names[0]}_{self.tool.name}_force")
        self.view = view
        hz = view_hz if view_hz is not None else getattr(view, "fps", 60.0)
        self.publish_every = max(1, int(round(self.rate / float(hz)))) if view is not None else 0
        self.realtime = bool(realtime)
        self.max_lag = float(max_lag)
        self.ticks = 0
        self.sim_time = 0.0
        self.last_force = np.zeros(3)
        self._was_engaged = True
        self._starts: list = []
        self._ends: list = []
        self._deadlines: list = []
        self._publish_s: list = []
        self._sync = OrganSync(u.plugin, view) if view is not None else None
        self._publish_due = False
        #: Publications put off by a tick because the view held its lock (retried next tick).
        self.publish_skips = 0
        self.resyncs = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None

    # -- one tick ---------------------------------------------------------------------------------

    def tick(self) -> np.ndarray:
        """Read the device, advance one period, feed the force back; returns the force sent."""
        u, d, tool = self.u, self.u.data, self.tool
        state = self.device.read()
        pos = d.mocap_pos[tool.mocap]
        tip = pos.copy()
        p = np.asarray(state.position, dtype=float).reshape(3)
        if self.offset is None or (state.engaged and not self._was_engaged):
            self.offset = tip - self.scale * p                  # (re)index: no jump
        self._was_engaged = state.engaged
        if state.engaged:
            delta = self.offset + self.scale * p - tip
            limit = tool.max_speed * self.period
            delta = delta / max(1.0, float(np.abs(delta).max()) / limit)
            pos[:] = np.clip(tip + delta, tool.lo, tool.hi)
        if self.jaws is not None:
            d.ctrl[self.jaws.actuator] = self.jaws.gap_for(2.0 * float(np.clip(state.grip, 0, 1)) - 1.0)
        u.plugin.step(self.substeps)
        force = self._sensor.data * self.force_scale
        if self.force_limit is not None:
            n = float(np.linalg.norm(force))
            if n > self.force_limit:
                force = force * (self.force_limit / n)
        force = np.array(force, dtype=float)
        self.device.feedback(force)
        self.last_force = force
        self.ticks += 1
        self.sim_time += self.period
        if self.publish_every and (self._publish_due or self.ticks % self.publish_every == 0):
            self.publish()
        return force

    def publish(self) -> None:
        """Hand the view a copy of the state and a snapshot of the organs (physics thread;
        :class:`~mjbem.envs.viewer.OrganSync`): the deformed render meshes are computed on
        the view's thread (writing them here costs milliseconds, which a 1 kHz tick cannot
        spend), and a view busy with its lock is not waited for (retried next tick)."""
        if self._sync is None:
            return
        t0 = time.perf_counter()
        taken = self._sync(self.u.data, blocking=False)
        self._publish_due = not taken and self.view.is_running()
        self.publish_skips = self._sync.skipped
        self._publish_s.append(time.perf_counter() - t0)

    # -- running ----------------------------------------------------------------------------------

    def run(self, ticks: int | None = None, duration: float | None = None) -> dict:
        """Run ``ticks`` ticks (or ``duration`` s of simulated time; or until :meth:`stop`) in
        the calling thread; returns :meth:`stats`."""
        n = ticks if ticks is not None else (None if duration is None
                                             else int(round(duration * self.rate)))
        period = self.period
        old = sys.getswitchinterval()
        if self.realtime:
            sys.setswitchinterval(min(old, 2e-4))
        starts, ends, deadlines = self._starts, self._ends, self._deadlines
        clock = time.perf_counter
        try:
            k = 0
            deadline = clock()
            while not self._stop.is_set() and (n is None or k < n):
                if self.realtime:
                    now = clock()
                    if now - deadline > self.max_lag:           # too far behind: restart
                        deadline = now
                        self.resyncs += 1
                    wait = deadline - now
                    if wait > 4e-4:
                        time.sleep(wait - 3e-4)
                    while clock() < deadline:
                        pass
                t0 = clock()
                self.tick()
                t1 = clock()
                starts.append(t0)
                ends.append(t1)
                deadlines.append(deadline)
                if len(starts) > 2_000_000:
                    del starts[:1_000_000], ends[:1_000_000], deadlines[:1_000_000]
                deadline += period
                k += 1
        finally:
            if self.realtime:
                sys.setswitchinterval(old)
        return self.stats()

    def start(self, ticks: int | None = None, duration: float | None = None) -> "HapticLoop":
        """Run the loop in its own thread ("mjbem-physics"); :meth:`stop` or :meth:`join` it."""
        if self._thread is not None and self._thread.is_alive():
            raise RuntimeError("the loop is already running")
        self._stop.clear()
        self._error = None

        def main():
            try:
                self.run(ticks, duration)
            except BaseException as e:                   # reported by join() / stop()
                self._error = e

        self._thread = threading.Thread(target=main, name="mjbem-physics", daemon=True)
        self._thread.start()
        return self

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def join(self, timeout: float | None = None) -> dict:
        """Wait for the loop's thread to end (at most ``timeout`` s); re-raises its error;
        returns :meth:`stats`."""
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                raise TimeoutError(f"the physics loop did not end within {timeout} s")
        if self._error is not None:
            e, self._error = self._error, None
            raise RuntimeError(f"the physics loop failed: {e!r}") from e
        return self.stats()

    def stop(self, timeout: float = 5.0) -> dict:
        """Stop the loop's thread (idempotent) and return :meth:`stats`."""
        self._stop.set()
        return self.join(timeout)

    # -- what it achieved -------------------------------------------------------------------------

    def reset_stats(self) -> None:
        """Forget the timings so far (e.g. after a warm-up); not while the loop runs."""
        if self.running:
            raise RuntimeError("reset_stats() while the loop runs")
        for v in (self._starts, self._ends, self._deadlines, self._publish_s):
            v.clear()
        self.resyncs = 0

    def stats(self, window: int | None = None) -> dict:
        """The loop's rate and jitter over the ticks run (wall clock, ``perf_counter``); over
        the last ``window`` ticks only where given. Safe to call while the loop runs.

        Returns
        -------
        dict
            ``ticks``; ``wall_s``; ``rate_hz`` (target); ``achieved_hz`` (ticks per second of
            wall time between the first and the last tick's start); ``period_error_us``
            (p50 / p99 / max of ``|t[k+1] - t[k] - 1/rate|``, tick starts); ``lag_us``
            (p50 / p99 / max of how late a tick started after its deadline; real time only);
            ``tick_us`` (p50 / p99 / max of a tick's own duration: device read, physics,
            feedback, publishing); ``overruns`` (ticks longer than the period); ``resyncs``
            (schedule restarts after falling ``max_lag`` behind); ``publish_us`` (p50 / p99 of
            handing the view a copy); ``view_fps`` (the view's frame rate, if any).
        """
        def pct(x):
            if len(x) == 0:
                return {"p50": float("nan"), "p99": float("nan"), "max": float("nan")}
            x = np.asarray(x) * 1e6
            return {"p50": float(np.percentile(x, 50)), "p99": float(np.percentile(x, 99)),
                    "max": float(x.max())}

        n = len(self._deadlines)                     # appended last in a tick
        lo = 0 if window is None else max(0, n - int(window))
        s, e, dl = (np.asarray(v[lo:n], dtype=float)
                    for v in (self._starts, self._ends, self._deadlines))
        n = min(len(s), len(e), len(dl))
        s, e, dl = s[:n], e[:n], dl[:n]
        pub = np.asarray(self._publish_s[-(window or len(self._publish_s)):], dtype=float)
        span = float(s[-1] - s[0]) if n > 1 else 0.0
        out = {"ticks": int(self.ticks), "wall_s": float(e[-1] - s[0]) if n else 0.0,
               "rate_hz": self.rate, "achieved_hz": (n - 1) / span if span > 0 else float("nan"),
               "period_error_us": pct(np.abs(np.diff(s) - self.period)),
               "lag_us": pct(s - dl) if self.realtime else pct([]),
               "tick_us": pct(e - s), "overruns": int(np.sum(e - s > self.period)),
               "resyncs": int(self.resyncs), "publish_us": pct(pub),
               "publish_skips": int(self.publish_skips)}
        if self.view is not None and hasattr(self.view, "frame_rate"):
            out["view_fps"] = float(self.view.frame_rate())
            out["view_frames"] = int(self.view.frames)
        return out

    @staticmethod
    def format_stats(st: dict) -> str:
        """One line of :meth:`stats`."""
        pe, tk, lg = st["period_error_us"], st["tick_us"], st["lag_us"]
        line = (f"{st['ticks']} ticks in {st['wall_s']:.2f} s: {st['achieved_hz']:.1f} Hz "
                f"(target {st['rate_hz']:.0f}); period error p50 {pe['p50']:.0f} us, p99 "
                f"{pe['p99']:.0f} us, max {pe['max']:.0f} us; lag p99 {lg['p99']:.0f} us; tick "
                f"p50 {tk['p50']:.0f} us, p99 {tk['p99']:.0f} us; overruns {st['overruns']}, "
                f"resyncs {st['resyncs']}")
        if "view_fps" in st:
            line += f"; view {st['view_fps']:.1f} fps ({st['view_frames']} frames)"
        return line

