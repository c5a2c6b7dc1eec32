"""The plugin's hard-case matrix: timestep x Young's modulus x Poisson ratio x integrator.

For each MuJoCo timestep (0.5 to 10 ms), Young's modulus (1 kPa to 1 MPa), Poisson ratio (0.3 to
0.5) and integrator, three cases of the plugin issue are run on small organs
(:mod:`mjbem.reference.scenes`) and judged against the BEM operator itself:

``press``
    A probe (2.5 mm sphere tip on a capsule shaft) pushed 3 mm below the rest surface of the
    organ-like body (492 coarse vertices, held at one end) and held. Two instruments: a mocap
    probe (position-controlled, no dofs) and a probe on a slide joint with a position servo
    (65 g, kp 1000 N/m, critically damped), whose force reaches MuJoCo through
    ``xfrc_applied``. Measured: settled force error against :func:`scenes.reference_force` (dense
    masked BEM operator, exact NNLS contact solve) at the final pose, overshoot (peak / settled
    - 1), ripple (peak-to-peak over the last :data:`SETTLED` s / mean), worst penetration of the
    probe into the deformed particle surface. Stable: finite, no MuJoCo warning, ripple < 1 %,
    force error < 3 %.
``strike``
    The servo probe launched at 1 m/s from 2 mm above the surface towards a target 6 mm below
    it (the servo and the organ stop it). Tunnelled: the struck vertex ends up above the tip
    centre, or the tip sinks through the surface by more than its radius. Bounded: the peak
    force lies within 50 % of the BEM force for the pose it was felt at. Stable: finite, no
    warning, not tunnelled, bounded.
``grasp``
    The two-jaw grasper of ``models/instruments`` closes on the free end of the 12 mm flap
    (600 vertices, held at -x), lifts 5 mm and opens. Dragged: the grasped vertices follow the
    grasper's lift within :data:`GRASP_FOLLOW_TOL`. Recovered: after release, the grasped
    vertices' mean height follows the spring layer's free response (``h'' + d h' + k h = 0``,
    exact solution from the state at release) within :data:`RECOVERY_TOL` of the lift. Stable:
    finite, no warning, captured, dragged, released (within :data:`GRASP_OPENING` of the open
    command), recovered. The row's note also gives how far the moving jaw closed past the stop
    the plugin sets at capture, and how long the release took. Penetration here is the deepest
    particle-surface point inside a jaw box, so it saturates at the jaw's half thickness
    (0.75 mm): a jaw that sinks into the held tissue reads 0.75 mm.

Only what matters varies: the Poisson ratio changes the BEM operator (one per organ and nu,
built once, cached on disk, about 3 s each on a 500-vertex organ), ``E`` only rescales it
(``organ.material`` is reassigned on the same organ). A mocap probe has no dofs, so the
integrator does not enter its press: it runs once per (dt, E, nu), under the default
integrator, in the full matrix, and under every integrator in quick mode (the tests check the
traces are identical).

Integrators: MuJoCo 4.0.1 offers Euler, RK4, implicit, implicitfast (and discrete);
:data:`INTEGRATORS` runs Euler, implicitfast (:data:`DEFAULT_INTEGRATOR`, the one the scenes in
``models/scenes`` use) and RK4 (``plugin.step`` advances RK4 models with a full ``mj_step``, the
coupling's forces held over its four stages; other integrators with ``mj_step1`` / coupling /
``mj_step2``). Euler and RK4 are explicit in the actuators' velocity feedback: a stiff servo
limits their step whatever the organ does, and the rows say so.

The cases and the matrix are validation (the tests run the quick matrix); the timed command
that prints it is ``python -m mjbem.bench hardcases [--quick]`` (:mod:`mjbem.bench.hardcases`).
"""

from __future__ import annotations

import itertools
import math
import os

import mujoco
import numpy as np

from mjbem.constants import TINY
from mjbem.reference import scenes

