"""What the report's rows say: fits, speed-ups at equal error, where each alternative stops being
usable, and the goals of issue 6, met or not. Pure functions of the rows of
:mod:`mjbem.bench.measure` (plain dicts in, plain dicts out); :mod:`mjbem.bench.report` renders
them.
"""

from __future__ import annotations

import numpy as np

#: The goals of issue 6.
SPEEDUP_GOAL = 20.0
ERROR_GOAL = 0.05
ERROR_GOAL_VERTICES = 1200
#: How far from ERROR_GOAL_VERTICES a resolution may be and still count as "about" it.
ERROR_GOAL_SPAN = 0.25
GOAL_NUS = (0.3, 0.45, 0.49, 0.5)

METHOD_ORDER = ("mjbem BEM", "mjbem BEM, vertex-held mesh", "dense product", "sparse FEM", "mujoco flex")


# ---------------------------------------------------------------------------------------------
# numbers
# ---------------------------------------------------------------------------------------------


def is_finite(x) -> bool:
    """Whether ``x`` is a finite number (False for None, strings, NaN and inf)."""
    try:
        return bool(np.isfinite(float(x)))
    except (TypeError, ValueError):
        return False


def fmt(x, spec="{:.3g}", missing="—", scale=1.0) -> str:
    """``scale * x`` formatted, or ``missing`` for None / NaN / inf (tables never print nan)."""
    return spec.format(scale * float(x)) if is_finite(x) else missing


def pct(x) -> str:
    """A fraction as a percentage with two decimals, or a dash."""
    return fmt(100 * x if is_finite(x) else x, "{:.2f} %")


def loglog_fit(x, y) -> tuple[float, float]:
    """Least-squares fit of ``log y = p log x + c`` over the finite, positive points.

    Returns
    -------
    (p, r2) : float, float
        The exponent and the coefficient of determination (NaN with fewer than two points).
    """
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    ok = np.isfinite(x) & np.isfinite(y) & (x > 0) & (y > 0)
    if ok.sum() < 2 or np.ptp(np.log(x[ok])) == 0:
        return float("nan"), float("nan")
    lx, ly = np.log(x[ok]), np.log(y[ok])
    p, c = np.polyfit(lx, ly, 1)
    resid = ly - (p * lx + c)
    total = np.sum((ly - ly.mean()) ** 2)
    r2 = 1.0 - np.sum(resid**2) / total if total > 0 else 1.0
    return float(p), float(r2)


def methods_of(rows):
    seen = {r["method"] for r in rows}
    return [m for m in METHOD_ORDER if m in seen] + sorted(seen - set(METHOD_ORDER))


def curve_of(rows, organ, method, nu):
    pts = [r for r in rows if r["organ"] == organ and r["method"] == method
           and np.isclose(r["poisson_ratio"], nu)]
    return sorted(pts, key=lambda r: r["n_vertices"])


# ---------------------------------------------------------------------------------------------
# the hard-case rows
# ---------------------------------------------------------------------------------------------


def case_label(r) -> str:
    return f"{r['case']} ({r['instrument']})" if r.get("instrument") else str(r["case"])


def default_integrator() -> str:
    """The integrator whose stability goal 3 asks for: the hard-case module's default
    (``DEFAULT_INTEGRATOR``) when it names one, else MuJoCo's own default (Euler)."""
    try:
        from mjbem.bench import hardcases

        name = getattr(hardcases, "DEFAULT_INTEGRATOR", None)
    except ImportError:
        name = None
    return str(name) if name else "Euler"


def _is_default(integrator, default) -> bool:
    norm = lambda s: str(s).lower().replace("mjint_", "")  # noqa: E731
    return norm(integrator) == norm(default)


def is_stable(r) -> bool:
    return bool(r["stable"]) and not (int(r.get("nan_count") or 0) > 0)


# ---------------------------------------------------------------------------------------------
# 2. the alternatives
# ---------------------------------------------------------------------------------------------


