"""MuJoCo's own deformable on the organ benchmark: the tables, timed.

The alternative a MuJoCo user would pick for a deformable organ is a volumetric ``flexcomp``
with continuum elasticity; its model (TetGen mesh, MJCF, the same mesh as linear P1 FEM, the run
to steady state and the stable-timestep bisection) is :mod:`mjbem.reference.flex`, where the
MuJoCo 4.0.1 facts that shape the comparison are listed. This module measures it the way
:mod:`mjbem.bench` measures mjbem: the error of the static deformation under the patch load
against the converged FEM reference and what a step costs (:func:`flex_rows`), the largest
stable timestep over E, nu and integrator (:func:`stable_timesteps`) and the hard-case matrix
(:func:`flex_hard_cases`).

Run ``python -m mjbem.bench flex [--quick]`` for the tables.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from mjbem.reference.flex import (  # noqa: F401  (the model's names, for the tables and the report)
    DEFAULT_TIMESTEP,
    NU_NEAR_INCOMPRESSIBLE,
    QUICK_RTOL,
    RTOL,
    FlexMesh,
    _apply_load,
    _compile,
    _damping_for,
    _density,
    _displacement,
    _relative_l2,
    _settle_time,
    flex_mesh,
    flex_static,
    flex_xml,
    p1_static,
    settle,
    stable_timestep,
)

__all__ = [
    "stable_timesteps", "flex_hard_cases", "flex_rows", "wall_per_simulated_second", "steps_to_error",
    "flex_cost_at_error", "MATRIX_TIMESTEPS", "MATRIX_YOUNG", "MATRIX_POISSON", "MATRIX_INTEGRATORS",
]

MATRIX_TIMESTEPS = (5e-4, 1e-3, 2e-3, 5e-3, 1e-2)
MATRIX_YOUNG = (1e3, 1e5, 1e6)
MATRIX_POISSON = (0.3, 0.45, 0.49, 0.5)
#: The issue's three integrators, and MuJoCo 4's ``discrete`` (the one that runs flex implicitly).
MATRIX_INTEGRATORS = ("Euler", "implicitfast", "implicit", "discrete")
#: Surface vertices of the mesh of the hard-case matrix (liver), and the wall-clock cap per case (s).
MATRIX_VERTICES = 200
MATRIX_WALL = 2.5
#: Peak traction of the matrix's patch load per unit E (1 kPa at 100 kPa): the same ~1 % strain
#: at every E. A fixed 1 kPa at E = 1 kPa would be ~100 % strain, where the Saint Venant-Kirchhoff
#: flex and the linear answer part ways (measured: 100-270 % apart) and nothing is learned about
#: the time integration.
MATRIX_STRAIN = 1.0e-2


# -- the largest stable timestep ----------------------------------------------------------

def stable_timesteps(problem=None, n_vertices: int = MATRIX_VERTICES,
                     young_moduli=MATRIX_YOUNG, poisson_ratios=(0.3, 0.45, 0.49),
                     integrators=("Euler", "discrete"), quick: bool = False) -> list[dict]:
    """Largest stable timestep of the flex for each E, nu and integrator (see
    :func:`stable_timestep`), the load scaled to the same strain at every E as in
    :func:`flex_hard_cases`. Rows: ``young_modulus, poisson_ratio, integrator,
    stable_timestep, bounded_timestep, bound_2_over_omega_max`` (s), ``n_vertices``, ``note``."""
    from mjbem.reference.organ_patch import OrganPatchProblem

    problem = OrganPatchProblem("liver") if problem is None else problem
    base_mesh = flex_mesh(problem, n_vertices)
    mass = _density(problem) * base_mesh.volume
    rows = []
    for young in young_moduli:
        mesh = dataclasses.replace(base_mesh, forces=base_mesh.forces * (MATRIX_STRAIN * young / problem.p0))
        for nu in poisson_ratios:
            lin = p1_static(mesh, young, nu, point_mass=mass / mesh.nodes.shape[0])
            for integrator in integrators:
                xml = flex_xml(mesh, young, nu, timestep=DEFAULT_TIMESTEP, integrator=integrator,
                               damping=_damping_for(integrator, lin, DEFAULT_TIMESTEP), mass=mass)
                model, data, error = _compile(xml)
                h = hb = float("nan")
                if model is not None:
                    h = stable_timestep(model, data, mesh, lin, integrator=integrator, quick=quick)
                    hb = h if integrator != "discrete" else stable_timestep(
                        model, data, mesh, lin, integrator=integrator, quick=quick,
                        allow_warnings=True)
                rows.append({"young_modulus": young, "poisson_ratio": nu, "integrator": integrator,
                             "stable_timestep": h, "bounded_timestep": hb,
                             "bound_2_over_omega_max": 2.0 / lin.omega_max,
                             "n_vertices": mesh.n_surface, "note": error or ""})
    return rows


# -- the hard-case matrix ------------------------------------------------------------------

def flex_hard_cases(quick: bool = False, *, organ: str = "liver",
                    n_vertices: int = MATRIX_VERTICES) -> list[dict]:
    """The hard-case matrix for MuJoCo flex, static patch load ("press").

    Timestep (:data:`MATRIX_TIMESTEPS`) x E (:data:`MATRIX_YOUNG`) x nu
    (:data:`MATRIX_POISSON`) x integrator (:data:`MATRIX_INTEGRATORS`) on the liver at
    ``n_vertices`` surface vertices (quick: 2 ms and 10 ms, E 1e5, nu 0.45 and 0.5, smaller mesh),
    with the patch load scaled to the same strain at every E (``p0 = MATRIX_STRAIN E``).
    Each case compiles (once per E, nu, integrator; the timestep and damping are set on the
    compiled model) and runs to steady state with short caps (:data:`MATRIX_WALL` s wall,
    20 000 steps, 40 decay times).

    Returns
    -------
    list of dict
        ``case="press", solver="mujoco flex", timestep, young_modulus, poisson_ratio,
        integrator, stable`` (bool: ran, finite, no MuJoCo warning, bounded), ``bounded``
        (finite and bounded, MuJoCo warnings or not), ``settled``,
        ``displacement_error`` (relative L2 at the free surface vertices against the same mesh
        solved as linear P1 FEM: the flex's own steady state, so this isolates the time
        integration), ``steps``, ``sim_time``, ``step_s``, ``nan_count``, ``note``.
    """
    import mujoco

    from mjbem.reference.organ_patch import OrganPatchProblem

    problem = OrganPatchProblem(organ)
    timesteps, youngs, nus = MATRIX_TIMESTEPS, MATRIX_YOUNG, MATRIX_POISSON
    if quick:
        timesteps, youngs, nus, n_vertices = (2e-3, 1e-2), (1e5,), (0.45, 0.5), min(n_vertices, 100)
    base_mesh = flex_mesh(problem, n_vertices)
    mass = _density(problem) * base_mesh.volume
    point_mass = mass / base_mesh.nodes.shape[0]
    free = ~base_mesh.held
    n = base_mesh.n_surface
    rows = []
    for young in youngs:
        # the same strain at every E: p0 = MATRIX_STRAIN * E (the traction is linear in p0)
        scale = MATRIX_STRAIN * young / problem.p0
        mesh = dataclasses.replace(base_mesh, forces=base_mesh.forces * scale)
        for nu in nus:
            lin = None if nu >= 0.5 else p1_static(mesh, young, nu, point_mass=point_mass)
            for integrator in MATRIX_INTEGRATORS:
                base = {"case": "press", "solver": "mujoco flex", "young_modulus": young,
                        "poisson_ratio": nu, "integrator": integrator, "n_vertices": n,
                        "p0": MATRIX_STRAIN * young}
                if lin is None:
                    model, error = None, "Poisson ratio must be in [0, 0.5)"
                else:
                    xml = flex_xml(mesh, young, nu, timestep=timesteps[0], integrator=integrator,
                                   damping=_damping_for(integrator, lin, timesteps[0]), mass=mass)
                    model, data, error = _compile(xml)
                for h in timesteps:
                    row = dict(base, timestep=h, stable=False, bounded=False, settled=False,
                               displacement_error=float("nan"), steps=0, sim_time=0.0,
                               step_s=float("nan"), nan_count=0)
                    if model is None:
                        rows.append(dict(row, note=f"rejected by MuJoCo compiler: {error}"))
                        continue
                    mujoco.mj_resetData(model, data)
                    model.opt.timestep = h
                    damping = _damping_for(integrator, lin, h)
                    model.flex_damping[:] = damping
                    _apply_load(model, data, mesh)
                    u_scale = float(np.linalg.norm(lin.displacement, axis=1).max())
                    run = settle(model, data, mesh, omega_1=lin.omega_1, u_scale=u_scale,
                                 rtol=QUICK_RTOL if quick else RTOL,
                                 max_time=_settle_time(lin, damping),
                                 max_steps=2000 if quick else 20000,
                                 max_wall=1.0 if quick else MATRIX_WALL)
                    u = _displacement(model, data, mesh)[:n]
                    err = _relative_l2(u, lin.displacement[:n], free) if run["bounded"] else float("nan")
                    rows.append(dict(row, stable=run["stable"], bounded=run["bounded"],
                                     settled=run["settled"],
                                     displacement_error=err, steps=run["steps"],
                                     sim_time=run["sim_time"], step_s=run["step_s"],
                                     nan_count=run["nan_count"], note=run["note"]))
    return rows


# -- speed against error -------------------------------------------------------------------

#: Surface resolutions of the speed-against-error rows.
RESOLUTIONS = (200, 400, 800, 1200)
QUICK_RESOLUTIONS = (100,)


def flex_rows(quick: bool = False, organs=("liver", "kidney"), resolutions=None,
              poisson_ratios=(0.3, 0.45, 0.49, 0.5), young_modulus: float = 1.0e5,
              integrator: str = "discrete", timestep: float | None = None) -> list[dict]:
    """Rows of the speed-against-error plot for MuJoCo flex.

    For each organ, resolution and Poisson ratio: :func:`flex_static` (``discrete``, 2 ms by
    default), at ``young_modulus`` (the error is independent of E for a linear problem).
    Quick: one small mesh (100 vertices), liver only, nu 0.45 and 0.5.

    Returns
    -------
    list of dict
        ``organ, method="mujoco flex", n_vertices, poisson_ratio, error`` (vs the FEM
        reference; nan without one), ``p1_error``, ``step_s`` (wall s per step),
        ``precompute_s`` (TetGen + MJCF compile), ``memory_mb`` (mjModel + mjData buffers +
        arena used), ``timestep``, ``steps`` (to steady state), ``sim_time`` (s),
        ``wall_to_steady_s`` (steps x step_s), ``wall_per_sim_s``, ``stable_timestep`` (no
        MuJoCo warning), ``bounded_timestep`` (finite and bounded), ``stable`` and ``settled``
        (this run), ``mujoco_poisson`` (what MuJoCo ran), ``error_history``, ``integrator``,
        ``n_nodes``, ``nv``, ``note``.
    """
    from mjbem.reference.organ_patch import OrganPatchProblem

    if quick:
        organs, poisson_ratios = organs[:1], tuple(p for p in poisson_ratios if p in (0.45, 0.5)) or poisson_ratios[:1]
    resolutions = (QUICK_RESOLUTIONS if quick else RESOLUTIONS) if resolutions is None else resolutions
    rows = []
    for organ in organs:
        problem = OrganPatchProblem(organ)
        for n in resolutions:
            for nu in poisson_ratios:
                r = flex_static(problem, n, young_modulus, nu, timestep=timestep,
                                integrator=integrator, quick=quick, find_stable=not quick)
                rows.append({
                    "organ": organ, "method": "mujoco flex", "n_vertices": r["n_vertices"],
                    "poisson_ratio": nu, "error": r["error"], "p1_error": r["p1_error"],
                    "step_s": r["step_s"], "precompute_s": r["precompute_s"],
                    "memory_mb": r["memory_mb"], "timestep": r["timestep"], "steps": r["steps"],
                    "sim_time": r["sim_time"], "wall_to_steady_s": r["steps"] * r["step_s"],
                    "wall_per_sim_s": wall_per_simulated_second(r),
                    "stable_timestep": r["stable_timestep"],
                    "bounded_timestep": r["bounded_timestep"], "stable": r["stable"],
                    "settled": r["settled"], "mujoco_poisson": r["mujoco_poisson"],
                    "error_history": r["error_history"], "integrator": integrator,
                    "n_nodes": r["n_nodes"], "nv": r["nv"], "note": r["note"]})
    return rows


def wall_per_simulated_second(result: dict) -> float:
    """Wall-clock seconds per simulated second of a :func:`flex_static` result."""
    return float(result["step_s"] / result["timestep"])


def steps_to_error(rows, target_error: float, organ: str, poisson_ratio: float) -> dict:
    """The cheapest flex row of ``rows`` (:func:`flex_rows`) with ``error <= target_error``.

    Returns ``{"reached", "n_vertices", "error", "step_s", "steps", "wall_to_steady_s",
    "steps_to_target", "wall_to_target_s"}`` of that row (the last two: the first check of its
    run at which the error was within the target), or the most accurate row with
    ``"reached": False`` when none gets there.
    """
    pick = [r for r in rows if r["organ"] == organ and r["poisson_ratio"] == poisson_ratio
            and np.isfinite(r["error"])]
    if not pick:
        return {"reached": False}
    ok = [r for r in pick if r["error"] <= target_error]
    best = min(ok, key=lambda r: r["step_s"]) if ok else min(pick, key=lambda r: r["error"])
    keys = ("n_vertices", "error", "step_s", "steps", "wall_to_steady_s")
    out = {"reached": bool(ok), **{k: best[k] for k in keys}}
    first = [k for k, e in best.get("error_history", []) if e <= target_error]
    out["steps_to_target"] = first[0] if (ok and first) else None
    out["wall_to_target_s"] = first[0] * best["step_s"] if (ok and first) else None
    return out


def flex_cost_at_error(rows, target_error: float, organ: str, poisson_ratio: float) -> dict:
    """The flex resolution and step time at which its error would reach ``target_error``.

    Power-law fits over the rows of :func:`flex_rows` for one organ and nu (least squares in
    log-log): ``error ~ a n^-p`` and ``step_s ~ b n^q``. Where the measured rows already reach
    the target, the interpolated values; beyond them, an extrapolation (``extrapolated``).

    Returns
    -------
    dict
        ``n_vertices`` (nan when the error does not fall with n: ``p <= 0.05``, e.g. locking at
        nu = 0.5), ``step_s``, ``error_exponent`` p, ``step_exponent`` q, ``extrapolated``.
    """
    pick = [r for r in rows if r["organ"] == organ and r["poisson_ratio"] == poisson_ratio
            and np.isfinite(r["error"]) and np.isfinite(r["step_s"])]
    if len(pick) < 2:
        return {"n_vertices": float("nan"), "step_s": float("nan"), "error_exponent": float("nan"),
                "step_exponent": float("nan"), "extrapolated": True}
    n = np.log([r["n_vertices"] for r in pick])
    slope_e, icpt_e = np.polyfit(n, np.log([r["error"] for r in pick]), 1)
    slope_s, icpt_s = np.polyfit(n, np.log([r["step_s"] for r in pick]), 1)
    p, q = -slope_e, slope_s
    out = {"error_exponent": float(p), "step_exponent": float(q)}
    if p <= 0.05:
        return {**out, "n_vertices": float("nan"), "step_s": float("nan"), "extrapolated": True}
    log_n = (np.log(target_error) - icpt_e) / slope_e
    return {**out, "n_vertices": float(np.exp(log_n)), "step_s": float(np.exp(icpt_s + q * log_n)),
            "extrapolated": bool(log_n > n.max() or log_n < n.min())}


# -- command line --------------------------------------------------------------------------

def add_arguments(parser) -> None:
    parser.add_argument("--quick", action="store_true", help="one small mesh, short matrix")
    parser.add_argument("--resolutions", type=int, nargs="*", help="surface vertex counts")
    parser.add_argument("--organs", nargs="*", default=["liver", "kidney"])
    parser.add_argument("--no-matrix", action="store_true", help="skip the hard-case matrix")


def _fmt(x, spec=".3g"):
    return "-" if x is None or (isinstance(x, float) and not np.isfinite(x)) else format(x, spec)


def main(args) -> int:
    rows = flex_rows(quick=args.quick, organs=tuple(args.organs), resolutions=args.resolutions)
    print("organ   n     nu     error   p1_err  step_ms  steps  h_ms  h_stable_ms  compile_s  MB   note")
    for r in rows:
        print(f"{r['organ']:7s} {r['n_vertices']:5d} {r['poisson_ratio']:<6g} {_fmt(r['error']):>7s} "
              f"{_fmt(r['p1_error']):>7s} {_fmt(r['step_s'] * 1e3):>8s} {r['steps']:6d} "
              f"{r['timestep'] * 1e3:5.2g} {_fmt(r['stable_timestep'] * 1e3):>11s} "
              f"{_fmt(r['precompute_s']):>9s} {_fmt(r['memory_mb'], '.1f'):>5s}  {r['note'][:110]}")
    if not args.no_matrix:
        start = time.perf_counter()
        limits = stable_timesteps(quick=args.quick, young_moduli=(1e5,) if args.quick else MATRIX_YOUNG,
                                  poisson_ratios=(0.45,) if args.quick else (0.3, 0.45, 0.49))
        print(f"\nlargest stable timestep, liver {limits[0]['n_vertices']} vertices "
              f"({time.perf_counter() - start:.0f} s):")
        print("E        nu    integrator  h_stable_ms  h_bounded_ms  2/omega_max_ms")
        for r in limits:
            print(f"{r['young_modulus']:<8g} {r['poisson_ratio']:<5g} {r['integrator']:11s} "
                  f"{_fmt(r['stable_timestep'] * 1e3):>11s} {_fmt(r['bounded_timestep'] * 1e3):>13s} "
                  f"{_fmt(r['bound_2_over_omega_max'] * 1e3):>14s}  {r['note']}")
        start = time.perf_counter()
        cases = flex_hard_cases(quick=args.quick)
        print(f"\nhard-case matrix ({len(cases)} cases, {time.perf_counter() - start:.0f} s):")
        print("E        nu    integrator    h_ms  stable bounded settled err     steps  note")
        for c in cases:
            print(f"{c['young_modulus']:<8g} {c['poisson_ratio']:<5g} {c['integrator']:13s} "
                  f"{c['timestep'] * 1e3:<5g} {str(c['stable']):6s} {str(c['bounded']):7s} "
                  f"{str(c['settled']):7s} {_fmt(c['displacement_error']):7s} {c['steps']:6d}  "
                  f"{c['note'][:110]}")
    return 0

