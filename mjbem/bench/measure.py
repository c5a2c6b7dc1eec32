"""The report's measurements: each returns plain rows (dicts), nothing is written or rendered.

What :mod:`mjbem.bench.report` turns into ``report.md`` and its plots, section by section:

1. :func:`speed_vs_error_rows`: :func:`mjbem.bench.accuracy.speed_vs_error` (BEM, dense product,
   sparse FEM) and :func:`mjbem.bench.flex.flex_rows` (MuJoCo flex);
2. :func:`flex_stable_timesteps` (with the rows of 1 and 4, read by
   :func:`mjbem.bench.analysis.alternatives_rows`);
3. :func:`paper_table_rows`: the BEM operator built at the paper's sizes (:func:`operator_rows`);
4. :func:`hard_case_rows`: :func:`mjbem.reference.hardcases.hard_case_matrix` and
   :func:`mjbem.bench.flex.flex_hard_cases`;
5. :func:`scaling_rows`: precompute, memory and step time against the vertices and the loaded
   vertices, with their fitted exponents;
6. the goals are derived from 1 and 4 (:func:`mjbem.bench.analysis.goal_rows`).

The modules of sections 1 and 4 are imported inside their functions, so that one missing or
failing module costs only its own section. Timings are wall-clock (step times medians over
repeats, precompute times single runs).
"""

from __future__ import annotations

import datetime
import os
import platform
from pathlib import Path

import numpy as np

from mjbem.bench import median_time
from mjbem.bench.analysis import loglog_fit
from mjbem.constants import DEFAULT_MASK_SCALE

#: Zhu & Gu (2012), Table 2, 2.26 GHz Pentium M: vertices, matrix MB, precompute H&G s,
#: inverse s, BEM ms, hybrid ms, overall ms.
PAPER_TABLE_2 = (
    (200, 2.77, 0.61, 0.44, 0.63, 0.36, 0.99),
    (750, 21.10, 4.56, 10.09, 1.75, 1.07, 2.82),
    (1200, 44.93, 9.83, 31.67, 2.53, 1.64, 4.17),
)
#: The organ of sections 3 and 5 (the paper's Table 2 is for its liver).
TABLE_ORGAN = "liver"
#: Coarse vertex counts of section 5 (section 3 uses those of the paper among them).
SCALING_SIZES = (200, 400, 750, 1200, 1800, 2500)
QUICK_SCALING_SIZES = (200, 400, 750)
#: Section 5 fits its exponents from this many coarse vertices up (where at least 3 sizes are),
#: so that fixed costs of the small sizes do not flatten them.
FIT_FROM = 700
#: Loaded-vertex counts of the step-time sweep (section 5), at the largest size.
LOADED_COUNTS = (1, 3, 10, 30, 100, 300)
QUICK_LOADED_COUNTS = (1, 10, 100)
#: Nodal forces below this fraction of the largest are dropped from the patch load's product
#: (the Gaussian never vanishes; what is dropped carries < 0.1 % of the peak per vertex).
PATCH_CUTOFF = 1e-3
#: Dynamics step of section 3's "overall" column (s); the mask scale is the dynamics bench's
#: (:data:`mjbem.constants.DEFAULT_MASK_SCALE`).
STEP_DT = 1e-3


#: Wall-clock budgets of the report on the 2-core machine (issue 6), s.
FULL_BUDGET_S = 30 * 60
QUICK_BUDGET_S = 3 * 60
#: MuJoCo flex's resolutions in the full report (its default adds 800: about 3 minutes more on
#: the 2-core machine, for a point between two it already has).
FLEX_RESOLUTIONS = (200, 400, 1200)


# ---------------------------------------------------------------------------------------------
# 1. speed against error
# ---------------------------------------------------------------------------------------------


SPEED_KEYS = ("organ", "method", "n_vertices", "poisson_ratio", "error", "step_s", "precompute_s",
              "memory_mb", "note")


