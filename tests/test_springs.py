"""Spring-damper layer: exactness, stability, energy, and where the paper's RK2 fails."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from mjbem.organ.springs import SpringLayer, propagator

# Tolerances, in one place.
#: The closed-form propagator against scipy's expm (Pade, scaling and squaring), in the scaled
#: variables (e, v / omega): both are accurate to ~1e-15 times the growth of the rounding with
#: omega dt; 1e-12 leaves room for scipy's own error at omega dt ~ 10.
EXPM_TOL = 1e-12
#: Frequency and decay rate fitted from a simulated trajectory vs the analytic oscillator (the
#: issue's figure). The samples of the exact integrator lie on the true curve, so the error is only
#: that of locating crossings and peaks between samples (~(omega dt)^2 / 24 ~ 2e-6 here).
FIT_TOL = 5e-3
#: Energy may "grow" only by rounding: a few ulps per step of the energy itself.
ENERGY_ROUNDING = 1e-12


def _omega_dt_grid():
    for w2 in (1.0, 1e2, 1e4, 1e6, 1e8):
        for dt in (1e-4, 1e-3, 1e-2, 1e-1):
            yield w2, dt


# ---------------------------------------------------------------------------------------------
# the propagator itself
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("zeta", [0.0, 0.05, 0.5, 1.0 - 1e-9, 1.0, 1.0 + 1e-9, 1.01, 3.0, 1e3])
@pytest.mark.parametrize("w2, dt", [(40.0, 0.01), (40.0, 0.5), (1e4, 1e-3), (1e6, 1e-2)])
def test_exact_propagator_equals_expm(zeta, w2, dt):
    c = 2.0 * zeta * np.sqrt(w2)
    phi = propagator(w2, c, 1.0, dt)
    ref = scipy.linalg.expm(np.array([[0.0, 1.0], [-w2, -c]]) * dt)
    s = np.sqrt(w2)
    scale = np.array([[1.0, s], [1.0 / s, 1.0]])  # compare e and v / omega on equal footing
    assert np.abs((phi - ref) * scale).max() < EXPM_TOL


def test_no_blow_up_across_critical_damping():
    """Sweeping zeta through 1 (b^2 through 0, where a formula dividing by b would lose every
    digit): the map agrees with expm all across, including zeta = 1 +- 1e-12."""
    w2, dt = 1e6, 0.01  # omega dt = 10
    zetas = 1.0 + np.r_[np.linspace(-1e-3, 1e-3, 41), -1e-12, 1e-12, -1e-8, 1e-8]
    phi = propagator(w2, 2.0 * zetas * np.sqrt(w2), 1.0, dt)
    s = np.sqrt(w2)
    scale = np.array([[1.0, s], [1.0 / s, 1.0]])
    for zeta, p in zip(zetas, phi):
        ref = scipy.linalg.expm(np.array([[0.0, 1.0], [-w2, -2 * zeta * s]]) * dt)
        assert np.abs((p - ref) * scale).max() < EXPM_TOL * np.abs(ref * scale).max(), zeta


@pytest.mark.parametrize("zeta", [0.0, 0.3, 1.0 - 1e-12, 1.0, 1.0 + 1e-12, 2.0, 1e4])
def test_exact_map_contracts_the_energy_norm(zeta):
    """In the energy coordinates (omega e, v) the exact map of a damped oscillator is a
    contraction (2-norm <= 1, = 1 without damping), for omega dt from 1e-4 to 1e3. Huge omega dt
    with any zeta is where cosh/sinh overflow or cancel in naive formulas."""
    for w2, dt in _omega_dt_grid():
        s = np.sqrt(w2)
        phi = propagator(w2, 2 * zeta * s, 1.0, dt)
        assert np.isfinite(phi).all()
        scaled = np.diag([s, 1.0]) @ phi @ np.diag([1.0 / s, 1.0])
        norm = np.linalg.norm(scaled, 2)
        assert norm <= 1.0 + 1e-13, (w2, dt, norm)
        if zeta == 0.0:
            assert norm == pytest.approx(1.0, abs=1e-13)


def test_strong_overdamping_does_not_overflow():
    """k/m = 1e8 with zeta = 1e4 at dt = 0.1: b dt ~ 2e7 (cosh would overflow at 710)."""
    w2, dt = 1e8, 0.1
    c = 2.0 * 1e4 * np.sqrt(w2)
    phi = propagator(w2, c, 1.0, dt)
    assert np.isfinite(phi).all()
    slow = w2 / c  # slow rate ~ k / d when strongly overdamped
    assert phi[0, 0] == pytest.approx(np.exp(-slow * dt), rel=1e-7)


def test_rk2_matrix_is_the_midpoint_rule():
    w2, c, h = 40.0, 3.0, 0.01
    A = np.array([[0.0, 1.0], [-w2, -c]])
    expected = np.eye(2) + A * h + (A @ A) * h * h / 2.0
    np.testing.assert_allclose(propagator(w2, c, 1.0, h, integrator="rk2"), expected, rtol=1e-15)


# ---------------------------------------------------------------------------------------------
# free vibration: frequency and decay from the trajectory
# ---------------------------------------------------------------------------------------------


def _trajectory(layer, x0, dt, steps):
    x = np.array([[x0, 0.0, 0.0]])
    v = np.zeros((1, 3))
    target = np.zeros((1, 3))
    out = np.empty(steps + 1)
    out[0] = x0
    for i in range(steps):
        layer.step(x, v, target, dt, out=(x, v))
        out[i + 1] = x[0, 0]
    return out


def fit_frequency_and_decay(signal, dt):
    """Angular frequency from the zero crossings, decay rate from the log decrement of peaks."""
    s = signal
    i = np.flatnonzero(np.sign(s[:-1]) != np.sign(s[1:]))
    crossings = (i - s[i] / (s[i + 1] - s[i])) * dt          # linear interpolation
    half_period = np.diff(crossings).mean()
    omega_d = np.pi / half_period
    j = np.flatnonzero((s[1:-1] > s[:-2]) & (s[1:-1] >= s[2:]) & (s[1:-1] > 0)) + 1
    # Parabolic refinement of each sampled maximum.
    y0, y1, y2 = s[j - 1], s[j], s[j + 1]
    denom = y0 - 2 * y1 + y2
    offset = 0.5 * (y0 - y2) / denom
    peak = y1 - 0.25 * (y0 - y2) * offset
    t = (j + offset) * dt
    decay = -np.polyfit(t, np.log(peak), 1)[0]
    return omega_d, decay


@pytest.mark.parametrize("integrator, dt", [("exact", 1e-3), ("exact", 1e-2), ("rk2", 1e-3)])
@pytest.mark.parametrize("k, d", [(40.0, 1.0), (60.0, 6.0), (20.0, 3.0), (2.0e3, 10.0)])
def test_free_vibration_frequency_and_decay(k, d, integrator, dt):
    m = 0.37  # kg: the motion depends on k/m and d/m only
    layer = SpringLayer(k * m, d * m, m, integrator=integrator)
    omega0 = np.sqrt(k)
    alpha = d / 2.0
    omega_d = np.sqrt(omega0**2 - alpha**2)
    steps = int(4 * 2 * np.pi / omega_d / dt)  # four periods (down to e^-9 at most: harmless)
    x = _trajectory(layer, 1e-3, dt, steps)
    w_fit, a_fit = fit_frequency_and_decay(x, dt)
    assert w_fit == pytest.approx(omega_d, rel=FIT_TOL), (w_fit, omega_d)
    assert a_fit == pytest.approx(alpha, rel=FIT_TOL), (a_fit, alpha)


def test_exact_samples_lie_on_the_analytic_curve():
    k, d, dt = 40.0, 1.0, 0.05
    layer = SpringLayer.from_rates(k, d)
    x = _trajectory(layer, 1.0, dt, 200)
    t = np.arange(201) * dt
    a, w = d / 2, np.sqrt(k - d * d / 4)
    exact = np.exp(-a * t) * (np.cos(w * t) + a / w * np.sin(w * t))
    np.testing.assert_allclose(x, exact, rtol=0, atol=1e-13)


# ---------------------------------------------------------------------------------------------
# constant force: steady state and creep
# ---------------------------------------------------------------------------------------------


def test_steady_state_under_constant_force():
    k, d, m = 50.0, 20.0, 2e-3          # N/m, N s/m, kg
    layer = SpringLayer(k, d, m)
    x, v = np.zeros((4, 3)), np.zeros((4, 3))
    target = np.arange(12.0).reshape(4, 3) * 1e-3
    force = np.full((4, 3), 0.7)
    for _ in range(200):                # 20 s: the slow mode exp(-2.5 * 20) is gone
        layer.step(x, v, target, 0.1, force, out=(x, v))
    np.testing.assert_allclose(x, target + force / k, rtol=1e-12)


def test_overdamped_creep_is_monotone():
    k, d = 40.0, 60.0                   # zeta = 4.7
    layer = SpringLayer.from_rates(k, d)
    x, v = np.zeros((1, 3)), np.zeros((1, 3))
    target = np.array([[1e-3, -2e-3, 0.5e-3]])
    history = []
    for _ in range(3000):
        layer.step(x, v, target, 2e-3, out=(x, v))
        history.append(x[0] / target[0])
    s = np.array(history)
    assert np.all(np.diff(s, axis=0) >= 0.0)
    assert np.all(s <= 1.0)
    # The analytic step response of the overdamped oscillator, rates l1 < l2.
    a = d / 2
    l1, l2 = k / (a + np.sqrt(a * a - k)), a + np.sqrt(a * a - k)
    t = np.arange(1, 3001) * 2e-3
    step_response = 1 - (l2 * np.exp(-l1 * t) - l1 * np.exp(-l2 * t)) / (l2 - l1)
    # (atol: the closed form itself cancels near t = 0)
    np.testing.assert_allclose(s, step_response[:, None] * np.ones(3), rtol=1e-12, atol=1e-15)


# ---------------------------------------------------------------------------------------------
# stability and energy: exact for any dt, RK2 only for small omega dt
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("zeta", [0.0, 0.01, 1.0, 100.0])
def test_exact_is_stable_and_never_gains_energy(zeta):
    rng = np.random.default_rng(1)
    for w2, dt in _omega_dt_grid():
        m = 1e-3
        layer = SpringLayer(w2 * m, 2 * zeta * np.sqrt(w2) * m, m)
        target = rng.normal(size=(5, 3)) * 1e-2
        x = target + rng.normal(size=(5, 3)) * 1e-3
        v = rng.normal(size=(5, 3)) * 1e-3 * np.sqrt(w2)
        e0 = layer.energy(x, v, target)
        # Once a particle has reached its target, x - x_t is the rounding of x (a few ulps of
        # |x_t|): the energy of that floor may come and go.
        floor = 0.5 * w2 * m * 3 * (4 * np.finfo(float).eps * np.abs(target).max(axis=1)) ** 2
        previous = e0
        for _ in range(300):
            layer.step(x, v, target, dt, out=(x, v))
            e = layer.energy(x, v, target)
            assert np.isfinite(x).all() and np.isfinite(v).all()
            assert np.all(e <= previous * (1 + ENERGY_ROUNDING) + floor), (w2, dt, zeta)
            previous = e
        if zeta == 0.0:
            # Conserved: 300 rotations by up to omega dt = 1000 rad, each exact to rounding.
            np.testing.assert_allclose(e, e0, rtol=1e-10, err_msg=f"w2={w2} dt={dt}")


def _spectral_radius(integrator, w2, c, dt):
    """Largest |eigenvalue| of the one-step map: < 1 decays, > 1 grows without bound."""
    return np.abs(np.linalg.eigvals(propagator(w2, c, 1.0, dt, integrator=integrator))).max()


@pytest.mark.parametrize("omega_dt", [0.5, 1.0, 1.9, 2.1, 3.0, 10.0, 1e3])
def test_where_rk2_fails_and_exact_does_not(omega_dt):
    """Critically damped particle (double real eigenvalue -omega): RK2's amplification
    1 - z + z^2 / 2 (z = omega dt) exceeds 1 exactly when omega dt > 2, so it decays below that
    and blows up above; the exact map decays for every dt."""
    w2 = 1e4
    dt = omega_dt / np.sqrt(w2)
    c = 2.0 * np.sqrt(w2)
    rk2 = _spectral_radius("rk2", w2, c, dt)
    exact = _spectral_radius("exact", w2, c, dt)
    assert exact == pytest.approx(np.exp(-omega_dt), rel=1e-6)
    z = omega_dt
    assert rk2 == pytest.approx(abs(1 - z + z * z / 2), rel=1e-6)
    assert (rk2 < 1.0) == (omega_dt < 2.0)


def test_rk2_blows_up_in_a_simulation_and_exact_does_not():
    """Same check, as a simulation: k/m = 1e8, critically damped, dt = 1 ms (omega dt = 10)."""
    w2, dt = 1e8, 1e-3
    for integrator, bounded in (("exact", True), ("rk2", False)):
        layer = SpringLayer.from_rates(w2, 2.0 * np.sqrt(w2), integrator=integrator)
        x, v, target = np.full((1, 3), 1e-3), np.zeros((1, 3)), np.zeros((1, 3))
        with np.errstate(over="ignore", invalid="ignore"):
            for _ in range(500):
                layer.step(x, v, target, dt, out=(x, v))
        ok = bool(np.isfinite(x).all() and np.abs(x).max() <= 1e-3)
        assert ok == bounded, integrator


@pytest.mark.parametrize("omega_dt", [0.01, 0.3, 1.0])
def test_rk2_gains_energy_without_damping_for_any_dt(omega_dt):
    """Undamped: RK2's eigenvalues have modulus sqrt(1 + (omega dt)^4 / 4) > 1."""
    w2 = 40.0
    dt = omega_dt / np.sqrt(w2)
    phi = propagator(w2, 0.0, 1.0, dt, integrator="rk2")
    modulus = np.abs(np.linalg.eigvals(phi))
    np.testing.assert_allclose(modulus, np.sqrt(1 + omega_dt**4 / 4), rtol=1e-12)
    exact = np.abs(np.linalg.eigvals(propagator(w2, 0.0, 1.0, dt)))
    np.testing.assert_allclose(exact, 1.0, rtol=1e-14)