__all__ = [
    "TIMESTEPS",
    "MODULI",
    "POISSON_RATIOS",
    "INTEGRATORS",
    "DEFAULT_INTEGRATOR",
    "QUICK_CELLS",
    "hard_case_matrix",
    "summarize",
    "press_cell",
    "strike_cell",
    "grasp_cell",
    "format_row",
]

TIMESTEPS = (0.0005, 0.001, 0.002, 0.005, 0.010)   # s
MODULI = (1e3, 100e3, 1e6)                          # Pa
POISSON_RATIOS = (0.3, 0.45, 0.49, 0.5)
INTEGRATORS = ("euler", "implicitfast", "rk4")
DEFAULT_INTEGRATOR = "implicitfast"
#: Quick mode: the extremes of every axis, each integrator at least once; (dt, E, nu, integrator).
QUICK_CELLS = (
    (0.0005, 1e3, 0.3, "implicitfast"),
    (0.010, 1e6, 0.5, "implicitfast"),
    (0.010, 1e3, 0.49, "implicitfast"),
    (0.002, 1e6, 0.45, "euler"),
    (0.005, 100e3, 0.5, "rk4"),
)

# press ---------------------------------------------------------------------------------------
DEPTH = 0.003          # m below the rest surface
START = 0.005          # m: tip starts this far above the surface
RAMP = 0.10            # s
HOLD = 0.15            # s
SETTLED = 0.08         # s at the end over which ripple is measured
#: Every phase lasts at least this many steps: at 10 ms the 0.1 s ramp would be 10 steps and
#: the servo's discrete transient would still be decaying in the ripple window (measured: 9 %
#: peak-to-peak at 0.15 s, under 0.1 % at 0.5 s; it decays, it is not sustained).
MIN_RAMP_STEPS, MIN_HOLD_STEPS, MIN_SETTLED_STEPS = 20, 40, 10
FORCE_RTOL = 0.03
RIPPLE_MAX = 0.01
OVERSHOOT_MAX = 0.10   # the figure: reported in the note, not part of "stable"
SERVO_KP = 1000.0      # N/m
PROBE_MASS = 0.065     # kg (tip 15 g + shaft 50 g, scenes.SLIDE_PROBE)
# strike --------------------------------------------------------------------------------------
STRIKE_SPEED = 1.0     # m/s
STRIKE_GAP = 0.002     # m above the surface at launch
STRIKE_TARGET = 0.006  # m below the surface: the servo's set point
STRIKE_TIME = 0.06     # s
STRIKE_FORCE_RTOL = 0.5
# grasp ---------------------------------------------------------------------------------------
GRASP_OPEN, GRASP_SQUEEZE = 0.015, 0.009   # jaw gaps (m), flap 12 mm
GRASP_START_GAP = 0.0125                   # m: jaws start open just wider than the flap
GRASP_CLOSE, GRASP_LIFT, GRASP_HOLD, GRASP_OPENING, GRASP_RECOVER = 0.08, 0.10, 0.04, 0.30, 0.20  # s
GRASP_LIFT_HEIGHT = 0.005                  # m
GRASP_FOLLOW_TOL = 0.2                     # grasped vertices' lift within 20 % of the jaws'
RECOVERY_TOL = 0.05                        # |h - h_free| < 5 % of the lift

_ORGANS: dict = {}
_XIM: dict = {}


# --------------------------------------------------------------------------------------------
# operators, one per organ and nu
# --------------------------------------------------------------------------------------------


def _organ(kind: str, nu: float, E: float):
    """The organ ``kind`` ("body" or "flap") for ``nu``, built once, set to ``E`` and at rest."""
    key = (kind, float(nu))
    if key not in _ORGANS:
        os.environ.setdefault("MJBEM_QUIET", "1")
        _ORGANS[key] = (scenes.organ_like_organ(E, poisson_ratio=nu) if kind == "body"
                        else scenes.plate_organ(E, poisson_ratio=nu))
    organ = _ORGANS[key]
    if organ.material.young_modulus != E:
        organ.material = organ.material.replace(young_modulus=E)
    organ.reset()
    return organ


