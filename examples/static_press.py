"""Static BEM demo: an organ-like body held on one side, pressed on its top by a point force.

The body (:func:`mjbem.surfaces.shapes.organ_like`, 10 cm long, ~1200 vertices) is held on the
quarter of its length with the smallest x and pressed by a 1 N force spread by the paper's
pressure mask. Prints the displacement field's summary and the timings of the precompute (or
cache load) and of the runtime product. No MuJoCo::

    python examples/static_press.py [--frequency 11]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from mjbem.bem import Compliance
from mjbem.bem.mask import PressureMask
from mjbem.surfaces import shapes

YOUNG_MODULUS = 1.0e5  # Pa, porcine liver (Zhu & Gu 2012)
POISSON_RATIO = 0.48
FORCE = np.array([0.0, 0.0, -1.0])  # N, pressing down on the top
MASK_SCALE = 0.02  # neighbours / vertices, the paper's range 0.01-0.05


def run(frequency: int = 11, out=None) -> dict:
    """Build (or load) the operator, press the body once, print and return the summary."""
    out = sys.stdout if out is None else out
    vertices, faces = shapes.organ_like(frequency)
    x = vertices[:, 0]
    fixed = shapes.held_end(vertices)
    start = time.perf_counter()
    compliance = Compliance.build(vertices, faces, fixed, YOUNG_MODULUS, POISSON_RATIO)
    build_s = time.perf_counter() - start
    mask = PressureMask(vertices, faces, scale=MASK_SCALE, exclude=fixed)
    # The free vertex highest on the body's far half: where a probe would press.
    far = ~fixed & (x > np.median(x))
    tip = np.flatnonzero(far)[np.argmax(vertices[far, 2])]
    indices, forces = mask.spread(np.array([tip]), FORCE[None])
    u = compliance.displacement(forces, indices=indices)
    start = time.perf_counter()
    repeats = 1000
    for _ in range(repeats):
        spread = mask.spread(np.array([tip]), FORCE[None])
        compliance.free_displacement(*spread)
    step_us = (time.perf_counter() - start) / repeats * 1e6
    magnitude = np.linalg.norm(u, axis=1)
    summary = {
        "vertices": len(vertices),
        "fixed": int(fixed.sum()),
        "loaded": len(indices),
        "max_displacement_m": float(magnitude.max()),
        "tip_displacement_m": u[tip].copy(),
        "stiffness_N_per_m": float(np.linalg.norm(FORCE) / -u[tip, 2]),
        "build_s": build_s,
        "step_us": step_us,
    }
    timings = compliance.timings
    how = (f"assembled in {timings['assembly_s']:.2f} s, solved in {timings['solve_s']:.2f} s"
           if timings else "loaded from the cache")
    print(f"mjbem static demo: organ-like body, {len(vertices)} vertices, {fixed.sum()} held; "
          f"E = {YOUNG_MODULUS / 1e3:g} kPa, nu = {POISSON_RATIO}", file=out)
    print(f"compliance operator: {compliance.nbytes / 1e6:.1f} MB float32, {how} "
          f"({build_s:.2f} s in all)", file=out)
    print(f"load: {np.linalg.norm(FORCE):g} N at vertex {tip} {np.round(vertices[tip] * 1e3, 1)} mm, "
          f"spread over {len(indices)} vertices (mask scale {MASK_SCALE})", file=out)
    print(f"displacement under the load: {np.round(u[tip] * 1e3, 3)} mm "
          f"(local stiffness {summary['stiffness_N_per_m']:.0f} N/m)", file=out)
    print(f"largest displacement: {magnitude.max() * 1e3:.3f} mm at vertex {int(magnitude.argmax())}; "
          f"mean over free vertices {magnitude[~fixed].mean() * 1e3:.3f} mm; held vertices "
          f"{magnitude[fixed].max():.1e} m", file=out)
    print(f"runtime step (mask + BEM product over {len(indices)} loaded vertices): {step_us:.1f} us", file=out)
    return summary


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frequency", type=int, default=11,
                        help="resolution: the body's geodesic frequency f (10 f^2 + 2 vertices)")
    run(parser.parse_args(argv).frequency)
    return 0


if __name__ == "__main__":
    sys.exit(main())