# ---------------------------------------------------------------------------------------------
# moving targets, per-particle parameters, in-place updates
# ---------------------------------------------------------------------------------------------


def test_linearly_moving_target_is_exact():
    """Against expm of the augmented system [x, v, t, 1] with x_t(t) = x0 + r t."""
    w2, c, dt = 40.0, 3.0, 0.05
    x0t, r = 0.01, 0.2        # target at start (m), target velocity (m/s)
    layer = SpringLayer.from_rates(w2, c)
    x, v = np.array([[0.002, 0.0, 0.0]]), np.array([[-0.1, 0.0, 0.0]])
    start = np.array([[x0t, 0, 0]])
    end = np.array([[x0t + r * dt, 0, 0]])
    A = np.zeros((4, 4))
    A[0, 1] = 1.0
    A[1] = [-w2, -c, w2 * r, w2 * x0t]
    A[2, 3] = 1.0
    ref = scipy.linalg.expm(A * dt) @ np.array([x[0, 0], v[0, 0], 0.0, 1.0])
    xn, vn = layer.step(x, v, start, dt, targets_end=end)
    assert xn[0, 0] == pytest.approx(ref[0], rel=1e-12)
    assert vn[0, 0] == pytest.approx(ref[1], rel=1e-12)


def test_steady_lag_behind_a_moving_target():
    """A target moving at constant r is followed with the constant lag (d / k) r."""
    w2, c, dt, r = 40.0, 6.0, 0.01, 0.05
    layer = SpringLayer.from_rates(w2, c)
    x, v = np.zeros((1, 3)), np.zeros((1, 3))
    for i in range(2000):
        a, b = np.full((1, 3), r * i * dt), np.full((1, 3), r * (i + 1) * dt)
        layer.step(x, v, a, dt, targets_end=b, out=(x, v))
    np.testing.assert_allclose(b - x, c / w2 * r, rtol=1e-9)
    np.testing.assert_allclose(v, r, rtol=1e-9)


