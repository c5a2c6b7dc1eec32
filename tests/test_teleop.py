"""Teleoperation at haptic rates: a scripted device through the 1 kHz physics loop in its own
thread, with an offscreen view drawing in another, gives the same forces as the same
trajectory run directly; frames are never torn; the keyboard / mouse device; the example."""

import runpy
import sys
import threading

import numpy as np

import pytest

pytest.importorskip("gymnasium")

import mjbem.envs  # noqa: E402
from mjbem.envs.teleop import HapticLoop, KeyboardDevice, ScriptedDevice  # noqa: E402

#: In the full run only (`-m "not slow"` leaves it out): real-time 1 kHz loops.
pytestmark = pytest.mark.slow

RATE = 1000.0
TICKS = 800                    # 0.8 s: 0.4 s to the contact point, then a 1 mm press


@pytest.fixture(scope="module")
def env():
    e = mjbem.envs.make("mjbem/Palpation-v0", timestep=1.0 / RATE, max_speed=0.1)
    yield e
    e.close()


def press(u):
    """Device trajectory (device frame = tip start): to 1 mm below the contact point in
    0.4 s, then hold."""
    task = u._task
    goal = task["contact"] - u.instruments[0].position(u.data) - 0.001 * task["normal"]
    return lambda t: (goal * min(t / 0.4, 1.0), 1.0)


class LoggingDevice(ScriptedDevice):
    """A scripted device that also logs, per tick, the state the physics thread fed back
    from: ``log[tick] = (time, mocap_pos, sensordata)``."""

    def __init__(self, trajectory, dt, data):
        super().__init__(trajectory, dt)
        self.data = data
        self.log = {}

    def feedback(self, force):
        super().feedback(force)
        d = self.data
        self.log[len(self.forces)] = (d.time, d.mocap_pos.copy(), d.sensordata.copy())


def offscreen_view(u, **kw):
    from mjbem.envs.viewer import OffscreenView

    try:
        return OffscreenView(u.model, width=96, height=72, fps=30, **kw)
    except RuntimeError as e:
        pytest.skip(f"no offscreen GL context here: {e}")


def test_threaded_loop_matches_direct_run(env):
    """The same trajectory, stepped in lockstep by simulated time: directly (no thread, no
    pacing, no view) and through the real-time loop thread with an offscreen view drawing at
    30 Hz on a third thread. The forces fed back are identical; the loop reports its rate."""
    u = env.unwrapped
    env.reset(seed=0)
    direct = ScriptedDevice(press(u), dt=1.0 / RATE)
    loop = HapticLoop(env, direct, rate=RATE, realtime=False)
    for _ in range(TICKS):
        loop.tick()
    F_direct = np.asarray(direct.forces)
    assert F_direct.shape == (TICKS, 3)
    n_contact = int((np.linalg.norm(F_direct, axis=1) > 1e-6).sum())
    assert n_contact > 100, f"the press touched on only {n_contact} ticks"
    assert 0.1 < np.linalg.norm(F_direct[-1]) < 10.0, F_direct[-1]

    env.reset(seed=0)
    view = offscreen_view(u)
    device = ScriptedDevice(press(u), dt=1.0 / RATE)
    try:
        loop = HapticLoop(env, device, rate=RATE, view=view)
        assert threading.current_thread() is threading.main_thread()
        loop.start(ticks=TICKS)
        st = loop.join(timeout=120)
        assert view.is_running() and view.failure is None, view.errors
        frames = view.frames
    finally:
        view.close()
    F = np.asarray(device.forces)
    np.testing.assert_array_equal(np.asarray(device.poses), np.asarray(direct.poses))
    np.testing.assert_allclose(F, F_direct, rtol=0, atol=1e-12)
    assert frames >= 1
    assert st["ticks"] == TICKS and st["achieved_hz"] > 0
    for key in ("period_error_us", "lag_us", "tick_us", "publish_us"):
        assert set(st[key]) == {"p50", "p99", "max"}
    print("\n" + HapticLoop.format_stats(st))


