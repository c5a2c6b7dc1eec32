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

Each section is a function that returns rows (dicts), rendered into Markdown; a section whose
measurement fails is reported with its error in the report (never skipped), and the command
exits with status 1. The modules of sections 1 and 4 are imported inside their section
functions, so that one missing or failing module costs only its own section.

Timings are wall-clock; on a machine shared with other work they are inflated, more so the
shorter they are (step times are medians over repeats, precompute times single runs).
"""

from __future__ import annotations

import datetime
import os
import platform
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mjbem.bench import median_time

DEFAULT_OUT = Path("docs") / "report"
REPORT_NAME = "report.md"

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
#: Dynamics step of section 3's "overall" column (s), and the mask scale (as the dynamics bench).
STEP_DT = 1e-3
MASK_SCALE = 0.02

#: Wall-clock budgets of the report on the 2-core machine (issue 6), s.
FULL_BUDGET_S = 30 * 60
QUICK_BUDGET_S = 3 * 60
#: MuJoCo flex's resolutions in the full report (its default adds 800: about 3 minutes more on
#: the 2-core machine, for a point between two it already has).
FLEX_RESOLUTIONS = (200, 400, 1200)

#: The goals of issue 6.
SPEEDUP_GOAL = 20.0
ERROR_GOAL = 0.05
ERROR_GOAL_VERTICES = 1200
#: How far from ERROR_GOAL_VERTICES a resolution may be and still count as "about" it.
ERROR_GOAL_SPAN = 0.25
GOAL_NUS = (0.3, 0.45, 0.49, 0.5)

METHOD_ORDER = ("mjbem BEM", "mjbem BEM, vertex-held mesh", "dense product", "sparse FEM", "mujoco flex")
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
                        help="fewer resolutions and Poisson ratios (under 3 minutes; for the tests)")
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

    def run(key, title, measure):
        log(f"[report] {title} ...")
        section = Section(key, title)
        t0 = time.perf_counter()
        try:
            section.rows, section.markdown, section.plots = measure()
        except Exception as exc:  # the section fails loudly in the report, the others go on
            section.error = "".join(traceback.format_exception_only(type(exc), exc)).strip()
            section.markdown = (f"**This section failed:** `{section.error}`\n\n```\n"
                                f"{traceback.format_exc()[-3000:]}```\n")
        section.seconds = time.perf_counter() - t0
        failed = f" FAILED: {section.error}" if section.error else ""
        log(f"[report] {title}: {section.seconds:.1f} s{failed}")
        sections[key] = section
        return section

    speed = run("speed", "Speed against error", lambda: _speed_section(quick, out))
    hard = run("hardcases", "The hard-case matrix", lambda: _hard_section(quick))
    table = run("table2", "The paper's Table 2 on this machine", lambda: _table_section(quick))
    run("scaling", "Scaling", lambda: _scaling_section(quick, out, table.rows))
    run("alternatives", "The alternatives", lambda: _alternatives_section(speed.rows, hard.rows, quick))
    run("goals", "Goals", lambda: _goals_section(speed, hard))
    seconds = time.perf_counter() - start
    header = machine_header(quick, seconds)
    order = ("speed", "alternatives", "table2", "hardcases", "scaling", "goals")
    text = _render_report(header, [sections[k] for k in order])
    path = out / REPORT_NAME
    path.write_text(text)
    return Report(path=path, sections=sections, header=header, seconds=seconds, quick=quick)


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


def _render_report(header, sections) -> str:
    lines = [
        "# mjbem: speed against error, the alternatives, and the hard cases",
        "",
        f"Generated by `python -m mjbem.bench report{' --quick' if header['mode'] == 'quick' else ''}` "
        f"on {header['date']}; {header['mode']} mode; total wall time {header['wall_s']:.0f} s.",
        "",
        f"Time budget for this mode: {_fmt(header['budget_s'] / 60, '{:g}')} min "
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


def _finite(x) -> bool:
    try:
        return bool(np.isfinite(float(x)))
    except (TypeError, ValueError):
        return False


def _fmt(x, spec="{:.3g}", missing="—", scale=1.0) -> str:
    """``scale * x`` formatted, or ``missing`` for None / NaN / inf (tables never print nan)."""
    return spec.format(scale * float(x)) if _finite(x) else missing


def _pct(x) -> str:
    return _fmt(100 * x if _finite(x) else x, "{:.2f} %")


def _us(x) -> str:
    return _fmt(1e6 * x if _finite(x) else x, "{:.1f}")


def _ms(x) -> str:
    return _fmt(1e3 * x if _finite(x) else x, "{:.3f}")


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


def _methods(rows):
    seen = {r["method"] for r in rows}
    return [m for m in METHOD_ORDER if m in seen] + sorted(seen - set(METHOD_ORDER))


def _sorted_curve(rows, organ, method, nu):
    pts = [r for r in rows if r["organ"] == organ and r["method"] == method
           and np.isclose(r["poisson_ratio"], nu)]
    return sorted(pts, key=lambda r: r["n_vertices"])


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


def _speed_section(quick, out):
    rows = speed_vs_error_rows(quick)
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
                        key=lambda r: (r["poisson_ratio"], _methods(rows).index(r["method"]), r["n_vertices"])):
            body.append([_fmt(r["poisson_ratio"], "{:g}"), r["method"], str(int(r["n_vertices"])),
                         _pct(r["error"]), _us(r["step_s"]), _fmt(r["precompute_s"], "{:.3g}"),
                         _fmt(r["memory_mb"], "{:.3g}"), r.get("note") or ""])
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
    methods = _methods(rows)
    for organ in sorted({r["organ"] for r in rows}):
        nus = sorted({float(r["poisson_ratio"]) for r in rows if r["organ"] == organ})
        fig, axes = plt.subplots(1, len(nus), figsize=(3.6 * len(nus) + 0.6, 3.6), squeeze=False,
                                 sharey=True)
        for ax, nu in zip(axes[0], nus):
            for method in methods:
                pts = [r for r in _sorted_curve(rows, organ, method, nu)
                       if _finite(r["error"]) and _finite(r["step_s"]) and r["error"] > 0 and r["step_s"] > 0]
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

#: Keys every hard-case row must have.
HARD_KEYS = ("case", "solver", "timestep", "young_modulus", "poisson_ratio", "integrator", "stable")
#: Quantities a case may not measure (MuJoCo flex's press has no contact force): NaN if absent.
HARD_QUANTITIES = ("force_error", "overshoot", "ripple", "penetration_m", "displacement_error")


def hard_case_rows(quick: bool = False) -> list:
    """Rows of section 4: :func:`mjbem.bench.hardcases.hard_case_matrix` and
    :func:`mjbem.bench.flex.flex_hard_cases`, checked for their keys (:data:`HARD_KEYS`);
    the quantities of :data:`HARD_QUANTITIES` a row lacks are NaN, ``nan_count`` 0 and ``note``
    empty."""
    from mjbem.bench import flex, hardcases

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


def _case_label(r) -> str:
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


def _stable(r) -> bool:
    return bool(r["stable"]) and not (int(r.get("nan_count") or 0) > 0)


def _hard_section(quick):
    rows = hard_case_rows(quick)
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
        for case in sorted({_case_label(r) for r in rows if r["solver"] == solver}):
            sub = [r for r in rows if r["solver"] == solver and _case_label(r) == case]
            Es = sorted({float(r["young_modulus"]) for r in sub})
            md += [f"### {solver}: {case}", ""]
            body = []
            for integ in sorted({str(r["integrator"]) for r in sub}):
                for dt in sorted({float(r["timestep"]) for r in sub}):
                    cells = []
                    for E in Es:
                        cell = [r for r in sub if str(r["integrator"]) == integ
                                and np.isclose(r["timestep"], dt) and np.isclose(r["young_modulus"], E)]
                        bad = sorted({float(r["poisson_ratio"]) for r in cell if not _stable(r)})
                        cells.append("·" if not cell else
                                     ("✓" if not bad else "✗ nu=" + ",".join(f"{nu:g}" for nu in bad)))
                    if any(c != "·" for c in cells):
                        body.append([integ, _fmt(1e3 * dt, "{:g}")] + cells)
            md.append(_table(["integrator", "timestep (ms)"] + [f"E = {E:g} Pa" for E in Es], body))
    md += ["### Worst numbers (over the stable runs)", ""]
    body = []
    for key in sorted({(r["solver"], _case_label(r), str(r["integrator"])) for r in rows}):
        sub = [r for r in rows if (r["solver"], _case_label(r), str(r["integrator"])) == key]
        ok = [r for r in sub if _stable(r)]
        worst = lambda k: max((float(r[k]) for r in ok if _finite(r[k])), default=float("nan"))  # noqa: E731
        body.append([*key, f"{len(ok)}/{len(sub)}", _pct(worst("force_error")),
                     _pct(worst("displacement_error")), _pct(worst("overshoot")), _pct(worst("ripple")),
                     _fmt(1e3 * worst("penetration_m"), "{:.3g}"),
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
        if not _stable(r) and r["note"]:
            notes.setdefault(f"{r['solver']}, {_case_label(r)}: {r['note']}", []).append(r)
    if notes:
        md += ["Why the unstable runs failed (their notes; count of runs):", ""]
        md += [f"- {n} ({len(v)})" for n, v in sorted(notes.items(), key=lambda kv: -len(kv[1]))[:15]]
        md.append("")
    return rows, "\n".join(md), []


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
    organ = Organ(model.surfaces, material, fixed=model.fixed, compliance=compliance, mask_scale=MASK_SCALE)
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


def _table_section(quick):
    rows = paper_table_rows(quick)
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


def _scaling_section(quick, out, operators):
    data = scaling_rows(quick, operators)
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
               [[str(r["n_vertices"]), str(r["n_free"]), _fmt(r["memory_mb"], "{:.2f}"),
                 _fmt(r["assembly_s"], "{:.3f}"), _fmt(r["solve_s"], "{:.3f}"), str(r["patch_loaded"]),
                 _us(r["patch_step_s"]), _us(r["dense_step_s"])] for r in sizes]),
        f"Step time against the number of loaded vertices, at {loaded[0]['n_vertices']} coarse vertices:",
        "",
        _table(["loaded vertices", "step (us)"], [[str(r["loaded"]), _us(r["step_s"])] for r in loaded]),
        "Fitted exponents (least squares in log-log):",
        "",
        _table(["quantity", "against", "exponent", "expected", "r^2"],
               [[f["quantity"], f["against"], _fmt(f["exponent"], "{:.2f}"), str(f["expected"]),
                 _fmt(f["r2"], "{:.3f}")] for f in fits]),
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
    p = lambda key: _fmt(loglog_fit(n, [r[key] for r in sizes])[0], "{:.2f}")  # noqa: E731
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


def largest_stable_timestep(hard_rows, solver_word: str, young_modulus: float) -> float:
    """The largest timestep (s) at which every hard-case run of the solvers whose name contains
    ``solver_word`` at ``young_modulus`` is stable, over all its cases, ratios and integrators
    (NaN when none is; the largest timestep run when all are)."""
    sub = [r for r in hard_rows if solver_word in str(r["solver"]).lower()
           and np.isclose(float(r["young_modulus"]), young_modulus)]
    good = [dt for dt in sorted({float(r["timestep"]) for r in sub})
            if all(_stable(r) for r in sub if np.isclose(r["timestep"], dt))]
    return max(good) if good else float("nan")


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
    for method in _methods(speed_rows):
        for organ in sorted({r["organ"] for r in speed_rows if r["method"] == method}):
            sub = [r for r in speed_rows if r["method"] == method and r["organ"] == organ]
            out.append(_alternative(method, organ, sub, speed_rows, hard_rows or [], flex_steps))
    return out


def _alternative(method, organ, sub, speed_rows, hard_rows, flex_steps) -> dict:
    n_max = max(r["n_vertices"] for r in sub)
    top = [r for r in sub if r["n_vertices"] == n_max]
    errs = {float(r["poisson_ratio"]): float(r["error"]) for r in top}
    finite = {nu: e for nu, e in errs.items() if _finite(e)}
    failed = sorted(nu for nu, e in errs.items() if not _finite(e))
    exps = []
    for nu in {r["poisson_ratio"] for r in sub}:
        pts = [r for r in _sorted_curve(speed_rows, organ, method, nu) if _finite(r["step_s"])]
        if len(pts) >= 3:
            exps.append(loglog_fit([r["n_vertices"] for r in pts], [r["step_s"] for r in pts])[0])
    exps = [e for e in exps if _finite(e)]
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
        why = "; ".join(sorted({str(r.get("note")) for r in top if not _finite(r["error"])}))
        limit.append(f"no finite answer at nu = {', '.join(f'{nu:g}' for nu in failed)} ({why})")
    if "flex" in method.lower():
        limit += _flex_limits(top, n_max, hard_rows, flex_steps)
    mem = max((float(r["memory_mb"]) for r in top if _finite(r["memory_mb"])), default=float("nan"))
    if _finite(exponent) and exponent > 1.5:
        why = (" (it reads the whole operator)" if method == "dense product" else
               " (the patch covers more vertices as n grows)" if method == "mjbem BEM" else "")
        limit.append(f"time per step grows as n^{exponent:.1f} over the resolutions run{why}")
    if method == "mjbem BEM" and _finite(mem):
        limit.append(f"memory grows as n^2: {mem:.0f} MB at {n_max} vertices, so about "
                     f"{mem * (10000 / n_max) ** 2 / 1e3:.1f} GB at 10 000")
    steps = [float(r["step_s"]) for r in top if _finite(r["step_s"])]
    pre = [float(r["precompute_s"]) for r in top
           if _finite(r["precompute_s"]) and "disk cache" not in str(r.get("note", ""))]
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
        hs = sorted((r for r in flex_steps if r["integrator"] == integ and _finite(r["stable_timestep"])),
                    key=lambda r: r["poisson_ratio"])
        if hs:
            span = f"{1e3 * hs[0]['stable_timestep']:.3g} ms at nu = {hs[0]['poisson_ratio']:g}"
            if len(hs) > 1:
                span += f" to {1e3 * hs[-1]['stable_timestep']:.3g} ms at nu = {hs[-1]['poisson_ratio']:g}"
            limit.append(f"largest stable timestep at E = {hs[0]['young_modulus']:g} Pa under {integ}: {span}")
    for E in (1e6, 1e5):
        dt = largest_stable_timestep(hard_rows, "flex", E)
        if _finite(dt):
            limit.append(f"hard-case matrix at E = {E:g} Pa stable up to {1e3 * dt:g} ms under every "
                         "integrator run")
        elif any("flex" in str(r["solver"]).lower() and np.isclose(r["young_modulus"], E) for r in hard_rows):
            limit.append(f"no timestep of the hard-case matrix at E = {E:g} Pa stable under every "
                         "integrator run")
    rejected = sorted({float(r["poisson_ratio"]) for r in top if "reject" in str(r.get("note", "")).lower()})
    if rejected:
        limit.append(f"MuJoCo rejects nu = {', '.join(f'{nu:g}' for nu in rejected)} (a nearby ratio was run)")
    steps = [r.get("steps") for r in top if _finite(r.get("steps"))]
    if steps:
        limit.append(f"{int(np.median(steps))} steps to a steady state at {n_max} vertices (median over "
                     "ratios): a static answer costs that many steps")
    return limit


def _alternatives_section(speed_rows, hard_rows, quick):
    if not speed_rows:
        raise ValueError("section 1 (speed against error) produced no rows to compare")
    flex_steps = flex_stable_timesteps(quick)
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
                 f"{_pct(r['best_error'])} ({_fmt(r['best_error_nu'], '{:g}')})",
                 f"{_pct(r['worst_error'])} ({_fmt(r['worst_error_nu'], '{:g}')})",
                 _us(r["step_s"]), _fmt(r["precompute_s"], "{:.3g}"), _fmt(r["memory_mb"], "{:.3g}"),
                 _fmt(r["step_exponent"], "{:.2f}"), r["limit"]] for r in rows]),
        "MuJoCo flex's largest stable timestep (bisection on short runs under the patch load; "
        "`mjbem.bench.flex.stable_timesteps`), beside the explicit bound 2 / omega_max of the "
        "same mesh:",
        "",
        _table(["E (Pa)", "nu", "integrator", "vertices", "largest stable timestep (ms)",
                "2 / omega_max (ms)", "note"],
               [[f"{r['young_modulus']:g}", _fmt(r["poisson_ratio"], "{:g}"), str(r["integrator"]),
                 str(r.get("n_vertices", "")), _fmt(r["stable_timestep"], "{:.3g}", scale=1e3),
                 _fmt(r.get("bound_2_over_omega_max"), "{:.3g}", scale=1e3), r.get("note") or ""]
                for r in flex_steps]),
    ]
    return rows, "\n".join(md), []


# ---------------------------------------------------------------------------------------------
# 6. goals
# ---------------------------------------------------------------------------------------------


def _cost_at_error(curve, error):
    """Time per step at which ``curve`` (rows along the resolutions) reaches ``error``:
    log-log interpolation between its points, its cheapest point when all are more accurate
    (an upper bound), NaN when no point reaches it."""
    pts = sorted(((float(r["error"]), float(r["step_s"])) for r in curve
                  if _finite(r["error"]) and _finite(r["step_s"]) and r["error"] > 0 and r["step_s"] > 0),
                 key=lambda p: p[1])
    if not pts:
        return float("nan")
    reach = [t for e, t in pts if e <= error]
    best = min(reach) if reach else float("nan")
    for (e0, t0), (e1, t1) in zip(pts, pts[1:]):  # along increasing cost
        if (e0 - error) * (e1 - error) < 0:
            w = np.log(e0 / error) / np.log(e0 / e1)
            best = min(best, float(np.exp(np.log(t0) + w * np.log(t1 / t0)))) if _finite(best) else \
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
        if r["method"] != "mujoco flex" or not (_finite(r["error"]) and _finite(r["step_s"])):
            continue
        bem_curve = _sorted_curve(speed_rows, r["organ"], "mjbem BEM", r["poisson_ratio"])
        t = _cost_at_error(bem_curve, float(r["error"]))
        out.append({"organ": r["organ"], "poisson_ratio": float(r["poisson_ratio"]),
                    "flex_vertices": int(r["n_vertices"]), "flex_error": float(r["error"]),
                    "flex_step_s": float(r["step_s"]), "bem_step_s": t,
                    "speedup": float(r["step_s"]) / t if _finite(t) else float("nan")})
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
    comparable = [s for s in su if _finite(s["speedup"])]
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
    flex = _sorted_curve(rows, worst["organ"], "mujoco flex", worst["poisson_ratio"])
    bem = _sorted_curve(rows, worst["organ"], "mjbem BEM", worst["poisson_ratio"])
    q = loglog_fit([r["n_vertices"] for r in flex], [r["step_s"] for r in flex])[0]
    cheapest = min((float(r["step_s"]) for r in bem if _finite(r["step_s"])), default=float("nan"))
    why = f"along its resolutions flex's step grows as n^{_fmt(q, '{:.2f}')}"
    if _finite(cheapest) and np.isclose(worst["bem_step_s"], cheapest):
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
    worst = max(per, key=lambda r: float(r["error"]) if _finite(r["error"]) else np.inf)
    over = [r for r in per if not (_finite(r["error"]) and r["error"] <= ERROR_GOAL)]
    measured = "; ".join(f"{r['organ']}, nu = {r['poisson_ratio']:g}, {r['n_vertices']} vertices: "
                         f"{_pct(r['error'])}" for r in per)
    if not over and not missing:
        return _goal("accuracy", "met", measured, value=float(worst["error"]))
    short = []
    if over:
        short.append(f"{len(over)} of {len(per)} above {ERROR_GOAL:.0%}; the worst, {_pct(worst['error'])} "
                     f"({worst['organ']}, nu = {worst['poisson_ratio']:g}), is "
                     f"{_fmt(100 * (worst['error'] - ERROR_GOAL), '{:.2f}')} points over")
    if missing:
        short.append(f"not measured for {', '.join(missing)}")
    why = ""
    if over:
        curve = _sorted_curve(rows, worst["organ"], "mjbem BEM", worst["poisson_ratio"])
        n = [r["n_vertices"] for r in curve]
        e = [r["error"] for r in curve]
        p = -loglog_fit(n, e)[0]
        trend = f"its error goes from {_pct(e[0])} at {n[0]} to {_pct(e[-1])} at {n[-1]} vertices"
        if _finite(p) and p > 0.2 and _finite(worst["error"]):
            need = worst["n_vertices"] * (worst["error"] / ERROR_GOAL) ** (1 / p)
            why = (f"{trend}, falling as n^-{p:.2f}: at that rate {ERROR_GOAL:.0%} needs about "
                   f"{need:.0f} vertices")
        elif len(n) > 1:
            why = (f"{trend}: it hardly falls with the resolution, so the error is not the "
                   "surface discretization's but a difference between the problems solved")
        spread = [float(r["error"]) for r in per if r["organ"] == worst["organ"] and _finite(r["error"])]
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
    bad = [r for r in sub if not _stable(r)]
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
    cases = sorted({_case_label(r) for r in bad})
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
                          [[s["organ"], _fmt(s["poisson_ratio"], "{:g}"), str(s["flex_vertices"]),
                            _pct(s["flex_error"]), _us(s["flex_step_s"]),
                            _us(s["bem_step_s"]) if _finite(s["bem_step_s"]) else "not reached",
                            _fmt(s["speedup"], "{:.1f}x")] for s in su])]
    return rows, "\n".join(md), []