def _compliance_matrix(organ):
    """Dense BEM compliance of ``organ`` (cached per organ and nu at 1 Pa; scaled by ``1 / E``)."""
    key = (organ.n_vertices, float(organ.material.poisson_ratio))
    if key not in _XIM:
        _XIM[key] = np.asarray(organ.compliance.matrix()) * organ.material.young_modulus
    return _XIM[key] / organ.material.young_modulus


# --------------------------------------------------------------------------------------------
# geometry of the instruments and the deformed surface
# --------------------------------------------------------------------------------------------


def _geoms(model, data, coupling, instrument=0):
    """(type, size, pos, mat) of an instrument's geoms, organ frame."""
    out = []
    for g in coupling.instruments[instrument].geoms:
        R = coupling.rot.T @ data.geom_xmat[g].reshape(3, 3)
        out.append((int(model.geom_type[g]), model.geom_size[g].copy(),
                    coupling.to_organ(data.geom_xpos[g][None])[0], R))
    return out


def _depth(kind, size, pos, R, pts):
    """(m,) depth of points inside a sphere, capsule or box geom (m; <= 0 outside)."""
    q = (pts - pos) @ R
    if kind == 2:
        return size[0] - np.linalg.norm(q, axis=1)
    if kind == 3:
        z = np.clip(q[:, 2], -size[1], size[1])
        return size[0] - np.sqrt(q[:, 0] ** 2 + q[:, 1] ** 2 + (q[:, 2] - z) ** 2)
    if kind == 6:
        return np.min(size - np.abs(q), axis=1)
    raise ValueError(f"penetration is measured for spheres, capsules and boxes, not type {kind}")


def _penetration(geoms, pts) -> float:
    """Deepest point of ``pts`` inside any of ``geoms`` (m, >= 0)."""
    return max(0.0, max(float(_depth(*g, pts).max(initial=-np.inf)) for g in geoms))


def _near(coupling, centre, radius):
    """Contact points within ``radius`` of ``centre`` at rest (organ frame)."""
    return np.flatnonzero(np.linalg.norm(coupling.points.rest - centre, axis=1) < radius)


def _reference(organ, model, data, coupling, geoms=None):
    """The BEM force (N, organ frame) on instrument 0 at its current pose.

    Points in the plugin's solution keep the direction the plugin pushed them in (the contact
    law freezes it, ``m = -f / |f|``); every other point near the instrument gets ``m`` minus
    the geom's outward normal at its current target, so a contact the plugin missed enters the
    reference's complementarity problem."""
    from mjbem.plugin.geometry import outward_normal

    geoms = _geoms(model, data, coupling) if geoms is None else geoms
    pts = coupling.points
    directions = {}
    for kind, size, pos, R in geoms:
        near = _near(coupling, pos, float(np.linalg.norm(size)) + 0.01)
        if near.size:
            m = -outward_normal(kind, size, pos, R, coupling.point_targets(near))
            directions.update({int(i): mi for i, mi in zip(near, m)})
    sol = coupling.solution
    if sol is not None and sol.points.size:
        f = np.asarray(sol.forces)
        mag = np.linalg.norm(f, axis=1)
        for i, fi, a in zip(sol.points, f, mag):
            if a > 0:
                directions[int(i)] = -fi / a
    return scenes.reference_force(organ, pts, geoms, directions, Xi=_compliance_matrix(organ))


def _row(case, instrument, dt, E, nu, integrator, extra="", **values):
    row = dict(case=case, solver="mjbem", instrument=instrument, timestep=dt, young_modulus=E,
               poisson_ratio=nu, integrator=integrator, stable=False, force_error=math.nan,
               overshoot=math.nan, ripple=math.nan, penetration_m=math.nan, nan_count=0, note="")
    row.update(values)
    if extra:
        row["note"] = (row["note"] + "; " if row["note"] else "") + extra
    return row