def largest_stable_timestep(hard_rows, solver_word: str, young_modulus: float) -> float:
    """The largest timestep (s) at which every hard-case run of the solvers whose name contains
    ``solver_word`` at ``young_modulus`` is stable, over all its cases, ratios and integrators
    (NaN when none is; the largest timestep run when all are)."""
    sub = [r for r in hard_rows if solver_word in str(r["solver"]).lower()
           and np.isclose(float(r["young_modulus"]), young_modulus)]
    good = [dt for dt in sorted({float(r["timestep"]) for r in sub})
            if all(is_stable(r) for r in sub if np.isclose(r["timestep"], dt))]
    return max(good) if good else float("nan")


def alternatives_rows(speed_rows, hard_rows, flex_steps=()) -> list:
    """Per method and organ: error and step time at its largest resolution over the Poisson
    ratios, and where it stops being usable, derived from the rows of sections 1 and 4 and
    :func:`flex_stable_timesteps`.

    Returns
    -------
    list of dict
        ``method, organ, n_vertices, best_error, best_error_nu, worst_error, worst_error_nu,
        step_s, precompute_s`` (median over the ratios; operators loaded from the disk cache
        left out), ``memory_mb, step_exponent`` (median over the ratios of the log-log slope of
        step time against vertices, with at least 3 resolutions), ``limit`` (a sentence).
    """
    out = []
    for method in methods_of(speed_rows):
        for organ in sorted({r["organ"] for r in speed_rows if r["method"] == method}):
            sub = [r for r in speed_rows if r["method"] == method and r["organ"] == organ]
            out.append(_alternative(method, organ, sub, speed_rows, hard_rows or [], flex_steps))
    return out


def _alternative(method, organ, sub, speed_rows, hard_rows, flex_steps) -> dict:
    n_max = max(r["n_vertices"] for r in sub)
    top = [r for r in sub if r["n_vertices"] == n_max]
    errs = {float(r["poisson_ratio"]): float(r["error"]) for r in top}
    finite = {nu: e for nu, e in errs.items() if is_finite(e)}
    failed = sorted(nu for nu, e in errs.items() if not is_finite(e))
    exps = []
    for nu in {r["poisson_ratio"] for r in sub}:
        pts = [r for r in curve_of(speed_rows, organ, method, nu) if is_finite(r["step_s"])]
        if len(pts) >= 3:
            exps.append(loglog_fit([r["n_vertices"] for r in pts], [r["step_s"] for r in pts])[0])
    exps = [e for e in exps if is_finite(e)]
    exponent = float(np.median(exps)) if exps else float("nan")
    limit = []
    if len(finite) > 1:
        nus = sorted(finite)
        ratio = finite[nus[-1]] / finite[nus[0]] if finite[nus[0]] > 0 else float("inf")
        if ratio > 2:
            limit.append(f"its error grows {ratio:.1f}x from nu = {nus[0]:g} ({finite[nus[0]]:.1%}) to "
                         f"nu = {nus[-1]:g} ({finite[nus[-1]]:.1%}) at {n_max} vertices (locking)")
    over = sorted(nu for nu, e in finite.items() if e > ERROR_GOAL)
    if over:
        limit.append(f"above {ERROR_GOAL:.0%} error at nu = {', '.join(f'{nu:g}' for nu in over)} "
                     f"even at {n_max} vertices")
    if failed:
        why = "; ".join(sorted({str(r.get("note")) for r in top if not is_finite(r["error"])}))
        limit.append(f"no finite answer at nu = {', '.join(f'{nu:g}' for nu in failed)} ({why})")
    if "flex" in method.lower():
        limit += _flex_limits(top, n_max, hard_rows, flex_steps)
    mem = max((float(r["memory_mb"]) for r in top if is_finite(r["memory_mb"])), default=float("nan"))
    if is_finite(exponent) and exponent > 1.5:
        why = (" (it reads the whole operator)" if method == "dense product" else
               " (the patch covers more vertices as n grows)" if method == "mjbem BEM" else "")
        limit.append(f"time per step grows as n^{exponent:.1f} over the resolutions run{why}")
    if method == "mjbem BEM" and is_finite(mem):
        limit.append(f"memory grows as n^2: {mem:.0f} MB at {n_max} vertices, so about "
                     f"{mem * (10000 / n_max) ** 2 / 1e3:.1f} GB at 10 000")
    steps = [float(r["step_s"]) for r in top if is_finite(r["step_s"])]
    pre = [float(r["precompute_s"]) for r in top
           if is_finite(r["precompute_s"]) and "disk cache" not in str(r.get("note", ""))]
    pick = lambda f: min(finite, key=finite.get) if f == "best" else max(finite, key=finite.get)  # noqa: E731
    best_nu = pick("best") if finite else float("nan")
    worst_nu = pick("worst") if finite else float("nan")
    return {
        "method": method, "organ": organ, "n_vertices": n_max,
        "best_error": finite.get(best_nu, float("nan")), "best_error_nu": best_nu,
        "worst_error": finite.get(worst_nu, float("nan")), "worst_error_nu": worst_nu,
        "step_s": float(np.median(steps)) if steps else float("nan"),
        "precompute_s": float(np.median(pre)) if pre else float("nan"),
        "memory_mb": mem, "step_exponent": exponent,
        "limit": "; ".join(limit) if limit else "usable over the whole range measured",
    }


