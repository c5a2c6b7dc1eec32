"""The report command, end to end: ``python -m mjbem.bench report --quick`` in a subprocess, into a
temporary folder (the tests do not import ``mjbem.bench``), and its goals checked by their
numbers.

The goals section's verdicts are recomputed here from the report's own tables, with the goals of
issue 6 (see ``GOALS``): a verdict that disagrees with its numbers, a speed-up that is not the
flex step over the BEM step, or a BEM cost that is not where the BEM curve reaches the flex
error fails, whatever the wording says.

About five minutes on two shared cores: marked ``slow``.
"""

from __future__ import annotations

import math
import re
import subprocess
import sys

import numpy as np
import pytest

pytestmark = pytest.mark.slow

SECTION_TITLES = ("Speed against error", "The alternatives", "The paper's Table 2 on this machine",
                  "The hard-case matrix", "Scaling", "Goals")
NUMBER = re.compile(r"[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?", re.IGNORECASE)
#: The goals of issue 6: speed-up at equal error against MuJoCo flex; error against the FEM
#: reference at about 1200 coarse vertices (within 25 % of it counts as "about") for every nu.
GOALS = dict(speedup=20.0, error=0.05, vertices=1200, span=0.25, nus=(0.3, 0.45, 0.49, 0.5))
#: The quick report takes ~5 minutes on two shared cores; this is its ceiling here.
TIMEOUT_S = 1500


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    proc = subprocess.run([sys.executable, "-m", "mjbem.bench", "report", "--quick", "--out", str(out)],
                          capture_output=True, text=True, timeout=TIMEOUT_S)
    path = out / "report.md"
    text = path.read_text() if path.exists() else ""
    return dict(rc=proc.returncode, stdout=proc.stdout, stderr=proc.stderr, out=out, path=path,
                text=text)


# -- reading the report ----------------------------------------------------------------------


def _tables(markdown):
    """Markdown tables as ``{"header": [...], "body": [[cells], ...]}``."""
    tables, current = [], None
    for line in markdown.splitlines():
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if current is None:
                current = {"header": cells, "body": []}
            elif not all(set(c) <= set("-: ") for c in cells):
                current["body"].append(cells)
        elif current is not None:
            tables.append(current)
            current = None
    if current is not None:
        tables.append(current)
    return tables


def _section(text, number):
    """The markdown of section ``number`` (``## n. title`` to the next ``## ``)."""
    start = text.index(f"## {number}. ")
    end = text.find("\n## ", start + 1)
    return text[start:] if end < 0 else text[start:end]


def _subsections(markdown):
    """``{title: markdown}`` of the ``### title`` parts of a section."""
    parts = re.split(r"^### (.+)$", markdown, flags=re.MULTILINE)
    return {parts[i].strip(): parts[i + 1] for i in range(1, len(parts) - 1, 2)}


def _number(cell, scale=1.0):
    """A table cell as a float: ``12.3 %`` -> 0.123, ``157.0x`` -> 157, a dash -> NaN."""
    m = NUMBER.search(cell)
    if m is None:
        return math.nan
    x = float(m.group())
    return x / 100 if cell.rstrip().endswith("%") else x * scale


def _speed_rows(text):
    """Section 1's rows: ``dict(organ, nu, method, vertices, error, step_s)``."""
    rows = []
    for organ, md in _subsections(_section(text, 1)).items():
        for t in _tables(md):
            h = t["header"]
            if h[:5] != ["nu", "method", "vertices", "error", "step (us)"]:
                continue
            for c in t["body"]:
                rows.append(dict(organ=organ, nu=float(c[0]), method=c[1], vertices=int(c[2]),
                                 error=_number(c[3]), step_s=_number(c[4], 1e-6)))
    return rows


def _goal(text, i):
    """``(verdict "met" / "not met", paragraph)`` of goal ``i``."""
    goals = _section(text, 6)
    m = re.search(rf"\*\*Goal {i}: (.+?)\*\* — \*\*(met|not met)\.\*\*(.*)", goals)
    assert m, goals[:2000]
    return m.group(2), m.group(3)