def speed_vs_error_rows(quick: bool = False) -> list:
    """Rows of section 1: :func:`mjbem.bench.accuracy.speed_vs_error` (BEM, dense product,
    sparse FEM) and :func:`mjbem.bench.flex.flex_rows` (MuJoCo flex), checked for their keys.

    Returns
    -------
    list of dict
        Keys :data:`SPEED_KEYS`: ``error`` relative (fraction), ``step_s`` and ``precompute_s``
        in s, ``memory_mb`` in MB.
    """
    from mjbem.bench import accuracy, flex  # lazily: a missing module fails this section only

    rows = list(accuracy.speed_vs_error(quick=quick))
    rows += list(flex.flex_rows(quick=quick, resolutions=None if quick else FLEX_RESOLUTIONS))
    for r in rows:
        missing = [k for k in SPEED_KEYS if k not in r]
        if missing:
            raise ValueError(f"speed row {r} lacks {missing}")
    if not rows:
        raise ValueError("no speed-against-error rows came back")
    return rows


# ---------------------------------------------------------------------------------------------
# 2. the alternatives: MuJoCo flex's stable timesteps
# ---------------------------------------------------------------------------------------------


def flex_stable_timesteps(quick: bool = False, young_modulus: float = 1.0e6) -> list:
    """MuJoCo flex's largest stable timestep at ``young_modulus`` for each Poisson ratio and
    integrator it accepts (:func:`mjbem.bench.flex.stable_timesteps`, by bisection).

    Returns
    -------
    list of dict
        ``young_modulus, poisson_ratio, integrator, stable_timestep, bound_2_over_omega_max``
        (s), ``n_vertices``, ``note``.
    """
    from mjbem.bench import flex

    return list(flex.stable_timesteps(young_moduli=(young_modulus,), quick=quick))


# ---------------------------------------------------------------------------------------------
# 3. the paper's Table 2, and 5. scaling (one set of operator builds)
# ---------------------------------------------------------------------------------------------


def _patch_load(problem, vertices, faces, fixed):
    """The patch load's nodal forces on the free vertices above :data:`PATCH_CUTOFF`."""
    forces = problem.nodal_forces(vertices, faces, fixed)
    size = np.linalg.norm(forces, axis=1)
    idx = np.flatnonzero(size > PATCH_CUTOFF * size.max())
    return idx, forces[idx]


def _organ_step_time(model, compliance, repeats) -> float:
    """Median seconds of one dynamics step (as ``python -m mjbem.bench dynamics``): a new
    contact force at a random free particle every step, on the organ built on ``compliance``."""
    from mjbem.organ.material import Material
    from mjbem.organ.organ import Organ
    from mjbem.bench.dynamics import random_contact_step

    material = Material.porcine_liver().replace(poisson_ratio=compliance.poisson_ratio,
                                                young_modulus=compliance.young_modulus)
    organ = Organ(model.surfaces, material, fixed=model.fixed, compliance=compliance, mask_scale=DEFAULT_MASK_SCALE)
    step = random_contact_step(organ, repeats, STEP_DT)[0]
    step()
    return median_time(step, repeats)


