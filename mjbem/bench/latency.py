"""Step latency: the distribution of the plugin's step time, for a 1 kHz (haptic) loop.

``python -m mjbem.bench latency`` (``--quick`` for a smoke test, ``--steps N`` per scenario)
times every ``plugin.step()`` (``time.perf_counter_ns`` around the whole call) over scripted,
looped instrument motions in each shipped scene (``models/scenes/liver.xml``,
``models/scenes/kidney.xml``) and prints, per scene and scenario, the median, p99, p99.9 and
max step time, the organ part beyond MuJoCo's own step (``plugin.timings["organs"]``), and the
fraction of steps with an instrument in contact. Scenarios (each looped until the step count is
reached, so that contacts start and end many times: the tail is at first contact):

``press``
    The probe (mocap) moves along its shaft at 5 cm/s from 5 mm above the organ to the surface,
    presses 3 mm deeper at 1 cm/s, holds 0.2 s, rises back to 5 mm above at 5 cm/s, waits 0.1 s;
    repeat. The surface is found once, untimed, by lowering the probe until it feels a force
    (the main job's :class:`mjbem.episode.Script` descent).
``grasp``
    The grasper (mocap shaft, jaw servo ``grasper_open``) advances with open jaws from 1 cm
    short of the liver's inferior border (:func:`mjbem.organ.sites.grasp_site`) over it, closes
    (ramp 0.25 s), lifts 1 cm at 2 cm/s, holds 0.3 s, opens (0.1 s), backs off to its start and
    waits 0.3 s for the tissue to recover; repeat (the main job's grasp, shortened).
``strike``
    The probe moves at 1 m/s (2 mm per 2 ms step) from 6 mm above the surface to 4 mm into it,
    holds 0.1 s, rises at 5 cm/s, waits 0.1 s; repeat.

Before each scenario is timed it runs once, untimed (one full cycle after finding the surface:
numba kernels compiled or loaded from their cache, the BEM operators loaded, every branch of
the cycle taken once). Rendering is excluded from the step times; a short separate measurement
(``--frames``) times what one rendered frame adds: ``plugin.update_render_mesh(renderer)``, then
``renderer.update_scene`` and ``renderer.render`` of a 480x480 offscreen frame (EGL, or OSMesa,
chosen by :func:`mjbem.gl.select_backend` where ``MUJOCO_GL`` is unset), while the probe presses.

Where the tail comes from: every step's parts are recorded (``plugin.timings``: MuJoCo and the
organs; per organ ``organs[name].coupling.timings`` and ``organs[name].timings``), with the
script's phase, the number of contact points (active + grasped, ``coupling.stats``), the steps
since the contact began, numba compilations (``numba:compiler_lock`` events) and Python garbage
collections (:data:`gc.callbacks`) that ran inside the step. The worst steps are listed with the
part that dominated them, and the steps above p99 are summarised by phase, by contact onset and
by cause.

Targets (issue 13), on an idle machine: median <= 200 us, p99 <= 600 us, max <= 1 ms in every
scene (the verdict column checks the wall-clock figures). A shared or loaded machine preempts the
process at random, and a preemption's milliseconds land in whichever part of the step was
running: the wall-clock p99.9 and max then measure the machine, not the plugin. Two columns
tell them apart: the CPU time of each step (``time.process_time_ns``: what the process itself
ran, without the time it was off the CPU), and with ``--repeat R`` the per-step minimum over R
runs of the same steps (the motion and the plugin are deterministic; a preemption seldom hits
the same step twice), whose worst steps are the plugin's own tail.
"""

from __future__ import annotations

import argparse
import gc
import os
import time

import numpy as np

from mjbem.models import MODELS_DIR

SCENES = {"liver": MODELS_DIR / "scenes" / "liver.xml",
          "kidney": MODELS_DIR / "scenes" / "kidney.xml"}
SCENARIOS = ("press", "grasp", "strike")
#: Targets of the issue (us): median, p99, max.
TARGETS_US = {"median": 200.0, "p99": 600.0, "max": 1000.0}
DEFAULT_STEPS = 20000
QUICK_STEPS = 2000
DEFAULT_FRAMES = 200
QUICK_FRAMES = 20
FRAME_SIZE = 480

