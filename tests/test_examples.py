"""Every example runs briefly (``--quick``) and writes what it promises."""

import runpy
import sys

import pytest

EXAMPLES = "examples"


def run_example(name, *args, monkeypatch):
    monkeypatch.setattr(sys, "argv", [name, *args])
    return runpy.run_path(f"{EXAMPLES}/{name}", run_name="not_main")


def test_paper_figures(tmp_path, monkeypatch):
    pytest.importorskip("matplotlib")
    module = run_example("paper_figures.py", monkeypatch=monkeypatch)
    written = module["main"](["--quick", "--out", str(tmp_path)])
    assert written, "no figure written"
    for path in written:
        assert path.exists() and path.stat().st_size > 10_000, path
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_static_demo(capsys):
    from mjbem.__main__ import run

    summary = run(frequency=5)
    out = capsys.readouterr().out
    assert "static demo" in out and "runtime step" in out
    assert summary["max_displacement_m"] > 0
    # A 1 N press on a 100 kPa, 10 cm body: local stiffness of order 2 a E / (1 - nu^2) with a
    # mask radius a of a few mm, i.e. hundreds to a few thousand N/m.
    assert 100 < summary["stiffness_N_per_m"] < 1e4, summary