def operator_rows(sizes, *, organ: str = TABLE_ORGAN, step_sizes=(), repeats: int = 200) -> list:
    """Build the BEM operator of ``organ`` at each coarse size (no cache) and time it.

    Parameters
    ----------
    sizes : sequence of int
        Coarse vertex counts (the organ's surface remeshed from its volume).
    step_sizes : sequence of int
        Sizes at which the whole dynamics step is also timed.
    repeats : int
        Repeats of each median step timing.

    Returns
    -------
    list of dict
        ``n_vertices, n_free, memory_mb, assembly_s, solve_s, patch_loaded, patch_step_s``
        (the product over the patch load's vertices), ``dense_step_s`` (the same single-threaded
        product over every free vertex: the whole operator), ``organ_step_s`` (s; NaN where not
        timed), and
        ``compliance`` (the operator of the last size only, for the loaded-vertex sweep; None
        elsewhere, to free memory).
    """
    from mjbem.bem import operator as bem
    from mjbem.organ import loader as models
    from mjbem.reference.organ_patch import OrganPatchProblem

    problem = OrganPatchProblem(organ)
    nu = float(problem.model.material["poisson_ratio"])
    E = float(problem.model.material["young_modulus"])
    _warm_up(E, nu)
    rows = []
    for k, n in enumerate(sizes):
        model = models.load(organ, coarse_vertices=int(n))
        v = np.asarray(model.surfaces.coarse.vertices, dtype=float)
        f = np.asarray(model.surfaces.coarse.faces, dtype=np.int64)
        fixed = np.asarray(model.fixed, dtype=bool)
        c = bem.Compliance.build(v, f, fixed, E, nu, cache=False)
        idx, forces = _patch_load(problem, v, f, fixed)
        c.free_displacement(idx, forces)
        patch = median_time(lambda: c.free_displacement(idx, forces), repeats)
        every = np.ones((len(c.free), 3))
        dense = median_time(lambda: c.free_displacement(c.free, every), max(20, repeats // 5))
        step = _organ_step_time(model, c, repeats) if int(n) in step_sizes else float("nan")
        rows.append({
            "n_vertices": len(v), "n_free": len(c.free), "memory_mb": c.nbytes / 1e6,
            "assembly_s": c.timings["assembly_s"], "solve_s": c.timings["solve_s"],
            "patch_loaded": len(idx), "patch_step_s": patch, "dense_step_s": dense, "organ_step_s": step,
            "compliance": c if k == len(sizes) - 1 else None,
        })
        del c
    return rows


def _warm_up(E, nu):
    """Load the compiled kernels and exercise the build once on a small body (not counted)."""
    from mjbem.bem import operator as bem
    from mjbem.surfaces import shapes

    v, f = shapes.organ_like(3)
    bem.Compliance.build(v, f, shapes.held_end(v), E, nu, cache=False)


def paper_table_rows(quick: bool = False) -> list:
    """Rows of section 3: the operator built at the paper's three sizes and every size of
    section 5 (:func:`operator_rows`), each with the paper's numbers where it has them
    (``quick``: :data:`QUICK_SCALING_SIZES` only, which leave out the paper's largest).

    Returns
    -------
    list of dict
        :func:`operator_rows`' keys, plus ``paper`` (dict of the paper's row or None).
    """
    sizes = QUICK_SCALING_SIZES if quick else sorted(set(SCALING_SIZES) | {p[0] for p in PAPER_TABLE_2})
    rows = operator_rows(sizes, step_sizes={p[0] for p in PAPER_TABLE_2}, repeats=100 if quick else 400)
    for r in rows:
        r["paper"] = None
        for n, mb, hg, inv, bem_ms, hybrid_ms, overall_ms in PAPER_TABLE_2:
            if abs(r["n_vertices"] - n) <= 0.05 * n:
                r["paper"] = {"n_vertices": n, "memory_mb": mb, "assembly_s": hg, "solve_s": inv,
                              "bem_ms": bem_ms, "hybrid_ms": hybrid_ms, "overall_ms": overall_ms}
    return rows


def loaded_rows(compliance, counts, repeats: int = 200) -> list:
    """Step time against the number of loaded vertices (random free vertices, random forces).

    Returns
    -------
    list of dict
        ``n_vertices, loaded, step_s``.
    """
    rng = np.random.default_rng(1)
    rows = []
    for k in counts:
        k = min(int(k), len(compliance.free))
        idx = rng.choice(compliance.free, k, replace=False)
        forces = rng.normal(size=(k, 3))
        compliance.free_displacement(idx, forces)
        rows.append({"n_vertices": len(compliance.fixed), "loaded": k,
                     "step_s": median_time(lambda: compliance.free_displacement(idx, forces), repeats)})
    return rows


def scaling_rows(quick: bool = False, operators=None) -> dict:
    """Rows of section 5: per size, the operator's precompute and step times (from section 3's
    builds when given), the loaded-vertex sweep at the largest size, and the fitted exponents.

    Returns
    -------
    dict
        ``sizes`` (rows of :func:`operator_rows`), ``loaded`` (rows of :func:`loaded_rows`),
        ``fits`` (rows ``quantity, against, exponent, r2, expected``).
    """
    if not operators:
        operators = operator_rows(QUICK_SCALING_SIZES if quick else SCALING_SIZES)
    largest = next((r["compliance"] for r in reversed(operators) if r.get("compliance") is not None), None)
    if largest is None:
        raise ValueError("the operator rows carry no operator for the loaded-vertex sweep")
    loaded = loaded_rows(largest, QUICK_LOADED_COUNTS if quick else LOADED_COUNTS, 100 if quick else 300)
    # Fit where the asymptotic terms dominate: from FIT_FROM vertices when that leaves 3 sizes.
    upper = [r for r in operators if r["n_vertices"] >= FIT_FROM]
    fitted = upper if len(upper) >= 3 else operators
    n = [r["n_vertices"] for r in fitted]
    fits = []
    for quantity, key, expected in (("assembly time", "assembly_s", 2), ("solve time", "solve_s", 3),
                                    ("operator memory", "memory_mb", 2),
                                    ("step, patch load", "patch_step_s", 2),
                                    ("step, dense product", "dense_step_s", 2)):
        p, r2 = loglog_fit(n, [r[key] for r in fitted])
        fits.append({"quantity": quantity, "against": f"coarse vertices ({min(n)}-{max(n)})", "exponent": p,
                     "r2": r2, "expected": expected})
    p, r2 = loglog_fit([r["loaded"] for r in loaded], [r["step_s"] for r in loaded])
    fits.append({"quantity": "step", "against": f"loaded vertices (at {loaded[0]['n_vertices']})",
                 "exponent": p, "r2": r2, "expected": 1})
    p, r2 = loglog_fit(n, [r["patch_loaded"] for r in fitted])
    fits.append({"quantity": "loaded vertices, patch load", "against": f"coarse vertices ({min(n)}-{max(n)})",
                 "exponent": p, "r2": r2, "expected": 1})
    return {"sizes": operators, "loaded": loaded, "fits": fits}


# ---------------------------------------------------------------------------------------------
# 4. the hard-case matrix
# ---------------------------------------------------------------------------------------------


#: Keys every hard-case row must have.
HARD_KEYS = ("case", "solver", "timestep", "young_modulus", "poisson_ratio", "integrator", "stable")
#: Quantities a case may not measure (MuJoCo flex's press has no contact force): NaN if absent.
HARD_QUANTITIES = ("force_error", "overshoot", "ripple", "penetration_m", "displacement_error")


def hard_case_rows(quick: bool = False) -> list:
    """Rows of section 4: :func:`mjbem.bench.hardcases.hard_case_matrix` and
    :func:`mjbem.bench.flex.flex_hard_cases`, checked for their keys (:data:`HARD_KEYS`);
    the quantities of :data:`HARD_QUANTITIES` a row lacks are NaN, ``nan_count`` 0 and ``note``
    empty."""
    from mjbem.bench import flex, hardcases  # lazily: a missing module fails this section only

    rows = [dict(r) for r in hardcases.hard_case_matrix(quick=quick)]
    rows += [dict(r) for r in flex.flex_hard_cases(quick=quick)]
    for r in rows:
        missing = [k for k in HARD_KEYS if k not in r]
        if missing:
            raise ValueError(f"hard-case row {r} lacks {missing}")
        for k in HARD_QUANTITIES:
            r.setdefault(k, float("nan"))
        r.setdefault("nan_count", 0)
        r["note"] = r.get("note") or ""
    if not rows:
        raise ValueError("no hard-case rows came back")
    return rows


# ---------------------------------------------------------------------------------------------
# the header
# ---------------------------------------------------------------------------------------------


def machine_header(quick: bool, seconds: float) -> dict:
    """Machine, versions, date, mode and wall time of the report."""
    import mujoco
    import scipy

    cpu = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
        "mujoco": mujoco.__version__,
        "mode": "quick" if quick else "full",
        "wall_s": seconds,
        "budget_s": QUICK_BUDGET_S if quick else FULL_BUDGET_S,
    }