# press / strike (m, m/s, s) --------------------------------------------------------------------
SEEK_SPEED = 0.05          # lowering the probe to find the surface (untimed)
APPROACH_SPEED = 0.05
PRESS_SPEED = 0.01
PRESS_DEPTH = 0.003
PRESS_CLEAR = 0.005        # above the surface between presses
PRESS_HOLD = 0.2
WAIT = 0.1                 # out of contact between cycles
STRIKE_SPEED = 1.0
STRIKE_CLEAR = 0.006
STRIKE_DEPTH = 0.004
STRIKE_HOLD = 0.1
RISE_SPEED = 0.05
# grasp --------------------------------------------------------------------------------------
JAW_OPEN = 0.015
GRASP_STAGING = 0.01       # m short of the grasp site along the approach
ADVANCE_SPEED = 0.05
CLOSE_TIME = 0.25
LIFT = 0.01
LIFT_SPEED = 0.02
GRASP_HOLD = 0.3
OPEN_TIME = 0.1
BACK_SPEED = 0.05
RECOVER = 0.3

#: Steps from the first contact step counted as "at contact onset".
ONSET_STEPS = 3


# --------------------------------------------------------------------------------------------
# scripted motions
# --------------------------------------------------------------------------------------------


def _sensor_adrs(model, instrument):
    """Addresses of the ``<organ>_<instrument>_force`` sensors (one per organ touching it)."""
    import mujoco

    out = []
    for s in range(model.nsensor):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SENSOR, s) or ""
        if name.endswith(f"_{instrument}_force"):
            out.append(int(model.sensor_adr[s]))
    return out


def _felt(data, adrs) -> bool:
    sd = data.sensordata
    return any(sd[a] != 0.0 or sd[a + 1] != 0.0 or sd[a + 2] != 0.0 for a in adrs)


class _Cycle:
    """A looped motion: ``setup()`` (untimed: find the surface, go to the cycle's start), then
    ``next()`` before each step sets the instrument targets and returns the phase index. The
    phases are :attr:`PHASES`; :attr:`cycles` counts completed cycles."""

    PHASES: tuple = ()

    def __init__(self, model, data, plugin):
        self.model, self.data, self.plugin = model, data, plugin
        self.dt = float(model.opt.timestep)
        self.cycles = 0
        self.phase = 0
        self.k = 0              # steps in the current phase

    def _to(self, phase):
        self.phase, self.k = phase, 0

    def _wrap(self):
        self.cycles += 1
        self._to(0)


class _ProbeCycle(_Cycle):
    """The probe along its shaft (``-z`` of its body), positions ``s`` (m) along that line from
    its start; ``s_c`` is where it first felt the organ."""

    def __init__(self, model, data, plugin):
        super().__init__(model, data, plugin)
        self.mocap = int(model.body("probe").mocapid[0])
        if self.mocap < 0:
            raise ValueError("the probe is not a mocap body")
        self.adrs = _sensor_adrs(model, "probe")
        self.start = data.mocap_pos[self.mocap].copy()
        R = np.zeros(9)
        import mujoco

        mujoco.mju_quat2Mat(R, data.mocap_quat[self.mocap])
        self.axis = -R.reshape(3, 3)[:, 2]
        self.s = 0.0
        self.s_c = None

    def _put(self, s):
        self.s = s
        self.data.mocap_pos[self.mocap] = self.start + s * self.axis

    def setup(self):
        """Lower the probe until it feels the organ (untimed), then back to the cycle start."""
        step = SEEK_SPEED * self.dt
        for _ in range(int(1.0 / step)):
            self._put(self.s + step)
            self.plugin.step()
            if _felt(self.data, self.adrs):
                self.s_c = self.s
                break
        else:
            raise RuntimeError("the probe never touched an organ")
        # back out slowly (no jump: a jump out of the organ is fine, but keep it a motion)
        clear = self.s_c - self.clearance
        while self.s > clear:
            self._put(max(clear, self.s - RISE_SPEED * self.dt))
            self.plugin.step()
        for _ in range(int(round(WAIT / self.dt))):
            self.plugin.step()
        self._to(0)


class PressCycle(_ProbeCycle):
    PHASES = ("approach", "press", "hold", "rise", "wait")
    clearance = PRESS_CLEAR

    def next(self):
        dt, s_c = self.dt, self.s_c
        p = self.phase
        if p == 0:                               # approach the surface
            self._put(min(self.s + APPROACH_SPEED * dt, s_c))
            if self.s >= s_c:
                self._to(1)
        elif p == 1:                             # press 3 mm deeper
            self._put(min(self.s + PRESS_SPEED * dt, s_c + PRESS_DEPTH))
            if self.s >= s_c + PRESS_DEPTH:
                self._to(2)
        elif p == 2:
            if self.k * dt >= PRESS_HOLD:
                self._to(3)
        elif p == 3:                             # rise to 5 mm above
            self._put(max(self.s - RISE_SPEED * dt, s_c - PRESS_CLEAR))
            if self.s <= s_c - PRESS_CLEAR:
                self._to(4)
        elif self.k * dt >= WAIT:
            self._wrap()
        self.k += 1
        return self.phase


