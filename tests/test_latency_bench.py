"""The latency benchmark, end to end: ``python -m mjbem.bench latency`` on a few hundred steps of
each scenario in the liver scene, in a subprocess (the tests do not import ``mjbem.bench``).

Checked: it runs, prints one table row per scenario with the steps asked for, the scripted
motions do touch the organ (contact fraction above zero; the grasp loop needs more steps than
this to complete a cycle, so it is only required to touch), and the worst-step report names a
phase and a part of ``plugin.timings``. Timings themselves are not asserted (a shared machine).
About 10 s on two shared cores.
"""

from __future__ import annotations

import re
import subprocess
import sys

import pytest

STEPS = 300
TIMEOUT_S = 600


@pytest.fixture(scope="module")
def output():
    proc = subprocess.run([sys.executable, "-m", "mjbem.bench", "latency", "--steps", str(STEPS),
                           "--frames", "0", "--scenes", "liver", "--worst", "2"],
                          capture_output=True, text=True, timeout=TIMEOUT_S)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout


def _row(text, scenario):
    for line in text.splitlines():
        cells = line.split()
        if len(cells) > 2 and cells[0] == "liver" and cells[1] == scenario:
            return line
    raise AssertionError(f"no table row for liver / {scenario}:\n{text}")


@pytest.mark.slow      # several seconds: the full run only
@pytest.mark.parametrize("scenario", ["press", "grasp", "strike"])
def test_row_per_scenario(output, scenario):
    line = _row(output, scenario)
    cells = line.split()
    assert int(cells[2]) == STEPS
    median, p99, p999, mx = (float(c) for c in cells[3:7])
    assert 0 < median <= p99 <= p999 <= mx
    contact = re.search(r"(\d+)%", line.split("|")[3])
    assert contact and int(contact.group(1)) > 0, line


@pytest.mark.slow      # the same benchmark run as above (6 s): the full run only
def test_worst_steps_are_explained(output):
    assert "where the worst steps happened" in output
    worst = [ln for ln in output.splitlines() if re.match(r"\s+\d+ us \(cpu\s+\d+\)\s+step", ln)]
    assert worst, output
    assert all("top: " in ln for ln in worst)
    assert any(ph in output for ph in ("press", "hold", "rise", "approach"))
