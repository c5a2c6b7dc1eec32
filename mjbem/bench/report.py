"""The report: speed against error beside the alternatives, the paper's Table 2, the hard cases.

``python -m mjbem.bench report [--quick] [--out DIR]`` (default ``docs/report/``) measures, in
one run on this machine, and writes ``report.md`` with PNG plots into ``DIR``:

1. **Speed against error**: the error of the static deformation under the organ benchmark's patch
   load (:mod:`mjbem.reference.organ_patch`) against the converged fine FEM reference, and the cost of one
   update step, for the BEM, the dense product over the whole operator, a sparse FEM that re-solves
   with a reused factorization (:func:`mjbem.bench.accuracy.speed_vs_error`) and MuJoCo's own
   flex (:func:`mjbem.bench.flex.flex_rows`): one log-log plot per organ, a panel per Poisson ratio.
2. **The alternatives**: each method's error and time per step, and where each stops being
   usable, derived from the rows of 1 and 4.
3. **The paper's Table 2** (Zhu & Gu 2012) at its three sizes on the liver, beside the paper's own.
4. **The hard-case matrix** (:func:`mjbem.bench.hardcases.hard_case_matrix`,
   :func:`mjbem.bench.flex.flex_hard_cases`): stable / unstable grids and the worst numbers.
5. **Scaling**: precompute time and memory, and step time, against the number of coarse vertices
   and of loaded vertices, with exponents fitted in log-log.
6. **Goals**, met or not, with the measured numbers.

Measuring is separate from writing: each section's rows come from :mod:`mjbem.bench.measure`
(plain dicts; the goals and the alternatives derived from them by :mod:`mjbem.bench.analysis`),
and this module only renders them into Markdown tables and PNG plots. A section whose
measurement fails is reported with its error in the report (never skipped), and the command
exits with status 1; the modules of sections 1 and 4 are imported inside their measurements,
so that one missing or failing module costs only its own section.

Timings are wall-clock; on a machine shared with other work they are inflated, more so the
shorter they are (step times are medians over repeats, precompute times single runs).
"""

from __future__ import annotations

import os
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mjbem.bench import measure as M
from mjbem.bench.analysis import (
    ERROR_GOAL,
    alternatives_rows,
    case_label,
    curve_of,
    default_integrator,
    fmt,
    goal_rows,
    is_finite,
    is_stable,
    loglog_fit,
    methods_of,
    pct,
    speedup_rows,
)
from mjbem.bench.measure import FIT_FROM, PAPER_TABLE_2, TABLE_ORGAN

DEFAULT_OUT = Path("docs") / "report"
REPORT_NAME = "report.md"

MARKERS = {"mjbem BEM": "o-", "mjbem BEM, vertex-held mesh": "o", "dense product": "s--",
           "sparse FEM": "^-.", "mujoco flex": "D:"}
COLOURS = {"mjbem BEM": "C0", "mjbem BEM, vertex-held mesh": "C4", "dense product": "C1",
           "sparse FEM": "C2", "mujoco flex": "C3"}

#: Hand-written explanations for a goal that is not met (why, and the proposed fix); the
#: measured shortfall is generated from the data and printed before it.
EXPLANATIONS = {
    "speed": (
        "Each flex step is a solve over the whole tetrahedral mesh (under MuJoCo 4's `discrete` "
        "integrator an iterative solve with M + h D + h^2 K; under Euler a cheap step that must "
        "be very small when the organ is stiff), and a static answer takes many steps, while "
        "the BEM step reads only the operator rows of the loaded vertices. A shortfall shows up "
        "where flex is coarse and cheap and its error is large: the BEM meets that error at its "
        "own smallest size, so the comparison is bounded by the smallest BEM mesh built. The "
        "fix is to run the BEM coarser for such loose tolerances (a few hundred vertices), or "
        "to load fewer vertices per step (the mask folded into the operator reads three rows "
        "per contact)."
    ),
    "accuracy": (
        "What limits the BEM here, as seen on the clamped organ-like body of issue 2, is the "
        "held region: the BEM holds whole vertices, so its held boundary ends up to half an "
        "element short of (or past) the curve the rule draws, while the reference holds exactly "
        "the points the rule selects, and the answer is very sensitive to where that boundary "
        "falls. The fix is to hold the boundary where the rule puts it: split the faces the "
        "rule's boundary cuts when remeshing (a conforming held region), or integrate the held "
        "part of each cut face with its own boundary condition."
    ),
    "stability": (
        "A run counts as unstable when any of its case's checks fails (see the hard-case "
        "module: a settled force off the BEM answer, ripple, tunnelling, a grasp that does not "
        "capture, drag or release), not only when it diverges; the failed checks are quoted "
        "above. Failures confined to the largest timestep mean that an instrument moves farther "
        "in one MuJoCo step than the coupling's contact and grasp logic can follow (the jaws "
        "close or open past the capture distance within a step). The fix is to sub-step the "
        "organ coupling inside a long MuJoCo step (several contact updates per step, the BEM "
        "product being cheap) or to have the plugin refuse such timesteps with a clear warning."
    ),
}


