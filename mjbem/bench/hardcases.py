"""The plugin's hard-case matrix (press, strike, grasp over dt, E, nu, integrator), timed and printed.

``python -m mjbem.bench hardcases [--quick]``. The cases, their judgement against the BEM
operator and the matrix of timestep x Young's modulus x Poisson ratio x integrator are
validation and live in :mod:`mjbem.reference.hardcases` (the tests run its quick matrix); this
module is the command that runs them, prints one line per row and the summary, and the
report's section 4 reads the same rows through :func:`hard_case_matrix`.
"""

from __future__ import annotations

import time

from mjbem.reference.hardcases import (  # noqa: F401  (DEFAULT_INTEGRATOR: the report's)
    DEFAULT_INTEGRATOR,
    format_row,
    hard_case_matrix,
    summarize,
)


def add_arguments(parser) -> None:
    parser.add_argument("--quick", action="store_true", help="only the extreme cells (about 30 s with warm caches)")
    parser.add_argument("--cases", nargs="*", default=["press", "strike", "grasp"])


def main(args) -> int:
    start = time.perf_counter()
    rows = hard_case_matrix(quick=args.quick, cases_run=tuple(args.cases),
                            progress=lambda r: print(format_row(r), flush=True))
    s = summarize(rows)
    print(f"\n{len(rows)} rows in {time.perf_counter() - start:.1f} s")
    for case, per in s["by_instrument"].items():
        print(f"  {case:16s} " + "  ".join(f"{k}: {a}/{b}" for k, (a, b) in per.items()))
    print(f"  worst force error {s['worst_force_error']:.2e}, worst penetration "
          f"{s['worst_penetration_m'] * 1e3:.3f} mm, NaNs {s['total_nans']}, default integrator "
          f"stable everywhere: {s['default_integrator_stable']}")
    return 0