class StrikeCycle(_ProbeCycle):
    PHASES = ("strike", "hold", "rise", "wait")
    clearance = STRIKE_CLEAR

    def next(self):
        dt, s_c = self.dt, self.s_c
        p = self.phase
        if p == 0:                               # 1 m/s to 4 mm deep
            self._put(min(self.s + STRIKE_SPEED * dt, s_c + STRIKE_DEPTH))
            if self.s >= s_c + STRIKE_DEPTH:
                self._to(1)
        elif p == 1:
            if self.k * dt >= STRIKE_HOLD:
                self._to(2)
        elif p == 2:
            self._put(max(self.s - RISE_SPEED * dt, s_c - STRIKE_CLEAR))
            if self.s <= s_c - STRIKE_CLEAR:
                self._to(3)
        elif self.k * dt >= WAIT:
            self._wrap()
        self.k += 1
        return self.phase


class GraspCycle(_Cycle):
    """The grasper on the liver's inferior border (both scenes have the liver and a grasper)."""

    PHASES = ("advance", "close", "lift", "open", "back off", "recover")

    def __init__(self, model, data, plugin, organ="liver"):
        super().__init__(model, data, plugin)
        from mjbem.organ.sites import fine_surface, grasp_site

        self.mocap = int(model.body("grasper").mocapid[0])
        self.jaw = int(model.actuator("grasper_open").id)
        self.organ = organ
        self.start = data.mocap_pos[self.mocap].copy()
        v = np.asarray(plugin.surface(organ))
        free = ~np.asarray(plugin.organs[organ].organ.fixed)
        self.site = grasp_site(v, free, self.start[0], JAW_OPEN, fine_surface(plugin, organ))[1]
        path = self.site - self.start
        self.staging = self.site - GRASP_STAGING * path / np.linalg.norm(path)
        self.grasped_cycles = 0
        self._grasped = False

    def _move(self, a, b, speed, s):
        """Position at time ``s`` on the segment a -> b at ``speed``; whether it arrived."""
        length = float(np.linalg.norm(b - a))
        f = 1.0 if length == 0 else min(1.0, speed * s / length)
        self.data.mocap_pos[self.mocap] = a + f * (b - a)
        return f >= 1.0

    def _holding(self):
        return bool(getattr(self.plugin.organs[self.organ].coupling, "grasps", ()))

    def setup(self):
        """Open the jaws and move to the staging point (untimed)."""
        d = self.data
        d.ctrl[self.jaw] = JAW_OPEN
        k = 0
        while not self._move(self.start, self.staging, ADVANCE_SPEED, k * self.dt):
            self.plugin.step()
            k += 1
        for _ in range(int(round(RECOVER / self.dt))):
            self.plugin.step()
        self._to(0)

    def next(self):
        d, dt = self.data, self.dt
        s = self.k * dt
        p = self.phase
        if p == 0:
            d.ctrl[self.jaw] = JAW_OPEN
            if self._move(self.staging, self.site, ADVANCE_SPEED, s):
                self._to(1)
        elif p == 1:
            d.ctrl[self.jaw] = JAW_OPEN * max(0.0, 1.0 - s / CLOSE_TIME)
            holding = self._holding()
            if (holding and s >= 0.05) or s >= CLOSE_TIME + 0.3:
                self._grasped = holding
                self.lift_start = d.mocap_pos[self.mocap].copy()
                self._to(2)
        elif p == 2:
            d.mocap_pos[self.mocap, 2] = self.lift_start[2] + min(LIFT, LIFT_SPEED * s)
            if s >= LIFT / LIFT_SPEED + GRASP_HOLD:
                self._to(3)
        elif p == 3:
            d.ctrl[self.jaw] = JAW_OPEN
            if s >= OPEN_TIME:
                self.release_pos = d.mocap_pos[self.mocap].copy()
                self._to(4)
        elif p == 4:
            if self._move(self.release_pos, self.staging, BACK_SPEED, s):
                self._to(5)
        elif s >= RECOVER:
            self.grasped_cycles += int(self._grasped)
            self._wrap()
        self.k += 1
        return self.phase


CYCLES = {"press": PressCycle, "grasp": GraspCycle, "strike": StrikeCycle}


# --------------------------------------------------------------------------------------------
# what happens inside a step
# --------------------------------------------------------------------------------------------