# ---------------------------------------------------------------------------------------------
# the report and its sections
# ---------------------------------------------------------------------------------------------


@dataclass
class Section:
    """One section of the report.

    Attributes
    ----------
    key, title : str
    rows : list of dict
        The measured rows (for tests and other tools).
    markdown : str
        Its body (tables, plots, sentences), without the heading.
    plots : list of Path
    seconds : float
        Wall-clock time the section took.
    error : str or None
        The exception and traceback when it failed.
    """

    key: str
    title: str
    rows: list = field(default_factory=list)
    markdown: str = ""
    plots: list = field(default_factory=list)
    seconds: float = 0.0
    error: str | None = None


@dataclass
class Report:
    """What :func:`build_report` wrote: the file, its sections, the header and the wall time."""

    path: Path
    sections: dict
    header: dict
    seconds: float
    quick: bool

    @property
    def failed(self) -> list:
        return [s.key for s in self.sections.values() if s.error]


def add_arguments(parser) -> None:
    parser.add_argument("--quick", action="store_true",
                        help="fewer resolutions and Poisson ratios (the tests' mode): about 1 CPU-minute "
                             "with warm caches, 2 from cold (kernels compiled, operators built); "
                             "2.5 to 4.5 minutes wall on a busy 2-core machine")
    parser.add_argument("--out", default=str(DEFAULT_OUT), help=f"output folder (default: {DEFAULT_OUT}/)")


def main(args) -> int:
    os.environ.setdefault("MJBEM_QUIET", "1")
    report = build_report(args.out, quick=args.quick, log=print)
    plots = sum(len(s.plots) for s in report.sections.values())
    print(f"report written to {report.path} ({plots} plots, {report.seconds:.0f} s)")
    if report.failed:
        print(f"sections that failed: {', '.join(report.failed)} (their errors are in the report)")
        return 1
    return 0


def build_report(out_dir, *, quick: bool = False, log=None) -> Report:
    """Measure everything and write ``report.md`` and its plots into ``out_dir``.

    Parameters
    ----------
    out_dir : path
        Created if missing; an existing ``report.md`` and plots of the same names are replaced.
    quick : bool
        Fewer resolutions and Poisson ratios everywhere (the tests' mode).
    log : callable, optional
        Called with a line of progress per section.

    Returns
    -------
    Report
    """
    import matplotlib

    matplotlib.use("Agg")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    for stale in [*out.glob("speed_vs_error_*.png"), out / "scaling.png"]:
        stale.unlink(missing_ok=True)  # plots of an earlier run that this one may not redraw
    log = log or (lambda *_: None)
    start = time.perf_counter()
    sections: dict = {}

    def run(key, title, produce):
        log(f"[report] {title} ...")
        section = Section(key, title)
        t0 = time.perf_counter()
        try:
            section.rows, section.markdown, section.plots = produce()
        except Exception as exc:  # the section fails loudly in the report, the others go on
            section.error = "".join(traceback.format_exception_only(type(exc), exc)).strip()
            section.markdown = (f"**This section failed:** `{section.error}`\n\n```\n"
                                f"{traceback.format_exc()[-3000:]}```\n")
        section.seconds = time.perf_counter() - t0
        failed = f" FAILED: {section.error}" if section.error else ""
        log(f"[report] {title}: {section.seconds:.1f} s{failed}")
        sections[key] = section
        return section

    def alternatives():
        if not speed.rows:
            raise ValueError("section 1 (speed against error) produced no rows to compare")
        return _alternatives_section(speed.rows, hard.rows, M.flex_stable_timesteps(quick))

    # each section: measure (mjbem.bench.measure), then render (here)
    speed = run("speed", "Speed against error", lambda: _speed_section(M.speed_vs_error_rows(quick), out))
    hard = run("hardcases", "The hard-case matrix", lambda: _hard_section(M.hard_case_rows(quick)))
    table = run("table2", "The paper's Table 2 on this machine",
                lambda: _table_section(M.paper_table_rows(quick)))
    run("scaling", "Scaling", lambda: _scaling_section(M.scaling_rows(quick, table.rows), out))
    run("alternatives", "The alternatives", alternatives)
    run("goals", "Goals", lambda: _goals_section(speed, hard))
    seconds = time.perf_counter() - start
    header = M.machine_header(quick, seconds)
    order = ("speed", "alternatives", "table2", "hardcases", "scaling", "goals")
    text = _render_report(header, [sections[k] for k in order])
    path = out / REPORT_NAME
    path.write_text(text)
    return Report(path=path, sections=sections, header=header, seconds=seconds, quick=quick)