def test_per_particle_parameters_match_individual_layers():
    k = np.array([10.0, 40.0, 40.0, 1e6])
    d = np.array([0.0, 6.0, 6.0, 3e3])
    m = np.array([1.0, 2.0, 0.5, 1e-3])
    layer = SpringLayer(k, d, m)
    rng = np.random.default_rng(2)
    x, v, t, f = (rng.normal(size=(4, 3)) for _ in range(4))
    xn, vn = layer.step(x, v, t, 0.02, f)
    for i in range(4):
        single = SpringLayer(k[i], d[i], m[i])
        xi, vi = single.step(x[i : i + 1], v[i : i + 1], t[i : i + 1], 0.02, f[i : i + 1])
        np.testing.assert_allclose(xn[i], xi[0], rtol=1e-14, atol=1e-300)
        np.testing.assert_allclose(vn[i], vi[0], rtol=1e-14, atol=1e-300)


@pytest.mark.parametrize("integrator", ["exact", "rk2"])
def test_in_place_update_matches_out_of_place(integrator):
    layer = SpringLayer.from_rates(40.0, 6.0, np.linspace(1e-4, 2e-4, 7), integrator=integrator)
    rng = np.random.default_rng(3)
    x, v, t, f, t1 = (rng.normal(size=(7, 3)) for _ in range(5))
    xn, vn = layer.step(x, v, t, 0.01, f, targets_end=t1)
    layer.step(x, v, t, 0.01, f, targets_end=t1, out=(x, v))
    assert np.array_equal(x, xn) and np.array_equal(v, vn)