class _InsideStep:
    """Numba compilations (:class:`mjbem.compiling.CompileWatch`) and Python garbage
    collections, in seconds, while a block runs (listeners installed for the whole measurement;
    :meth:`take` reads and clears them)."""

    def __init__(self):
        from mjbem.compiling import CompileWatch

        self._compiles = CompileWatch()
        self._compiled = 0.0
        self.gc_s = 0.0
        self.gc_gen = -1
        self._g_start = 0.0

    def _gc(self, phase, info):
        if phase == "start":
            self._g_start = time.perf_counter()
        else:
            self.gc_s += time.perf_counter() - self._g_start
            self.gc_gen = max(self.gc_gen, int(info.get("generation", 0)))

    def __enter__(self):
        gc.callbacks.append(self._gc)
        self._compiles.__enter__()
        return self

    def __exit__(self, *exc):
        gc.callbacks.remove(self._gc)
        self._compiles.__exit__(*exc)
        return False

    def take(self):
        compile_s = self._compiles.seconds - self._compiled
        self._compiled = self._compiles.seconds
        out = (compile_s, self.gc_s, self.gc_gen)
        self.gc_s, self.gc_gen = 0.0, -1
        return out


class _Parts:
    """Columns for the parts of ``plugin.timings`` (flattened: ``mujoco``, ``organs``, and per
    organ ``NAME/part`` for its coupling's and handle's timings), grown as parts appear."""

    def __init__(self, n):
        self.n = n
        self.names = []
        self.col = {}
        self.values = np.zeros((n, 0))

    def _column(self, key):
        c = self.col.get(key)
        if c is None:
            c = self.col[key] = len(self.names)
            self.names.append(key)
            self.values = np.concatenate([self.values, np.zeros((self.n, 1))], axis=1)
        return c

    def record(self, i, plugin):
        col = self.col
        for key, s in plugin.timings.items():
            c = col.get(key)
            if c is None:
                c = self._column(key)
            self.values[i, c] = s
        for name, h in plugin.organs.items():
            for source in (getattr(h.coupling, "timings", None), getattr(h, "timings", None)):
                if source:
                    for key, s in source.items():
                        c = col.get((name, key))
                        if c is None:
                            c = self._column((name, key))
                        self.values[i, c] = s

    def label(self, key):
        return key if isinstance(key, str) else f"{key[0]}/{key[1]}"


def _contacts(plugin):
    """Contact points (active + grasped) over the organs, from ``coupling.stats``."""
    n = 0
    for h in plugin.organs.values():
        st = getattr(h.coupling, "stats", None) or {}
        n += int(st.get("active", 0)) + int(st.get("grasped", 0))
    return n


def _solve_stats(plugin):
    """Candidates, active-set iterations and capacitance-matrix rebuilds (organs that solved
    a contact without reusing the matrix) over the organs, from ``coupling.stats``."""
    cand = iters = rebuilt = 0
    for h in plugin.organs.values():
        st = getattr(h.coupling, "stats", None) or {}
        c = int(st.get("candidates", 0))
        cand += c
        iters += int(st.get("iterations", 0))
        rebuilt += int(c > 0 and not st.get("matrix_reused", True))
    return cand, iters, rebuilt


def _touching(plugin):
    for h in plugin.organs.values():
        f = getattr(h.coupling, "instrument_forces", None)
        if f is not None and np.any(f):
            return True
    return False


def run_scenario(model, data, plugin, scenario, steps):
    """Reset, warm up (the scenario once, untimed), then time ``steps`` steps of it.

    Returns a dict of per-step arrays: ``total_ns``, ``mujoco_s``, ``organs_s``, ``phase``,
    ``cycle``, ``contacts``, ``touching``, ``onset`` (steps since the contact began, -1 out of
    contact), ``compile_s``, ``gc_s``, ``gc_gen``, the ``parts`` (:class:`_Parts`), and the
    ``phases`` names, ``cycles``, ``grasped_cycles`` (grasp only)."""
    plugin.reset()
    cycle = CYCLES[scenario](model, data, plugin)
    cycle.setup()
    while cycle.cycles < 1:                    # warm-up: one full cycle, untimed
        cycle.next()
        plugin.step()
    first = cycle.cycles
    grasped0 = getattr(cycle, "grasped_cycles", 0)

    total = np.zeros(steps, np.int64)
    cpu = np.zeros(steps, np.int64)
    mj = np.zeros(steps)
    org = np.zeros(steps)
    phase = np.zeros(steps, np.int8)
    cyc = np.zeros(steps, np.int32)
    ncon = np.zeros(steps, np.int32)
    ncand = np.zeros(steps, np.int32)
    niter = np.zeros(steps, np.int32)
    rebuilt = np.zeros(steps, np.int8)
    touch = np.zeros(steps, bool)
    onset = np.full(steps, -1, np.int32)
    comp = np.zeros(steps)
    gcs = np.zeros(steps)
    gcg = np.full(steps, -1, np.int8)
    parts = _Parts(steps)
    clock, cpu_clock = time.perf_counter_ns, time.process_time_ns
    step = plugin.step
    since = -1
    with _InsideStep() as inside:
        for i in range(steps):
            phase[i] = cycle.next()
            inside.take()
            c0 = cpu_clock()
            t0 = clock()
            step()
            t1 = clock()
            c1 = cpu_clock()
            comp[i], gcs[i], gcg[i] = inside.take()
            total[i] = t1 - t0
            cpu[i] = c1 - c0
            tm = plugin.timings
            mj[i] = tm.get("mujoco", 0.0)
            org[i] = tm.get("organs", 0.0)
            parts.record(i, plugin)
            n = _contacts(plugin)
            t = n > 0 or _touching(plugin)
            ncon[i], touch[i] = n, t
            ncand[i], niter[i], rebuilt[i] = _solve_stats(plugin)
            since = (since + 1) if t else -1
            onset[i] = since
            cyc[i] = cycle.cycles - first
    return dict(total_ns=total, cpu_ns=cpu, mujoco_s=mj, organs_s=org, phase=phase, cycle=cyc, contacts=ncon,
                touching=touch, onset=onset, candidates=ncand, iterations=niter, rebuilt=rebuilt, compile_s=comp, gc_s=gcs, gc_gen=gcg, parts=parts,
                phases=cycle.PHASES, cycles=cycle.cycles - first,
                grasped_cycles=getattr(cycle, "grasped_cycles", 0) - grasped0)


