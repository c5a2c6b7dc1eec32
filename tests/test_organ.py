"""Organ: loads -> mask -> compliance -> targets -> springs; steady state, creep, vibration,
reaction force, reset, rest cost and errors.

The organ is a geodesic sphere (92 coarse vertices, radius 5 cm) held on its bottom cap, with
one particle per coarse vertex and one per face centroid (272 particles), a once-subdivided
render mesh and the real BEM compliance (built once per test module, ~0.5 s). A random
symmetric positive-definite stand-in with the same interface checks the generic product path.
"""

from __future__ import annotations

import warnings
from types import SimpleNamespace

import numpy as np
import pytest
import trimesh

from mjbem.bem.operator import Compliance
from mjbem.organ.material import Material
from mjbem.organ.organ import SETTLE_CHECK_INTERVAL, Organ
from mjbem.reference.scenes import particle_surfaces
from mjbem.surfaces.shapes import geodesic_sphere

# Tolerances, in one place.
#: Steady state against the static BEM answer (the issue's figure). The spring error decays as
#: exp(-t d / 2); after 12 s at d = 6 /s that is 2e-16 of the load's displacement.
STEADY_RTOL = 1e-9
#: Fitted free-vibration frequency and decay rate against the analytic oscillator.
FIT_RTOL = 5e-3
#: Quantities that are equal in exact arithmetic and differ by float64 rounding only.
ROUNDING_RTOL = 1e-12

RADIUS = 0.05   # m
DT = 0.01       # s


def sphere_surfaces(frequency: int = 3, radius: float = RADIUS):
    """Duck-typed ``OrganSurfaces``: coarse sphere, particles at vertices and face centroids."""
    v, f = geodesic_sphere(frequency, radius)
    return particle_surfaces(v, f, v[:, 2] < -0.6 * radius, centroids=True)


class SPDCompliance:
    """Stand-in compliance: a random symmetric positive-definite matrix on the free dofs."""

    def __init__(self, fixed, young_modulus=100e3, poisson_ratio=0.48, seed=0, unit=None):
        self.fixed = fixed
        self.free = np.flatnonzero(~fixed)
        self.young_modulus = young_modulus
        self.poisson_ratio = poisson_ratio
        if unit is None:
            m = 3 * len(self.free)
            a = np.random.default_rng(seed).normal(size=(m, m))
            unit = (a @ a.T / m + np.eye(m)) * 100.0  # m/N at E = 1 Pa: ~1e-3 m/N at 100 kPa
        self._unit = unit

    def with_young_modulus(self, young_modulus):
        return SPDCompliance(self.fixed, young_modulus, self.poisson_ratio, unit=self._unit)

    def displacement(self, forces, indices=None):
        n = len(self.fixed)
        full = np.zeros((n, 3))
        if indices is None:
            full[:] = forces
        else:
            np.add.at(full, indices, forces)
        u = np.zeros((n, 3))
        u[self.free] = (self._unit @ full[self.free].reshape(-1) / self.young_modulus).reshape(-1, 3)
        return u


@pytest.fixture(scope="module")
def surfaces():
    return sphere_surfaces()


@pytest.fixture(scope="module")
def compliance(surfaces):
    c = surfaces.coarse
    return Compliance.build(c.vertices, c.faces, surfaces.fixed, 100e3, 0.48, cache=False)


@pytest.fixture
def organ(surfaces, compliance):
    return Organ(surfaces, Material.porcine_liver(), compliance=compliance)


def top_particle(organ):
    return int(np.argmax(organ.rest_positions[:, 2]))


def static_displacement(organ, particle, force):
    """The static BEM answer computed independently of Organ.step: split, mask, compliance, map."""
    face = organ._particle_face[particle]
    corners = organ._coarse_faces[face]
    w = organ._particle_bary[particle]
    idx, f = corners, w[:, None] * np.asarray(force, float)[None, :]
    keep = ~organ.fixed[idx]
    if organ.mask is not None and organ.response is not None:
        # The organ applies the compliance with the mask folded in (test_masked_compliance
        # checks it against spreading first, to float32 rounding).
        u = organ.response.displacement(f[keep], indices=idx[keep])
    else:
        idx, f = organ.mask.spread(idx[keep], f[keep])
        u = organ.compliance.displacement(f, indices=idx)
    return organ.barycentric_map @ u


