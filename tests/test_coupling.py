"""Coupling: instrument contacts in, organ deformation and forces out (issue 4, hard cases).

The reference for every press is the BEM operator itself, dense: ``Xi M`` (compliance after the
pressure mask) assembled from :meth:`Compliance.matrix` and the mask matrix, and the contact
complementarity problem on the touched points solved by projected Gauss-Seidel (not the
plugin's active set), with the instrument's surface intersected along each point's contact
direction by the test. The plugin steps MuJoCo and the organ through the ramp; its force sensor
must settle on that answer.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mjbem.plugin.coupling import (
    ContactPoints,
    MaskedCompliance,
    implicit_forces,
    line_interval,
    solve_contacts,
)

from mjbem.reference.scenes import GRASPER_FILE, GRASPER_SCENE, SLIDE_JOINT, body_scene
from organ_fixtures import (
    MOCAP_PROBE,
    PROBE_RADIUS,
    SLIDE_PROBE,
    organ_like_organ,
    plate_organ,
    probe_scene,
    top_point,
    warnings,
)

# Tolerances and settings, in one place (the figures).
FORCE_RTOL = 0.03          # settled force against the BEM prediction
OVERSHOOT_MAX = 0.10       # max |F| / settled |F| - 1
RIPPLE_MAX = 0.01          # peak-to-peak of |F| after settling / mean
TIMESTEPS = (0.0005, 0.001, 0.002, 0.005)
MODULI = (1e3, 100e3, 1e6)
DEPTH = 0.003              # press depth below the rest surface (m)
RAMP = 0.4                 # s, probe from 5 mm above to the depth
HOLD = 0.8                 # s
SETTLED = 0.3              # s at the end over which the ripple is measured
PGS_SWEEPS = 5000


# --------------------------------------------------------------------------------------------
# references
# --------------------------------------------------------------------------------------------


def dense_masked_compliance(organ):
    """``Xi M`` (3n x 3n): displacement per nodal force through the mask, forces on held
    vertices going into the support."""
    Xi = organ.compliance.matrix()
    M = organ.mask.matrix.toarray().copy()
    M[:, organ.fixed] = 0.0
    return Xi @ np.kron(M, np.eye(3))


def reference_force(organ, model, data, geoms, directions, XiM=None):
    """Force on the instrument (N, world) that the BEM predicts for its current pose.

    Points: the free coarse vertices, each with the direction ``m`` it is pushed along (the
    contact law's geometry: towards the instrument; ``directions`` maps vertex -> unit vector,
    the plugin's frozen contact directions). The instrument surface on each point's line
    ``rest + s m`` gives the required displacement; the contact LCP ``W lam >= g, lam >= 0``
    on the dense ``Xi M`` is solved by projected Gauss-Seidel.
    """
    XiM = dense_masked_compliance(organ) if XiM is None else XiM
    v = np.asarray(organ.surfaces.coarse.vertices)
    S = np.array(sorted(directions), dtype=np.int64)
    S = S[~organ.fixed[S]]
    m = np.array([directions[i] for i in S])
    lo_all = np.full(len(S), np.inf)
    for g in geoms:
        lo, hi = line_interval(int(model.geom_type[g]), model.geom_size[g], data.geom_xpos[g],
                               data.geom_xmat[g], v[S], m)
        ok = np.isfinite(lo)
        lo_all[ok] = np.minimum(lo_all[ok], lo[ok])
    keep = np.isfinite(lo_all)
    S, m, g = S[keep], m[keep], -lo_all[keep]
    dofs = (3 * S[:, None] + np.arange(3)).ravel()
    W = np.einsum("pa,paqb,qb->pq", m, XiM[np.ix_(dofs, dofs)].reshape(len(S), 3, len(S), 3), m)
    lam = np.zeros(len(S))
    for _ in range(PGS_SWEEPS):
        for i in range(len(S)):
            r = g[i] - W[i] @ lam + W[i, i] * lam[i]
            lam[i] = max(0.0, r / W[i, i])
    return (lam[:, None] * m).sum(axis=0)


# --------------------------------------------------------------------------------------------
# building blocks
# --------------------------------------------------------------------------------------------

_SIZES = {2: [0.3, 0, 0], 3: [0.2, 0.5, 0], 4: [0.2, 0.3, 0.4], 5: [0.2, 0.5, 0], 6: [0.2, 0.3, 0.4]}


def _inside(kind, size, q):
    """Whether local points ``q (m, 3)`` are inside the geom."""
    x, y, z = q.T
    if kind == 2:
        return np.linalg.norm(q, axis=1) <= size[0]
    if kind == 3:
        zc = np.clip(z, -size[1], size[1])
        return x * x + y * y + (z - zc) ** 2 <= size[0] ** 2
    if kind == 4:
        return np.sum((q / size) ** 2, axis=1) <= 1
    if kind == 5:
        return (x * x + y * y <= size[0] ** 2) & (np.abs(z) <= size[1])
    return np.all(np.abs(q) <= size, axis=1)


@pytest.mark.parametrize("kind", sorted(_SIZES))
def test_line_interval_matches_sampling(kind):
    rng = np.random.default_rng(kind)
    size = np.array(_SIZES[kind])
    R, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    pos = rng.normal(size=3) * 0.1
    P = rng.normal(size=(200, 3)) * 0.5
    N = rng.normal(size=(200, 3))
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    lo, hi = line_interval(kind, size, pos, R, P, N)
    s = np.linspace(-3, 3, 6001)
    worst = 0.0
    for i in range(len(P)):
        inside = _inside(kind, size, (P[i] + s[:, None] * N[i] - pos) @ R)
        if inside.any():
            assert np.isfinite(lo[i]), f"line {i} meets the geom but lo is NaN"
            worst = max(worst, abs(s[inside].min() - lo[i]), abs(s[inside].max() - hi[i]))
        else:
            assert not np.isfinite(lo[i]) or hi[i] - lo[i] < 2e-3, f"line {i} misses, got {lo[i]}..{hi[i]}"
    assert worst < 2e-3, f"interval ends off by {worst} (sampling step 1e-3)"


@pytest.mark.parametrize("kind", sorted(_SIZES))
def test_compiled_geometry_matches_numpy(kind):
    """The compiled geometry the step uses against its NumPy reference (tests/plugin_reference)."""
    import plugin_reference as numpy_ref

    from mjbem.plugin.geometry import line_interval as compiled_interval
    from mjbem.plugin.geometry import outward_normal as compiled_normal

    rng = np.random.default_rng(10 + kind)
    size = np.array(_SIZES[kind])
    R, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    pos = rng.normal(size=3) * 0.1
    P = rng.normal(size=(300, 3)) * 0.5
    N = rng.normal(size=(300, 3))
    N /= np.linalg.norm(N, axis=1, keepdims=True)
    a, b = numpy_ref.line_interval(kind, size, pos, R, P, N), compiled_interval(kind, size, pos, R, P, N)
    np.testing.assert_allclose(a[0], b[0], atol=1e-12)
    np.testing.assert_allclose(a[1], b[1], atol=1e-12)
    np.testing.assert_allclose(numpy_ref.outward_normal(kind, size, pos, R, P),
                               compiled_normal(kind, size, pos, R, P), atol=1e-12)


def test_compiled_winding_number_matches_numpy():
    """The compiled inside test of the onset check (winding number of the rest surface) against
    the same formula in NumPy, for points inside, outside and near the surface."""
    from mjbem.plugin.kernels import winding

    organ = organ_like_organ(frequency=5)
    v = np.asarray(organ.surfaces.coarse.vertices)
    f = np.asarray(organ.surfaces.coarse.faces, dtype=np.int64)
    rng = np.random.default_rng(5)
    lo, hi = v.min(axis=0), v.max(axis=0)
    pts = rng.uniform(lo - 0.01, hi + 0.01, size=(60, 3))
    inside = 0
    for q in pts:
        a, b, c = (v[f[:, k]] - q for k in range(3))
        la, lb, lc = (np.linalg.norm(x, axis=1) for x in (a, b, c))
        num = np.einsum("ij,ij->i", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("ij,ij->i", a, b) * lc + np.einsum("ij,ij->i", b, c) * la
               + np.einsum("ij,ij->i", c, a) * lb)
        ref = np.arctan2(num, den).sum() / (2 * np.pi)
        got = winding(np.ascontiguousarray(v), f, *q)
        assert abs(got - ref) < 1e-9, (q, got, ref)
        inside += got > 0.5
    assert 0 < inside < len(pts), "the sample must have points inside and outside"


def test_masked_blocks_match_dense_operator():
    organ = organ_like_organ(frequency=5)
    s = organ.surfaces
    pts = ContactPoints.from_mesh(s.coarse.vertices, s.coarse.faces, s.particles.face, s.particles.barycentric)
    C = MaskedCompliance.of_organ(organ, pts)
    XiM = dense_masked_compliance(organ)
    ids = np.array([3, 40, 120, 121, 200, 251])
    dofs = (3 * ids[:, None] + np.arange(3)).ravel()
    err = np.abs(C.block(ids, ids) - XiM[np.ix_(dofs, dofs)]).max() / np.abs(XiM).max()
    assert err < 1e-6, f"block differs from the dense Xi M by {err:.2e} (relative)"
    assert C.held[organ.fixed].all() and not C.held[~organ.fixed].any()


def test_active_set_solves_the_complementarity_problem():
    rng = np.random.default_rng(1)
    m = 12
    B = rng.normal(size=(m + 2, m + 2))
    A = B @ B.T / (m + 2) + np.eye(m + 2)                 # SPD, like a capacitance matrix
    rhs = rng.normal(size=m + 2)
    uni = np.r_[np.ones(m, bool), [False, False]]         # two bilateral rows
    G = rng.normal(size=(m + 2, 6))
    z, K, _, active = solve_contacts(A, rhs, uni, G)
    slack = A @ z - rhs
    assert z[uni].min() >= 0 and slack[uni].min() > -1e-8, (z[uni].min(), slack[uni].min())
    assert np.abs(z[uni] * slack[uni]).max() < 1e-8 and np.abs(slack[~uni]).max() < 1e-8
    assert np.all(np.linalg.eigvalsh(0.5 * (K + K.T)) > -1e-9), "contact stiffness must not be negative"
    # warm-started from any set, the same solution
    z2, *_ = solve_contacts(A, rhs, uni, G, warm=rng.random(m + 2) < 0.5)
    assert np.allclose(z, z2, atol=1e-10)


def test_constraint_matrix_matches_dense_operator():
    organ = organ_like_organ(frequency=5)
    s = organ.surfaces
    pts = ContactPoints.refined(s.coarse.vertices, s.coarse.faces)
    C = MaskedCompliance.of_organ(organ, pts)
    rng = np.random.default_rng(2)
    ids = rng.choice(len(pts), 20, replace=False)
    e = rng.normal(size=(20, 3))
    e /= np.linalg.norm(e, axis=1, keepdims=True)
    XiM = dense_masked_compliance(organ)
    n = len(s.coarse.vertices)
    Bm = np.zeros((3 * len(ids), 3 * n))
    for r, p in enumerate(ids):
        for c, w in zip(pts.corners[p], pts.weights[p]):
            Bm[3 * r : 3 * r + 3, 3 * c : 3 * c + 3] += w * np.eye(3)
    E = np.zeros((3 * len(ids), len(ids)))
    for r in range(len(ids)):
        E[3 * r : 3 * r + 3, r] = e[r]
    ref = E.T @ Bm @ XiM @ Bm.T @ E
    err = np.abs(C.constraint_matrix(ids, e) - ref).max() / np.abs(ref).max()
    assert err < 1e-6, f"constraint matrix differs from the dense one by {err:.2e}"


def test_implicit_force_is_exact_at_rest_and_damps_a_stiff_spring():
    K = np.eye(3) * 1e7          # N/m, far stiffer than dt allows explicitly
    A = np.eye(3) / 0.01         # 10 g
    F = np.array([0.0, 0.0, 5.0])
    at_rest = implicit_forces(F, K, A, np.zeros(3), 0.005, other_acceleration=-A @ F)
    assert np.allclose(at_rest, F, rtol=1e-12), at_rest
    # explicit Euler on this spring grows by |1 - dt^2 k/m| per step; the implicit force decays
    x, v, dt = 1e-3, 0.0, 0.005
    for _ in range(200):
        f = implicit_forces(np.array([0, 0, -K[2, 2] * x]), K, A, np.array([0, 0, v]), dt)[2]
        v += dt * f / 0.01
        x += dt * v
        assert np.isfinite(x) and abs(x) <= 1e-3 * (1 + 1e-12), x


# --------------------------------------------------------------------------------------------
# quasi-static press: the force settles on the BEM's answer, for every dt and E
# --------------------------------------------------------------------------------------------


def _press(organ, template, dt, **kw):
    i, top = top_point(organ)
    model, data, plugin = probe_scene(organ, template, dt, top, **kw)
    geoms = plugin.organs["organ"].coupling._geoms
    steps = int(round((RAMP + HOLD) / dt))
    start = 0.005 + PROBE_RADIUS
    forces = np.zeros((steps, 3))
    for k in range(steps):
        s = min(k * dt / RAMP, 1.0)
        offset = start - (0.005 + DEPTH) * s            # tip centre above the rest top point
        if template is MOCAP_PROBE:
            data.mocap_pos[0] = top + [0, 0, PROBE_RADIUS + offset]
        else:
            data.ctrl[0] = offset - start
        plugin.step()
        forces[k] = data.sensor("organ_force").data
    assert not warnings(data), warnings(data)
    return model, data, plugin, geoms, forces


def _check_press(label, organ, model, data, geoms, forces, dt, coupling):
    held = np.flatnonzero(coupling.detector.direction_geom >= 0)
    ref = reference_force(organ, model, data, geoms, {int(i): coupling.detector.directions[i] for i in held})
    mag = np.linalg.norm(forces, axis=1)
    final = mag[-1]
    err = np.linalg.norm(forces[-1] - ref) / np.linalg.norm(ref)
    overshoot = mag.max() / final - 1.0
    tail = mag[-max(2, int(round(SETTLED / dt))):]
    ripple = np.ptp(tail) / tail.mean()
    msg = (f"{label}: F = {forces[-1].round(6)} N, BEM {ref.round(6)} N, error {err:.2%} "
           f"(< {FORCE_RTOL:.0%}), overshoot {overshoot:.2%} (< {OVERSHOOT_MAX:.0%}), "
           f"ripple {ripple:.3%} (< {RIPPLE_MAX:.0%})")
    print(msg)
    assert np.all(np.isfinite(forces)), msg
    assert err < FORCE_RTOL and overshoot < OVERSHOOT_MAX and ripple < RIPPLE_MAX, msg


@pytest.mark.parametrize("E", MODULI)
@pytest.mark.parametrize("dt", TIMESTEPS)
def test_press_kinematic_probe_settles_on_bem_force(dt, E):
    organ = organ_like_organ(E)
    model, data, plugin, geoms, forces = _press(organ, MOCAP_PROBE, dt)
    _check_press(f"mocap probe dt={dt * 1e3:g} ms E={E:g} Pa", organ, model, data, geoms, forces, dt,
                 plugin.organs["organ"].coupling)


@pytest.mark.parametrize("E", MODULI)
@pytest.mark.parametrize("dt", TIMESTEPS)
def test_press_actuated_probe_settles_on_bem_force(dt, E):
    """A probe with a slide joint and a position servo (65 g, kp 1000 N/m): its force reaches
    MuJoCo through the linearly implicit xfrc_applied, stable at 5 ms even at 1 MPa."""
    organ = organ_like_organ(E)
    kp, mass = 1000.0, 0.065
    model, data, plugin, geoms, forces = _press(organ, SLIDE_PROBE, dt, kp=kp, kv=2 * np.sqrt(kp * mass))
    _check_press(f"actuated probe dt={dt * 1e3:g} ms E={E:g} Pa", organ, model, data, geoms, forces, dt,
                 plugin.organs["organ"].coupling)


# --------------------------------------------------------------------------------------------
# hard cases
# --------------------------------------------------------------------------------------------


def test_fast_strike_does_not_tunnel():
    """A mocap probe driven at 1 m/s, 5 mm per step, into the organ: the point under it stays
    under the tip at every step and the force grows with depth."""
    organ = organ_like_organ(100e3)
    dt = 0.005
    i, top = top_point(organ)
    model, data, plugin = probe_scene(organ, MOCAP_PROBE, dt, top, height=0.01)
    tip0 = top[2] + PROBE_RADIUS + 0.01
    last = 0.0
    for k in range(1, 6):                      # tip down to 1.5 cm (6 radii) below the surface
        data.mocap_pos[0, 2] = tip0 - 1.0 * dt * k
        plugin.step()
        centre = data.mocap_pos[0]
        fz = data.sensor("organ_force").data[2]
        # distance of the struck point's target to the probe's axis (tip centre up the shaft)
        p = organ.particle_targets[i] - centre
        gap = np.linalg.norm(p - [0, 0, np.clip(p[2], 0.0, 0.1)]) - PROBE_RADIUS
        if centre[2] - PROBE_RADIUS < top[2]:
            # the point the tip came down on is not inside the probe (it went down with it)
            assert gap > -1e-6 and organ.particle_targets[i, 2] < top[2] - 0.5 * (top[2] - centre[2]), \
                f"step {k}: struck point {gap * 1e3:.3f} mm from the probe surface"
            assert fz > last, f"step {k}: force {fz} did not grow (was {last})"
            last = fz
    assert last > 0


def test_dynamic_probe_striking_at_1_m_per_s_is_stopped_and_thrown_back():
    """A 65 g probe on a slide, unactuated (kp = kv = 0), hitting the organ at 1 m/s with 5 ms
    steps (5 mm per step: twice the tip radius): the organ stops it and throws it back."""
    organ = organ_like_organ(100e3)
    dt = 0.005
    i, top = top_point(organ)
    model, data, plugin = probe_scene(organ, SLIDE_PROBE, dt, top, height=0.002, kp=0.0, kv=0.0)
    data.qvel[0] = -1.0
    z = []
    for _ in range(200):
        plugin.step()
        z.append(data.qpos[0])
        assert np.all(np.isfinite(data.qpos)) and np.all(np.isfinite(organ.particle_positions))
    z = np.array(z)
    depth = -(z.min() + 0.002)                     # tip below the rest surface point (m)
    rebound = np.flatnonzero(np.diff(z) > 0)
    msg = f"deepest tip {depth * 1e3:.1f} mm below the surface, rebound after {rebound[:1] * dt} s"
    print(msg)
    assert 0 < depth < 0.02, msg
    assert rebound.size, msg
    assert not warnings(data), warnings(data)


def _contact_force(model, data, i):
    import mujoco

    f = np.zeros(6)
    mujoco.mj_contactForce(model, data, i, f)
    return f[:3]


PADDLE = body_scene("paddle", [SLIDE_JOINT,
                               '<geom name="paddle" type="box" size="0.02 0.02 0.002" mass="0.2"/>'],
                    option=' integrator="implicitfast" gravity="0 0 0"',
                    world=['<geom name="support" type="plane" size="0.2 0.2 0.01" pos="0 0 {floor}"/>'])


@pytest.mark.slow      # several seconds: the full run only
def test_1000_N_push_stays_bounded_and_finite():
    """A 4 x 4 cm paddle (200 g, on a slide) pushed down with 1000 N on an organ lying on its
    support: it comes to rest where the organ (and, once the tissue is crushed, the support)
    pushes back 1000 N; nothing rings, nothing is NaN."""
    import mujoco

    from mjbem.plugin.scene import load_scene

    organ = organ_like_organ(1e6, held="bottom")
    dt = 0.002
    v = np.asarray(organ.surfaces.coarse.vertices)
    xml = PADDLE.format(dt=dt, x=0.0, y=0.0, z=v[:, 2].max() + 0.0021, floor=v[:, 2].min())
    model, data, plugin = load_scene(mujoco.MjSpec.from_string(xml), organs={"organ": organ})
    body = model.body("paddle").id
    zs = []
    for k in range(1000):                     # push ramped to 1000 N over 0.5 s, then held
        push = 1000.0 * min(1.0, k * dt / 0.5)
        coupling_part = plugin.organs["organ"].coupling.wrenches.applied
        data.xfrc_applied[body, 2] = -push + (coupling_part[:, 2].sum() if len(coupling_part) else 0.0)
        plugin.step()
        zs.append(data.qpos[0])
        assert np.all(np.isfinite(data.qpos)) and np.all(np.isfinite(data.qvel))
        assert np.all(np.isfinite(organ.particle_positions))
    zs = np.array(zs)
    fz = data.sensor("organ_force").data[2]
    support = sum(np.linalg.norm(_contact_force(model, data, i)) for i in range(data.ncon))
    msg = (f"paddle at {zs[-1] * 1e3:.1f} mm, moved {np.ptp(zs[-100:]) * 1e6:.1f} um in the last "
           f"0.2 s; organ force {fz:.1f} N + support {support:.1f} N against the 1000 N push")
    print(msg)
    assert np.ptp(zs[-100:]) < 1e-4, msg
    assert abs(fz + support - 1000.0) < 10.0, msg
    assert not warnings(data), warnings(data)


def test_push_on_the_fixed_region_moves_nothing_there():
    organ = organ_like_organ(100e3)
    v = np.asarray(organ.surfaces.coarse.vertices)
    held = np.flatnonzero(organ.fixed)
    i = int(held[np.argmax(v[held, 2] - 10 * np.abs(v[held, 1]))])
    model, data, plugin = probe_scene(organ, MOCAP_PROBE, 0.002, v[i])
    for k in range(200):
        data.mocap_pos[0, 2] = v[i, 2] + PROBE_RADIUS + 0.005 - 0.01 * min(1.0, k / 100)
        plugin.step()
    x = organ.particle_positions
    moved = np.abs(x[organ.fixed] - organ.rest_positions[organ.fixed]).max()
    assert moved == 0.0, f"held particles moved by {moved} m"
    assert plugin.organs["organ"].coupling.held_contacts > 0, "the push on the held region must be reported"
    assert np.all(np.isfinite(data.sensor("organ_force").data))


def test_instrument_starting_inside_is_reported_then_released():
    organ = organ_like_organ(100e3)
    i, top = top_point(organ)
    model, data, plugin = probe_scene(organ, MOCAP_PROBE, 0.002, top)
    data.mocap_pos[0] = top - [0, 0, 0.015]            # tip 1.5 cm inside, shaft through the wall
    coupling = plugin.organs["organ"].coupling
    plugin.step()
    assert coupling.inside[0], "a probe starting inside must be reported"
    assert np.all(np.isfinite(data.sensor("organ_force").data))
    assert np.linalg.norm(data.sensor("organ_force").data) == 0.0
    for k in range(100):                                # pull it out
        data.mocap_pos[0, 2] += 0.0005
        plugin.step()
        assert np.all(np.isfinite(organ.particle_positions))
    assert not coupling.inside[0], "the report clears once the probe is out"
    # and it presses normally afterwards
    for k in range(100):
        data.mocap_pos[0, 2] = top[2] + PROBE_RADIUS + 0.002 - 0.004 * k / 100
        plugin.step()
    assert data.sensor("organ_force").data[2] > 0


# --------------------------------------------------------------------------------------------
# grasping
# --------------------------------------------------------------------------------------------

GRASPER = GRASPER_SCENE   # the grasper mounted shaft along +x (mjbem.reference.scenes)


@pytest.mark.slow      # several seconds: the full run only
def test_grasp_drags_the_surface_and_release_recovers():
    """A grasper (shaft along +x, jaws pointing -x, moving jaw above) closes on the free end of
    a 6 mm plate, lifts 1 cm and opens: the grasped points follow the jaws, the sensor feels
    the plate pulling down, and after the release the plate recovers with its viscosity."""
    OPEN, SQUEEZE = 0.015, 0.009                           # jaw gaps (m), flap 12 mm
    import mujoco

    from mjbem.plugin.scene import load_scene

    organ = plate_organ(100e3)
    dt = 0.002
    xml = GRASPER.format(dt=dt, file=GRASPER_FILE)
    model, data, plugin = load_scene(mujoco.MjSpec.from_string(xml), organs={"organ": organ})
    coupling = plugin.organs["organ"].coupling
    bottom = np.asarray(organ.surfaces.coarse.vertices)[:, 2].min()
    hinge = np.array([0.05 + 0.008, 0.0, bottom - 1e-4])   # jaws 12 mm over the flap's end
    rest = coupling.points.rest
    data.mocap_pos[0] = hinge + [0.03, 0, 0]               # away, open the jaw
    data.ctrl[0] = OPEN
    plugin.step(750)
    for k in range(100):                                   # slide in under / over the end
        data.mocap_pos[0] = hinge + [0.03 * (1 - (k + 1) / 100), 0, 0]
        plugin.step()
    data.ctrl[0] = SQUEEZE                                 # close to a 3 mm gap
    plugin.step(300)
    assert coupling.grasps, f"nothing grasped (stats {coupling.stats})"
    grasped = np.concatenate([g.points for g in coupling.grasps])
    z0 = coupling.point_positions(grasped)[:, 2].mean()
    for k in range(250):                                   # lift 1 cm in 0.5 s
        data.mocap_pos[0, 2] += 0.01 / 250
        plugin.step()
    plugin.step(250)
    lift = coupling.point_positions(grasped)[:, 2].mean() - z0
    fz = data.sensor("organ_force").data[2]
    assert lift > 0.008, f"grasped points rose {lift * 1e3:.2f} mm for a 10 mm lift"
    assert fz < 0, f"the plate must pull the grasper down, sensor says {fz:.4f} N"
    data.ctrl[0] = OPEN                                    # open: release
    plugin.step(100)
    assert not coupling.grasps, "opening the jaws releases"
    data.mocap_pos[0, 0] += 0.05                           # out of the way
    heights = []
    for _ in range(1500):
        plugin.step()
        heights.append(coupling.point_positions(grasped)[:, 2].mean() - rest[grasped, 2].mean())
    heights = np.array(heights)
    t90 = dt * np.argmax(np.abs(heights) < 0.1 * heights[0])
    msg = (f"lift {lift * 1e3:.2f} mm, pull {fz:.4f} N; after release {heights[0] * 1e3:.2f} mm, "
           f"90 % recovered after {t90:.3f} s, undershoot {heights.min() * 1e3:.2f} mm, "
           f"{heights[-1] * 1e3:.4f} mm at 3 s")
    print(msg)
    assert abs(heights[-1]) < 1e-4, msg
    # the recovery takes the time of the spring layer (k = 40 /s^2, d = 6 /s: ~0.1-0.3 s) and
    # overshoots little (damping ratio 0.47)
    assert heights[0] > 0.004 and t90 > 0.05 and heights.min() > -0.3 * heights[0], msg
    assert not warnings(data), warnings(data)


#: Jaw creep past the grasp stop (m) allowed: the servo's command is clamped at the stop, so
#: the jaw settles on it (measured 0.01-0.02 mm at 0.5-10 ms; the soft joint limit alone let it
#: creep 0.84-1.43 mm, with a ~2 N squeeze into the tissue it holds).
JAW_CREEP_MAX = 1e-4


def _grasper_on_plate(dt, integrator="implicitfast"):
    """The grasper of ``models/instruments`` with its jaws open (12.5 mm) around the free end
    of a 6 mm plate (100 kPa); returns ``model, data, plugin, coupling``."""
    import mujoco

    from mjbem.plugin.scene import load_scene

    organ = plate_organ(100e3)
    xml = GRASPER.format(dt=dt, file=GRASPER_FILE).replace('"implicitfast"', f'"{integrator}"')
    model, data, plugin = load_scene(mujoco.MjSpec.from_string(xml), organs={"organ": organ})
    bottom = np.asarray(organ.surfaces.coarse.vertices)[:, 2].min()
    data.mocap_pos[0] = [0.05 + 0.008, 0.0, bottom - 1e-4]    # jaws 12 mm over the flap's end
    data.qpos[model.joint("grasper_jaw_a").qposadr[0]] = 0.0125
    return model, data, plugin, plugin.organs["organ"].coupling


@pytest.mark.parametrize("dt", (0.002, 0.01))
def test_grasp_jaw_holds_its_stop_and_opening_releases_at_once(dt):
    """Squeezed shut (servo target 9 mm, 3 mm inside the tissue), the moving jaw stops where it
    captured the tissue and stays there while the grasper lifts; commanding it open releases
    the grasp on that step (its bilateral hold ends: the load it carried is handed back as the
    jaws open, mjbem.plugin.grasp), restores the jaw's joint and control ranges once the load
    is back (within GRASP_RELEASE_TIME; before issue 13 they were restored on the open step,
    with the whole load dropped at once), and does not grasp again while the jaws open."""
    from mjbem.plugin.grasp import GRASP_RELEASE_TIME

    model, data, plugin, coupling = _grasper_on_plate(dt)
    jaw = model.joint("grasper_jaw_a")
    q = lambda: float(data.qpos[jaw.qposadr[0]])                     # noqa: E731
    ranges = model.jnt_range[jaw.id].copy(), model.actuator_ctrlrange[0].copy()
    data.ctrl[0] = 0.009
    for _ in range(int(round(0.08 / dt))):
        plugin.step()
    assert coupling.grasps, f"nothing grasped (stats {coupling.stats})"
    stop = float(model.jnt_range[jaw.id, 0])
    assert model.actuator_ctrlrange[0, 0] == pytest.approx(stop, abs=1e-12)   # kp = -bias
    lowest = q()
    for k in range(int(round(0.14 / dt))):                           # lift 5 mm, hold
        data.mocap_pos[0, 2] += 0.005 / max(1, int(round(0.1 / dt))) if k * dt < 0.1 else 0.0
        plugin.step()
        lowest = min(lowest, q())
    msg = f"dt {dt}: jaw {1e3 * (stop - lowest):.3f} mm past its stop {1e3 * stop:.2f} mm"
    print(msg)
    assert coupling.grasps, msg
    assert stop - lowest < JAW_CREEP_MAX, msg
    data.ctrl[0] = 0.015                                             # open
    plugin.step()
    assert not coupling.grasps, f"{msg}; still grasping one step after the open command"
    for _ in range(int(round(GRASP_RELEASE_TIME / dt)) + 1):
        plugin.step()
        assert not coupling.grasps, "grasped again while the jaws open"
    assert not coupling.grasping.active, f"{msg}; still letting go after {GRASP_RELEASE_TIME} s"
    assert np.array_equal(model.jnt_range[jaw.id], ranges[0])
    assert np.array_equal(model.actuator_ctrlrange[0], ranges[1])
    for _ in range(int(round(0.05 / dt))):
        plugin.step()
        assert not coupling.grasps, "grasped again while the jaws open"
    assert q() > stop, msg


def test_a_grasp_taken_nearly_open_lets_go_when_commanded_fully_open():
    """Jaws that took the tissue closer to their open end than GRASP_RELEASE_COMMAND (a thick
    border between nearly open jaws: the main job's grasp at 0.5 ms took it 0.18 mm from the
    end and held it for good) let go when the servo is commanded to the open end of its
    original control range, or beyond it; short of that end, or with an unlimited control
    range, the threshold alone decides."""
    from types import SimpleNamespace

    from mjbem.plugin.grasp import GRASP_RELEASE_COMMAND, _commanded_open

    stop = 0.015 - 0.18e-3                                  # ctrl holding the jaw at capture
    data = SimpleNamespace(ctrl=np.zeros(1))
    for ctrl, limited, opens in ((0.015, True, True), (0.016, True, True),
                                 (0.0149, True, False), (0.015, False, False),
                                 (stop - 1e-3, True, False)):
        data.ctrl[0] = ctrl
        wanted = _commanded_open(data, (0, (0.0, 0.015), limited, stop, 1.0))
        assert (wanted > 0.0) == opens, (ctrl, limited, wanted)
        if opens:
            assert wanted == pytest.approx(ctrl - stop)
    # a closing slope of the other sign (the command grows as the jaw closes)
    data.ctrl[0] = -0.015
    assert _commanded_open(data, (0, (-0.015, 0.0), True, -stop, -1.0)) > 0.0
    data.ctrl[0] = stop + 2 * GRASP_RELEASE_COMMAND - 0.015   # far from the open end
    assert _commanded_open(data, (0, (0.0, 0.03), True, stop - 0.015, 1.0)) > 0.0


#: Capture continuity: the organ's load across the step a grasp captures, against the step
#: before. Holding the captured vertices where the contacts left them, with the same other
#: loads, reproduces the contact forces that put them there (linear BEM, the jaws' load moves
#: onto the held vertices), so the load is continuous up to the jaws' motion over one step;
#: measured ratios 1.000 (plate, 2 and 10 ms) and 1.000 (Retraction seed 3, where the load had
#: jumped 2.1 -> 14.2 N when a point kept one jaw's push direction against the other jaw).
CAPTURE_JUMP_MAX = 1.25
CAPTURE_JUMP_FLOOR = 1e-3    # N: below this a jump is round-off on an unloaded organ


@pytest.mark.parametrize("dt", (0.002, 0.01))
def test_grasp_capture_does_not_jump_the_force(dt):
    """Across the capture step, the squeeze (sum of the contact force magnitudes on the organ)
    and the net force on the grasper change by at most ``CAPTURE_JUMP_MAX``."""
    model, data, plugin, coupling = _grasper_on_plate(dt)
    data.ctrl[0] = 0.009
    squeeze, net = [0.0], [0.0]
    for _ in range(int(round(0.08 / dt))):
        plugin.step()
        squeeze.append(float(np.linalg.norm(coupling.solution.forces, axis=1).sum()))
        net.append(float(np.linalg.norm(coupling.instrument_forces[0])))
        if coupling.grasps:
            break
    assert coupling.grasps, f"nothing grasped (stats {coupling.stats})"
    msg = (f"dt {dt}: squeeze {squeeze[-2]:.4f} -> {squeeze[-1]:.4f} N, net {net[-2]:.4f} -> "
           f"{net[-1]:.4f} N at the capture")
    print(msg)
    for before, at in ((squeeze[-2], squeeze[-1]), (net[-2], net[-1])):
        assert at <= CAPTURE_JUMP_MAX * before + CAPTURE_JUMP_FLOOR, msg
        assert at >= before / CAPTURE_JUMP_MAX - CAPTURE_JUMP_FLOOR, msg


@pytest.mark.slow      # several seconds: the full run only
def test_retraction_seed_3_captures_without_a_force_spike():
    """The scripted Retraction episode with seed 3 (the env run that found it): the liver's
    force on the grasper never reaches the tear force up to well past the capture, and changes
    by at most ``CAPTURE_JUMP_MAX`` over the MuJoCo step that captures. Before the fix a point
    that one jaw pushed (direction frozen) was measured against the other jaw along that
    direction, asked to move 14 mm through it, and the force jumped 2.1 -> 14.2 N."""
    gym = pytest.importorskip("gymnasium")
    import mjbem.envs  # noqa: F401  (registers the ids)
    from mjbem.envs.policies import scripted_policy

    env = gym.make("mjbem/Retraction-v0")
    policy = scripted_policy("mjbem/Retraction-v0")
    u = env.unwrapped
    env.reset(seed=3)
    coupling = u.plugin.organs["liver"].coupling
    forces, captured = [], None
    step = coupling.step

    def recording(model, data, dt):
        held = bool(coupling.grasps)
        step(model, data, dt)
        forces.append(float(np.linalg.norm(coupling.instrument_forces, axis=1).max()))
        nonlocal captured
        if captured is None and coupling.grasps and not held:
            captured = len(forces) - 1

    coupling.step = recording
    try:
        for _ in range(150):
            _, _, terminated, truncated, _ = env.step(policy(env))
            if terminated or truncated or (captured is not None and len(forces) > captured + 50):
                break
    finally:
        del coupling.step
        env.close()
    assert captured is not None and captured > 0, "the scripted policy grasped nothing"
    before, at = forces[captured - 1], forces[captured]
    msg = (f"capture at MuJoCo step {captured}: {before:.3f} -> {at:.3f} N; largest force "
           f"{max(forces):.3f} N (tear force {u.tear_force} N)")
    print(msg)
    assert max(forces) < u.tear_force, msg
    assert at <= CAPTURE_JUMP_MAX * before + CAPTURE_JUMP_FLOOR, msg


# --------------------------------------------------------------------------------------------
# soak
# --------------------------------------------------------------------------------------------

SOAK = """
<mujoco>
  <option timestep="0.002" integrator="implicitfast"/>
  <asset>
    <model name="grasper" file="{grasper}"/>
    <model name="probe" file="{probe}"/>
  </asset>
  <worldbody>
    <frame quat="0 0.70710678 0 0.70710678"><attach model="grasper" body="grasper" prefix=""/></frame>
    <frame><attach model="probe" body="probe" prefix=""/></frame>
  </worldbody>
  <custom><text name="mjbem:organ:organ" data="pos=0 0 0"/></custom>
</mujoco>"""
SOAK_PERIOD = 2.0     # s: press, let go, grasp and lift, let go


def soak_scene():
    import mujoco

    from mjbem.plugin.scene import load_scene

    root = Path(__file__).resolve().parents[1] / "models" / "instruments"
    xml = SOAK.format(grasper=root / "grasper.xml", probe=root / "probe.xml")
    organ = plate_organ(100e3)
    return load_scene(mujoco.MjSpec.from_string(xml), organs={"organ": organ})


def soak(steps):
    """Scripted pressing (probe into the flap's middle, 3 mm) and grasping (the flap's free end,
    lifted 5 mm), one cycle every 2 s. Returns the plugin and a digest of its final state."""
    model, data, plugin = soak_scene()
    organ = plugin.organs["organ"].organ
    v = np.asarray(organ.surfaces.coarse.vertices)
    top, bottom = v[:, 2].max(), v[:, 2].min()
    hinge = np.array([0.058, 0.0, bottom - 1e-4])
    probe_up = np.array([0.01, 0.0, top + 0.0025 + 0.004])
    dt = model.opt.timestep
    worst = 0.0
    for k in range(steps):
        t = (k * dt) % SOAK_PERIOD
        press = np.clip(min(t / 0.25, (0.5 - t) / 0.25), 0.0, 1.0) if t < 0.5 else 0.0
        data.mocap_pos[1] = probe_up - [0, 0, 0.007 * press]
        if t < 1.0:                                    # grasper waits, open, at the end
            data.ctrl[0] = 0.015
            data.mocap_pos[0] = hinge + [0.0, 0, 0]
        elif t < 1.2:
            data.ctrl[0] = 0.009                       # close
        elif t < 1.6:
            data.ctrl[0] = 0.009                       # lift 5 mm and hold
            data.mocap_pos[0] = hinge + [0, 0, 0.005 * min(1.0, (t - 1.2) / 0.2)]
        else:
            data.ctrl[0] = 0.015                       # let go, come back down
            data.mocap_pos[0] = hinge + [0, 0, 0.005 * max(0.0, 1.0 - (t - 1.6) / 0.2)]
        plugin.step()
        if k % 500 == 0:
            x = organ.particle_positions
            assert np.all(np.isfinite(x)) and np.all(np.isfinite(data.qpos)), f"NaN at step {k}"
            worst = max(worst, float(np.abs(x - organ.rest_positions).max()))
    digest = (organ.particle_positions.copy(), data.qpos.copy(), data.sensordata.copy())
    return model, data, plugin, digest, worst


def _soak_checks(steps):
    model, data, plugin, digest, worst = soak(steps)
    organ = plugin.organs["organ"].organ
    coupling = plugin.organs["organ"].coupling
    # let everything go and settle: the rest shape comes back (no drift)
    data.mocap_pos[1, 2] += 0.05
    data.mocap_pos[0, 0] += 0.05
    data.ctrl[0] = 0.015
    plugin.step(int(5.0 / model.opt.timestep))
    drift = float(np.abs(organ.particle_positions - organ.rest_positions).max())
    assert not coupling.grasps and coupling.solution.points.size == 0
    assert not warnings(data), warnings(data)
    return digest, worst, drift


def _same(a, b):
    return all(np.array_equal(x, y) for x, y in zip(a, b))


@pytest.mark.slow      # several seconds: the full run only
def test_soak_short_is_deterministic_and_returns_to_rest():
    steps = 4000                                      # two cycles of pressing and grasping
    d1, worst, drift = _soak_checks(steps)
    d2, _, _ = _soak_checks(steps)
    msg = f"{steps} steps: largest displacement {worst * 1e3:.2f} mm, rest drift {drift:.2e} m"
    print(msg)
    assert worst > 1e-3, "the scripted instruments must deform the organ"
    assert drift < 1e-9, msg
    assert _same(d1, d2), "the same inputs must give the same result, bit for bit"


@pytest.mark.slow
def test_soak_100000_steps():
    """100 000 steps (200 s simulated, 100 cycles), twice: no NaN, no drift of the rest shape,
    the same result both times (~1-2 min per run on an idle core; about twice that here)."""
    d_full, worst, drift = _soak_checks(100_000)
    msg = f"100000 steps: largest displacement {worst * 1e3:.2f} mm, rest drift {drift:.2e} m"
    print(msg)
    assert drift < 1e-9, msg
    again, _, _ = _soak_checks(100_000)
    assert _same(d_full, again), "the same inputs must give the same result, bit for bit"


def test_small_dense_solves_against_numpy():
    """The contact solve's compiled dense solves (a hand-written LU, and the pseudo-inverse of
    the singular fallback) against NumPy's LAPACK ones, on random and on rank-deficient
    systems: equal to rounding (1e-10 relative for these conditioned matrices)."""
    from mjbem.plugin.solve_kernels import lu_solve, pinv_solve, solve_small

    rng = np.random.default_rng(3)
    for n in (1, 2, 5, 12):
        A = rng.normal(size=(n, n)) + n * np.eye(n)
        b = rng.normal(size=n)
        x, ok = lu_solve(A, b)
        assert ok
        np.testing.assert_allclose(x, np.linalg.solve(A, b), rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(solve_small(A, b, 1e-4), np.linalg.solve(A, b), rtol=1e-10,
                                   atol=1e-12)
    # two identical rows (two constraints on one point): singular, the minimum-norm answer
    B = rng.normal(size=(4, 4))
    B = B @ B.T
    B[1] = B[0]
    B[:, 1] = B[:, 0]
    rhs = rng.normal(size=4)
    rhs[1] = rhs[0]
    expect = np.linalg.lstsq(B, rhs, rcond=1e-4)[0]
    np.testing.assert_allclose(pinv_solve(B, rhs, 1e-4), expect, rtol=1e-6, atol=1e-12)
    # solve_small keeps an elimination answer when it is of the size the system implies (as
    # LAPACK's did): it must solve the consistent system and stay bounded
    x = solve_small(B, rhs, 1e-4)
    np.testing.assert_allclose(B @ x, rhs, rtol=1e-8, atol=1e-12)
    assert np.abs(x).max() <= 1e3 * np.abs(rhs).max() / np.abs(np.diag(B)).min()
    assert not lu_solve(np.zeros((2, 2)), np.ones(2))[1]
    # an exactly zero pivot falls back to the pseudo-inverse
    Z = np.array([[1.0, 1.0], [1.0, 1.0]])
    np.testing.assert_allclose(solve_small(Z, np.array([2.0, 2.0]), 1e-4), [1.0, 1.0], rtol=1e-12)
