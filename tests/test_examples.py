"""Every example runs briefly (``--quick``) and writes what it promises."""

import runpy
import sys

import numpy as np

import pytest

EXAMPLES = "examples"


def run_example(name, *args, monkeypatch):
    monkeypatch.setattr(sys, "argv", [name, *args])
    return runpy.run_path(f"{EXAMPLES}/{name}", run_name="not_main")


@pytest.mark.slow      # several seconds: the full run only
def test_paper_figures(tmp_path, monkeypatch):
    pytest.importorskip("matplotlib")
    module = run_example("paper_figures.py", monkeypatch=monkeypatch)
    written = module["main"](["--quick", "--out", str(tmp_path)])
    assert written, "no figure written"
    for path in written:
        assert path.exists() and path.stat().st_size > 10_000, path
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_static_demo(capsys, monkeypatch):
    module = run_example("static_press.py", monkeypatch=monkeypatch)
    summary = module["run"](frequency=5)
    out = capsys.readouterr().out
    assert "static demo" in out and "runtime step" in out
    assert summary["max_displacement_m"] > 0
    # A 1 N press on a 100 kPa, 10 cm body: local stiffness of order 2 a E / (1 - nu^2) with a
    # mask radius a of a few mm, i.e. hundreds to a few thousand N/m.
    assert 100 < summary["stiffness_N_per_m"] < 1e4, summary


# --- the environments' examples (issue 5) ------------------------------------------------------


def test_scripted_palpation(tmp_path, monkeypatch):
    pytest.importorskip("gymnasium")
    pytest.importorskip("matplotlib")
    module = run_example("scripted_palpation.py", monkeypatch=monkeypatch)
    written = module["main"](["--quick", "--out", str(tmp_path)])
    csv_path, png = written
    rows = csv_path.read_text().splitlines()
    assert rows[0].startswith("time_s,") and len(rows) > 50
    forces = [float(r.split(",")[7]) for r in rows[1:]]
    assert max(forces) > 0.5, "the probe never pressed"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_render_episode(tmp_path, monkeypatch):
    pytest.importorskip("gymnasium")
    pytest.importorskip("imageio_ffmpeg")
    from mjbem.envs.video import gl_available

    ok, why = gl_available()
    if not ok:
        pytest.skip(f"no GL backend: {why}")
    module = run_example("render_episode.py", monkeypatch=monkeypatch)
    video, strip = module["main"](["--quick", "--out", str(tmp_path)])
    import imageio.v2 as iio

    frames = [f for f in iio.get_reader(str(video))]
    assert len(frames) == 21 and frames[0].shape == (240, 480, 3)   # frame + force plot
    assert strip.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_teleop_headless(monkeypatch):
    pytest.importorskip("gymnasium")
    import mujoco

    from mjbem.surfaces.projector import Projector

    module = run_example("teleop.py", monkeypatch=monkeypatch)
    result = module["main"](["--quick"])
    assert result["forces"].shape == (120, 3)
    # The same scripted press, followed step by step: the 2.5 mm tip's depth into the organ's
    # true (fine) surface (the servo overshoots the device's 0.3 mm, and the 2 mm circle then
    # moves the tip over the sloping surface: at the seed-0 site, 24 degrees off level, the
    # depth reaches 1.6 mm; under 0.8 R keeps it in Hertz's range) and the force fed back. At the peak the force is Hertz's F = 4/3 E* sqrt(R) d^1.5 at that depth
    # (the task's own E and nu), less the liver's compliance in series (a few per cent) and the
    # step's lag: between 0.7 and 1.05 of it. A force from the contact points' depth instead of
    # the tool's (0.032 N here before the apex row: 0.19 of it), the handle, the pressure mask's
    # 2 cm patch or a wrong modulus scale falls outside.
    device = module["ScriptedDevice"](lambda t: (np.zeros(3), 1.0))
    example = module["TeleopExample"]("mjbem/Palpation-v0", device, 0)
    u = example.env.unwrapped
    device.trajectory = module["press_and_circle"](module["press_goal"](u),
                                                   reach=min(2.0, 0.5 * 120 * u.control_dt))
    cp = next(iter(u.plugin.organs.values())).coupling
    fine = cp.organ.surfaces.fine
    projector = Projector(np.asarray(fine.vertices), np.asarray(fine.faces))
    tip = next(g for g in range(u.model.ngeom) if u.model.geom_type[g] == mujoco.mjtGeom.mjGEOM_SPHERE
               and u.model.geom_bodyid[g] == cp.instruments[0].root)
    R = float(u.model.geom_size[tip][0])
    forces, depths = [], []
    for _ in range(120):
        forces.append(float(np.linalg.norm(example.step())))
        centre = cp.to_organ(u.data.geom_xpos[tip][None])
        depths.append(R - float(np.linalg.norm(projector.closest(centre)[0][0] - centre[0])))
    k = int(np.argmax(forces))
    material = cp.organ.material
    E_star = material.young_modulus / (1.0 - material.poisson_ratio**2)
    hertz = 4.0 / 3.0 * E_star * np.sqrt(R) * max(depths[k], 0.0) ** 1.5
    assert 0.2e-3 < depths[k] < 0.8 * R, depths[k]
    assert 0.7 * hertz < forces[k] < 1.05 * hertz, (forces[k], hertz, depths[k])


