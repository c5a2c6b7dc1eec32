"""BEM operator: size, precompute time, runtime product time and error, beside the paper's Table 2.

For each organ-like body (``mjbem.surfaces.shapes.organ_like``, held on its quarter with the smallest x):
operator size, assembly and solve time, the runtime product for 1, 10 and 50 loaded vertices
(and what streaming the bytes it reads costs on this machine), the manufactured-solution error
(Kelvin's point force one body length away) and, where scikit-fem and tetgen are installed, the
error against the fine FEM reference of the clamped body with a patch load.

The FEM column is solved on the benchmark's own BEM mesh of about the row's vertex count:
``ClampPatchProblem.surface(m, graded=True)``, which conforms to the clamp curve (so the BEM
holds exactly the region the FEM holds) and is refined towards it (the clamp edge is a stress
singularity). On the row's uniform mesh held at whole vertices, the held region ends up to an
edge short of the clamp plane and the error stays at 6-7 % (see
``mjbem.reference.fem.BEM_CLAMP_EDGE_RATIO``).
"""

from __future__ import annotations

import os
import time

import numpy as np

from mjbem.bem import operator as bem

from mjbem.surfaces import shapes
from mjbem.bench import median_time
from mjbem.reference.manufactured import kelvin_problem

#: Geodesic frequencies: 252, 812, 1212 and 2562 vertices.
FREQUENCIES = (5, 9, 11, 16)
QUICK_FREQUENCIES = (5,)
LOADED = (1, 10, 50)
#: Poisson ratios of the FEM column (the pure-displacement FEM reference is limited to
#: nu < 0.4999; at 0.49 its level-4 -> 5 change is 2.7e-3, against 1.9e-3 at 0.3).
FEM_POISSON_RATIOS = (0.3, 0.45, 0.49)
YOUNG_MODULUS = 1.0e5
POISSON_RATIO = 0.45
KELVIN_SOURCE = np.array([0.02, 0.03, 0.125])
KELVIN_FORCE = np.array([0.3, -0.5, 1.0])
#: Zhu & Gu (2012), Table 2, on a 2.26 GHz Pentium M: vertices, matrix MB, H&G s, inverse s, BEM ms.
PAPER_TABLE = ((200, 2.77, 0.61, 0.44, 0.63), (750, 21.10, 4.56, 10.09, 1.75), (1200, 44.93, 9.83, 31.67, 2.53))


def add_arguments(parser) -> None:
    parser.add_argument("--quick", action="store_true", help="smallest body only, no FEM")
    parser.add_argument("--frequencies", type=int, nargs="*", help="geodesic frequencies to run")
    parser.add_argument("--nu", type=float, nargs="*", default=[0.3, 0.5],
                        help="Poisson ratios for the manufactured-solution error")
    parser.add_argument("--no-fem", action="store_true", help="skip the FEM reference column")


def body(frequency):
    vertices, faces = shapes.organ_like(frequency)
    return vertices, faces, shapes.held_end(vertices)


def product_times(compliance, rng):
    """Median seconds of the runtime product for each count of loaded vertices, and of
    streaming the same number of operator bytes (a contiguous sum over as many rows)."""
    out = []
    unit = compliance.unit_operator
    for k in LOADED:
        idx = rng.choice(compliance.free, k, replace=False)
        forces = rng.normal(size=(k, 3))
        compliance.free_displacement(idx, forces)  # warm up
        product = median_time(lambda: compliance.free_displacement(idx, forces), 200)
        block = unit[: 3 * k]
        stream = median_time(lambda: np.add.reduce(block, axis=0), 200)
        out.append((k, product, stream))
    return out


def kelvin_error(vertices, faces, fixed, nu):
    u_exact, t_free = kelvin_problem(vertices, faces, fixed, KELVIN_SOURCE, KELVIN_FORCE, YOUNG_MODULUS, nu)
    u, _ = bem.solve_mixed(vertices, faces, fixed, u_exact, t_free, YOUNG_MODULUS, nu)
    return np.linalg.norm(u[~fixed] - u_exact[~fixed]) / np.linalg.norm(u_exact[~fixed])


def fem_error(n_vertices, nu):
    """``(vertices, error)``: the BEM-vs-FEM error of the clamped patch-load benchmark on the
    graded clamp-conforming mesh with the vertex count nearest ``n_vertices``; NaN without the
    FEM's optional dependencies."""
    try:
        from mjbem.reference.fem import ClampPatchProblem, bem_vs_fem_error

        import skfem  # noqa: F401
        import tetgen  # noqa: F401
    except ImportError:
        return n_vertices, float("nan")
    problem = ClampPatchProblem(shape="organ")
    frequency = problem.graded_frequency(n_vertices)
    n = len(problem.surface(frequency, graded=True)[0])
    return n, bem_vs_fem_error(problem, frequency, YOUNG_MODULUS, nu, graded=True)


def main(args) -> int:
    os.environ.setdefault("MJBEM_QUIET", "1")
    frequencies = args.frequencies or (QUICK_FREQUENCIES if args.quick else FREQUENCIES)
    rng = np.random.default_rng(0)
    print(f"BEM operator, organ-like body held on a quarter of its length; E = {YOUNG_MODULUS:g} Pa, "
          f"nu = {POISSON_RATIO} for timings")
    start = time.perf_counter()
    bem.assemble(*shapes.geodesic_sphere(1), POISSON_RATIO)  # load the compiled kernels once
    print(f"compiled kernels loaded in {time.perf_counter() - start:.2f} s (not counted below)")
    rows = []
    for m in frequencies:
        vertices, faces, fixed = body(m)
        compliance = bem.Compliance.build(vertices, faces, fixed, YOUNG_MODULUS, POISSON_RATIO, cache=False)
        timing = compliance.timings
        products = product_times(compliance, rng)
        errors = {nu: kelvin_error(vertices, faces, fixed, nu) for nu in args.nu}
        fem = {} if (args.quick or args.no_fem) else {nu: fem_error(len(vertices), nu)
                                                       for nu in FEM_POISSON_RATIOS}
        rows.append((len(vertices), compliance.nbytes / 1e6, timing, products, errors, fem))
        print_row(rows[-1])
    print()
    print("Zhu & Gu (2012) Table 2 (2.26 GHz Pentium M):")
    print(f"{'vertices':>9} {'MB':>7} {'H&G s':>7} {'inverse s':>10} {'BEM ms':>7}")
    for n, mb, hg, inv, ms in PAPER_TABLE:
        print(f"{n:>9} {mb:>7.2f} {hg:>7.2f} {inv:>10.2f} {ms:>7.2f}")
    return 0


def print_row(row) -> None:
    n, mb, timing, products, errors, fem = row
    product = "  ".join(f"{k:>2} loaded: {p * 1e6:6.1f} us (stream {s * 1e6:5.1f} us, {p / s:3.1f}x)"
                        for k, p, s in products)
    print(f"\n{n} vertices: operator {mb:.2f} MB float32; assembly {timing['assembly_s']:.2f} s, "
          f"solve {timing['solve_s']:.2f} s, precompute {timing['assembly_s'] + timing['solve_s']:.2f} s")
    print(f"  runtime product  {product}")
    print("  manufactured error  " + "  ".join(f"nu={nu:g}: {e:.2e}" for nu, e in errors.items()))
    if fem:
        n_fem = next(iter(fem.values()))[0]
        print(f"  FEM reference error (patch load, graded clamp-conforming mesh, {n_fem} vertices)"
              + "  " + "  ".join(f"nu={nu:g}: {e:.2%}" for nu, (_, e) in fem.items()))
