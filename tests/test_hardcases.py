"""The hard-case matrix (issue 6): quick mode runs, its rows are complete and finite, and the
plugin is stable in every quick cell with the default integrator (a check of the product, not
of the bench: an unstable cell fails with its row in the message).

The quick matrix takes minutes on two shared cores: its tests are ``slow``; one default-integrator
press cell stands in for it in the fast loop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mjbem.reference import hardcases

#: The thickness of the flap the grasp case closes on (mjbem.reference.hardcases: "flap 12 mm").
FLAP = 0.012
KEYS = {"case", "solver", "timestep", "young_modulus", "poisson_ratio", "integrator", "stable",
        "force_error", "overshoot", "ripple", "penetration_m", "nan_count", "note"}


@pytest.fixture(scope="module")
def rows():
    return hardcases.hard_case_matrix(quick=True)


def _cell(r):
    return (f"{r['case']}/{r['instrument']} dt={r['timestep'] * 1e3:g} ms E={r['young_modulus']:g} Pa "
            f"nu={r['poisson_ratio']} {r['integrator']}: {hardcases.format_row(r)}")


@pytest.mark.slow  # the quick matrix: 20 runs, 1-5 min on two shared cores
def test_quick_matrix_covers_every_case_and_extreme(rows):
    assert {(r["case"], r["instrument"]) for r in rows} == {
        ("press", "mocap"), ("press", "servo"), ("strike", "servo"), ("grasp", "grasper")}
    for key, axis in (("timestep", hardcases.TIMESTEPS), ("young_modulus", hardcases.MODULI),
                      ("poisson_ratio", hardcases.POISSON_RATIOS), ("integrator", hardcases.INTEGRATORS)):
        values = {r[key] for r in rows}
        assert {min(axis), max(axis)} <= values if key != "integrator" else set(axis) <= values, key
    for r in rows:
        assert KEYS <= set(r), f"missing keys {KEYS - set(r)}"
        assert r["solver"] == "mjbem"


@pytest.mark.slow  # the quick matrix: 20 runs, 1-5 min on two shared cores
def test_quick_rows_are_finite_and_bounded(rows):
    """Every measured quantity is finite, and bounded by what the contact must achieve.

    - Press, force error: the coupling solves the same complementarity problem as the dense
      BEM + NNLS reference at the settled pose, so the goal's 3 % (``FORCE_RTOL``) is loose;
      ripple (peak-to-peak over mean in the settled window) under the goal's 1 %
      (``RIPPLE_MAX``). Both asserted for every integrator where the row is stable, and for the
      default integrator always.
    - Mocap press: the probe is prescribed and ramped monotonically into the organ, and a
      prescribed-displacement contact's force is the quasi-static BEM answer for the pose: no
      overshoot and no ripple beyond round-off (1e-9 relative).
    - Penetration of the contact points into the instrument: without a contact response the
      surface would stay put and the probe would sit its whole commanded depth inside
      (``DEPTH`` 3 mm for the press, ``STRIKE_TARGET`` 6 mm for the strike); the contact must
      keep it under a third of that. Grasp: the jaws squeeze the 12 mm flap to a 9 mm gap, so
      without a contact response each would sit 1.5 mm inside it; the contact must keep the
      penetration under that.
    - Strike: peak force within ``STRIKE_FORCE_RTOL`` (50 %) of the BEM force for its pose.
    """
    for r in rows:
        assert r["nan_count"] == 0, _cell(r)
        pen = r["penetration_m"]
        assert math.isfinite(pen), _cell(r)
        if r["case"] == "press":
            for k in ("force_error", "overshoot", "ripple"):
                assert math.isfinite(r[k]), _cell(r)
            assert pen < hardcases.DEPTH / 3, _cell(r)
            if r["stable"] or r["integrator"] == hardcases.DEFAULT_INTEGRATOR:
                assert r["force_error"] < hardcases.FORCE_RTOL, _cell(r)
                assert r["ripple"] < hardcases.RIPPLE_MAX, _cell(r)
            if r["instrument"] == "mocap":
                assert abs(r["overshoot"]) < 1e-9 and r["ripple"] < 1e-9, _cell(r)
        elif r["case"] == "strike":
            assert math.isfinite(r["force_error"]), _cell(r)
            assert pen < hardcases.STRIKE_TARGET / 3, _cell(r)
            if r["integrator"] == hardcases.DEFAULT_INTEGRATOR:
                assert r["force_error"] < hardcases.STRIKE_FORCE_RTOL, _cell(r)
        elif r["case"] == "grasp":
            assert pen < (FLAP - hardcases.GRASP_SQUEEZE) / 2, _cell(r)


@pytest.mark.slow  # the quick matrix: 20 runs, 1-5 min on two shared cores
def test_default_integrator_cells_are_stable(rows):
    """The issue's goal: stable across the matrix with the default integrator. Criteria
    (press: force within 3 % of the dense BEM + NNLS reference, ripple under 1 %; strike: no
    tunnelling, peak force within 50 % of the BEM force for its pose; grasp: the grasped
    vertices follow the lift within 20 % and recover on the spring layer's free response within
    5 % of the lift; all: finite and no MuJoCo warning) are the module's constants."""
    bad = [_cell(r) for r in rows if r["integrator"] == hardcases.DEFAULT_INTEGRATOR and not r["stable"]]
    assert not bad, "unstable default-integrator cells:\n" + "\n".join(bad)


