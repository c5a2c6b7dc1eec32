"""The ``render_mode="human"`` viewer under a virtual X display (Xvfb), many times over.

Each check runs in a subprocess with its own display (``Xvfb -displayfd``: a free display
number) and ``MUJOCO_GL=glfw`` (the window needs GLFW; the rest of the suite renders with EGL):
a crash (segmentation fault), an ``exit`` from Xlib or a hang shows as the subprocess's exit
code or its timeout. Skipped, with the reason, where the ``Xvfb`` binary is absent.
"""

import os
import shutil
import subprocess
import sys
import textwrap
import time

import pytest

pytest.importorskip("glfw")

XVFB = shutil.which("Xvfb")
pytestmark = [pytest.mark.skipif(XVFB is None or not sys.platform.startswith("linux"),
                                reason="needs the Xvfb binary (apt-get install xvfb) on Linux"),
              pytest.mark.slow]   # Xvfb and 20 viewer cycles: the full run only

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def xdisplay():
    """A running Xvfb server: yields its ``DISPLAY`` string (``:N``)."""
    r, w = os.pipe()
    proc = subprocess.Popen([XVFB, "-displayfd", str(w), "-screen", "0", "1280x1024x24",
                             "-nolisten", "tcp"], pass_fds=(w,), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    os.close(w)
    number = b""
    deadline = time.monotonic() + 30
    try:
        import select

        while not number.endswith(b"\n") and time.monotonic() < deadline:
            ready, _, _ = select.select([r], [], [], 1.0)
            if ready:
                chunk = os.read(r, 64)
                if not chunk:
                    break
                number += chunk
        if not number.strip().isdigit():
            pytest.fail(f"Xvfb did not report a display number (exit code {proc.poll()})")
        yield f":{number.strip().decode()}"
    finally:
        os.close(r)
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def run_script(code: str, display: str, *args, timeout: float = 150.0):
    """Run ``code`` in a fresh interpreter on ``display``; returns (exit code, output)."""
    env = dict(os.environ, DISPLAY=display, MUJOCO_GL="glfw", PYTHONUNBUFFERED="1")
    env.pop("WAYLAND_DISPLAY", None)
    env.pop("PYOPENGL_PLATFORM", None)
    try:
        p = subprocess.run([sys.executable, "-W", "ignore::UserWarning", "-c", textwrap.dedent(code),
                            *map(str, args)], env=env, cwd=ROOT, capture_output=True, text=True,
                           timeout=timeout)
    except subprocess.TimeoutExpired as e:
        out = (e.stdout or b"").decode(errors="replace") if isinstance(e.stdout, bytes) else (e.stdout or "")
        pytest.fail(f"hung: no exit within {timeout} s; output so far:\n{out[-3000:]}")
    return p.returncode, p.stdout + p.stderr


# open / 30 steps / close, CYCLES times in one process; the last cycle optionally leaves the
# viewer open for the interpreter's exit to close.
CYCLES_SCRIPT = """
    import sys, time
    import numpy as np
    import mjbem.envs
    from mjbem.envs.viewer import x_errors

    cycles, leave_open = int(sys.argv[1]), sys.argv[2] == "1"
    env = mjbem.envs.make("mjbem/Palpation-v0", render_mode="human", width=160, height=120)
    rng = np.random.default_rng(0)
    frames = 0
    for c in range(cycles):
        env.reset(seed=c)                                   # opens the viewer
        v = env.unwrapped.viewer
        assert v is not None and v.is_running(), "viewer did not open"
        for _ in range(30):
            env.step(rng.uniform(-1, 1, env.action_space.shape))
        assert v.is_running() and v.failure is None, v.errors
        if c == 0:                                          # the window shows the scene
            img = v.capture(timeout=30)
            assert img is not None and img.shape == (120, 160, 3) and img.std() > 5, "blank"
        frames += v.frames
        if leave_open and c == cycles - 1:
            break
        t0 = time.perf_counter()
        env.close()
        env.close()                                         # idempotent
        dt = time.perf_counter() - t0
        assert dt < 5.0, f"close took {dt:.2f} s"
        assert not v.is_running()
    print(f"CYCLES {cycles} frames {frames} x_errors {len(x_errors())} glfw_errors "
          f"{[e for e in v.errors if e[0] != 'X']}", flush=True)
"""


def check_cycles(xdisplay, cycles, leave_open):
    rc, out = run_script(CYCLES_SCRIPT, xdisplay, cycles, int(leave_open))
    assert "Segmentation fault" not in out and rc == 0, f"exit code {rc}:\n{out[-3000:]}"
    assert f"CYCLES {cycles} frames" in out, out[-3000:]
    frames = int(out.split("frames ")[1].split()[0])
    assert frames > 0, out[-2000:]
    return out


def test_human_viewer_open_step_close_20_times(xdisplay):
    """20 open / 30 steps / close cycles in 2 processes (the second exits with its last viewer
    still open): both exit 0, neither hangs, the viewers draw and close within 5 s."""
    for k in range(2):
        check_cycles(xdisplay, 10, leave_open=k == 1)


@pytest.mark.slow
def test_human_viewer_soak_20_processes(xdisplay):
    """The issue's failure mode: 20 separate processes, each open / 30 steps / close / exit."""
    for k in range(20):
        check_cycles(xdisplay, 1, leave_open=k % 4 == 3)


X_ERROR_SCRIPT = """
    import ctypes, time
    import mujoco
    from mjbem.envs.viewer import Viewer, x_errors

    model = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size='.1'/></worldbody></mujoco>")
    v = Viewer(model, width=64, height=48, visible=False)
    t0 = time.perf_counter()
    while v.frames < 3 and time.perf_counter() - t0 < 30:
        time.sleep(0.01)
    assert v.frames >= 3, "no frames drawn"
    # an X protocol error (BadWindow): Xlib's default handler would print it and exit(1)
    x = ctypes.CDLL("libX11.so.6")
    x.XOpenDisplay.restype = ctypes.c_void_p
    x.XOpenDisplay.argtypes = [ctypes.c_char_p]
    x.XDestroyWindow.argtypes = [ctypes.c_void_p, ctypes.c_ulong]
    x.XSync.argtypes = [ctypes.c_void_p, ctypes.c_int]
    x.XCloseDisplay.argtypes = [ctypes.c_void_p]
    dpy = x.XOpenDisplay(None)
    x.XDestroyWindow(dpy, 0x7ffffff)
    x.XSync(dpy, 0)
    x.XCloseDisplay(dpy)
    errs = x_errors()
    assert errs and errs[0]["error_code"] == 3, errs                # 3: BadWindow
    assert v.is_running(), "the viewer stopped after an X error"
    f = v.frames
    time.sleep(0.3)
    assert v.frames > f, "the viewer stopped drawing"
    assert v.close() and v.close()
    print("XERROR-RECORDED", errs[0], flush=True)
"""


def test_x_error_is_recorded_not_fatal(xdisplay):
    rc, out = run_script(X_ERROR_SCRIPT, xdisplay, timeout=90)
    assert rc == 0 and "XERROR-RECORDED" in out, f"exit code {rc}:\n{out[-3000:]}"


GLFW_ERROR_SCRIPT = """
    import mujoco
    from mjbem.envs.viewer import Viewer

    model = mujoco.MjModel.from_xml_string("<mujoco><worldbody><geom size='.1'/></worldbody></mujoco>")
    for _ in range(2):                                      # and GLFW is free again after it
        try:
            Viewer(model, width=64, height=48)
        except RuntimeError as e:
            print("RAISED", e, flush=True)
        else:
            raise SystemExit("no error without a display")
"""


def test_glfw_error_reaches_python():
    """No X server at the display: the constructor raises ``RuntimeError`` with GLFW's message
    (the process does not exit), twice in a row."""
    rc, out = run_script(GLFW_ERROR_SCRIPT, ":987", timeout=60)
    assert rc == 0, f"exit code {rc}:\n{out[-3000:]}"
    assert out.count("RAISED") == 2 and "display" in out.lower(), out[-2000:]


def test_teleop_viewer_example(xdisplay):
    """``examples/teleop.py`` in the viewer: the 1 kHz physics thread, the window's thread and
    the main thread together, closed after 1.5 s; the loop's stats are printed."""
    code = """
        import runpy, sys
        sys.argv = ["teleop.py"]
        m = runpy.run_path("examples/teleop.py", run_name="not_main")
        st = m["main"](["--seconds", "1.5"])["stats"]
        assert st["ticks"] > 100 and st.get("view_frames", 0) > 0, st
        print("TELEOP-VIEWER-OK", flush=True)
    """
    rc, out = run_script(code, xdisplay, timeout=150)
    assert rc == 0 and "TELEOP-VIEWER-OK" in out, f"exit code {rc}:\n{out[-3000:]}"
    assert "ticks in" in out
