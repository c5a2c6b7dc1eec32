"""Costs of the small operations the tests used to time: mesh checks, the pressure mask, the small model build.

``python -m mjbem.bench costs`` (``--quick`` for fewer repetitions) prints, per operation, the
median wall-clock time per call on this machine, beside the bound the tests once asserted:

- ``check_surface`` on a 5120-face organ-like surface (the public boundary's mesh check; "a
  few ms" on an idle core, once asserted under 100 ms);
- ``PressureMask.spread`` of 5 point forces on an 812-vertex organ-like surface (the per-step
  load path; ~15 us on an idle core, once asserted under 1 ms);
- ``python -m mjbem.organ.anatomy --small`` into a temporary folder (the synthetic models at
  small size; once asserted under 30 s).

These were assertions in ``tests/test_meshcheck.py``, ``tests/test_mask.py`` and
``tests/test_models.py``; a timing on a shared machine is a measurement, not a pass/fail check,
so it lives here. Medians are robust to other processes on a shared machine.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import statistics
import tempfile
import time

import numpy as np

#: The bounds the tests asserted before these timings moved here (seconds per call).
BOUNDS_S = {"check_surface": 0.1, "spread": 1e-3, "small_build": 30.0}


def _median_time(fn, repeats, inner=1):
    """Median over ``repeats`` of the mean time of ``inner`` calls of ``fn`` (after one warm-up)."""
    fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(inner):
            fn()
        times.append((time.perf_counter() - start) / inner)
    return statistics.median(times)


def time_check_surface(repeats=11):
    from mjbem.surfaces.meshcheck import check_surface
    from mjbem.surfaces.shapes import organ_like

    v, f = organ_like(16)  # 5120 faces
    return _median_time(lambda: check_surface(v, f), repeats)


def time_spread(repeats=11, inner=200):
    from mjbem.bem.mask import PressureMask
    from mjbem.surfaces.shapes import organ_like

    v, f = organ_like(9)  # 812 vertices
    mask = PressureMask(v, f, scale=0.02)
    rng = np.random.default_rng(0)
    idx, force = rng.integers(0, len(v), size=5), rng.normal(size=(5, 3))
    return _median_time(lambda: mask.spread(idx, force), repeats, inner)


def time_small_build(repeats=1):
    from mjbem.organ import anatomy

    def build():
        with tempfile.TemporaryDirectory() as out, contextlib.redirect_stdout(io.StringIO()):
            if anatomy.main(["--small", "--out", out]) != 0:
                raise RuntimeError("the small model build failed")

    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        build()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def measure(quick=False):
    """Rows ``dict(operation, seconds, bound_s)``, one per operation."""
    r = 3 if quick else 11
    rows = [("check_surface", time_check_surface(r)), ("spread", time_spread(r, 50 if quick else 200)),
            ("small_build", time_small_build(1))]
    return [dict(operation=name, seconds=s, bound_s=BOUNDS_S[name]) for name, s in rows]


def add_arguments(parser):
    parser.add_argument("--quick", action="store_true", help="fewer repetitions")


def main(args=None) -> int:
    """Print the table; ``args`` is a parsed namespace (from ``python -m mjbem.bench``) or argv."""
    if args is None or isinstance(args, (list, tuple)):
        parser = argparse.ArgumentParser(prog="python -m mjbem.bench costs",
                                         description=__doc__.splitlines()[0])
        add_arguments(parser)
        args = parser.parse_args(args)
    rows = measure(quick=args.quick)
    print(f"{'operation':<16} {'median per call':>16} {'former test bound':>18}")
    for row in rows:
        print(f"{row['operation']:<16} {row['seconds'] * 1e3:>13.3f} ms {row['bound_s'] * 1e3:>15.1f} ms")
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main(sys.argv[1:]))
