"""The main job: a scripted press-and-grasp episode on the liver scene (``python -m mjbem``).

The scene ``models/scenes/liver.xml`` (the liver held at its ligaments, a palpation probe above
its right lobe, a grasper in front of its thin inferior border) is stepped with plain MuJoCo
calls through :func:`mjbem.load_scene` / ``plugin.step()``, with instrument trajectories scripted
in time:

1. **press**: the probe (a mocap body) descends at ``DESCENT_SPEED`` until it touches, goes
   ``PRESS_DEPTH`` deeper, holds, and rises again;
2. **grasp**: the grasper (mocap shaft, jaw on a position servo) opens its jaws, advances over the
   liver's edge, closes (the plugin grasps the tissue both jaws squeeze), lifts ``LIFT``,
   holds, opens (the plugin lets go as the jaws open: the tissue settles onto the lower jaw),
   lowers the jaws by the lift (handing the tissue back) and backs off, while the liver recovers
   with its viscosity.

Every MuJoCo step records the force sensors (``liver_probe_force``, ``liver_grasper_force``),
the number of grasped surface points, and the plugin's timings (MuJoCo's step, the organ
update). The summary of the force trace and of the per-step timings is printed; the trace is
written as CSV, and the episode rendered to MP4 (force plot beside it) where MuJoCo has an
offscreen GL backend (``MUJOCO_GL=egl`` or ``osmesa`` on a headless machine).
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mjbem.compiling import CompileWatch
from mjbem.organ.sites import fine_surface, grasp_site

__all__ = ["Script", "run_press_and_grasp"]

#: Probe descent and press speed (m/s), depth beyond first contact (m), hold (s).
DESCENT_SPEED = 0.05
PRESS_SPEED = 0.01
PRESS_DEPTH = 0.003
PRESS_HOLD = 0.4
#: Grasper: jaw gap when open (m), jaw length (m, models/instruments/grasper.xml), how far the
#: jaws reach over the liver's inferior border (m), approach speed (m/s), closing time (s), lift
#: (m) and its speed (m/s), holds (s), recovery after release (s).
JAW_OPEN = 0.015
ADVANCE_SPEED = 0.05
CLOSE_TIME = 0.25
LIFT = 0.01
LIFT_SPEED = 0.02
GRASP_HOLD = 0.3
RECOVERY = 0.6
#: Lowering after the release stops once the grasper's force is down to this share of its value
#: when the lowering started (the tissue is back on its own; the organ's viscous lag does the rest).
LOWERED_FORCE = 0.002
#: The jaws count as open (the advance starts) within this of ``JAW_OPEN`` (m).
JAW_OPEN_TOLERANCE = 5e-4
#: Phases of the grasp, in order (:class:`Script`), and the phases in which it is held.
GRASP_PHASES = ("open", "advance", "close", "lift", "release", "lower", "back off")
#: With ``colour=True``: the displacement (m) at the colour map's top.
COLOUR_SCALE = 0.005
#: Video frame rate (frames per simulated second): one frame every 20 steps of 2 ms, so the
#: video plays in real time (and a software-GL frame costs ~55 ms: MuJoCo's mesh upload and render).
FPS = 25


@dataclass
class Script:
    """Time-scripted instrument targets for the liver scene (module docstring).

    Parameters
    ----------
    model, data : mujoco.MjModel, mujoco.MjData
    plugin : mjbem.plugin.scene.ScenePlugin
    press : bool
        Whether the probe presses first (False: the grasp alone, from the "open" phase).
    organ : str
        The organ the grasper takes (its border at the grasper's x).
    """

    model: object
    data: object
    plugin: object
    press: bool = True
    organ: str = "liver"

    def __post_init__(self):
        m = self.model
        self.probe = int(m.body("probe").mocapid[0])
        self.grasper = int(m.body("grasper").mocapid[0])
        self.jaw = int(m.actuator("grasper_open").id)
        self.jaw_qpos = int(m.jnt_qposadr[m.actuator_trnid[self.jaw, 0]])
        self.probe_start = self.data.mocap_pos[self.probe].copy()
        self.grasper_start = self.data.mocap_pos[self.grasper].copy()
        self.grasp_at = self.grasp_position()
        self.phase = "descend" if self.press else "open"
        self.phase_start = 0.0
        self.contact_z = None

    @property
    def coupling(self):
        return self.plugin.organs[self.organ].coupling

    def grasper_force(self) -> float:
        """|force| (N) of the organ on the grasper at the last step."""
        c = self.coupling
        k = [ins.name for ins in c.instruments].index("grasper")
        return float(np.linalg.norm(c.instrument_forces[k]))

    def grasp_position(self) -> np.ndarray:
        """Where the grasper's origin goes to grasp the liver's inferior border at the
        grasper's x (:func:`grasp_site` on the organ's fine surface, the same site on every
        coarse mesh), m, world."""
        v = np.asarray(self.plugin.surface(self.organ))
        free = ~self.plugin.organs[self.organ].organ.fixed
        return grasp_site(v, free, self.grasper_start[0], JAW_OPEN,
                          fine_surface(self.plugin, self.organ))[1]

    def _to(self, phase, t):
        self.phase, self.phase_start = phase, t

    def __call__(self, t: float, dt: float, probe_force: float) -> None:
        """Set the instrument targets for the step that starts at time ``t`` (s)."""
        d = self.data
        s = t - self.phase_start
        z = d.mocap_pos[self.probe, 2]
        if self.phase == "descend":
            d.mocap_pos[self.probe, 2] = z - DESCENT_SPEED * dt
            if probe_force > 0.0:
                self.contact_z = z
                self._to("press", t)
        elif self.phase == "press":
            d.mocap_pos[self.probe, 2] = max(z - PRESS_SPEED * dt, self.contact_z - PRESS_DEPTH)
            if z <= self.contact_z - PRESS_DEPTH:
                self._to("hold press", t)
        elif self.phase == "hold press" and s >= PRESS_HOLD:
            self._to("rise", t)
        elif self.phase == "rise":
            d.mocap_pos[self.probe, 2] = min(z + DESCENT_SPEED * dt, self.probe_start[2])
            if z >= self.contact_z + 0.02:
                self._to("open", t)
                d.ctrl[self.jaw] = JAW_OPEN
        elif self.phase == "open":                       # open the jaws before moving in
            d.ctrl[self.jaw] = JAW_OPEN
            if d.qpos[self.jaw_qpos] >= JAW_OPEN - JAW_OPEN_TOLERANCE or s >= 1.0:
                self._to("advance", t)
        elif self.phase == "advance":
            d.ctrl[self.jaw] = JAW_OPEN
            path = self.grasp_at - self.grasper_start
            reach = min(1.0, ADVANCE_SPEED * s / np.linalg.norm(path))
            d.mocap_pos[self.grasper] = self.grasper_start + reach * path
            if reach >= 1.0:
                self._to("close", t)
        elif self.phase == "close":
            d.ctrl[self.jaw] = JAW_OPEN * max(0.0, 1.0 - s / CLOSE_TIME)
            holding = bool(self.coupling.grasps)
            if (holding and s >= 0.05) or s >= CLOSE_TIME + 0.3:
                self.lift_start = d.mocap_pos[self.grasper].copy()
                self._to("lift", t)
        elif self.phase == "lift":
            d.mocap_pos[self.grasper, 2] = self.lift_start[2] + min(LIFT, LIFT_SPEED * s)
            if LIFT_SPEED * s >= LIFT + LIFT_SPEED * GRASP_HOLD:
                self._to("release", t)
        elif self.phase == "release":                    # open: the grip lets go as they open
            d.ctrl[self.jaw] = JAW_OPEN
            if s >= 0.1 and not self.coupling.grasping.active:
                self.lower_start = d.mocap_pos[self.grasper].copy()
                self.lower_force = self.lowest_force = self.grasper_force()
                self._to("lower", t)
        elif self.phase == "lower":                      # hand the lifted tissue back down
            f = self.grasper_force()
            self.lowest_force = min(self.lowest_force, f)
            # down by the lift at most, and only while the tissue still rests on the lower jaw:
            # once its load is handed back (or the other jaw starts pressing), back off
            unloaded = f <= LOWERED_FORCE * self.lower_force or f > self.lowest_force + 1e-3
            if not unloaded:
                d.mocap_pos[self.grasper, 2] = self.lower_start[2] - min(LIFT, LIFT_SPEED * s)
            if unloaded or LIFT_SPEED * s >= LIFT:
                self.release_pos = d.mocap_pos[self.grasper].copy()
                self._to("back off", t)
        elif self.phase == "back off":
            back = self.grasper_start - self.grasp_at
            d.mocap_pos[self.grasper] = self.release_pos + min(1.0, ADVANCE_SPEED * s / np.linalg.norm(back)) * back
            if s >= RECOVERY:
                self._to("done", t)


def _summary(name, values_s):
    v = np.asarray(values_s) * 1e6
    return f"  {name}: median {np.median(v):.0f} us, p90 {np.percentile(v, 90):.0f} us, max {v.max():.0f} us"


def run_press_and_grasp(scene=None, *, video="out/episode.mp4", trace="out/episode_forces.csv",
                        width: int = 480, height: int = 480, max_time: float = 8.0,
                        colour: bool = False, out=None) -> dict:
    """Run the scripted press-and-grasp episode and report it.

    Parameters
    ----------
    scene : path, optional
        An MJCF scene with a liver organ, a ``probe`` and a ``grasper`` (default
        ``models/scenes/liver.xml``).
    video : path or None
        MP4 to write (skipped, with the reason, where there is no GL backend).
    trace : path or None
        CSV of the force trace: time (s), probe force xyz (N), grasper force xyz (N), grasped
        points, phase.
    width, height : int
        Video frame size (pixels); the force plot is added beside it.
    max_time : float
        Simulated time limit (s).
    colour : bool
        Colour the liver in the video by its displacement (up to :data:`COLOUR_SCALE`), with a
        colour bar in the force plot.
    out : file, optional
        Where the report goes (default: the current ``sys.stdout``).

    Returns
    -------
    dict
        ``times`` (k,), ``probe_force`` (k, 3), ``grasper_force`` (k, 3) (N), ``grasped`` (k,),
        ``phases`` (k,) str, ``mujoco_s`` and ``organs_s`` (k,) per-step seconds, ``video``,
        ``trace`` (paths or None).
    """
    out = sys.stdout if out is None else out
    import mujoco

    from mjbem.models import MODELS_DIR
    from mjbem.plugin.scene import load_scene

    scene = Path(scene) if scene is not None else MODELS_DIR / "scenes" / "liver.xml"
    model, data, plugin = load_scene(scene)
    script = Script(model, data, plugin)
    coupling = plugin.organs["liver"].coupling
    dt = float(model.opt.timestep)

    render, why = False, "no video asked"
    if video is not None:
        from mjbem.envs.video import gl_available

        render, why = gl_available()
    renderer = mujoco.Renderer(model, height, width) if render else None
    if renderer is not None and colour:
        plugin.colour_by_displacement("liver", COLOUR_SCALE)
    frames, frame_every = [], max(1, int(round(1.0 / (FPS * dt))))

    rows = []
    letting_go = []                   # per step: a grasp handing its load back (the release)
    t, k = 0.0, 0
    wall0 = time.perf_counter()
    with CompileWatch() as compiles:
        while script.phase != "done" and t < max_time:
            probe_f = np.linalg.norm(data.sensor("liver_probe_force").data)
            script(t, dt, probe_f)
            before = compiles.seconds
            plugin.step()
            t += dt
            rows.append((t, *data.sensor("liver_probe_force").data,
                         *data.sensor("liver_grasper_force").data,
                         int(coupling.stats.get("grasped", 0)), script.phase,
                         plugin.timings["mujoco"], plugin.timings["organs"],
                         compiles.seconds - before))
            letting_go.append(bool(coupling.grasping.releasing))
            if renderer is not None and k % frame_every == 0:
                plugin.update_render_mesh(renderer)
                renderer.update_scene(data, camera="laparoscope")
                frames.append(renderer.render().copy())
            k += 1
    wall = time.perf_counter() - wall0
    if renderer is not None:
        renderer.close()

    times = np.array([r[0] for r in rows])
    probe = np.array([r[1:4] for r in rows])
    grasper = np.array([r[4:7] for r in rows])
    grasped = np.array([r[7] for r in rows])
    phases = np.array([r[8] for r in rows])
    mujoco_s = np.array([r[9] for r in rows])
    organs_s = np.array([r[10] for r in rows])
    compile_s = np.array([r[11] for r in rows])
    for name, a in (("probe force", probe), ("grasper force", grasper)):
        if not np.all(np.isfinite(a)):
            raise RuntimeError(f"the episode produced a non-finite {name}")

    written_trace = _write_trace(trace, times, probe, grasper, grasped, phases)
    written_video = None
    if frames:
        from mjbem.envs.video import ForcePanel, side_by_side, write_video

        curves = {f"{name} |F| (N)": np.r_[0.0, np.linalg.norm(f, axis=1)[::frame_every]]
                  for name, f in (("probe", probe), ("grasper", grasper))}
        panel = ForcePanel(np.r_[0.0, times[::frame_every]], curves, height, width,
                           title="liver: force on each instrument",
                           colour_bar=COLOUR_SCALE if colour else None)
        written_video = write_video(video, (side_by_side(f, panel.frame(i + 1)) for i, f in enumerate(frames)),
                                    fps=FPS)

    _report(out, scene, model, times, probe, grasper, grasped, phases, np.array(letting_go, bool),
            mujoco_s, organs_s, compile_s,
            wall, k, written_trace, written_video, why, len(frames))
    return {"times": times, "probe_force": probe, "grasper_force": grasper, "grasped": grasped,
            "phases": phases, "mujoco_s": mujoco_s, "organs_s": organs_s,
            "video": written_video, "trace": written_trace}


def _write_trace(path, times, probe, grasper, grasped, phases):
    if path is None:
        return None
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w") as f:
        f.write("time_s,probe_fx_N,probe_fy_N,probe_fz_N,grasper_fx_N,grasper_fy_N,grasper_fz_N,"
                "grasped_points,phase\n")
        for i in range(len(times)):
            f.write(f"{times[i]:.4f}," + ",".join(f"{x:.6g}" for x in (*probe[i], *grasper[i]))
                    + f",{grasped[i]},{phases[i]}\n")
    return path


def _largest_step(F, rows) -> str:
    """The largest one-step change of the force (k, 3) into any of ``rows`` (bool), N."""
    d = np.linalg.norm(np.diff(F, axis=0), axis=1)[rows[1:]]
    return f"{d.max():.3f} N" if d.size else "-"


def _report_grasp(p, times, grasper, grasped, phases, letting_go) -> None:
    """The grasp's phases: approach and closing, held (lifting), letting go, after the release."""
    fg = np.linalg.norm(grasper, axis=1)
    idx = np.arange(len(fg))
    held = grasped > 0
    first = int(np.flatnonzero(held)[0])
    before = np.isin(phases, ("open", "advance", "close")) & (idx < first)
    lifted = held & (phases == "lift")
    p(f"  grasp: {grasped.max()} surface points grasped at {times[first]:.3f} s "
      f"({fg[first]:.3f} N at the capture; approach and closing: max {fg[before].max():.3f} N, "
      f"largest step {_largest_step(grasper, before)})")
    p(f"    while grasped: max grasper force {fg[held].max():.3f} N"
      + (f" (lifted {LIFT * 1e3:g} mm and held)" if lifted.any() else "")
      + f", largest step {_largest_step(grasper, held)}")
    go = np.flatnonzero(letting_go)
    if go.size:
        a, b = int(go[0]), int(go[-1])
        p(f"    release: from {times[a]:.3f} s the held {fg[a - 1]:.3f} N handed back as the jaws "
          f"open, over {(times[b] - times[a]) * 1e3:.0f} ms (largest step "
          f"{_largest_step(grasper, letting_go)})")
        after = idx > b
        if after.any():
            p(f"    after release: max grasper force {fg[after].max():.3f} N (the tissue on the "
              f"lower jaw, lowered back), largest step {_largest_step(grasper, after)}, "
              f"at the end {fg[-1]:.2e} N")
    elif not held[-1]:
        p(f"    released at {times[np.flatnonzero(held)[-1]]:.3f} s; grasper force at the end "
          f"{fg[-1]:.2e} N")