def test_frames_are_whole_ticks(env):
    """Every frame the view draws shows one tick's state: its time, instrument pose and sensor
    readings are those the physics thread had at the end of that tick (no torn copy)."""
    u = env.unwrapped
    env.reset(seed=1)
    device = LoggingDevice(press(u), 1.0 / RATE, u.data)
    seen, bad = [], []

    def on_frame(rgb, data, synced):
        if synced == 0:
            return
        k = int(round(data.time * RATE))
        rec = device.log.get(k)
        seen.append(k)
        if rec is None or rec[0] != data.time or not (
                np.array_equal(rec[1], data.mocap_pos) and np.array_equal(rec[2], data.sensordata)):
            bad.append(k)

    view = offscreen_view(u, on_frame=on_frame)
    try:
        loop = HapticLoop(env, device, rate=RATE, view=view, view_hz=200)
        loop.start(ticks=500).join(timeout=120)
    finally:
        view.close()
    assert len(seen) >= 1, "no frame drawn"
    assert not bad, f"{len(bad)} of {len(seen)} frames do not match a tick: {bad[:5]}"


def test_loop_checks_its_rate(env):
    with pytest.raises(ValueError, match="timestep"):
        HapticLoop(env, ScriptedDevice(lambda t: (np.zeros(3), 1.0)), rate=300.0)
    with pytest.raises(ValueError, match="rate"):
        HapticLoop(env, ScriptedDevice(lambda t: (np.zeros(3), 1.0)), rate=0.0)


def test_keyboard_mouse_device():
    d = KeyboardDevice(step=0.001, mouse_step=1e-4)
    d.on_key(262)                                       # right arrow: +x
    d.on_key(266)                                       # page up: +z
    assert np.allclose(d.read().position, [0.001, 0, 0.001])
    assert d.on_mouse(10, 0, 0, 0) is False             # no Ctrl: the camera's drag
    assert np.allclose(d.read().position, [0.001, 0, 0.001])
    assert d.on_mouse(10, -20, 0, KeyboardDevice.MOD_CONTROL) is True
    assert np.allclose(d.read().position, [0.002, 0.002, 0.001])
    assert d.on_mouse(0, 10, 1, KeyboardDevice.MOD_CONTROL) is True       # right drag: z
    assert np.allclose(d.read().position, [0.002, 0.002, 0.0])
    d.on_key(32)
    d.on_key(67)
    s = d.read()
    assert s.grip == 0.0 and s.engaged is False


def test_example_realtime(monkeypatch):
    """``examples/teleop.py --realtime``: the scripted press through the 1 kHz loop."""
    monkeypatch.setattr(sys, "argv", ["teleop.py"])
    module = runpy.run_path("examples/teleop.py", run_name="not_main")
    result = module["main"](["--realtime", "--seconds", "0.6"])
    assert result["forces"].shape == (600, 3)
    assert result["stats"]["ticks"] == 600 and result["stats"]["achieved_hz"] > 0


def test_organ_mesh_job_matches_the_scene(env):
    """The render mesh a view computes from a snapshot (off the physics thread) is the one the
    scene writes itself."""
    from mjbem.envs.viewer import organ_mesh_job

    u = env.unwrapped
    env.reset(seed=0)
    loop = HapticLoop(env, ScriptedDevice(press(u), dt=1.0 / RATE), rate=RATE, realtime=False)
    u.plugin.update_render_mesh(None)                  # the render transforms
    loop.run(ticks=600)                                # pressing: the organ is deformed
    h = next(h for h in u.plugin.organs.values() if h.mesh_id >= 0)
    m = u.model
    adr, n = m.mesh_vertadr[h.mesh_id], m.mesh_vertnum[h.mesh_id]
    nadr, nn = m.mesh_normaladr[h.mesh_id], m.mesh_normalnum[h.mesh_id]
    versions = {}
    job = organ_mesh_job(u.plugin, versions)
    assert callable(job) and versions[h.name] == h.version
    assert organ_mesh_job(u.plugin, versions) is None  # nothing moved since
    assert job()() == [h.mesh_id]
    ours = m.mesh_vert[adr:adr + n].copy(), m.mesh_normal[nadr:nadr + nn].copy()
    h.render_version.clear()
    u.plugin.update_render_mesh(None)
    np.testing.assert_allclose(ours[0], m.mesh_vert[adr:adr + n], rtol=0, atol=1e-6)
    np.testing.assert_allclose(ours[1], m.mesh_normal[nadr:nadr + nn], rtol=0, atol=1e-5)
    assert np.abs(ours[0] - m.mesh_vert[adr:adr + n]).max() < 1e-6