def _explicit_damping_note(model, data, integrator) -> str:
    """Under Euler and RK4, MuJoCo integrates actuator damping explicitly: a position servo with
    gain ``kv`` on a dof of inertia ``M`` is unstable above ``dt = c M / kv`` whatever the organ
    does (``c = 2`` for Euler, 2.785 for RK4: where their stability regions end on the negative
    real axis). Names the actuators past that limit."""
    if integrator not in ("euler", "rk4") or model.nu == 0:
        return ""
    limit = 2.0 if integrator == "euler" else 2.785
    mujoco.mj_forward(model, data)
    M = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, M)
    out = []
    for a in range(model.nu):
        kv = -float(model.actuator_biasprm[a, 2])
        dof = model.jnt_dofadr[model.actuator_trnid[a, 0]]
        if kv > 0 and model.opt.timestep > limit * M[dof, dof] / kv:
            out.append(f"{model.actuator(a).name}: dt above {integrator}'s explicit-damping limit "
                       f"{limit:g} M / kv = {1e3 * limit * M[dof, dof] / kv:.2g} ms (MuJoCo-side)")
    return "; ".join(out)


def _warned(data) -> str:
    w = scenes.warnings(data)
    return ", ".join(f"{k} x{v}" for k, v in w.items())


def _finite_state(data, organ) -> int:
    """Non-finite entries in MuJoCo's state and the organ's particles."""
    return int((~np.isfinite(data.qpos)).sum() + (~np.isfinite(data.qvel)).sum()
               + (~np.isfinite(organ.particle_positions)).sum())


# --------------------------------------------------------------------------------------------
# press
# --------------------------------------------------------------------------------------------


def press_cell(dt, E, nu, integrator=DEFAULT_INTEGRATOR, instrument="servo", trace=False):
    """One press: a probe ramped 3 mm into the organ-like body and held. Returns a row (and
    the force trace ``(steps, 3)`` N when ``trace``)."""
    if instrument not in ("mocap", "servo"):
        raise ValueError(f"instrument must be 'mocap' or 'servo', got {instrument!r}")
    organ = _organ("body", nu, E)
    i, top = scenes.top_point(organ)
    if instrument == "mocap":
        model, data, plugin = scenes.probe_scene(organ, scenes.MOCAP_PROBE, dt, top, height=START,
                                                 integrator=integrator)
    else:
        model, data, plugin = _servo_probe(organ, dt, top, START, integrator)
    coupling = plugin.organs["organ"].coupling
    damping_note = _explicit_damping_note(model, data, integrator)
    sensor = data.sensor("organ_force").data
    near = _near(coupling, top, 0.02)
    ramp = max(RAMP, MIN_RAMP_STEPS * dt)
    steps = int(round(ramp / dt)) + max(int(round(HOLD / dt)), MIN_HOLD_STEPS)
    forces = np.zeros((steps, 3))
    worst, nans = 0.0, 0
    base = top + [0.0, 0.0, scenes.PROBE_RADIUS]
    for k in range(steps):
        offset = START - (START + DEPTH) * min((k + 1) * dt / ramp, 1.0)   # tip above the surface
        if instrument == "mocap":
            data.mocap_pos[0] = base + [0.0, 0.0, offset]
        else:
            data.ctrl[0] = offset - START
        plugin.step()
        forces[k] = sensor
        geoms = _geoms(model, data, coupling)
        worst = max(worst, _penetration(geoms, coupling.point_positions(near)))
    nans = int((~np.isfinite(forces)).sum()) + _finite_state(data, organ)
    warned = _warned(data)
    values = dict(penetration_m=worst, nan_count=nans)
    if nans:
        values["note"] = "non-finite state"
    else:
        ref = _reference(organ, model, data, coupling)
        mag = np.linalg.norm(forces, axis=1)
        tail = mag[-max(MIN_SETTLED_STEPS, int(round(SETTLED / dt))):]
        err = float(np.linalg.norm(forces[-1] - ref) / max(np.linalg.norm(ref), TINY))
        values.update(force_error=err, overshoot=float(mag.max() / mag[-1] - 1.0),
                      ripple=float(np.ptp(tail) / tail.mean()))
        values["stable"] = bool(not warned and values["ripple"] < RIPPLE_MAX and err < FORCE_RTOL)
        notes = [f"F {mag[-1]:.4g} N vs BEM {np.linalg.norm(ref):.4g} N"]
        if values["overshoot"] > OVERSHOOT_MAX:
            notes.append(f"overshoot over {OVERSHOOT_MAX:.0%}")
        values["note"] = "; ".join(notes)
    if warned:
        values["note"] = (values["note"] + "; " if values["note"] else "") + "warnings: " + warned
    row = _row("press", instrument, dt, E, nu, integrator, extra=damping_note, **values)
    return (row, forces) if trace else row