def test_masked_compliance_equals_spread_then_multiply(surfaces, compliance):
    """Folding the pressure mask into the operator changes nothing but float32 rounding."""
    organ = Organ(surfaces, compliance=compliance)
    assert organ._response is not None
    rng = np.random.default_rng(7)
    idx = rng.choice(np.flatnonzero(~organ.fixed), 3, replace=False)
    f = rng.normal(size=(3, 3))
    spread_idx, spread_f = organ.mask.spread(idx, f)
    expected = organ.compliance.displacement(spread_f, indices=spread_idx)
    got = organ._response.displacement(f, indices=idx)
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-6 * np.abs(expected).max())


def run(organ, seconds, dt=DT, record=None):
    out = []
    for _ in range(int(round(seconds / dt))):
        organ.step(dt)
        if record is not None:
            out.append(record(organ))
    return np.array(out)


# ---------------------------------------------------------------------------------------------
# statics through the dynamics
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("settle", [True, False])
def test_steady_state_equals_static_bem(surfaces, compliance, settle):
    organ = Organ(surfaces, compliance=compliance, settle_tolerance=1e-9 if settle else 0.0)
    p = top_particle(organ)
    force = np.array([0.3, -0.2, -1.0])   # N
    organ.apply_forces(force, particles=p)
    run(organ, 12.0, dt=0.05)
    expected = static_displacement(organ, p, force)
    scale = np.abs(expected).max()
    assert scale > 1e-5                   # a real dent (m)
    err = np.abs(organ.displacements - expected).max() / scale
    assert err < STEADY_RTOL, err
    assert organ.settled == settle
    np.testing.assert_allclose(organ.reaction_force, -force, rtol=ROUNDING_RTOL)


def test_steady_state_with_the_generic_compliance_path(surfaces):
    """A compliance without the fast product (only .displacement), E rescaled on the way in."""
    double = SPDCompliance(surfaces.fixed, young_modulus=50e3)
    organ = Organ(surfaces, compliance=double, mask_scale=None)
    assert organ.compliance.young_modulus == 100e3   # rescaled to the material's E
    forces = np.array([[0.0, 0.0, -0.5], [0.2, 0.0, 0.0]])
    vertices = np.flatnonzero(~surfaces.fixed)[[3, 10]]
    organ.apply_forces(forces, vertices=vertices)
    run(organ, 12.0, dt=0.05)
    u = organ.compliance.displacement(forces, indices=vertices)
    expected = organ.barycentric_map @ u
    assert np.abs(organ.displacements - expected).max() < STEADY_RTOL * np.abs(expected).max()


def test_placements_agree(surfaces, compliance):
    """particles, faces + barycentric, points and the equivalent vertex split: same targets."""
    force = np.array([0.1, 0.4, -0.7])
    results = []
    for how in ("particles", "faces", "points", "vertices"):
        organ = Organ(surfaces, compliance=compliance)
        p = 100  # a face-centroid particle
        face, w = organ._particle_face[p], organ._particle_bary[p]
        if how == "particles":
            organ.apply_forces(force, particles=[p])
        elif how == "faces":
            organ.apply_forces(force, faces=[face], barycentric=[w])
        elif how == "points":
            outside = organ.rest_positions[p] + 1e-3 * surfaces.coarse.face_normals[face]
            organ.apply_forces(force, points=outside)           # projects back onto p
        else:
            organ.apply_forces(w[:, None] * force, vertices=organ._coarse_faces[face])
        organ.step(DT)
        results.append(organ.particle_targets.copy())
    for other in results[1:]:
        np.testing.assert_allclose(other, results[0], rtol=0, atol=1e-12 * RADIUS)


def test_loads_accumulate_and_clear(organ):
    p = top_particle(organ)
    organ.apply_forces([0, 0, -0.5], particles=p)
    organ.apply_forces([0, 0, -0.5], particles=p)
    idx, f = organ.load
    np.testing.assert_allclose(f.sum(axis=0), [0, 0, -1.0])
    organ.clear_forces()
    assert organ.load[0].size == 0


