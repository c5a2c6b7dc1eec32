"""The grasp on the force trace itself (issue 13, "The grasp"): the grasper's force, step by step,
while the jaws close, hold, lift and let go, in both scenes and in the Retraction env, at the
hard-case matrix's timesteps.

Two measures per phase, on the trace the main job writes (every MuJoCo step):

- **on/off cycles**: how often the contact switches off and on again (the grasper's force
  going to zero and back) and how often the force along the phase's mean direction changes
  sign. Before the fix the jaw's servo (kp 1000, kv 200, 10 N force limit) sat in a bang-bang
  limit cycle under implicitfast once its command saturated (MuJoCo drops a clamped actuator's
  kv from the implicit derivative), and the force alternated between 0 and 0.05-0.30 N every
  2 ms step: 146 cycles before the grasp took hold.
- **the largest one-step change** of the force against what the commanded motion implies:
  ``|dF| <= SAFETY (K (|dx_root| + |dq_jaw|) + |F_held| d_alpha) + FLOOR``. ``K`` is the organ's
  stiffness where the grasper holds it (the rigid-translation stiffness ``S^T A^-1 S`` of the
  grasped vertices, spectral norm, and at least any single contact point's own stiffness
  ``|A_pp^-1|``, from the coupling's contact operator), ``dx_root`` the grasper's commanded
  displacement over the step, ``dq_jaw`` the jaw's travel over it (the servo's response to its
  command), ``F_held d_alpha`` the share of the held load the release hands back over the step
  (:mod:`mjbem.plugin.grasp`: it follows the jaws' opening, so it is commanded motion too).
  ``SAFETY`` 2 covers the contact set changing within a step (a point entering or leaving
  contact is within the stiffness of the points around it) and, while letting go, the jaw
  beneath taking up what the grip hands back (the grip's share falls by ``|F_held| d_alpha``
  and the contact's rises by at most as much: the vector change is at most twice that),
  ``FLOOR`` 0.05 N a first touch on the coarse contact points. Before the fix: 2.6 N one-step drops on the approach, 5.8 N at
  the release and 9.1 N after it.

The trace keeps its columns (``time_s``, ``<instrument>_f{x,y,z}_N``, ...): scripts read it.
"""

from __future__ import annotations

import csv

import numpy as np
import pytest

from mjbem.reference.hardcases import TIMESTEPS

#: In the full run only (`-m "not slow"` leaves it out): whole grasp episodes at several timesteps (about 2 minutes).
pytestmark = pytest.mark.slow

#: One-step change bound (module docstring): safety factor on the stiffness term, floor (N).
SAFETY = 2.0
FLOOR = 0.05
#: Share of a phase's largest force below which its sign along the mean direction is not read.
SIGN_FLOOR = 0.05
#: The phases of the main job's grasp in which the force must be smooth, and how many contact
#: switches each may have (closing: the first touch; releasing, lowering: the tissue leaving
#: the jaws, touching them once more as the organ recovers, and leaving again: at 5 ms the
#: released border leaves the jaws, and 20 ms later its recoil touches the opening jaw for
#: three steps, 0.33 N at most, 0.41 of the one-step bound, against the held load's 3.4 N).
SMOOTH_PHASES = {"close": 2, "lift": 0, "release": 3, "lower": 2}
#: The phases whose force may cross zero once along its mean direction (check_smooth).
ONE_CROSSING = ("lift", "release", "lower")
#: Not asserted, reported (the printed table): the approach and the back off, where the jaws'
#: outer faces (the box's tip and side faces) meet the tissue away from the grasp. A point
#: pushed by a face near its edge keeps its line from the rest position (the small-deformation
#: contact, mjbem.plugin.detection), and when the edge passes that line the whole load of the
#: point drops in one step (measured: 0.83 N on the liver's border at 2 ms, 1.24 of the bound;
#: 0.74 N backing off, 1.10). Rounded jaws (ellipsoids of the same extent) remove it but narrow
#: the squeezing face, and the hard-case grasp at 10 ms, 1 MPa then captures nothing.


# --------------------------------------------------------------------------------------------
# measures on a trace
# --------------------------------------------------------------------------------------------


def contact_switches(F) -> int:
    """How often the force (k, 3) switches between zero and nonzero."""
    on = np.linalg.norm(np.asarray(F), axis=1) > 0
    return int(np.count_nonzero(on[1:] != on[:-1]))


def on_off_cycles(F) -> int:
    """Contact switching off and on again: the number of off -> on switches after the first."""
    on = np.linalg.norm(np.asarray(F), axis=1) > 0
    ups = np.count_nonzero(on[1:] & ~on[:-1]) + int(on[0])
    return max(0, int(ups) - 1)