def _servo_probe(organ, dt, top, height, integrator):
    """The probe on a critically damped position servo (a slide joint), ``height`` (m) above
    ``top``: ``(model, data, plugin)``."""
    kv = 2.0 * math.sqrt(SERVO_KP * PROBE_MASS)
    return scenes.probe_scene(organ, scenes.SLIDE_PROBE, dt, top, height=height,
                              integrator=integrator, kp=SERVO_KP, kv=kv)


# --------------------------------------------------------------------------------------------
# strike
# --------------------------------------------------------------------------------------------


def strike_cell(dt, E, nu, integrator=DEFAULT_INTEGRATOR):
    """The servo probe launched at 1 m/s into the organ-like body. Returns a row."""
    organ = _organ("body", nu, E)
    i, top = scenes.top_point(organ)
    model, data, plugin = _servo_probe(organ, dt, top, STRIKE_GAP, integrator)
    coupling = plugin.organs["organ"].coupling
    damping_note = _explicit_damping_note(model, data, integrator)
    sensor = data.sensor("organ_force").data
    near = _near(coupling, top, 0.03)
    data.qvel[0] = -STRIKE_SPEED
    data.ctrl[0] = -(STRIKE_GAP + STRIKE_TARGET)
    steps = max(MIN_HOLD_STEPS, int(round(STRIKE_TIME / dt)))
    worst, peak, peak_pose, wrong_side = 0.0, 0.0, None, False
    fmag = np.zeros(steps)
    for k in range(steps):
        plugin.step()
        fmag[k] = np.linalg.norm(sensor)
        geoms = _geoms(model, data, coupling)
        worst = max(worst, _penetration(geoms, coupling.point_positions(near)))
        tip = geoms[0][2]
        # the struck vertex stays under the tip (the tip never passes through it)
        wrong_side |= bool(coupling.point_positions(np.array([i]))[0, 2] > tip[2])
        if fmag[k] > peak and np.isfinite(fmag[k]):
            peak = fmag[k]
            sol = coupling.solution
            peak_pose = (geoms, np.asarray(data.sensor("organ_force").data).copy(),
                         sol.points.copy(), np.asarray(sol.forces).copy())
    nans = int((~np.isfinite(fmag)).sum()) + _finite_state(data, organ)
    warned = _warned(data)
    tunnelled = bool(wrong_side or worst > scenes.PROBE_RADIUS)
    values = dict(penetration_m=worst, nan_count=nans)
    notes = [f"peak {peak:.4g} N", "tunnelled" if tunnelled else "stopped"]
    if peak_pose is not None and not nans:
        ref = _reference_at(organ, coupling, *peak_pose)
        err = float(np.linalg.norm(peak_pose[1] - ref) / max(np.linalg.norm(ref), TINY))
        values["force_error"] = err
        bounded = err < STRIKE_FORCE_RTOL
        notes.append("bounded" if bounded else "force unbounded")
    else:
        bounded = peak_pose is None and not nans
        notes.append("no contact" if peak_pose is None else "non-finite")
    values["stable"] = bool(not nans and not warned and not tunnelled and bounded)
    if warned:
        notes.append("warnings: " + warned)
    values["note"] = "; ".join(notes)
    return _row("strike", "servo", dt, E, nu, integrator, extra=damping_note, **values)