def _flex_limits(top, n_max, hard_rows, flex_steps) -> list:
    """Sentences on where MuJoCo flex stops being usable: stable timesteps, rejected ratios,
    steps to a steady state."""
    limit = []
    for integ in sorted({r["integrator"] for r in flex_steps}):
        hs = sorted((r for r in flex_steps if r["integrator"] == integ and is_finite(r["stable_timestep"])),
                    key=lambda r: r["poisson_ratio"])
        if hs:
            span = f"{1e3 * hs[0]['stable_timestep']:.3g} ms at nu = {hs[0]['poisson_ratio']:g}"
            if len(hs) > 1:
                span += f" to {1e3 * hs[-1]['stable_timestep']:.3g} ms at nu = {hs[-1]['poisson_ratio']:g}"
            limit.append(f"largest stable timestep at E = {hs[0]['young_modulus']:g} Pa under {integ}: {span}")
    for E in (1e6, 1e5):
        dt = largest_stable_timestep(hard_rows, "flex", E)
        if is_finite(dt):
            limit.append(f"hard-case matrix at E = {E:g} Pa stable up to {1e3 * dt:g} ms under every "
                         "integrator run")
        elif any("flex" in str(r["solver"]).lower() and np.isclose(r["young_modulus"], E) for r in hard_rows):
            limit.append(f"no timestep of the hard-case matrix at E = {E:g} Pa stable under every "
                         "integrator run")
    rejected = sorted({float(r["poisson_ratio"]) for r in top if "reject" in str(r.get("note", "")).lower()})
    if rejected:
        limit.append(f"MuJoCo rejects nu = {', '.join(f'{nu:g}' for nu in rejected)} (a nearby ratio was run)")
    steps = [r.get("steps") for r in top if is_finite(r.get("steps"))]
    if steps:
        limit.append(f"{int(np.median(steps))} steps to a steady state at {n_max} vertices (median over "
                     "ratios): a static answer costs that many steps")
    return limit


# ---------------------------------------------------------------------------------------------
# 6. goals
# ---------------------------------------------------------------------------------------------