def test_force_on_the_held_region_moves_nothing(organ):
    held = np.flatnonzero(organ.fixed)[:3]
    organ.apply_forces(np.tile([1.0, 0.0, -2.0], (3, 1)), vertices=held)
    run(organ, 0.5)
    assert np.array_equal(organ.particle_positions, organ.rest_positions)
    np.testing.assert_allclose(organ.reaction_force, [-3.0, 0.0, 6.0])   # the support, at once


def test_young_modulus_change_rescales_the_steady_state(surfaces, compliance):
    organ = Organ(surfaces, compliance=compliance)
    p = top_particle(organ)
    organ.apply_forces([0, 0, -1.0], particles=p)
    run(organ, 12.0, dt=0.05)
    soft = organ.displacements
    organ.material = organ.material.replace(young_modulus=200e3)
    run(organ, 12.0, dt=0.05)
    np.testing.assert_allclose(organ.displacements, soft / 2, rtol=1e-9, atol=1e-18)
    with pytest.raises(ValueError, match="poisson_ratio"):
        organ.material = organ.material.replace(poisson_ratio=0.3)


def test_forces_for_displacement(organ):
    """Prescribed target displacements at two free vertices, with another load present."""
    organ.apply_forces([0.0, 0.0, -0.3], particles=top_particle(organ))
    free = np.flatnonzero(~organ.fixed)
    vertices = free[[5, 20]]
    wanted = np.array([[0.0, 0.0, -2e-3], [1e-3, 0.0, 0.0]])
    forces = organ.forces_for_displacement(vertices, wanted)
    organ.apply_forces(forces, vertices=vertices)
    u = organ._free_response(*organ.load)
    # The operator is float32 (products accumulate in float32): superposing the two loads in one
    # product agrees with the separate products to ~1e-7 of the displacement.
    np.testing.assert_allclose(u[vertices], wanted, rtol=0, atol=1e-6 * np.abs(wanted).max())
    with pytest.raises(ValueError, match="held"):
        organ.forces_for_displacement(np.flatnonzero(organ.fixed)[:1], wanted[:1])


# ---------------------------------------------------------------------------------------------
# dynamics
# ---------------------------------------------------------------------------------------------


def _fit(s, dt):
    """Angular frequency from zero crossings, decay rate from the log decrement of the maxima
    (as in test_springs)."""
    i = np.flatnonzero(np.sign(s[:-1]) != np.sign(s[1:]))
    crossings = (i - s[i] / (s[i + 1] - s[i])) * dt
    omega_d = np.pi / np.diff(crossings).mean()
    j = np.flatnonzero((s[1:-1] > s[:-2]) & (s[1:-1] >= s[2:]) & (s[1:-1] > 0)) + 1
    y0, y1, y2 = s[j - 1], s[j], s[j + 1]
    offset = 0.5 * (y0 - y2) / (y0 - 2 * y1 + y2)
    peak = y1 - 0.25 * (y0 - y2) * offset
    decay = -np.polyfit((j + offset) * dt, np.log(peak), 1)[0]
    return omega_d, decay


def test_free_vibration_after_release(surfaces, compliance):
    material = Material.porcine_liver().replace(damping=1.5)   # zeta 0.12: several periods
    organ = Organ(surfaces, material, compliance=compliance)
    p = top_particle(organ)
    organ.apply_forces([0, 0, -1.0], particles=p)
    run(organ, 30.0, dt=0.1)                    # exact integrator: big steps are fine
    assert organ.settled
    organ.clear_forces()
    dt = 1e-3
    z = run(organ, 4.0, dt=dt, record=lambda o: o.displacements[p, 2])
    w_fit, a_fit = _fit(z, dt)
    assert w_fit == pytest.approx(material.damped_frequency, rel=FIT_RTOL)
    assert a_fit == pytest.approx(material.damping / 2, rel=FIT_RTOL)