def _reference_at(organ, coupling, geoms, force, points, forces):
    """:func:`_reference` for a recorded pose and solution (directions of the active points
    from the recorded forces, the other candidates at their rest normals' instrument side)."""
    from mjbem.plugin.geometry import outward_normal

    directions = {}
    for kind, size, pos, R in geoms:
        near = _near(coupling, pos, float(np.linalg.norm(size)) + 0.01)
        if near.size:
            m = -outward_normal(kind, size, pos, R, coupling.points.rest[near])
            directions.update({int(i): mi for i, mi in zip(near, m)})
    mag = np.linalg.norm(forces, axis=1)
    for i, fi, a in zip(points, forces, mag):
        if a > 0:
            directions[int(i)] = -fi / a
    return scenes.reference_force(organ, coupling.points, geoms, directions,
                                  Xi=_compliance_matrix(organ))


# --------------------------------------------------------------------------------------------
# grasp
# --------------------------------------------------------------------------------------------


def _free_response(h0, v0, k, d, t):
    """Zero-length damped spring ``h'' + d h' + k h = 0`` from ``(h0, v0)`` after time ``t``."""
    w0 = math.sqrt(k)
    zeta = d / (2.0 * w0)
    if zeta < 1.0:
        wd = w0 * math.sqrt(1.0 - zeta * zeta)
        return math.exp(-zeta * w0 * t) * (h0 * math.cos(wd * t) + (v0 + zeta * w0 * h0) / wd * math.sin(wd * t))
    r1, r2 = -zeta * w0 + w0 * math.sqrt(zeta * zeta - 1.0), -zeta * w0 - w0 * math.sqrt(zeta * zeta - 1.0)
    if r1 == r2:
        return (h0 + (v0 - r1 * h0) * t) * math.exp(r1 * t)
    a = (v0 - r2 * h0) / (r1 - r2)
    return a * math.exp(r1 * t) + (h0 - a) * math.exp(r2 * t)