def test_teleop_device_interface():
    """Pose in, force out: a device's position moves the tip; the organ's force comes back."""
    pytest.importorskip("gymnasium")
    import mjbem.envs
    from mjbem.envs.teleop import DeviceState, Teleoperation

    class Recorder:
        def __init__(self):
            self.p, self.forces = np.zeros(3), []

        def read(self):
            return DeviceState(self.p.copy())

        def feedback(self, force):
            self.forces.append(force)

    env = mjbem.envs.make("mjbem/Palpation-v0")
    env.reset(seed=0)
    device = Recorder()
    teleop = Teleoperation(env, device, scale=0.5)
    start = env.unwrapped.instruments[0].position(env.unwrapped.data)
    teleop.step()                                       # indexes the device: the tip stays
    assert np.array_equal(env.unwrapped.instruments[0].position(env.unwrapped.data), start)
    device.p[:] = [0.002, 0.0, 0.0]                     # 2 mm on the device: 1 mm in the world
    for _ in range(3):
        teleop.step()
    moved = env.unwrapped.instruments[0].position(env.unwrapped.data) - start
    assert np.allclose(moved, [0.001, 0, 0], atol=1e-9), moved
    assert len(device.forces) == 4


def test_train_policy(tmp_path, monkeypatch):
    pytest.importorskip("gymnasium")
    pytest.importorskip("stable_baselines3")
    pytest.importorskip("torch")
    module = run_example("train_policy.py", monkeypatch=monkeypatch)
    summary = module["main"](["--quick", "--out", str(tmp_path)])
    assert summary["timesteps"] == 256
    assert (tmp_path / "learning_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow  # the README's main job: a whole press-and-grasp episode on the 1200-vertex liver
def test_main_episode(tmp_path, capsys):
    """The README's main job: the scripted press-and-grasp episode on the liver scene, its force
    trace, and its video where GL exists."""
    from mjbem.episode import PRESS_DEPTH, run_press_and_grasp

    result = run_press_and_grasp(video=tmp_path / "episode.mp4", trace=tmp_path / "trace.csv")
    out = capsys.readouterr().out
    assert "per MuJoCo step" in out and "press: first contact" in out and "grasp:" in out, out
    phases = result["phases"]
    assert phases[-1] == "done", f"the script did not finish: ended in {phases[-1]!r}"
    probe = np.linalg.norm(result["probe_force"], axis=1)
    hold = probe[phases == "hold press"]
    # The press holds a mocap probe at a set depth: the BEM force is steady (no oscillation).
    assert hold.min() > 0.1 and np.ptp(hold) < 0.01 * hold.mean(), (hold.min(), np.ptp(hold))
    # The jaws take the tissue once both press it (closing, or as the lift brings the lower jaw
    # up to it), keep it through the rest of the lift, and let go when they open.
    grasped = result["grasped"]
    lift = grasped[phases == "lift"]
    assert lift[len(lift) // 4:].min() > 0, f"tissue not held while lifting: {lift}"
    assert grasped[phases == "back off"][-1] == 0, "tissue not let go after opening"
    grasper = np.linalg.norm(result["grasper_force"], axis=1)
    assert grasper[phases == "lift"].max() > 0.1 and grasper[-1] < 1e-6
    lines = (tmp_path / "trace.csv").read_text().splitlines()
    assert len(lines) == len(phases) + 1 and lines[0].startswith("time_s,probe_fx_N")
    # The held force is that of the 2.5 mm probe tip (and the equally wide shaft above it)
    # pressed PRESS_DEPTH into the liver (its organ.json: E = 100 kPa, nu = 0.48). A rigid
    # body of radius R touches the tissue over a patch no wider than R, so it is no stiffer
    # than a flat punch of radius R, F <= 2 R E* d; a sphere on a half-space gives Hertz's
    # 4/3 E* sqrt(R) d^1.5, and the liver's own compliance in series (the dome is 6 cm thick,
    # held at its ligaments) takes less than half of that. Between the two: 0.71-1.95 N. The
    # pressure mask (7.1 N), a depth or a modulus off by a factor of two falls outside.
    import json

    from mjbem.models import MODELS_DIR

    material = json.loads((MODELS_DIR / "liver" / "organ.json").read_text())["material"]
    e_star = material["young_modulus"] / (1 - material["poisson_ratio"] ** 2)
    R = 0.0025
    hertz = 4.0 / 3.0 * e_star * np.sqrt(R) * PRESS_DEPTH**1.5
    assert 0.5 * hertz < hold.mean() < 2.0 * R * e_star * PRESS_DEPTH, (hold.mean(), hertz)
    _check_video(result["video"])


@pytest.mark.slow  # a whole 200-step episode, rendered to video where GL exists
def test_env_episode(tmp_path, capsys):
    """``python -m mjbem --env ID``: one scripted palpation episode, its video where GL exists."""
    pytest.importorskip("gymnasium")
    from mjbem.envs.rollout import run_episode

    result = run_episode("mjbem/Palpation-v0", seed=0, video=tmp_path / "episode.mp4")
    out = capsys.readouterr().out
    assert "per-step timings" in out and "force" in out
    assert result["success"] and result["steps"] == 200
    _check_video(result["video"])


def _check_video(video):
    """Where a GL backend works an episode writes its video (an mp4 of some size); where none
    does it writes none (and says why)."""
    from mjbem.envs.video import gl_available

    ok, why = gl_available()
    if ok:
        assert video is not None and video.stat().st_size > 10_000, (video, why)
    else:
        assert video is None, (video, why)