def _cost_at_error(curve, error):
    """Time per step at which ``curve`` (rows along the resolutions) reaches ``error``:
    log-log interpolation between its points, its cheapest point when all are more accurate
    (an upper bound), NaN when no point reaches it."""
    pts = sorted(((float(r["error"]), float(r["step_s"])) for r in curve
                  if is_finite(r["error"]) and is_finite(r["step_s"]) and r["error"] > 0 and r["step_s"] > 0),
                 key=lambda p: p[1])
    if not pts:
        return float("nan")
    reach = [t for e, t in pts if e <= error]
    best = min(reach) if reach else float("nan")
    for (e0, t0), (e1, t1) in zip(pts, pts[1:]):  # along increasing cost
        if (e0 - error) * (e1 - error) < 0:
            w = np.log(e0 / error) / np.log(e0 / e1)
            best = min(best, float(np.exp(np.log(t0) + w * np.log(t1 / t0)))) if is_finite(best) else \
                float(np.exp(np.log(t0) + w * np.log(t1 / t0)))
    return best


def speedup_rows(speed_rows) -> list:
    """For every flex point: the BEM's cost to reach the same error, and the speed-up.

    Returns
    -------
    list of dict
        ``organ, poisson_ratio, flex_vertices, flex_error, flex_step_s, bem_step_s, speedup``
        (``bem_step_s`` NaN where the BEM reaches no error that low).
    """
    out = []
    for r in speed_rows:
        if r["method"] != "mujoco flex" or not (is_finite(r["error"]) and is_finite(r["step_s"])):
            continue
        bem_curve = curve_of(speed_rows, r["organ"], "mjbem BEM", r["poisson_ratio"])
        t = _cost_at_error(bem_curve, float(r["error"]))
        out.append({"organ": r["organ"], "poisson_ratio": float(r["poisson_ratio"]),
                    "flex_vertices": int(r["n_vertices"]), "flex_error": float(r["error"]),
                    "flex_step_s": float(r["step_s"]), "bem_step_s": t,
                    "speedup": float(r["step_s"]) / t if is_finite(t) else float("nan")})
    return out


def goal_rows(speed_rows, hard_rows) -> list:
    """The three goals of issue 6, each met or not, with the numbers behind it.

    Parameters
    ----------
    speed_rows : list of dict or None
        Section 1's rows (None: the section failed).
    hard_rows : list of dict or None
        Section 4's rows (None: the section failed).

    Returns
    -------
    list of dict
        ``goal`` ("speed", "accuracy", "stability"), ``statement``, ``met`` (bool), ``status``
        ("met", "short" or "not measured"), ``measured``, ``shortfall`` and ``why`` (sentences
        generated from the rows), ``value`` (the deciding number: the smallest speed-up, the
        largest error, the number of unstable runs).
    """
    return [_speed_goal(speed_rows), _accuracy_goal(speed_rows), _stability_goal(hard_rows)]


def _speed_goal(rows):
    if rows is None:
        return _goal("speed", "not measured", "section 1 failed")
    su = speedup_rows(rows)
    comparable = [s for s in su if is_finite(s["speedup"])]
    if not comparable:
        return _goal("speed", "not measured", "no MuJoCo flex point of this run has an error that the BEM "
                     "reaches" if su else "no MuJoCo flex rows in this run")
    worst = min(comparable, key=lambda s: s["speedup"])
    med = float(np.median([s["speedup"] for s in comparable]))
    measured = (f"speed-up at equal error {worst['speedup']:.1f}x at the least, median {med:.1f}x over "
                f"{len(comparable)} flex points (least: flex at {worst['flex_vertices']} vertices, "
                f"{worst['organ']}, nu = {worst['poisson_ratio']:g}, error {worst['flex_error']:.1%}, "
                f"{1e6 * worst['flex_step_s']:.1f} us per step, against {1e6 * worst['bem_step_s']:.1f} us "
                "for the BEM to reach the same error)")
    skipped = len(su) - len(comparable)
    if skipped:
        measured += f"; {skipped} flex points are more accurate than any BEM point of this run"
    if worst["speedup"] >= SPEEDUP_GOAL:
        return _goal("speed", "met", measured, value=worst["speedup"])
    below = [s for s in comparable if s["speedup"] < SPEEDUP_GOAL]
    short = (f"{SPEEDUP_GOAL / worst['speedup']:.1f}x short of {SPEEDUP_GOAL:g}x at that point; "
             f"{len(below)} of {len(comparable)} flex points below {SPEEDUP_GOAL:g}x")
    flex = curve_of(rows, worst["organ"], "mujoco flex", worst["poisson_ratio"])
    bem = curve_of(rows, worst["organ"], "mjbem BEM", worst["poisson_ratio"])
    q = loglog_fit([r["n_vertices"] for r in flex], [r["step_s"] for r in flex])[0]
    cheapest = min((float(r["step_s"]) for r in bem if is_finite(r["step_s"])), default=float("nan"))
    why = f"along its resolutions flex's step grows as n^{fmt(q, '{:.2f}')}"
    if is_finite(cheapest) and np.isclose(worst["bem_step_s"], cheapest):
        why += (f"; the BEM's cost there is that of its cheapest point ({1e6 * cheapest:.1f} us), "
                "which is already more accurate than flex: the comparison is bounded by the BEM's "
                "smallest size, not by its accuracy")
    return _goal("speed", "short", measured, short, why, worst["speedup"])