def _cost_at_error(curve, error):
    """Where a method's curve reaches ``error``: the cheapest cost over its points at or below
    that error and its log-log interpolated crossings of it (between points in order of cost);
    NaN where it never does. Written here, apart from the report's, as the reference."""
    pts = sorted((r["step_s"], r["error"]) for r in curve if r["error"] > 0 and r["step_s"] > 0)
    costs = [t for t, e in pts if e <= error]
    for (t0, e0), (t1, e1) in zip(pts, pts[1:]):
        if (e0 - error) * (e1 - error) < 0:
            w = math.log(e0 / error) / math.log(e0 / e1)
            costs.append(math.exp(math.log(t0) + w * math.log(t1 / t0)))
    return min(costs, default=math.nan)


# -- the run and its shape -------------------------------------------------------------------


def test_quick_report_runs_and_every_section_succeeds(report):
    assert report["rc"] == 0, f"{report['stdout'][-4000:]}\n{report['stderr'][-4000:]}"
    assert str(report["path"]) in report["stdout"]
    text = report["text"]
    for i, title in enumerate(SECTION_TITLES, 1):
        assert f"## {i}. {title}" in text
    assert "This section failed" not in text
    assert "Machine:" in text and "quick mode" in text and "total wall time" in text


def test_tables_are_full_and_finite(report):
    # Every table has numbers, all finite (missing values print as a dash, never nan or inf).
    tables = _tables(report["text"])
    assert len(tables) >= 8
    for t in tables:
        cells = [c for row in t["body"] for c in row]
        assert t["body"], f"empty table {t['header']}"
        assert not any(re.search(r"\b(nan|inf)\b", c, re.IGNORECASE) for c in cells), t
        numbers = [float(m) for c in cells for m in NUMBER.findall(c)]
        assert numbers and np.isfinite(numbers).all(), t


def test_plots_are_images_linked_from_the_report(report):
    import matplotlib.image as mpimg

    pngs = sorted(report["out"].glob("*.png"))
    assert {p.name for p in pngs} >= {"scaling.png"}
    assert any(p.name.startswith("speed_vs_error_") for p in pngs)
    for p in pngs:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        image = mpimg.imread(p)
        assert image.shape[0] > 100 and image.shape[1] > 100
        assert f"]({p.name})" in report["text"]


def test_every_method_has_measured_rows(report):
    """Section 1 holds each method's curve; errors are fractions (0, 1.5) and steps positive
    wherever the method is defined (P1 FEM is not at nu = 0.5: a dash). MuJoCo flex's rows are
    there with finite errors and steps (they feed goal 1)."""
    rows = _speed_rows(report["text"])
    by_method = {}
    for r in rows:
        by_method.setdefault(r["method"], []).append(r)
    assert {"mjbem BEM", "dense product", "sparse FEM", "mujoco flex"} <= set(by_method), set(by_method)
    for r in rows:
        if r["method"] == "sparse FEM" and r["nu"] == 0.5:
            assert math.isnan(r["error"]), r
            continue
        assert 0 < r["error"] < 1.5 and r["step_s"] > 0, r
    # The dense product applies the same operator as the BEM row: same error at every size
    # (printed to 0.01 %, and the product is float32: 0.02 points).
    bem = {(r["organ"], r["nu"], r["vertices"]): r["error"] for r in by_method["mjbem BEM"]}
    for r in by_method["dense product"]:
        assert r["error"] == pytest.approx(bem[(r["organ"], r["nu"], r["vertices"])], abs=2e-4), r


# -- the goals, by their numbers -------------------------------------------------------------