def _report(out, scene, model, times, probe, grasper, grasped, phases, letting_go, mujoco_s,
            organs_s, compile_s,
            wall, steps, trace, video, why, n_frames):
    p = lambda *a: print(*a, file=out)  # noqa: E731
    fp, fg = np.linalg.norm(probe, axis=1), np.linalg.norm(grasper, axis=1)
    p(f"mjbem main job: scripted press and grasp on {scene.name}, {steps} MuJoCo steps of "
      f"{model.opt.timestep * 1e3:g} ms ({times[-1]:.2f} s simulated, {wall:.2f} s wall clock)")
    hold = phases == "hold press"
    touch = np.flatnonzero(fp > 0)
    if touch.size:
        p(f"  press: first contact at {times[touch[0]]:.3f} s; {PRESS_DEPTH * 1e3:g} mm deeper: "
          f"max {fp.max():.3f} N" + (f", held at {fp[hold].mean():.3f} N (peak-to-peak "
                                     f"{np.ptp(fp[hold]):.2e} N)" if hold.any() else ""))
    else:
        p("  press: the probe never touched the liver")
    if grasped.max() > 0:
        _report_grasp(p, times, grasper, grasped, phases, letting_go)
    else:
        p(f"  grasp: nothing grasped (max grasper force {fg.max():.3f} N)")
    touching = (fp > 0) | (fg > 0)
    compiled = compile_s > 0
    later = ~compiled
    p(f"  per MuJoCo step ({compiled.sum()} steps compiled or loaded kernels, "
      f"{compile_s.sum():.2f} s of numba: left out):")
    p(_summary("MuJoCo's own step", mujoco_s[later]))
    if (touching & later).any():
        p(_summary("organ update, instruments touching", organs_s[touching & later]))
    if (~touching & later).any():
        p(_summary("organ update, nothing touching", organs_s[~touching & later]))
    if trace is not None:
        p(f"  force trace: {trace}")
    if video is not None:
        p(f"  video: {video} ({n_frames} frames, {FPS} fps, force plot beside)")
    else:
        p(f"  video: not written ({why})")