def _accuracy_goal(rows):
    if rows is None:
        return _goal("accuracy", "not measured", "section 1 failed")
    bem = [r for r in rows if r["method"] == "mjbem BEM"]
    span = ERROR_GOAL_SPAN * ERROR_GOAL_VERTICES
    per, missing = [], []
    for organ in sorted({r["organ"] for r in bem}):
        for nu in GOAL_NUS:
            cand = [r for r in bem if r["organ"] == organ and np.isclose(r["poisson_ratio"], nu)
                    and abs(r["n_vertices"] - ERROR_GOAL_VERTICES) <= span]
            if cand:
                per.append(min(cand, key=lambda r: abs(r["n_vertices"] - ERROR_GOAL_VERTICES)))
            else:
                missing.append(f"{organ} nu = {nu:g}")
    if not per:
        largest = max((r["n_vertices"] for r in bem), default=0)
        return _goal("accuracy", "not measured",
                     f"this run has no BEM row within {ERROR_GOAL_SPAN:.0%} of {ERROR_GOAL_VERTICES} vertices "
                     f"(largest: {largest}; the quick mode stops short of it)" if bem else "no BEM rows")
    worst = max(per, key=lambda r: float(r["error"]) if is_finite(r["error"]) else np.inf)
    over = [r for r in per if not (is_finite(r["error"]) and r["error"] <= ERROR_GOAL)]
    measured = "; ".join(f"{r['organ']}, nu = {r['poisson_ratio']:g}, {r['n_vertices']} vertices: "
                         f"{pct(r['error'])}" for r in per)
    if not over and not missing:
        return _goal("accuracy", "met", measured, value=float(worst["error"]))
    short = []
    if over:
        short.append(f"{len(over)} of {len(per)} above {ERROR_GOAL:.0%}; the worst, {pct(worst['error'])} "
                     f"({worst['organ']}, nu = {worst['poisson_ratio']:g}), is "
                     f"{fmt(100 * (worst['error'] - ERROR_GOAL), '{:.2f}')} points over")
    if missing:
        short.append(f"not measured for {', '.join(missing)}")
    why = ""
    if over:
        curve = curve_of(rows, worst["organ"], "mjbem BEM", worst["poisson_ratio"])
        n = [r["n_vertices"] for r in curve]
        e = [r["error"] for r in curve]
        p = -loglog_fit(n, e)[0]
        trend = f"its error goes from {pct(e[0])} at {n[0]} to {pct(e[-1])} at {n[-1]} vertices"
        if is_finite(p) and p > 0.2 and is_finite(worst["error"]):
            need = worst["n_vertices"] * (worst["error"] / ERROR_GOAL) ** (1 / p)
            why = (f"{trend}, falling as n^-{p:.2f}: at that rate {ERROR_GOAL:.0%} needs about "
                   f"{need:.0f} vertices")
        elif len(n) > 1:
            why = (f"{trend}: it hardly falls with the resolution, so the error is not the "
                   "surface discretization's but a difference between the problems solved")
        spread = [float(r["error"]) for r in per if r["organ"] == worst["organ"] and is_finite(r["error"])]
        if len(spread) > 1:
            why += (f"; over the Poisson ratios it spans {min(spread):.1%} to {max(spread):.1%}"
                    if why else f"over the Poisson ratios it spans {min(spread):.1%} to {max(spread):.1%}")
    return _goal("accuracy", "short", measured, "; ".join(short), why, float(worst["error"]))