def _repeated(first, more):
    """``first`` with the per-step minimum over ``[first] + more`` (runs of the same steps):
    ``min_ns``, ``min_cpu_ns``, ``min_organs_s``, and ``best_of[i]``, the run whose step ``i``
    was fastest (for its parts)."""
    runs = [first] + more
    for r in more:
        if not (np.array_equal(r["phase"], first["phase"])
                and np.array_equal(r["contacts"], first["contacts"])):
            raise RuntimeError("the repeated runs took different steps (the motion or the "
                               "plugin is not deterministic): per-step minima are meaningless")
    total = np.stack([r["total_ns"] for r in runs])
    best = np.argmin(total, axis=0)
    cols = np.arange(total.shape[1])
    first = dict(first)
    first["min_ns"] = total[best, cols]
    first["min_cpu_ns"] = np.stack([r["cpu_ns"] for r in runs]).min(axis=0)
    first["min_organs_s"] = np.stack([r["organs_s"] for r in runs])[best, cols]
    first["best_of"] = [runs[b] for b in best]
    first["wall_s"] = sum(r.get("wall_s", 0.0) for r in runs)
    return first


# --------------------------------------------------------------------------------------------
# render cost, apart
# --------------------------------------------------------------------------------------------


def render_cost(model, data, plugin, frames, steps_between=16):
    """Seconds per frame of the render-mesh update, ``update_scene`` and ``render`` (480x480),
    while the probe presses (the organ moves between frames); or a string saying why not."""
    import mujoco

    try:
        renderer = mujoco.Renderer(model, FRAME_SIZE, FRAME_SIZE)
    except Exception as exc:  # noqa: BLE001 - any GL failure: no render measurement
        return f"{type(exc).__name__}: {exc}"
    camera = "laparoscope" if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA,
                                                "laparoscope") >= 0 else -1
    out = {"mesh": [], "scene": [], "render": []}
    try:
        plugin.reset()
        cycle = PressCycle(model, data, plugin)
        cycle.setup()
        clock = time.perf_counter
        for f in range(frames + 2):
            for _ in range(steps_between):
                cycle.next()
                plugin.step()
            t0 = clock()
            plugin.update_render_mesh(renderer)
            t1 = clock()
            renderer.update_scene(data, camera=camera)
            t2 = clock()
            renderer.render()
            t3 = clock()
            if f >= 2:                         # the first frames create GL buffers
                out["mesh"].append(t1 - t0)
                out["scene"].append(t2 - t1)
                out["render"].append(t3 - t2)
    finally:
        renderer.close()
    return {k: np.asarray(v) for k, v in out.items()}


# --------------------------------------------------------------------------------------------
# report
# --------------------------------------------------------------------------------------------


def _stats_us(ns):
    v = np.asarray(ns, dtype=float) / 1e3
    return dict(median=float(np.median(v)), p99=float(np.percentile(v, 99)),
                p999=float(np.percentile(v, 99.9)), max=float(v.max()))


def _verdict(st):
    bad = [k for k, lim in TARGETS_US.items() if st[k] > lim]
    return "ok" if not bad else "over: " + ", ".join(bad)