def sign_flips(F) -> int:
    """Sign changes of the force along its mean direction (where it is above SIGN_FLOOR of its
    largest value: near zero a direction means nothing)."""
    F = np.asarray(F)
    mean = F.sum(axis=0)
    if not np.any(mean):
        return 0
    s = F @ (mean / np.linalg.norm(mean))
    big = np.abs(s) > SIGN_FLOOR * np.abs(s).max()
    sg = np.sign(s[big])
    return int(np.count_nonzero(sg[1:] != sg[:-1]))


def one_step_ratio(F, bound):
    """``max |F_k - F_k-1| / bound_k`` and where (index k)."""
    dF = np.linalg.norm(np.diff(np.asarray(F), axis=0), axis=1)
    r = dF / np.asarray(bound)[1:]
    k = int(np.argmax(r)) if r.size else 0
    return (float(r[k]) if r.size else 0.0), k + 1, (float(dF[k]) if r.size else 0.0)


def read_trace(path, instrument="grasper"):
    """The main job's CSV: times (k,), the instrument's force (k, 3), phases (k,)."""
    with open(path) as f:
        rows = list(csv.DictReader(f))
    t = np.array([float(r["time_s"]) for r in rows])
    F = np.array([[float(r[f"{instrument}_f{a}_N"]) for a in "xyz"] for r in rows])
    return t, F, np.array([r["phase"] for r in rows])


# --------------------------------------------------------------------------------------------
# running the grasp: the main job's script in a scene, or the Retraction env
# --------------------------------------------------------------------------------------------


def organ_stiffness(coupling, points) -> float:
    """N/m: the larger of the rigid-translation stiffness of ``points`` together (spectral
    norm of ``S^T A^-1 S``) and of each point alone (``|A_pp^-1|``), from the coupling's contact
    operator (organ frame; a norm, so the frame does not matter)."""
    points = np.unique(np.asarray(points, dtype=np.int64))
    if not points.size:
        return 0.0
    p3 = np.repeat(points, 3)
    e3 = np.tile(np.eye(3), (len(points), 1))
    A = coupling.C.constraint_matrix(p3, e3, checked=False)
    S = np.tile(np.eye(3), (len(points), 1))
    # a pseudo-inverse: beside the held region a point whose face has one free corner moves as
    # a fraction of that vertex, so its rows are those of the vertex's point scaled (seed 3 on
    # the liver's smooth held region: 6 touched points, rank 15 of 18)
    k = float(np.linalg.norm(S.T @ np.linalg.pinv(A, rcond=1e-10) @ S, 2))
    for i in range(len(points)):
        k = max(k, float(np.linalg.norm(np.linalg.inv(A[3 * i:3 * i + 3, 3 * i:3 * i + 3]), 2)))
    return k


class Recorder:
    """Per MuJoCo step: the grasper's force (world, N), the grasper root's position, the jaw's
    joint position, the grasped points, the share of a releasing grasp's load still on the organ
    times its size (N), and the points the grasper touched (for the stiffness)."""

    def __init__(self, model, data, coupling):
        self.model, self.data, self.coupling = model, data, coupling
        self.k = [ins.name for ins in coupling.instruments].index("grasper")
        self.root = coupling.instruments[self.k].root
        jaw = model.joint("grasper_jaw_a")
        self.qadr = int(jaw.qposadr[0])
        self.F, self.x, self.q, self.grasped, self.fade, self.phase = [], [], [], [], [], []
        self.touched = set()
        self.held = set()

    def record(self, phase):
        c, d = self.coupling, self.data
        self.F.append(c.instrument_forces[self.k].copy())
        self.x.append(d.xpos[self.root].copy())
        self.q.append(float(d.qpos[self.qadr]))
        self.grasped.append(sum(len(g.points) for g in c.grasps))
        rel = getattr(c.grasping, "releasing", [])
        self.fade.append(sum(r.share * float(np.linalg.norm(r.forces.sum(axis=0))) for r in rel))
        self.phase.append(phase)
        sol = c.solution
        if sol is not None and sol.points.size:
            self.touched.update(int(p) for p in sol.points[:64])
        for g in c.grasps:
            self.held.update(int(p) for p in g.points)

    def result(self):
        F, x, q = np.array(self.F), np.array(self.x), np.array(self.q)
        K = organ_stiffness(self.coupling, sorted(self.held)) if self.held else 0.0
        if self.touched:
            K = max(K, organ_stiffness(self.coupling, sorted(self.touched - self.held)[:40]))
        move = np.r_[0.0, np.linalg.norm(np.diff(x, axis=0), axis=1)]
        jaw = np.r_[0.0, np.abs(np.diff(q))]
        fade = np.array(self.fade)
        handed = np.r_[0.0, np.maximum(0.0, -np.diff(fade))]
        # the step a release starts: the held load turns into the fading one (no hand-back yet)
        bound = SAFETY * (K * (move + jaw) + handed) + FLOOR
        return {"F": F, "phase": np.array(self.phase), "bound": bound, "K": K,
                "grasped": np.array(self.grasped)}


