"""The report command: ``python -m mjbem.bench report --quick`` end to end, into a temporary folder.

Sections 1 and 4 come from other modules of ``mjbem.bench`` (``accuracy``, ``flex``,
``hardcases``); where one of them is not importable in this checkout, the test stands in a small
fake for it (here only, never in the package), so that the report's own structure, arithmetic
and rendering are still checked. The goal arithmetic is checked on hand-made rows against values
worked out by hand.
"""

from __future__ import annotations

import importlib
import re
import sys
import types

import numpy as np
import pytest

from mjbem.bench import report as R

SECTION_TITLES = ("Speed against error", "The alternatives", "The paper's Table 2 on this machine",
                  "The hard-case matrix", "Scaling", "Goals")
NUMBER = re.compile(r"[-+]?\d+(?:\.\d+)?(?:e[-+]?\d+)?", re.IGNORECASE)


# -- fakes for modules other helpers own (used only where the real module is missing) --------

def _fake_speed_rows(quick=False):
    rows = []
    for nu in (0.3, 0.5):
        for n, err, step in ((200, 0.08, 8e-6), (750, 0.04, 12e-6)):
            rows.append(dict(organ="liver", method="mjbem BEM", n_vertices=n, poisson_ratio=nu, error=err,
                             step_s=step, precompute_s=n * 1e-3, memory_mb=n**2 * 3.6e-5, note=""))
            rows.append(dict(organ="liver", method="dense product", n_vertices=n, poisson_ratio=nu,
                             error=err, step_s=step * n / 50, precompute_s=n * 1e-3,
                             memory_mb=n**2 * 3.6e-5, note=""))
            rows.append(dict(organ="liver", method="sparse FEM", n_vertices=n, poisson_ratio=nu,
                             error=err * (1 + 5 * (nu == 0.5)), step_s=step * 100, precompute_s=0.1,
                             memory_mb=2.0, note="P1 tetrahedra"))
    return rows


def _fake_flex_rows(quick=False):
    return [dict(organ="liver", method="mujoco flex", n_vertices=n, poisson_ratio=nu, error=err, step_s=t,
                 precompute_s=0.05, memory_mb=1.0, note="fake")
            for nu in (0.3, 0.5) for n, err, t in ((150, 0.2, 2e-3), (400, 0.1, 8e-3))]


def _fake_hard_rows(quick=False, solver="mjbem", integrators=("Euler", "implicitfast")):
    return [dict(case=case, solver=solver, timestep=dt, young_modulus=E, poisson_ratio=nu, integrator=integ,
                 stable=not (solver != "mjbem" and E > 1e5 and dt > 1e-3), force_error=0.01, overshoot=0.02,
                 ripple=0.001, penetration_m=2e-4, nan_count=0, note="fake")
            for case in ("press", "strike") for dt in (5e-4, 2e-3) for E in (1e3, 1e6)
            for nu in (0.3, 0.5) for integ in integrators]


def _fakes():
    accuracy = types.ModuleType("mjbem.bench.accuracy")
    accuracy.speed_vs_error = _fake_speed_rows
    flex = types.ModuleType("mjbem.bench.flex")
    flex.flex_rows = _fake_flex_rows
    flex.flex_hard_cases = lambda quick=False: _fake_hard_rows(quick, "mujoco flex", ("Euler",))
    flex.stable_timesteps = lambda young_moduli=(1e6,), quick=False: [
        dict(young_modulus=E, poisson_ratio=nu, integrator="Euler", stable_timestep=1e-4 / (1 + nu),
             bound_2_over_omega_max=1.2e-4, n_vertices=200, note="fake")
        for E in young_moduli for nu in (0.3, 0.45)]
    hardcases = types.ModuleType("mjbem.bench.hardcases")
    hardcases.hard_case_matrix = _fake_hard_rows
    hardcases.DEFAULT_INTEGRATOR = "Euler"
    return {"accuracy": accuracy, "flex": flex, "hardcases": hardcases}


@pytest.fixture
def bench_modules(monkeypatch):
    """The real section modules where they import, fakes where they are missing."""
    used = {}
    for name, fake in _fakes().items():
        full = f"mjbem.bench.{name}"
        try:
            importlib.import_module(full)
            used[name] = "real"
        except ModuleNotFoundError as exc:
            if exc.name != full:
                raise  # the module exists but fails to import: that is a real failure
            monkeypatch.setitem(sys.modules, full, fake)
            monkeypatch.setattr(sys.modules["mjbem.bench"], name, fake, raising=False)
            used[name] = "fake"
    return used


def _tables(markdown):
    """Markdown tables as lists of body rows (lists of cells)."""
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