def _dominant(r, i):
    """The part of step ``i`` that took longest: a leaf of the parts (MuJoCo, an organ's part),
    the organs' time outside their parts, or the time outside ``plugin.timings``."""
    parts = r["parts"]
    row = parts.values[i]
    total = r["total_ns"][i] * 1e-9
    best, best_s = "outside plugin.timings", total - r["mujoco_s"][i] - r["organs_s"][i]
    leaves = 0.0
    for c, key in enumerate(parts.names):
        if key == "organs":
            continue
        if not isinstance(key, str):
            leaves += row[c]
        if row[c] > best_s:
            best, best_s = parts.label(key), row[c]
    rest = r["organs_s"][i] - leaves
    if rest > best_s:
        best, best_s = "organs, outside their parts", rest
    return best, best_s


def _describe(r, i):
    phase = r["phases"][r["phase"][i]]
    part, s = _dominant(r, i)
    extra = []
    if r["compile_s"][i] > 0:
        extra.append(f"numba compile {r['compile_s'][i] * 1e6:.0f} us")
    if r["gc_gen"][i] >= 0:
        extra.append(f"gc gen{r['gc_gen'][i]} {r['gc_s'][i] * 1e6:.0f} us")
    on = r["onset"][i]
    where = "no contact" if on < 0 else (f"contact onset +{on}" if on < ONSET_STEPS else "in contact")
    if r["rebuilt"][i]:
        extra.append("capacitance matrix rebuilt")
    return (f"{r['total_ns'][i] / 1e3:6.0f} us (cpu {r['cpu_ns'][i] / 1e3:5.0f})  step {i:6d} "
            f"cycle {r['cycle'][i]:3d} {phase:<9s} {where:<16s} {r['contacts'][i]:3d} pts "
            f"{r['candidates'][i]:3d} cand {r['iterations'][i]:2d} it  "
            f"mujoco {r['mujoco_s'][i] * 1e6:5.0f} organs {r['organs_s'][i] * 1e6:6.0f}  "
            f"top: {part} {s * 1e6:.0f} us" + ("; " + "; ".join(extra) if extra else ""))


def _preempted(r, idx):
    """Steps whose wall time is more than twice their CPU time (the process was off the CPU
    for most of it: another process, not the plugin)."""
    return r["total_ns"][idx] > 2 * r["cpu_ns"][idx]


def _tail_summary(r, q=99.0, key="total_ns"):
    """Steps above the ``q`` percentile: by phase, at onset, with gc / compile, by top part."""
    t = r[key]
    cut = np.percentile(t, q)
    idx = np.flatnonzero(t > cut)
    if not idx.size:
        return []
    n = idx.size
    what = "wall" if key == "total_ns" else "cpu"
    lines = [f"{n} steps above {what} p{q:g} ({cut / 1e3:.0f} us): preempted (wall > 2 cpu) "
             f"{np.mean(_preempted(r, idx)):.0%}"]
    ph = {}
    for i in idx:
        name = r["phases"][r["phase"][i]]
        ph[name] = ph.get(name, 0) + 1
    all_ph = {name: int((r["phase"] == k).sum()) for k, name in enumerate(r["phases"])}
    lines.append("  by phase (share of tail / of all steps): " + ", ".join(
        f"{k} {v / n:.0%}/{all_ph[k] / len(t):.0%}" for k, v in sorted(ph.items(), key=lambda x: -x[1])))
    on = r["onset"][idx]
    lines.append(f"  out of contact {np.mean(on < 0):.0%}, at contact onset (first {ONSET_STEPS} "
                 f"steps) {np.mean((on >= 0) & (on < ONSET_STEPS)):.0%}, in contact "
                 f"{np.mean(on >= ONSET_STEPS):.0%}; with a gc {np.mean(r['gc_gen'][idx] >= 0):.0%} "
                 f"(all steps {np.mean(r['gc_gen'] >= 0):.1%}), with a numba compile "
                 f"{np.mean(r['compile_s'][idx] > 0):.0%}")
    tops = {}
    for i in idx:
        part, _ = _dominant(r, i)
        tops[part] = tops.get(part, 0) + 1
    lines.append("  top part: " + ", ".join(f"{k} {v / n:.0%}" for k, v in
                                            sorted(tops.items(), key=lambda x: -x[1])[:6]))
    parts = r["parts"]
    cols = [(parts.label(k), c) for c, k in enumerate(parts.names) if k != "organs"]
    med_all = {lab: np.median(parts.values[:, c]) for lab, c in cols}
    med_tail = {lab: np.median(parts.values[idx, c]) for lab, c in cols}
    grown = sorted(cols, key=lambda lc: -(med_tail[lc[0]] - med_all[lc[0]]))[:4]
    lines.append("  parts grown most (median over these steps vs all): " + ", ".join(
        f"{lab} {med_tail[lab] * 1e6:.0f} vs {med_all[lab] * 1e6:.0f} us" for lab, _ in grown))
    return lines