def test_overdamped_creep_is_monotone_and_reaction_tracks_the_shape(surfaces, compliance):
    """Constant push on a viscous organ (zeta 2.4): every particle moves along its static
    displacement by one common, monotone factor s(t) from 0 to 1, and the reaction force is
    exactly -s(t) F (it is the elastic force of the current shape)."""
    material = Material.porcine_liver().replace(damping=30.0)
    organ = Organ(surfaces, material, compliance=compliance, settle_tolerance=0.0)
    p = top_particle(organ)
    force = np.array([0.0, 0.0, -1.0])
    organ.apply_forces(force, particles=p)
    static = static_displacement(organ, p, force)
    flat = static.reshape(-1)
    history, reactions = [], []
    for _ in range(800):
        organ.step(DT)
        u = organ.displacements.reshape(-1)
        s = u @ flat / (flat @ flat)
        np.testing.assert_allclose(u, s * flat, rtol=0, atol=1e-12 * np.abs(flat).max())
        history.append(s)
        reactions.append(organ.reaction_force)
    s = np.array(history)
    assert np.all(np.diff(s) > 0) and 0 < s[0] and s[-1] < 1
    assert s[-1] == pytest.approx(1.0, abs=2e-3)            # 8 s at slow rate 1.44 /s
    np.testing.assert_allclose(np.array(reactions), -s[:, None] * force, rtol=1e-9, atol=1e-15)


def test_release_recovers_to_the_rest_shape_exactly(organ):
    p = top_particle(organ)
    organ.apply_forces([0.2, 0, -1.0], particles=p)
    run(organ, 2.0)
    organ.clear_forces()
    run(organ, 20.0, dt=0.05)
    assert organ.at_rest
    assert np.array_equal(organ.particle_positions, organ.rest_positions)
    assert not organ.particle_velocities.any()
    assert not organ.reaction_force.any()


@pytest.mark.parametrize("dt", [1e-4, 1e-3, 1e-2, 1e-1, 1.0])
def test_any_step_is_stable(surfaces, compliance, dt):
    stiff = Material.porcine_liver().replace(stiffness=1e8, damping=0.0)   # omega dt up to 1e4
    organ = Organ(surfaces, stiff, compliance=compliance, settle_tolerance=0.0)
    organ.apply_forces([0, 0, -5.0], particles=top_particle(organ))
    target = organ.particle_targets  # (view; filled at the first step)
    for _ in range(200):
        organ.step(dt)
        assert np.isfinite(organ.particle_positions).all()
    err = np.abs(organ.particle_positions - target).max()
    assert err <= np.abs(target - organ.rest_positions).max() * (1 + 1e-9)


# ---------------------------------------------------------------------------------------------
# state: reset, snapshots, rest cost
# ---------------------------------------------------------------------------------------------


def test_reset_is_bit_for_bit(surfaces, compliance):
    rest = surfaces.particles.positions.copy()
    organ = Organ(surfaces, compliance=compliance)

    def episode():
        organ.apply_forces([0.1, 0.2, -0.8], particles=top_particle(organ))
        run(organ, 0.3)
        organ.clear_forces()
        run(organ, 0.2)
        return organ.particle_positions.copy(), organ.reaction_force.copy()

    first = episode()
    organ.reset()
    assert np.array_equal(organ.particle_positions, rest)
    assert not organ.particle_velocities.any() and not organ.reaction_force.any()
    assert organ.at_rest and organ.time == 0.0 and organ.load[0].size == 0
    second = episode()
    assert np.array_equal(first[0], second[0]) and np.array_equal(first[1], second[1])


def test_snapshot_replays_identically(organ):
    organ.apply_forces([0, 0, -1.0], particles=top_particle(organ))
    run(organ, 0.2)
    state = organ.get_state()
    run(organ, 0.3)
    later = organ.particle_positions.copy()
    organ.set_state(state)
    run(organ, 0.3)
    assert np.array_equal(organ.particle_positions, later)


def test_untouched_organ_at_rest_skips_the_springs(organ, monkeypatch):
    assert organ.at_rest

    def forbidden(*args, **kwargs):
        raise AssertionError("spring update ran on an organ at rest")

    monkeypatch.setattr(organ._springs, "step", forbidden)
    organ.clear_forces()   # what a coupling does every step when nothing touches the organ
    run(organ, 1.0)
    assert organ.at_rest
    assert np.array_equal(organ.render_vertices(), organ.surfaces.fine.vertices)