def test_one_default_integrator_press_by_value():
    """The fast loop's stand-in for the (slow) matrix: a servo press at a middle cell (2 ms,
    E = 100 kPa, nu = 0.45) with the default integrator, judged by its numbers against the
    criteria of test_quick_rows_are_finite_and_bounded, not by the row's own verdict."""
    r = hardcases.press_cell(0.002, 100e3, 0.45)
    assert r["nan_count"] == 0 and "warnings" not in r["note"], _cell(r)
    assert r["force_error"] < hardcases.FORCE_RTOL and r["ripple"] < hardcases.RIPPLE_MAX, _cell(r)
    assert r["penetration_m"] < hardcases.DEPTH / 3, _cell(r)
    assert r["stable"], _cell(r)


def test_mocap_press_does_not_depend_on_the_integrator():
    """A mocap probe has no dofs: its press is the same under every integrator, bit for bit
    (why the full matrix runs it once per dt, E, nu)."""
    traces = [hardcases.press_cell(0.005, 100e3, 0.45, integ, instrument="mocap", trace=True)[1]
              for integ in hardcases.INTEGRATORS]
    for t in traces[1:]:
        assert np.array_equal(t, traces[0])


@pytest.mark.slow  # the quick matrix: 20 runs, 1-5 min on two shared cores
def test_summary_counts_rows(rows):
    s = hardcases.summarize(rows)
    total = sum(b for per in s["cells"].values() for _, b in per.values())
    assert total == len(rows)
    assert s["total_nans"] == sum(r["nan_count"] for r in rows)
    assert s["worst_penetration_m"] == max(r["penetration_m"] for r in rows)
    assert len(s["unstable"]) == sum(not r["stable"] for r in rows)


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="unknown cases"):
        hardcases.hard_case_matrix(quick=True, cases_run=("poke",))
    with pytest.raises(ValueError, match="instrument"):
        hardcases.press_cell(0.002, 100e3, 0.45, instrument="laser")


def test_reference_force_reproduces_the_indentation_through_the_organ():
    """The reference's force, put back on the organ through its own load path (``apply_forces``,
    pressure mask, BEM product), displaces the pressed point by exactly the indentation the
    instrument asks for: the reference and the organ share only the operator, not the code.
    A 2.5 mm sphere 0.5 mm into a top vertex touches only that vertex (contact radius 1.6 mm,
    mesh spacing ~8 mm). Tolerance 1e-6 relative: the NNLS solve is exact, the rest is float
    round-off."""
    from mjbem.reference import scenes as cases
    from mjbem.plugin.coupling import ContactPoints

    organ = cases.organ_like_organ(100e3, frequency=5)
    s = organ.surfaces
    pts = ContactPoints.refined(s.coarse.vertices, s.coarse.faces)
    i, top = cases.top_point(organ)
    depth, r = 5e-4, cases.PROBE_RADIUS
    sphere = (2, np.array([r, 0, 0]), top + [0, 0, r - depth], np.eye(3))
    F = cases.reference_force(organ, pts, [sphere], {i: np.array([0.0, 0.0, 1.0])})
    assert F[2] > 0 and np.allclose(F[:2], 0), F
    organ.reset()
    organ.apply_forces(-F[None], vertices=np.array([i]))
    organ.step(1e-3)
    dz = organ.particle_targets[i, 2] - organ.rest_positions[i, 2]
    assert abs(dz + depth) < 1e-6 * depth, f"target moved {dz * 1e3:.6f} mm for a {depth * 1e3} mm press"