def _stability_goal(rows):
    if rows is None:
        return _goal("stability", "not measured", "section 4 failed")
    default = default_integrator()
    sub = [r for r in rows if "flex" not in str(r["solver"]).lower() and _is_default(r["integrator"], default)]
    if not sub:
        return _goal("stability", "not measured",
                     f"no mjbem hard-case runs with the default integrator ({default})")
    bad = [r for r in sub if not is_stable(r)]
    dts = [float(r["timestep"]) for r in sub]
    Es = [float(r["young_modulus"]) for r in sub]
    cases = ", ".join(sorted({r["case"] for r in sub}))
    measured = (f"{len(sub) - len(bad)} of {len(sub)} runs stable (cases {cases}; "
                f"integrator {default}; timesteps {1e3 * min(dts):g} to {1e3 * max(dts):g} ms; "
                f"E {min(Es):g} to {max(Es):g} Pa)")
    if not bad:
        return _goal("stability", "met", measured, value=0.0)
    where = "; ".join(sorted({f"{r['case']} at {1e3 * r['timestep']:g} ms, E = {r['young_modulus']:g} Pa, "
                              f"nu = {r['poisson_ratio']:g}" for r in bad})[:8])
    short = f"{len(bad)} of {len(sub)} runs unstable: {where}" + (" ..." if len(bad) > 8 else "")
    return _goal("stability", "short", measured, short, _instability_pattern(sub, bad), float(len(bad)))


def _instability_pattern(runs, bad) -> str:
    """A sentence on what the unstable runs share (the axes they are confined to, their cases
    and the checks that failed, from their notes)."""
    parts = []
    for key, name, unit, scale in (("timestep", "timesteps", "ms", 1e3), ("young_modulus", "E", "Pa", 1.0),
                                   ("poisson_ratio", "nu", "", 1.0)):
        lo_all, lo_bad = min(float(r[key]) for r in runs), min(float(r[key]) for r in bad)
        hi_all, hi_bad = max(float(r[key]) for r in runs), max(float(r[key]) for r in bad)
        if lo_bad > lo_all:
            parts.append(f"only at {name} of {scale * lo_bad:g} {unit} and above".strip())
        elif hi_bad < hi_all:
            parts.append(f"only at {name} up to {scale * hi_bad:g} {unit}".strip())
    cases = sorted({case_label(r) for r in bad})
    notes = sorted({r["note"] for r in bad if r.get("note")})
    text = (f"the unstable runs are {', '.join(parts)}; " if parts else "the unstable runs span the matrix; ")
    text += f"case{'s' if len(cases) > 1 else ''} {', '.join(cases)}"
    if notes:
        text += f"; the failed checks: {'; '.join(notes[:4])}"
    return text


_STATEMENTS = {
    "speed": f"At equal error against the FEM reference, mjbem's step is at least {SPEEDUP_GOAL:g}x "
             "faster than MuJoCo flex.",
    "accuracy": f"Within {ERROR_GOAL:.0%} of the FEM reference at about {ERROR_GOAL_VERTICES} coarse "
                f"vertices for every nu in {{{', '.join(f'{nu:g}' for nu in GOAL_NUS)}}}.",
    "stability": "Stable across the whole hard-case matrix with the default integrator.",
}


def _goal(key, status, measured, shortfall="", why="", value=float("nan")):
    return {"goal": key, "statement": _STATEMENTS[key], "met": status == "met", "status": status,
            "measured": measured, "shortfall": shortfall, "why": why, "value": value}