def test_constant_load_settles_and_stops_updating(organ):
    organ.apply_forces([0, 0, -1.0], particles=top_particle(organ))
    run(organ, 15.0, dt=0.05)
    assert organ.settled and not organ.at_rest
    calls = []
    original = organ._springs.step
    organ._springs.step = lambda *a, **k: calls.append(1) or original(*a, **k)
    # The same load re-applied (clear + apply each step, as a coupling does) keeps it settled.
    idx, f = organ.load
    for _ in range(3 * SETTLE_CHECK_INTERVAL):
        organ.clear_forces()
        organ.apply_forces(f, vertices=idx)
        organ.step(DT)
    assert not calls and organ.settled


def test_reapplied_load_still_settles(organ):
    """A coupling clears and re-applies its contact forces every step: an unchanged load must
    not restart the settling (nor the BEM product)."""
    p = top_particle(organ)
    for _ in range(300):
        organ.clear_forces()
        organ.apply_forces([0.0, 0.0, -1.0], particles=p)
        organ.step(0.05)
    assert organ.settled
    np.testing.assert_allclose(organ.reaction_force, [0.0, 0.0, 1.0], rtol=ROUNDING_RTOL)


def test_particle_masses_from_density_and_volume(organ):
    volume = 4.0 / 3.0 * np.pi * RADIUS**3
    assert organ.mass == pytest.approx(1050.0 * organ.volume, rel=1e-12)
    # The inscribed polyhedron (92 vertices) holds a bit less than the sphere: 5.9 %.
    assert 0.9 * volume < organ.volume < volume
    assert (organ.particle_masses > 0).all()


def test_render_vertices_follow_the_particles(organ):
    organ.apply_forces([0, 0, -1.0], particles=top_particle(organ))
    run(organ, 0.5)
    render = organ.render_vertices()
    assert render.shape == organ.surfaces.fine.vertices.shape
    moved = np.linalg.norm(render - organ.surfaces.fine.vertices, axis=1)
    assert moved.max() > 0.5 * np.linalg.norm(organ.displacements, axis=1).max()


# ---------------------------------------------------------------------------------------------
# errors at the boundary
# ---------------------------------------------------------------------------------------------


def test_nan_force_names_its_index(organ):
    forces = np.zeros((3, 3))
    forces[2, 1] = np.nan
    with pytest.raises(ValueError, match=r"force 2 is \[0.0, nan, 0.0\]"):
        organ.apply_forces(forces, particles=[0, 1, 2])
    assert organ.load[0].size == 0     # nothing was applied


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(forces=np.zeros((2, 2)), particles=[0, 1]), r"forces must have shape \(k, 3\)"),
        (dict(forces=np.zeros((2, 3)), particles=[0]), r"particles must be \(2,\) integers"),
        (dict(forces=np.zeros((1, 3)), particles=[10_000]), r"particles must lie in \[0, 272\)"),
        (dict(forces=np.zeros((1, 3))), "give exactly one of"),
        (dict(forces=np.zeros((1, 3)), particles=[0], vertices=[0]), "give exactly one of"),
        (dict(forces=np.zeros((1, 3)), faces=[0]), "faces and barycentric go together"),
        (dict(forces=np.zeros((1, 3)), faces=[0], barycentric=[[0.5, 0.5, 0.5]]), "sum to 1"),
        (dict(forces=np.zeros((1, 3)), points=[[np.inf, 0, 0]]), "point 0 is"),
        (dict(forces=np.zeros((1, 3)), vertices=[0.5]), "integers"),
    ],
)
def test_bad_loads(organ, kwargs, match):
    with pytest.raises(ValueError, match=match):
        organ.apply_forces(**kwargs)


def test_bad_construction(surfaces, compliance):
    with pytest.raises(ValueError, match="must be held somewhere"):
        Organ(SimpleNamespace(coarse=surfaces.coarse, particles=surfaces.particles), mask_scale=None)
    with pytest.raises(ValueError, match="boolean mask of shape"):
        Organ(surfaces, compliance=compliance, fixed=np.zeros(5, bool))
    with pytest.raises(ValueError, match="built for poisson_ratio"):
        Organ(surfaces, Material(poisson_ratio=0.3), compliance=compliance)
    with pytest.raises(ValueError, match="particle 0 has -1.0"):
        Organ(surfaces, compliance=compliance, particle_masses=-1.0)
    with pytest.raises(TypeError, match="surfaces must provide"):
        Organ(object(), compliance=compliance)
    with pytest.raises(ValueError, match="integrator must be one of"):
        Organ(surfaces, compliance=compliance, integrator="euler")
    organ = Organ(surfaces, compliance=compliance)
    with pytest.raises(ValueError, match="dt must be finite and > 0"):
        organ.step(-0.01)