def test_quick_report(tmp_path, bench_modules, capsys):
    from mjbem.bench.__main__ import main

    out = tmp_path / "report"
    rc = main(["report", "--quick", "--out", str(out)])
    printed = capsys.readouterr().out
    text = (out / "report.md").read_text()
    assert rc == 0, f"a section failed (modules: {bench_modules}):\n{printed}\n{text[:4000]}"
    assert str(out / "report.md") in printed

    # Every section, under its numbered heading, none failed.
    for i, title in enumerate(SECTION_TITLES, 1):
        assert f"## {i}. {title}" in text
    assert "This section failed" not in text
    assert "Machine:" in text and "quick mode" in text and "total wall time" in text

    # Every table has numbers, all finite (missing values print as a dash, never nan or inf).
    tables = _tables(text)
    assert len(tables) >= 8
    for t in tables:
        cells = [c for row in t["body"] for c in row]
        assert t["body"], f"empty table {t['header']}"
        assert not any(re.search(r"\b(nan|inf)\b", c, re.IGNORECASE) for c in cells), t
        numbers = [float(m) for c in cells for m in NUMBER.findall(c)]
        assert numbers and np.isfinite(numbers).all(), t

    # The plots exist and are real PNG images of some size.
    import matplotlib.image as mpimg

    pngs = sorted(out.glob("*.png"))
    assert {p.name for p in pngs} >= {"scaling.png"}
    assert any(p.name.startswith("speed_vs_error_") for p in pngs)
    for p in pngs:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        image = mpimg.imread(p)
        assert image.shape[0] > 100 and image.shape[1] > 100
        assert f"]({p.name})" in text

    # The goals section names all three goals, each met or not met.
    goals = text.split("## 6. Goals", 1)[1]
    for i in (1, 2, 3):
        assert re.search(rf"\*\*Goal {i}: .+?\*\* — \*\*(met|not met)\.\*\*", goals), goals[:2000]
    assert "20x faster than MuJoCo flex" in goals
    assert "5%" in goals and "0.5" in goals
    assert "default integrator" in goals


def test_goal_arithmetic():
    # Flex reaches 10 % error in 8 ms; the BEM curve passes 8 % at 8 us and 4 % at 12 us, so it
    # reaches 10 % at its cheapest point (8 us, an upper bound): speed-up 8e-3 / 8e-6 = 1000.
    # At 6 %: between its points, log-log interpolation gives 8 us * 1.5**(log(8/6)/log 2) us.
    bem = [dict(error=0.08, step_s=8e-6), dict(error=0.04, step_s=12e-6)]
    assert R._cost_at_error(bem, 0.10) == pytest.approx(8e-6)
    w = np.log(0.08 / 0.06) / np.log(2.0)
    assert R._cost_at_error(bem, 0.06) == pytest.approx(8e-6 * 1.5**w)
    assert np.isnan(R._cost_at_error(bem, 0.01))  # more accurate than any BEM point

    rows = _fake_speed_rows() + _fake_flex_rows()
    speed = R.speedup_rows(rows)
    assert len(speed) == 4
    # flex (0.2, 2 ms) and (0.1, 8 ms): the BEM's cheapest point (8 us) reaches both.
    assert sorted(s["speedup"] for s in speed) == pytest.approx([250, 250, 1000, 1000])

    hard = _fake_hard_rows() + _fake_hard_rows(solver="mujoco flex", integrators=("Euler",))
    goals = {g["goal"]: g for g in R.goal_rows(rows, hard)}
    assert goals["speed"]["met"] and goals["speed"]["value"] == pytest.approx(250)
    # No BEM row within 25 % of 1200 vertices: not measured, so not met.
    assert not goals["accuracy"]["met"]
    assert goals["stability"]["met"] and goals["stability"]["value"] == 0
    # Flex at E = 1 MPa is stable only at 0.5 ms in the fake matrix.
    assert R.largest_stable_timestep(hard, "flex", 1e6) == pytest.approx(5e-4)
    assert R.loglog_fit([1, 2, 4], [3, 12, 48])[0] == pytest.approx(2.0)

    # Where each alternative stops being usable, from the same rows: the fake sparse FEM's error
    # grows 6x from nu = 0.3 to 0.5 at 750 vertices; the fake flex steps are those of _fakes().
    alt = {a["method"]: a for a in R.alternatives_rows(rows, hard, _fakes()["flex"].stable_timesteps())}
    assert "grows 6.0x" in alt["sparse FEM"]["limit"] and "locking" in alt["sparse FEM"]["limit"]
    assert alt["sparse FEM"]["worst_error"] == pytest.approx(0.24)
    assert "largest stable timestep at E = 1e+06 Pa under Euler" in alt["mujoco flex"]["limit"]
    assert "stable up to 0.5 ms" in alt["mujoco flex"]["limit"]