def scene_grasp(scene: str, dt: float):
    """The main job's grasp (:class:`mjbem.episode.Script` without the press) in
    ``models/scenes/<scene>.xml`` at timestep ``dt``: the trace of :class:`Recorder`."""
    from mjbem.episode import Script
    from mjbem.models import MODELS_DIR
    from mjbem.plugin.scene import load_scene

    model, data, plugin = load_scene(MODELS_DIR / "scenes" / f"{scene}.xml")
    model.opt.timestep = dt                       # the plugin steps by the model's timestep
    script = Script(model, data, plugin, press=False, organ="liver")
    rec = Recorder(model, data, script.coupling)
    t = 0.0
    while script.phase != "done" and t < 6.0:
        phase = script.phase
        script(t, dt, 0.0)
        plugin.step()
        t += dt
        rec.record(phase)
    out = rec.result()
    out["done"] = script.phase == "done"
    return out


def env_grasp(seed: int = 0, timestep=None, hold_steps: int = 20):
    """The Retraction env's scripted policy (approach, close, lift) until it holds, then the
    jaws commanded open (the policy never lets go itself) and held still: the trace of
    :class:`Recorder` over every MuJoCo step, with the policy's phases (``release`` after)."""
    gym = pytest.importorskip("gymnasium")
    import mjbem.envs  # noqa: F401
    from mjbem.envs.policies import scripted_policy

    kw = {"visible_steps": 10 ** 6}                 # no early success: let it lift and release
    if timestep is not None:
        kw["timestep"] = timestep
    env = gym.make("mjbem/Retraction-v0", **kw)
    policy = scripted_policy("mjbem/Retraction-v0")
    u = env.unwrapped
    env.reset(seed=seed)
    coupling = u.plugin.organs["liver"].coupling
    rec = Recorder(u.model, u.data, coupling)
    phase = ["approach"]
    step = coupling.step

    def recording(model, data, dt):
        step(model, data, dt)
        rec.record(phase[0])

    coupling.step = recording
    released, held_for = None, 0
    try:
        for _ in range(250):
            a = policy(env)
            if released is None:
                phase[0] = policy.phase
                held_for = held_for + 1 if policy.phase == "hold" else 0
                if held_for > hold_steps:
                    released = 0
            if released is not None:
                phase[0] = "release"
                a = np.zeros(4, np.float32)
                a[3] = 1.0
                released += 1
                if released > 40:
                    break
            _, _, terminated, truncated, _ = env.step(a)
            if terminated or truncated:
                break
    finally:
        del coupling.step
        env.close()
    out = rec.result()
    out["done"] = released is not None
    return out


def phase_report(out):
    """Per phase: (steps, switches, cycles, sign flips, max |dF| / bound, max |dF|)."""
    F, ph, bound = out["F"], out["phase"], out["bound"]
    rep = {}
    for p in dict.fromkeys(ph.tolist()):
        m = np.flatnonzero(ph == p)
        sel = np.r_[m[0] - 1, m] if m[0] > 0 else m          # the step into the phase counts
        r, k, dF = one_step_ratio(F[sel], bound[sel])
        rep[p] = (len(m), contact_switches(F[sel]), on_off_cycles(F[m]), sign_flips(F[m]), r, dF)
    return rep


def _message(out, name):
    lines = [f"{name}: K {out['K']:.0f} N/m, max |F| {np.linalg.norm(out['F'], axis=1).max():.3f} N"]
    for p, (n, sw, cyc, flips, r, dF) in phase_report(out).items():
        lines.append(f"  {p:9s} {n:5d} steps: {sw} switches, {cyc} on/off cycles, {flips} sign "
                     f"flips, largest step {dF:.3f} N = {r:.2f} of the bound")
    return "\n".join(lines)