def _pct(v):
    return f"{v:5.0f}"


def _scene_spec(scene, contact=None):
    """The scene's file, or its spec with every organ's ``contact=`` set."""
    if contact is None:
        return SCENES[scene]
    from mjbem.plugin.scene import spec_from_file

    spec = spec_from_file(SCENES[scene])
    for text in spec.texts:
        if text.name.startswith("mjbem:organ:"):
            text.data = f"{text.data}; contact={contact}"
    return spec


def add_arguments(parser) -> None:
    parser.add_argument("--steps", type=int, default=None,
                        help=f"timed steps per scene and scenario (default {DEFAULT_STEPS}; "
                             f"--quick: {QUICK_STEPS})")
    parser.add_argument("--quick", action="store_true", help="fewer steps and frames (smoke test)")
    parser.add_argument("--scenes", nargs="*", default=list(SCENES), choices=list(SCENES))
    parser.add_argument("--scenarios", nargs="*", default=list(SCENARIOS), choices=list(SCENARIOS))
    parser.add_argument("--frames", type=int, default=None,
                        help=f"rendered frames timed per scene (default {DEFAULT_FRAMES}; "
                             f"--quick: {QUICK_FRAMES}; 0: no render measurement)")
    parser.add_argument("--worst", type=int, default=5, help="worst steps listed per row")
    parser.add_argument("--repeat", type=int, default=1,
                        help="run each scenario this many times (the same steps: the motion is "
                             "deterministic) and report also the per-step minimum over the runs: "
                             "the step's own cost, with a loaded machine's preemptions removed")
    parser.add_argument("--contact", choices=("patch", "mask"), default=None,
                        help="the organs' contact model (default: the scenes', the physical "
                             "patch contact; mask: the paper's pressure mask, for comparison)")
    parser.add_argument("--save", default=None,
                        help="write the per-step records to this .npz (for profiling)")