def _render_report(header, sections) -> str:
    lines = [
        "# mjbem: speed against error, the alternatives, and the hard cases",
        "",
        f"Generated by `python -m mjbem.bench report{' --quick' if header['mode'] == 'quick' else ''}` "
        f"on {header['date']}; {header['mode']} mode; total wall time {header['wall_s']:.0f} s.",
        "",
        f"Time budget for this mode: {fmt(header['budget_s'] / 60, '{:g}')} min "
        f"({'within it' if header['wall_s'] <= header['budget_s'] else 'over it'}).",
        "",
        f"Machine: {header['cpu']}, {header['cores']} cores; Python {header['python']}, NumPy "
        f"{header['numpy']}, SciPy {header['scipy']}, MuJoCo {header['mujoco']}. Timings are "
        "wall-clock on this machine, inflated by whatever else ran on it.",
        "",
        "| section | wall time (s) | status |",
        "|---|---|---|",
    ]
    lines += [f"| {s.title} | {s.seconds:.1f} | {'failed' if s.error else 'ok'} |" for s in sections]
    goals = next((s for s in sections if s.key == "goals"), None)
    if goals is not None and goals.rows:
        lines += ["", "Goals: " + "; ".join(f"{g['goal']} **{'met' if g['met'] else 'not met'}**"
                                           for g in goals.rows) + f" (section {len(sections)})."]
    for i, s in enumerate(sections, 1):
        lines += ["", f"## {i}. {s.title}", "", s.markdown.rstrip()]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------
# formatting
# ---------------------------------------------------------------------------------------------


def _us(x) -> str:
    return fmt(1e6 * x if is_finite(x) else x, "{:.1f}")


def _ms(x) -> str:
    return fmt(1e3 * x if is_finite(x) else x, "{:.3f}")