def check_smooth(out, name, phases=SMOOTH_PHASES, bounded=None):
    msg = _message(out, name)
    print(msg)
    assert out["done"], f"{name}: the grasp did not run to its end\n{msg}"
    assert out["grasped"].max() > 0, f"{name}: nothing grasped\n{msg}"
    rep = phase_report(out)
    for p, allowed in phases.items():
        if p not in rep:
            continue
        n, sw, cyc, flips, r, dF = rep[p]
        assert sw <= allowed and cyc <= max(0, allowed - 1), f"{name}, {p}: chatter\n{msg}"
        # lifting turns the capture's squeeze (the tissue pushing the jaws apart) into a pull;
        # lowering the opened jaws after the release, the lower jaw leaves the tissue's
        # underside while the upper one comes down onto its top (measured at 10 ms: each
        # jaw's force smooth, the net crossing zero in steps of 0.06 of the bound); releasing,
        # the recoil of the border that left the jaws touches them from the other side
        # (SMOOTH_PHASES): one crossing, bounded step by step like any other change; more is
        # chatter
        assert flips <= (1 if p in ONE_CROSSING else 0), \
            f"{name}, {p}: the force changes sign\n{msg}"
    for p in (phases if bounded is None else bounded):
        if p in rep:
            assert rep[p][4] <= 1.0, f"{name}, {p}: a one-step change above the bound\n{msg}"


# --------------------------------------------------------------------------------------------
# the tests
# --------------------------------------------------------------------------------------------


def test_measures_count_what_they_say():
    """The measures on hand-made traces: a force chattering 0 / 0.2 N every step is one on/off
    cycle per two steps; a smooth ramp has none; a reversal is one sign flip."""
    chatter = np.zeros((10, 3))
    chatter[::2, 2] = -0.2
    assert on_off_cycles(chatter) == 4 and contact_switches(chatter) == 9
    ramp = np.c_[np.zeros(10), np.zeros(10), -np.linspace(0.1, 1.0, 10)]
    assert on_off_cycles(ramp) == 0 and sign_flips(ramp) == 0
    assert sign_flips(np.r_[ramp, -ramp]) == 1
    r, k, dF = one_step_ratio(ramp, np.full(10, 0.2))
    assert dF == pytest.approx(0.1) and r == pytest.approx(0.5)


@pytest.mark.parametrize("scene", ("liver", "kidney"))
@pytest.mark.parametrize("dt", TIMESTEPS)
def test_scene_grasp_is_smooth(scene, dt):
    """The main job's grasp (open, advance, close, lift and hold, release, lower, back off) in
    both scenes at every timestep of the hard-case matrix: no chatter or sign flip while closing,
    holding, lifting, releasing and lowering, and no one-step change above the commanded
    motion's bound in those phases (the approach and the back off are reported: SMOOTH_PHASES)."""
    check_smooth(scene_grasp(scene, dt), f"{scene} dt {dt * 1e3:g} ms")


#: Retraction seed 3 was a strict xfail until the liver's conforming mesh: the approach rammed
#: the jaw's tip face into the border front to 2 N and closing slid that face's edge past the
#: pushed point (a 2.19 N one-step drop); the border site is now read off the fine surface.
@pytest.mark.parametrize("seed", (0, 3))
def test_retraction_env_grasp_is_smooth(seed):
    """The Retraction env (5 ms MuJoCo steps, its scripted policy, the jaws then commanded open):
    the same measures on every MuJoCo step (the approach is reported, not asserted:
    SMOOTH_PHASES)."""
    out = env_grasp(seed)
    check_smooth(out, f"Retraction seed {seed}", phases={"close": 2, "lift": 0, "hold": 0,
                                                         "release": 1})


@pytest.mark.parametrize("dt", (0.001, 0.002, 0.01))
def test_retraction_env_grasp_is_smooth_at_other_timesteps(dt):
    """The env at other MuJoCo timesteps of the matrix (dividing its 20 ms control step)."""
    out = env_grasp(0, timestep=dt)
    check_smooth(out, f"Retraction dt {dt * 1e3:g} ms", phases={"close": 2, "lift": 0, "hold": 0,
                                                                "release": 1})


def test_main_job_trace_keeps_its_columns_and_press(tmp_path):
    """The main job's CSV keeps its columns (scripts read them), and its grasp phases are
    smooth by the same measures."""
    from mjbem.episode import run_press_and_grasp

    import io

    res = run_press_and_grasp(video=None, trace=tmp_path / "t.csv", out=io.StringIO())
    header = (tmp_path / "t.csv").read_text().splitlines()[0].split(",")
    assert header[:7] == ["time_s", "probe_fx_N", "probe_fy_N", "probe_fz_N", "grasper_fx_N",
                          "grasper_fy_N", "grasper_fz_N"]
    t, F, ph = read_trace(tmp_path / "t.csv")
    assert np.allclose(F, res["grasper_force"], rtol=1e-5, atol=1e-9)
    rep = {p: (contact_switches(F[ph == p]), sign_flips(F[ph == p])) for p in SMOOTH_PHASES}
    for p, allowed in SMOOTH_PHASES.items():
        assert rep[p][0] <= allowed and rep[p][1] <= (1 if p in ONE_CROSSING else 0), rep