def main(args=None) -> int:
    """Print the tables; ``args`` is a parsed namespace (from ``python -m mjbem.bench``) or argv."""
    if args is None or isinstance(args, (list, tuple)):
        parser = argparse.ArgumentParser(prog="python -m mjbem.bench latency",
                                         description=__doc__.splitlines()[0])
        add_arguments(parser)
        args = parser.parse_args(args)
    from mjbem import gl

    # python -m mjbem.bench chose the backend before importing MuJoCo; else too late here
    backend = gl.CHOICE if gl.CHOICE != "not chosen yet" else gl.select_backend()
    os.environ.setdefault("MJBEM_QUIET", "1")
    import mjbem

    steps = args.steps or (QUICK_STEPS if args.quick else DEFAULT_STEPS)
    frames = args.frames if args.frames is not None else (QUICK_FRAMES if args.quick else DEFAULT_FRAMES)
    results, renders, saved = {}, {}, {}
    for scene in args.scenes:
        model, data, plugin = mjbem.load_scene(_scene_spec(scene, args.contact))
        for scenario in args.scenarios:
            t0 = time.perf_counter()
            r = run_scenario(model, data, plugin, scenario, steps)
            r["wall_s"] = time.perf_counter() - t0
            if args.repeat > 1:
                r = _repeated(r, [run_scenario(model, data, plugin, scenario, steps)
                                  for _ in range(args.repeat - 1)])
            results[scene, scenario] = r
            if args.save:
                for k in ("total_ns", "cpu_ns", "mujoco_s", "organs_s", "phase", "cycle", "contacts",
                          "onset", "gc_s", "gc_gen", "compile_s", "candidates", "iterations", "rebuilt"):
                    saved[f"{scene}/{scenario}/{k}"] = r[k]
                saved[f"{scene}/{scenario}/parts"] = r["parts"].values
                saved[f"{scene}/{scenario}/part_names"] = np.array(
                    [r["parts"].label(k) for k in r["parts"].names])
        if frames > 0:
            renders[scene] = render_cost(model, data, plugin, frames)
        del model, data, plugin

    print(f"plugin.step() latency: {steps} timed steps per row after one untimed cycle; "
          "us per step, the whole plugin.step() (wall: perf_counter_ns; cpu: process_time_ns, "
          "what the process itself ran: without preemption by other processes)")
    print(f"targets (wall, idle machine): median <= {TARGETS_US['median']:.0f}, p99 <= "
          f"{TARGETS_US['p99']:.0f}, max <= {TARGETS_US['max']:.0f} us; load average now "
          f"{os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
    head = (f"{'scene':<7} {'scenario':<8} {'steps':>6} {'median':>6} {'p99':>5} {'p99.9':>6} "
            f"{'max':>6} | {'cpu p50':>7} {'p99':>5} {'p99.9':>6} {'max':>6} | "
            f"{'organ p50':>9} {'p99':>5} {'max':>6} | {'contact':>7} {'cycles':>6} | targets (wall)")
    print(head)
    print("-" * len(head))

    def line(scene, scenario, r, extra=""):
        st, sc = _stats_us(r["total_ns"]), _stats_us(r["cpu_ns"])
        so = _stats_us(r["organs_s"] * 1e9)
        return (f"{scene:<7} {scenario:<8} {len(r['total_ns']):>6} {_pct(st['median']):>6} "
                f"{_pct(st['p99'])} {_pct(st['p999']):>6} {_pct(st['max']):>6} | "
                f"{_pct(sc['median']):>7} {_pct(sc['p99'])} {_pct(sc['p999']):>6} {_pct(sc['max']):>6} | "
                f"{_pct(so['median']):>9} {_pct(so['p99'])} {_pct(so['max']):>6} | "
                f"{np.mean(r['touching']):>7.0%} "
                f"{extra:>6} | {_verdict(st)} (cpu: {_verdict(sc)})")

    for scene in args.scenes:
        rows = [results[scene, s] for s in args.scenarios]
        for scenario, r in zip(args.scenarios, rows):
            cyc = f"{r['cycles']}" + (f" ({r['grasped_cycles']} held)" if scenario == "grasp" else "")
            print(line(scene, scenario, r, cyc))
        if len(rows) > 1:
            print(line(scene, "all", {k: np.concatenate([r[k] for r in rows])
                                      for k in ("total_ns", "cpu_ns", "organs_s", "touching")}))
    print("(organ = plugin.timings['organs'], the step beyond MuJoCo's own, wall; contact = "
          "fraction of steps with an instrument touching; cycles = loops of the scenario timed)")

    if args.repeat > 1:
        print(f"\nper-step minimum over {args.repeat} runs of the same steps (the step's own "
              "cost: a preemption seldom hits the same step twice):")
        print(head)
        print("-" * len(head))
        for scene in args.scenes:
            rows = [results[scene, s] for s in args.scenarios]
            for scenario, r in zip(args.scenarios, rows):
                print(line(scene, scenario, dict(r, total_ns=r["min_ns"], cpu_ns=r["min_cpu_ns"],
                                                 organs_s=r["min_organs_s"]), str(r["cycles"])))
            if len(rows) > 1:
                print(line(scene, "all", {k: np.concatenate([r[m] for r in rows]) for k, m in
                                          (("total_ns", "min_ns"), ("cpu_ns", "min_cpu_ns"),
                                           ("organs_s", "min_organs_s"), ("touching", "touching"))}))

    print("\nrendering, apart (per frame, 480x480 offscreen, " + backend + "):")
    for scene, rc in renders.items():
        if isinstance(rc, str):
            print(f"  {scene}: not measured ({rc})")
            continue
        tot = rc["mesh"] + rc["scene"] + rc["render"]
        med = lambda a: np.median(a) * 1e3  # noqa: E731
        print(f"  {scene}: {len(tot)} frames: update_render_mesh {med(rc['mesh']):.2f} ms, "
              f"update_scene {med(rc['scene']):.2f} ms, render {med(rc['render']):.2f} ms "
              f"(medians); total median {med(tot):.2f} ms, max {tot.max() * 1e3:.2f} ms")

    print("\nwhere the worst steps happened (phase, contact, points, the part of plugin.timings "
          "that dominated):")
    for (scene, scenario), r in results.items():
        print(f"{scene} / {scenario} ({r['wall_s']:.0f} s wall):")
        print("  worst by wall time:")
        for i in np.argsort(r["total_ns"])[::-1][: args.worst]:
            print("    " + _describe(r, i))
        print("  worst by cpu time:")
        for i in np.argsort(r["cpu_ns"])[::-1][: args.worst]:
            print("    " + _describe(r, i))
        if "min_ns" in r:
            print(f"  worst by the per-step minimum over {args.repeat} runs (its parts: the run "
                  "that gave the minimum):")
            for i in np.argsort(r["min_ns"])[::-1][: args.worst]:
                print("    " + _describe(r["best_of"][i], i))
        for ln in _tail_summary(r) + _tail_summary(r, key="cpu_ns"):
            print("  " + ln)
    if args.save:
        np.savez_compressed(args.save, **saved)
        print(f"\nper-step records: {args.save}")
    return 0


if __name__ == "__main__":
    import sys

    from mjbem.gl import select_backend

    select_backend()
    sys.exit(main(sys.argv[1:]))