def grasp_cell(dt, E, nu, integrator=DEFAULT_INTEGRATOR):
    """The grasper closes on the flap's free end, lifts 5 mm, opens. Returns a row."""
    organ = _organ("flap", nu, E)
    model, data, plugin = scenes.grasper_scene(organ, dt, integrator=integrator)
    coupling = plugin.organs["organ"].coupling
    jaw = model.joint("grasper_jaw_a")
    bottom = np.asarray(organ.surfaces.coarse.vertices)[:, 2].min()
    hinge = np.array([0.05 + 0.008, 0.0, bottom - 1e-4])     # jaws 12 mm over the flap's end
    jaw_geoms = [model.geom(n).id for n in ("grasper_jaw_a", "grasper_jaw_b")]
    near = np.flatnonzero(coupling.points.rest[:, 0] > 0.025)
    data.mocap_pos[0] = hinge
    data.qpos[jaw.qposadr[0]] = GRASP_START_GAP
    data.ctrl[0] = GRASP_SQUEEZE
    damping_note = _explicit_damping_note(model, data, integrator)
    worst, notes = 0.0, []

    creep = [math.inf]                                       # narrowest jaw gap while grasped

    def run(seconds, move=None, until=None):
        nonlocal worst
        n = max(1, int(round(seconds / dt)))
        for k in range(n):
            if move is not None:
                move((k + 1) / n)
            plugin.step()
            if coupling.grasps:
                creep[0] = min(creep[0], float(data.qpos[jaw.qposadr[0]]))
            geoms = [(int(model.geom_type[g]), model.geom_size[g], data.geom_xpos[g],
                      data.geom_xmat[g].reshape(3, 3)) for g in jaw_geoms]
            worst = max(worst, _penetration(geoms, coupling.to_world(coupling.point_positions(near))))
            if until is not None and until():
                return k + 1
        return n

    run(GRASP_CLOSE)
    captured = bool(coupling.grasps)
    dragged = released = recovered = False
    if captured:
        grasped = np.unique(np.concatenate([g.points for g in coupling.grasps]))
        stop = float(model.jnt_range[jaw.id, 0])                 # the stop set at capture
        z0 = coupling.point_positions(grasped)[:, 2].mean()
        run(GRASP_LIFT, lambda s: data.mocap_pos[0].__setitem__(2, hinge[2] + GRASP_LIFT_HEIGHT * s))
        run(GRASP_HOLD)
        lift = coupling.point_positions(grasped)[:, 2].mean() - z0
        dragged = bool(abs(lift - GRASP_LIFT_HEIGHT) < GRASP_FOLLOW_TOL * GRASP_LIFT_HEIGHT)
        notes.append(f"lift {lift * 1e3:.2f} mm of {GRASP_LIFT_HEIGHT * 1e3:g}")
        notes.append(f"jaw {1e3 * (stop - creep[0]):.2f} mm past its grasp stop")
        data.ctrl[0] = GRASP_OPEN
        # released: the grasp's load handed back as the jaws open (mjbem.plugin.grasp)
        took = run(GRASP_OPENING, until=lambda: not coupling.grasping.active)
        released = not coupling.grasping.active
        if released:
            notes.append(f"released {took * dt * 1e3:.0f} ms after opening")
        data.mocap_pos[0, 0] += 0.05                         # out of the way
        if released:
            rest_z = coupling.points.rest[grasped, 2].mean()
            h0 = coupling.point_positions(grasped)[:, 2].mean() - rest_z
            vel = organ.particle_velocities
            v0 = float(np.mean(np.einsum("pk,pk->p", coupling.points.weights[grasped],
                                         vel[coupling.points.corners[grasped], 2])))
            run(GRASP_RECOVER)
            h = coupling.point_positions(grasped)[:, 2].mean() - rest_z
            n = max(1, int(round(GRASP_RECOVER / dt)))
            mat = organ.material
            expected = _free_response(h0, v0, mat.stiffness, mat.damping, n * dt)
            recovered = bool(abs(h - expected) < RECOVERY_TOL * max(abs(lift), 1e-6))
            notes.append(f"after release {h0 * 1e3:.2f} mm -> {h * 1e3:.2f} mm "
                         f"(free response {expected * 1e3:.2f} mm)")
        else:
            notes.append("not released")
    else:
        notes.append("nothing grasped")
    nans = _finite_state(data, organ) + int((~np.isfinite(data.sensordata)).sum())
    warned = _warned(data)
    if warned:
        notes.append("warnings: " + warned)
    stable = bool(not nans and not warned and captured and dragged and released and recovered)
    return _row("grasp", "grasper", dt, E, nu, integrator, extra=damping_note, stable=stable,
                penetration_m=worst, nan_count=nans, note="; ".join(notes))


# --------------------------------------------------------------------------------------------
# the matrix
# --------------------------------------------------------------------------------------------


def _cells(quick: bool):
    if quick:
        return list(QUICK_CELLS)
    return [(dt, E, nu, integ) for nu, E, dt, integ in
            itertools.product(POISSON_RATIOS, MODULI, TIMESTEPS, INTEGRATORS)]


