"""The main job's command line: the GL backend chosen before MuJoCo is imported, a help text a
new user can read, and per-step timings that leave out the steps numba compiled in."""

import os
import subprocess
import sys

import numpy as np
import pytest


def _run(code, **env_changes):
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY", "WAYLAND_DISPLAY")}
    env.update(env_changes)
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env,
                          timeout=300)


def test_headless_backend_is_chosen_before_mujoco_and_renders():
    # what `python -m mjbem` does first: choose, then import MuJoCo and render a frame
    out = _run("from mjbem.gl import select_backend; print(select_backend()); import os; "
               "print(os.environ.get('MUJOCO_GL')); from mjbem.envs.video import gl_available; "
               "print(gl_available())")
    assert out.returncode == 0, out.stderr
    choice, backend, available = out.stdout.strip().splitlines()[-3:]
    if backend == "None":
        pytest.skip(f"no offscreen GL library on this machine: {choice}")
    assert backend in ("egl", "osmesa") and backend in choice
    assert available.startswith("(True"), available   # a frame was rendered with it


def test_a_users_backend_is_kept():
    out = _run("from mjbem.gl import select_backend; print(select_backend())", MUJOCO_GL="osmesa")
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "MUJOCO_GL=osmesa (set by the user)"


def test_too_late_is_said():
    out = _run("import mujoco; from mjbem.gl import select_backend; print(select_backend())")
    assert out.returncode == 0, out.stderr
    assert "imported before" in out.stdout


def test_help_reads():
    out = subprocess.run([sys.executable, "-m", "mjbem", "--help"], capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    text = out.stdout
    assert "`" not in text                                    # no literal markup
    assert "MUJOCO_GL" in text                                # how rendering is chosen
    for env_id in ("mjbem/Palpation-v0", "mjbem/Retraction-v0", "mjbem/TraceForce-v0"):
        assert env_id in text
    assert "--seed SEED" in text and "reset seed" in text     # --seed says what it seeds


def test_compile_watch_counts_what_numba_compiles():
    from numba import njit

    from mjbem.compiling import CompileWatch

    @njit
    def fresh(x):               # a new function: compiled inside the block, not before
        return 2.0 * x + 1.0

    with CompileWatch() as watch:
        before = watch.seconds
        assert fresh(1.0) == 3.0
        compiled = watch.seconds - before
        fresh(2.0)                                            # compiled already: nothing more
        again = watch.seconds - before - compiled
    assert compiled > 0.0
    assert again == 0.0
    assert np.isfinite(watch.seconds)