def test_goal_1_speedup_by_value(report):
    """Each speed-up is the flex step over the BEM's cost at the flex error (the BEM curve of
    section 1, read here); the verdict is whether the least of them reaches the goal."""
    text = report["text"]
    rows = _speed_rows(text)
    tables = [t for t in _tables(_section(text, 6)) if t["header"][-1] == "speed-up"]
    assert len(tables) == 1
    speedups = []
    for c in tables[0]["body"]:
        organ, nu, n = c[0], float(c[1]), int(c[2])
        flex_error, flex_step, bem_step, speedup = _number(c[3]), _number(c[4], 1e-6), _number(c[5], 1e-6), _number(c[6])
        flex = [r for r in rows if (r["organ"], r["nu"], r["vertices"], r["method"]) == (organ, nu, n, "mujoco flex")]
        assert len(flex) == 1, c
        # Printed to 0.01 % and 0.1 us in both places.
        assert flex_error == pytest.approx(flex[0]["error"], abs=1e-4) and flex_step == pytest.approx(flex[0]["step_s"], abs=1e-7)
        curve = [r for r in rows if (r["organ"], r["nu"], r["method"]) == (organ, nu, "mjbem BEM")]
        reference = _cost_at_error(curve, flex_error)
        if math.isnan(reference):
            assert c[5] == "not reached" and math.isnan(speedup), c
            continue
        # Read from 0.1 us steps and 0.01 % errors: 1 % covers the rounding of the inputs.
        assert bem_step == pytest.approx(reference, rel=0.01), (c, reference)
        assert speedup == pytest.approx(flex_step / bem_step, rel=0.01), c
        speedups.append(speedup)
    verdict, paragraph = _goal(text, 1)
    assert speedups, "no flex point the BEM reaches: goal 1 is not measured"
    assert verdict == ("met" if min(speedups) >= GOALS["speedup"] else "not met"), (speedups, verdict)
    least = re.search(r"([\d.]+)x at the least", paragraph)
    assert least and float(least.group(1)) == pytest.approx(min(speedups), abs=0.1), paragraph


def test_goal_2_accuracy_by_value(report):
    """Met only if every organ has, for every nu of the goal, a BEM row within 25 % of 1200
    vertices with an error at most 5 %. The quick mode stops at ~400 vertices: not met (not
    measured), and the paragraph says so."""
    text = report["text"]
    bem = [r for r in _speed_rows(text) if r["method"] == "mjbem BEM"]
    near = [r for r in bem if abs(r["vertices"] - GOALS["vertices"]) <= GOALS["span"] * GOALS["vertices"]]
    organs = {r["organ"] for r in bem}
    met = bool(near) and all(
        any(r["organ"] == o and r["nu"] == nu and r["error"] <= GOALS["error"] for r in near)
        for o in organs for nu in GOALS["nus"])
    verdict, paragraph = _goal(text, 2)
    assert verdict == ("met" if met else "not met"), (near, verdict)
    if not near:
        assert f"largest: {max(r['vertices'] for r in bem)}" in paragraph, paragraph


def test_goal_3_stability_by_value(report):
    """Met only if every mjbem hard-case run with the default integrator is stable: no ✗ in
    those rows of section 4's mjbem tables; and the count in the paragraph agrees."""
    from mjbem.reference.hardcases import DEFAULT_INTEGRATOR

    text = report["text"]
    cells, bad = 0, 0
    for title, md in _subsections(_section(text, 4)).items():
        if not title.startswith("mjbem:"):
            continue
        for t in _tables(md):
            for c in t["body"]:
                if c[0] == DEFAULT_INTEGRATOR:
                    runs = [x for x in c[2:] if x != "·"]
                    cells += len(runs)
                    bad += sum(x.startswith("✗") for x in runs)
    assert cells > 0, "no default-integrator run in the hard-case tables"
    verdict, paragraph = _goal(text, 3)
    assert f"integrator {DEFAULT_INTEGRATOR}" in paragraph, paragraph
    counts = re.search(r"(\d+) of (\d+) runs stable", paragraph)
    assert counts, paragraph
    stable, total = map(int, counts.groups())
    assert total >= cells and (stable == total) == (bad == 0), (stable, total, cells, bad)
    assert verdict == ("met" if bad == 0 else "not met"), (bad, verdict)


def test_flex_hard_cases_reject_what_mujoco_rejects(report):
    """MuJoCo rejects nu = 0.5 for a flex and its implicit integrators on a flex's elasticity: in
    section 4's flex table those cells are ✗ and list nu = 0.5 (the bench runs nu = 0.5 just
    below, and says so)."""
    md = _subsections(_section(report["text"], 4))["mujoco flex: press"]
    (table,) = _tables(md)
    runs = [(c[0], x) for c in table["body"] for x in c[2:] if x != "·"]
    assert runs
    nus = {nu for _, x in runs for nu in re.findall(r"[\d.]+", x.partition("nu=")[2])}
    assert "0.5" in nus
    for integrator, x in runs:
        assert x.startswith("✗") and "0.5" in x.partition("nu=")[2].split(","), (integrator, x)
        if integrator in ("implicit", "implicitfast"):
            assert set(x.partition("nu=")[2].split(",")) == nus, (integrator, x)