def hard_case_matrix(quick: bool = False, cases_run=("press", "strike", "grasp"),
                     progress=None) -> list[dict]:
    """Run the hard-case matrix; one row per case, instrument and cell.

    Parameters
    ----------
    quick : bool
        Only :data:`QUICK_CELLS` (the extremes; under 30 s here) instead of every
        ``TIMESTEPS x MODULI x POISSON_RATIOS x INTEGRATORS`` cell.
    cases_run : tuple of str
        Subset of ``("press", "strike", "grasp")``.
    progress : callable, optional
        Called with each finished row.

    Returns
    -------
    rows : list of dict
        Keys ``case, solver, instrument, timestep (s), young_modulus (Pa), poisson_ratio,
        integrator, stable, force_error, overshoot, ripple, penetration_m (m), nan_count, note``;
        quantities a case does not measure are NaN.
    """
    unknown = set(cases_run) - {"press", "strike", "grasp"}
    if unknown:
        raise ValueError(f"unknown cases {sorted(unknown)}; choose from press, strike, grasp")
    rows = []

    def add(row):
        rows.append(row)
        if progress is not None:
            progress(row)

    for dt, E, nu, integ in _cells(quick):
        if "press" in cases_run:
            if quick or integ == DEFAULT_INTEGRATOR:
                row = press_cell(dt, E, nu, integ, instrument="mocap")
                if not quick:
                    row["note"] += "; mocap probe: no dofs, the integrator does not enter"
                add(row)
            add(press_cell(dt, E, nu, integ, instrument="servo"))
        if "strike" in cases_run:
            add(strike_cell(dt, E, nu, integ))
        if "grasp" in cases_run:
            add(grasp_cell(dt, E, nu, integ))
    return rows


def summarize(rows) -> dict:
    """Stable cells per case and integrator, and the worst figures.

    Returns
    -------
    dict
        ``cells``: ``{case: {integrator: (stable, total)}}``; ``by_instrument``: the same per
        ``"case/instrument"``; ``unstable``: ``(case, instrument, dt, E, nu, integrator, note)``
        of every unstable row; ``worst_force_error`` (press rows), ``worst_penetration_m``,
        ``total_nans``; ``default_integrator_stable``: whether every cell with
        :data:`DEFAULT_INTEGRATOR` is stable.
    """
    cells: dict = {}
    by_instrument: dict = {}
    for r in rows:
        for table, key in ((cells, r["case"]), (by_instrument, f"{r['case']}/{r.get('instrument', '')}")):
            s, t = table.setdefault(key, {}).get(r["integrator"], (0, 0))
            table[key][r["integrator"]] = (s + int(bool(r["stable"])), t + 1)

    def worst(values):
        values = [v for v in values if v is not None and not math.isnan(v)]
        return max(values) if values else math.nan

    return {
        "cells": cells,
        "by_instrument": by_instrument,
        "unstable": [(r["case"], r.get("instrument"), r["timestep"], r["young_modulus"],
                      r["poisson_ratio"], r["integrator"], r["note"]) for r in rows if not r["stable"]],
        "worst_force_error": worst(r["force_error"] for r in rows if r["case"] == "press"),
        "worst_penetration_m": worst(r["penetration_m"] for r in rows),
        "total_nans": int(sum(r["nan_count"] for r in rows)),
        "default_integrator_stable": all(r["stable"] for r in rows
                                         if r["integrator"] == DEFAULT_INTEGRATOR),
    }


def format_row(r) -> str:
    """One line per row: the cell, the verdict, the figures and the note."""
    return (f"{r['case']:6s} {r['instrument']:7s} dt={r['timestep'] * 1e3:4g}ms E={r['young_modulus']:8.0f} "
            f"nu={r['poisson_ratio']:<4g} {r['integrator']:12s} {'ok ' if r['stable'] else 'BAD'} "
            f"err={r['force_error']:.2e} over={r['overshoot']:.2e} rip={r['ripple']:.2e} "
            f"pen={r['penetration_m'] * 1e3:.3f}mm nan={r['nan_count']}  {r['note']}")