def test_coefficients_are_cached_per_dt():
    layer = SpringLayer.from_rates(40.0, 6.0)
    a = layer.coefficients(0.01)
    assert layer.coefficients(0.01) is a
    assert layer.coefficients(0.02) is not a


# ---------------------------------------------------------------------------------------------
# errors at the boundary
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(stiffness=0.0, damping=1.0), "stiffness must be > 0"),
        (dict(stiffness=-1.0, damping=1.0), "stiffness must be > 0"),
        (dict(stiffness=1.0, damping=-1.0), "damping must be >= 0"),
        (dict(stiffness=1.0, damping=1.0, mass=0.0), "mass must be > 0"),
        (dict(stiffness=np.nan, damping=1.0), "stiffness must be finite"),
        (dict(stiffness=[1.0, np.inf], damping=1.0), "entry 1"),
        (dict(stiffness=1.0, damping=1.0, integrator="rk4"), "integrator must be one of"),
    ],
)
def test_bad_parameters(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SpringLayer(**kwargs)


def test_bad_step_arguments():
    layer = SpringLayer.from_rates(40.0, 6.0, np.ones(3))
    x = np.zeros((3, 3))
    with pytest.raises(ValueError, match="dt must be finite and > 0"):
        layer.step(x, x, x, 0.0)
    with pytest.raises(ValueError, match="dt must be finite and > 0"):
        layer.step(x, x, x, np.nan)
    with pytest.raises(ValueError, match=r"velocities must have shape \(3, 3\)"):
        layer.step(x, np.zeros((2, 3)), x, 0.01)
    with pytest.raises(ValueError, match=r"positions must have shape \(p, 3\)"):
        layer.step(np.zeros(3), x, x, 0.01)
    with pytest.raises(ValueError, match="this layer has 3 particles"):
        layer.step(np.zeros((4, 3)), np.zeros((4, 3)), np.zeros((4, 3)), 0.01)
    with pytest.raises(ValueError, match="out must be two distinct arrays"):
        layer.step(x, x.copy(), x.copy(), 0.01, out=(x, x))