def _table(headers, body) -> str:
    """A Markdown table: ``headers`` (list of str), ``body`` (list of lists of str)."""
    clean = [[str(c).replace("|", "/").replace("\n", " ") for c in row] for row in body]
    lines = ["| " + " | ".join(headers) + " |", "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(row) + " |" for row in clean]
    return "\n".join(lines) + "\n"


def _log_axes(ax) -> None:
    """Grid, and plain numbers without minor-tick labels on log axes."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    for axis in (ax.xaxis, ax.yaxis):
        axis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
        axis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        axis.set_minor_formatter(NullFormatter())
    ax.grid(True, which="both", lw=0.3)


def _image(path: Path, alt: str) -> str:
    return f"![{alt}]({path.name})\n"


# ---------------------------------------------------------------------------------------------
# 1. speed against error
# ---------------------------------------------------------------------------------------------


def _speed_section(rows, out):
    """Section 1 from :func:`mjbem.bench.measure.speed_vs_error_rows`: plots and tables."""
    plots = plot_speed_vs_error(rows, out)
    md = [
        "Error of the static deformation under the patch load (`mjbem.reference.organ_patch.OrganPatchProblem`) "
        "against the converged fine FEM reference (relative, over the free surface), against the "
        "wall time of one update step; one curve per method through its resolutions.",
        "",
    ]
    for organ, path in plots:
        md.append(_image(path, f"error against time per step, {organ}"))
    for organ in sorted({r["organ"] for r in rows}):
        md += [f"### {organ}", ""]
        body = []
        for r in sorted((r for r in rows if r["organ"] == organ),
                        key=lambda r: (r["poisson_ratio"], methods_of(rows).index(r["method"]), r["n_vertices"])):
            body.append([fmt(r["poisson_ratio"], "{:g}"), r["method"], str(int(r["n_vertices"])),
                         pct(r["error"]), _us(r["step_s"]), fmt(r["precompute_s"], "{:.3g}"),
                         fmt(r["memory_mb"], "{:.3g}"), r.get("note") or ""])
        md.append(_table(["nu", "method", "vertices", "error", "step (us)", "precompute (s)",
                          "memory (MB)", "note"], body))
    return rows, "\n".join(md), [p for _, p in plots]


def plot_speed_vs_error(rows, out) -> list:
    """One PNG per organ (a panel per Poisson ratio): error against time per step, log-log.

    Returns
    -------
    list of (organ, Path)
    """
    import matplotlib.pyplot as plt

    written = []
    methods = methods_of(rows)
    for organ in sorted({r["organ"] for r in rows}):
        nus = sorted({float(r["poisson_ratio"]) for r in rows if r["organ"] == organ})
        fig, axes = plt.subplots(1, len(nus), figsize=(3.6 * len(nus) + 0.6, 3.6), squeeze=False,
                                 sharey=True)
        for ax, nu in zip(axes[0], nus):
            for method in methods:
                pts = [r for r in curve_of(rows, organ, method, nu)
                       if is_finite(r["error"]) and is_finite(r["step_s"]) and r["error"] > 0 and r["step_s"] > 0]
                if pts:
                    ax.loglog([1e6 * r["step_s"] for r in pts], [100 * r["error"] for r in pts],
                              MARKERS.get(method, "x-"), color=COLOURS.get(method), label=method, ms=4)
                    last = (1e6 * pts[-1]["step_s"], 100 * pts[-1]["error"])
                    ax.annotate(str(int(pts[-1]["n_vertices"])), last, fontsize=6, color=COLOURS.get(method),
                                xytext=(3, 3), textcoords="offset points")
            ax.axhline(100 * ERROR_GOAL, color="0.6", lw=0.8, ls=":")
            ax.set_title(f"{organ}, nu = {nu:g}")
            ax.set_xlabel("time per step (us)")
            _log_axes(ax)
        axes[0][0].set_ylabel("error against the FEM reference (%)")
        handles = [plt.Line2D([], [], color=COLOURS.get(m), marker=MARKERS.get(m, "x-")[0],
                              ls=MARKERS.get(m, "x-")[1:], label=m) for m in methods]
        fig.legend(handles=handles, loc="lower center", ncol=len(methods), fontsize=8, frameon=False)
        fig.suptitle(f"{organ}: error against time per step (label: largest resolution, vertices; "
                     f"dotted: {ERROR_GOAL:.0%})", fontsize=9)
        fig.tight_layout(rect=(0, 0.07, 1, 0.95))
        path = Path(out) / f"speed_vs_error_{organ}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append((organ, path))
    return written


# ---------------------------------------------------------------------------------------------
# 4. the hard-case matrix
# ---------------------------------------------------------------------------------------------


def _hard_section(rows):
    """Section 4 from :func:`mjbem.bench.measure.hard_case_rows`: the grids and the worst numbers."""
    md = [
        "Each case of the plugin issue (press, strike, grasp; `mjbem.bench.hardcases`) and MuJoCo "
        "flex under the patch load (`mjbem.bench.flex`) at every MuJoCo timestep, Young's "
        "modulus, Poisson ratio and integrator run. A cell reads ✓ when the run is stable at "
        "every Poisson ratio run, else ✗ with the ratios at which it is not (unstable, NaN, or "
        "rejected by MuJoCo); · where the cell was not run (rows with no run are left out). "
        "The default integrator is "
        f"`{default_integrator()}`.",
        "",
    ]
    for solver in sorted({r["solver"] for r in rows}):
        for case in sorted({case_label(r) for r in rows if r["solver"] == solver}):
            sub = [r for r in rows if r["solver"] == solver and case_label(r) == case]
            Es = sorted({float(r["young_modulus"]) for r in sub})
            md += [f"### {solver}: {case}", ""]
            body = []
            for integ in sorted({str(r["integrator"]) for r in sub}):
                for dt in sorted({float(r["timestep"]) for r in sub}):
                    cells = []
                    for E in Es:
                        cell = [r for r in sub if str(r["integrator"]) == integ
                                and np.isclose(r["timestep"], dt) and np.isclose(r["young_modulus"], E)]
                        bad = sorted({float(r["poisson_ratio"]) for r in cell if not is_stable(r)})
                        cells.append("·" if not cell else
                                     ("✓" if not bad else "✗ nu=" + ",".join(f"{nu:g}" for nu in bad)))
                    if any(c != "·" for c in cells):
                        body.append([integ, fmt(1e3 * dt, "{:g}")] + cells)
            md.append(_table(["integrator", "timestep (ms)"] + [f"E = {E:g} Pa" for E in Es], body))
    md += ["### Worst numbers (over the stable runs)", ""]
    body = []
    for key in sorted({(r["solver"], case_label(r), str(r["integrator"])) for r in rows}):
        sub = [r for r in rows if (r["solver"], case_label(r), str(r["integrator"])) == key]
        ok = [r for r in sub if is_stable(r)]
        worst = lambda k: max((float(r[k]) for r in ok if is_finite(r[k])), default=float("nan"))  # noqa: E731
        body.append([*key, f"{len(ok)}/{len(sub)}", pct(worst("force_error")),
                     pct(worst("displacement_error")), pct(worst("overshoot")), pct(worst("ripple")),
                     fmt(1e3 * worst("penetration_m"), "{:.3g}"),
                     str(int(sum(int(r.get("nan_count") or 0) for r in sub)))])
    md.append(_table(["solver", "case", "integrator", "stable", "settled force error",
                      "settled displacement error", "overshoot", "ripple", "worst penetration (mm)",
                      "NaN count"], body))
    md += ["Force error: against the BEM operator's own answer for the final pose; displacement "
           "error (flex): against the same tetrahedral mesh solved statically as linear FEM, so it "
           "isolates the time integration. — where a case does not measure the quantity or no run "
           "was stable.", ""]
    notes = {}
    for r in rows:
        if not is_stable(r) and r["note"]:
            notes.setdefault(f"{r['solver']}, {case_label(r)}: {r['note']}", []).append(r)
    if notes:
        md += ["Why the unstable runs failed (their notes; count of runs):", ""]
        md += [f"- {n} ({len(v)})" for n, v in sorted(notes.items(), key=lambda kv: -len(kv[1]))[:15]]
        md.append("")
    return rows, "\n".join(md), []


# ---------------------------------------------------------------------------------------------
# 3. the paper's Table 2, and 5. scaling
# ---------------------------------------------------------------------------------------------


def _table_section(rows):
    """Section 3 from :func:`mjbem.bench.measure.paper_table_rows`: paper / this machine."""
    body = []
    for r in rows:
        p = r["paper"]
        if p is None:
            continue
        body.append([f"~{p['n_vertices']} / {r['n_vertices']}",
                     f"{p['memory_mb']:.2f} / {r['memory_mb']:.2f}",
                     f"{p['assembly_s']:.2f} / {r['assembly_s']:.2f}",
                     f"{p['solve_s']:.2f} / {r['solve_s']:.2f}",
                     f"{p['bem_ms']:.2f} / {_ms(r['patch_step_s'])}",
                     f"{p['overall_ms']:.2f} / {_ms(r['organ_step_s'])}",
                     f"{(p['assembly_s'] + p['solve_s']) / (r['assembly_s'] + r['solve_s']):.1f}x"])
    md = [
        f"The {TABLE_ORGAN} model remeshed at the paper's three sizes, operator built without the "
        "cache. Each cell reads *paper / this machine*. Matrix: the paper's H and G, ours the "
        "float32 compliance over the free vertices. Precompute: the paper's H&G assembly and "
        "inverse, ours the assembly and the solve for the compliance. BEM: the paper's BEM time "
        "per step, ours the runtime product for the benchmark's patch load "
        f"({'/'.join(str(r['patch_loaded']) for r in rows if r['paper'])} loaded vertices). "
        "Overall: one dynamics step with a new contact force at a random particle every step "
        "(`python -m mjbem.bench dynamics`: mask, product, particle targets, springs).",
        "",
        _table(["vertices", "matrix (MB)", "H&G / assembly (s)", "inverse / solve (s)", "BEM (ms)",
                "overall step (ms)", "precompute speed-up"], body),
        "The paper's figures are from a 2.26 GHz Pentium M laptop (2010)."
        + (" Quick mode: only the sizes of the quick scaling run, so the paper's largest row is "
           "left out." if len(body) < len(PAPER_TABLE_2) else ""),
    ]
    return rows, "\n".join(md), []


def _scaling_section(data, out):
    """Section 5 from :func:`mjbem.bench.measure.scaling_rows`: the plot, tables and fits."""
    for r in data["sizes"]:
        r["compliance"] = None  # free the operator memory
    sizes, loaded, fits = data["sizes"], data["loaded"], data["fits"]
    path = plot_scaling(data, out)
    md = [
        f"The {TABLE_ORGAN} model at each coarse size (operators of section 3). The step with the "
        "patch load reads the rows of its loaded vertices (their number grows with the mesh, the "
        "patch's area being fixed); the dense product, the same single-threaded kernel over "
        "every row, reads the whole operator.",
        "",
        _image(path, "scaling"),
        _table(["vertices", "free", "operator (MB)", "assembly (s)", "solve (s)", "patch loaded",
                "step, patch (us)", "step, dense product (us)"],
               [[str(r["n_vertices"]), str(r["n_free"]), fmt(r["memory_mb"], "{:.2f}"),
                 fmt(r["assembly_s"], "{:.3f}"), fmt(r["solve_s"], "{:.3f}"), str(r["patch_loaded"]),
                 _us(r["patch_step_s"]), _us(r["dense_step_s"])] for r in sizes]),
        f"Step time against the number of loaded vertices, at {loaded[0]['n_vertices']} coarse vertices:",
        "",
        _table(["loaded vertices", "step (us)"], [[str(r["loaded"]), _us(r["step_s"])] for r in loaded]),
        "Fitted exponents (least squares in log-log):",
        "",
        _table(["quantity", "against", "exponent", "expected", "r^2"],
               [[f["quantity"], f["against"], fmt(f["exponent"], "{:.2f}"), str(f["expected"]),
                 fmt(f["r2"], "{:.3f}")] for f in fits]),
        "The assembly is expected to grow as n^2 (every vertex against every face), the solve as "
        "n^3 (a dense factorization), the memory as n^2 and the step as the loaded area times the "
        f"number of vertices it moves. The fits start at {FIT_FROM} vertices where the run has three "
        "sizes from there (below, fixed costs flatten them); on a shared machine single "
        "precompute runs are noisy.",
    ]
    rows = [{k: v for k, v in r.items() if k != "compliance"} for r in sizes] + loaded + fits
    return rows, "\n".join(md), [path]


def plot_scaling(data, out) -> Path:
    """Precompute times, memory and step times against coarse vertices (one PNG)."""
    import matplotlib.pyplot as plt

    sizes, loaded = data["sizes"], data["loaded"]
    n = np.array([r["n_vertices"] for r in sizes], dtype=float)
    p = lambda key: fmt(loglog_fit(n, [r[key] for r in sizes])[0], "{:.2f}")  # noqa: E731
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    ax = axes[0]
    for key, label in (("assembly_s", "assembly (s)"), ("solve_s", "solve (s)")):
        ax.loglog(n, [r[key] for r in sizes], "o-", label=f"{label} ~ n^{p(key)}", ms=4)
    ax.loglog(n, [r["memory_mb"] for r in sizes], "s--", label=f"operator (MB) ~ n^{p('memory_mb')}", ms=4)
    ax.set_xlabel("coarse vertices")
    ax.set_ylabel("s  /  MB")
    ax.set_title("precompute and memory")
    ax.legend(fontsize=7)
    ax = axes[1]
    ax.loglog(n, [1e6 * r["patch_step_s"] for r in sizes], "o-", label=f"patch load ~ n^{p('patch_step_s')}",
              ms=4)
    ax.loglog(n, [1e6 * r["dense_step_s"] for r in sizes], "s--",
              label=f"dense product ~ n^{p('dense_step_s')}", ms=4)
    ax.set_xlabel("coarse vertices")
    ax.set_ylabel("time per step (us)")
    ax.set_title("step")
    ax.legend(fontsize=7)
    ax = axes[2]
    ax.loglog([r["loaded"] for r in loaded], [1e6 * r["step_s"] for r in loaded], "o-", ms=4)
    ax.set_xlabel("loaded vertices")
    ax.set_ylabel("time per step (us)")
    ax.set_title(f"step at {loaded[0]['n_vertices']} vertices")
    for ax in axes:
        _log_axes(ax)
    fig.tight_layout()
    path = Path(out) / "scaling.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ---------------------------------------------------------------------------------------------
# 2. the alternatives
# ---------------------------------------------------------------------------------------------


def _alternatives_section(speed_rows, hard_rows, flex_steps):
    """Section 2 from the rows of 1 and 4 and :func:`mjbem.bench.measure.flex_stable_timesteps`."""
    rows = alternatives_rows(speed_rows, hard_rows, flex_steps)
    md = [
        "Each method at its largest resolution in section 1, per organ: its best and worst "
        "error over the Poisson ratios, time per step and precompute (medians over the ratios; "
        "operators loaded from the disk cache left out), memory, how its step grows with the "
        "resolution (— with fewer than three), and where it stops being usable (from the rows "
        "of sections 1 and 4).",
        "",
        _table(["method", "organ", "vertices", "best error (nu)", "worst error (nu)", "step (us)",
                "precompute (s)", "memory (MB)", "step ~ n^p", "where it stops being usable"],
               [[r["method"], r["organ"], str(r["n_vertices"]),
                 f"{pct(r['best_error'])} ({fmt(r['best_error_nu'], '{:g}')})",
                 f"{pct(r['worst_error'])} ({fmt(r['worst_error_nu'], '{:g}')})",
                 _us(r["step_s"]), fmt(r["precompute_s"], "{:.3g}"), fmt(r["memory_mb"], "{:.3g}"),
                 fmt(r["step_exponent"], "{:.2f}"), r["limit"]] for r in rows]),
        "MuJoCo flex's largest stable timestep (bisection on short runs under the patch load; "
        "`mjbem.bench.flex.stable_timesteps`), beside the explicit bound 2 / omega_max of the "
        "same mesh:",
        "",
        _table(["E (Pa)", "nu", "integrator", "vertices", "largest stable timestep (ms)",
                "2 / omega_max (ms)", "note"],
               [[f"{r['young_modulus']:g}", fmt(r["poisson_ratio"], "{:g}"), str(r["integrator"]),
                 str(r.get("n_vertices", "")), fmt(r["stable_timestep"], "{:.3g}", scale=1e3),
                 fmt(r.get("bound_2_over_omega_max"), "{:.3g}", scale=1e3), r.get("note") or ""]
                for r in flex_steps]),
    ]
    return rows, "\n".join(md), []


# ---------------------------------------------------------------------------------------------
# 6. goals
# ---------------------------------------------------------------------------------------------


def _goals_section(speed: Section, hard: Section):
    rows = goal_rows(None if speed.error else speed.rows, None if hard.error else hard.rows)
    md = []
    for i, g in enumerate(rows, 1):
        md += [f"**Goal {i}: {g['statement']}** — **{'met' if g['met'] else 'not met'}.** "
               f"{g['measured'][0].upper() + g['measured'][1:]}.", ""]
        if g["status"] == "short":
            md += [f"*By how much:* {g['shortfall']}.", ""]
            if g["why"]:
                md += [f"*From the data:* {g['why']}.", ""]
            md += [f"*Why, and the proposed fix:* {EXPLANATIONS[g['goal']]}", ""]
        elif g["status"] == "not measured":
            md += ["*Not measured in this run*, so not shown to be met; the full report "
                   "(`python -m mjbem.bench report`) measures it.", ""]
    if speed.error is None:
        su = speedup_rows(speed.rows)
        if su:
            md += ["Speed-up at equal error, for each MuJoCo flex point (the BEM's cost to reach the "
                   "flex error, interpolated in log-log along its resolutions; its cheapest point "
                   "where all of them are more accurate):", "",
                   _table(["organ", "nu", "flex vertices", "flex error", "flex step (us)", "BEM step (us)",
                           "speed-up"],
                          [[s["organ"], fmt(s["poisson_ratio"], "{:g}"), str(s["flex_vertices"]),
                            pct(s["flex_error"]), _us(s["flex_step_s"]),
                            _us(s["bem_step_s"]) if is_finite(s["bem_step_s"]) else "not reached",
                            fmt(s["speedup"], "{:.1f}x")] for s in su])]
    return rows, "\n".join(md), []