# ---------------------------------------------------------------------------------------------
# with the real surfaces pipeline and model folders
# ---------------------------------------------------------------------------------------------


def test_on_surfaces_from_mesh():
    """An OrganSurfaces from mjbem.surfaces.build (particles at rho = 2, its own render map)."""
    from mjbem.surfaces.shapes import organ_like
    from mjbem.surfaces.build import from_mesh

    v, f = organ_like(8, 0.15)
    surfaces = from_mesh(trimesh.Trimesh(v, f, process=False), coarse_vertices=100,
                         particle_density=2.0)
    z = surfaces.coarse.vertices[:, 2]
    organ = Organ(surfaces, fixed=z < z.min() + 0.2 * np.ptp(z), cache=False)
    assert organ.n_particles == len(surfaces.particles)
    p = top_particle(organ)
    organ.apply_forces([0, 0, -1.0], particles=p)
    run(organ, 12.0, dt=0.05)
    expected = static_displacement(organ, p, [0, 0, -1.0])
    assert np.abs(organ.displacements - expected).max() < STEADY_RTOL * np.abs(expected).max()
    np.testing.assert_allclose(organ.render_vertices(),
                               surfaces.render_vertices(organ.particle_positions), rtol=0, atol=1e-15)


def test_from_model(tmp_path):
    pytest.importorskip("skimage")
    from mjbem.organ.anatomy import build

    build("kidney", tmp_path / "kidney", small=True)
    organ = Organ.from_model(tmp_path / "kidney", cache=False)
    assert organ.material == Material.porcine_kidney()
    assert organ.fixed.any() and not organ.fixed.all()
    organ.apply_forces([0, 0, -0.5], particles=top_particle(organ))
    run(organ, 0.2)
    assert np.isfinite(organ.particle_positions).all() and organ.displacements.any()


def test_rk2_warns_beyond_its_stability_limit(surfaces, compliance):
    """Critically damped, k = 1e4 1/s^2: RK2 is stable for omega dt <= 2, i.e. dt <= 20 ms."""
    material = Material(stiffness=1e4, damping=200.0)
    organ = Organ(surfaces, material, compliance=compliance, integrator="rk2")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        organ.step(0.019)                       # omega dt = 1.9: fine, no warning
    with pytest.warns(RuntimeWarning, match="rk2 is unstable at dt = 0.021 s"):
        organ.step(0.021)


def test_public_state_api(organ):
    """``response``, ``targets_for``, ``place_particles`` and ``revision``: what the MuJoCo
    coupling uses instead of the organ's private state."""
    p = top_particle(organ)
    organ.apply_forces([0, 0, -0.5], particles=p)
    organ.step(1e-3)
    idx, f = organ.load
    u_free = organ.response.free_displacement(idx, f)
    # the targets of a load are the response's free displacements mapped onto the particles
    np.testing.assert_array_equal(organ.targets_for(u_free), organ.particle_targets)
    organ.reset()
    assert organ.at_rest
    r0, t0 = organ.revision, organ.targets_revision
    organ.step(1e-3)
    assert organ.revision == r0, "a settled organ's particles do not move: same revision"
    target = organ.rest_positions[[p]] + [0.0, 0.0, -1e-3]
    organ.place_particles([p], target)
    assert organ.revision != r0 and organ.targets_revision == t0
    np.testing.assert_array_equal(organ.particle_positions[p], target[0])
    assert not organ.at_rest, "placing particles wakes the organ"
    assert np.all(organ.particle_velocities[p] == 0.0)
    organ.step(1e-3)                        # it springs back towards its (rest) target
    assert organ.particle_positions[p, 2] > target[0, 2]
    with pytest.raises(ValueError):
        organ.place_particles([organ.n_particles], target)
    with pytest.raises(ValueError):
        organ.place_particles([p], [[np.nan, 0.0, 0.0]])
