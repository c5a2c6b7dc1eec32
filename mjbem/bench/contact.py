"""The physical contact against analytic solutions: spheres and punches on a bonded block, spheres
on the liver's dome, and the force's convergence with the mesh (issue 11).

``python -m mjbem.bench contact [--quick]`` prints three tables:

- the block (12 x 12 x 6 cm, bonded on its bottom face, E = 100 kPa, 1200 coarse vertices):
  the force of spheres R = 2.5-20 mm pressed to ``d = min(0.3 R, 3 mm)`` over the corrected
  Hertz law, of flat punches (a = 2, 5 mm, 0.5 mm deep) over the corrected Boussinesq law, and
  the 20 mm / 2.5 mm force ratio at 0.75 mm over the analytic ratio, per Poisson ratio
  (:mod:`mjbem.reference.contact`);
- the liver (its model, E = 100 kPa, nu = 0.48), pressed at the right lobe's dome: the force of
  spheres R = 2.5-20 mm at 0.5-3 mm and its ratio to Hertz's half-space law (an upper bound
  for a held body: the body's own compliance is in series);
- the same press at 600 / 1200 / 2400 coarse vertices (R = 2.5 and 10 mm, 0.5 and 2 mm);
- the block's 10 mm sphere pressed between contact points (0, 1.3 and 2.6 mm from the nearest)
  at 600 and 2400 vertices, over the corrected Hertz law;
- the liver against its contact FEM (:mod:`mjbem.reference.contact_fem`, the stored reference
  of ``python -m mjbem.reference.contact_fem --write``): spheres of 2.5 and 10 mm at the dome
  and near the thin inferior border, pushed along the fine surface's inward normal, the
  mjbem force over the FEM's at each depth.
"""

from __future__ import annotations

import time

import numpy as np

RADII = (0.0025, 0.005, 0.01, 0.02)
PUNCHES = (0.002, 0.005)
POISSON = (0.3, 0.45, 0.49, 0.4999)
DEPTHS = (0.0005, 0.001, 0.002, 0.003)
RESOLUTIONS = (600, 1200, 2400)


def add_arguments(parser) -> None:
    parser.add_argument("--quick", action="store_true",
                        help="nu = 0.49 only, two radii, no 2400-vertex liver (smoke test)")


def block_rows(poisson, radii, n=1200):
    """Per Poisson ratio: the sphere ratios (per radius), the punch ratios and the 20 / 2.5 mm
    ratio, each the mjbem force over the analytic one."""
    from mjbem.reference import contact as ref

    E, h = 100e3, ref.BLOCK_SIZE[2]
    rows = []
    for nu in poisson:
        organ = ref.block_organ(n, nu, E)
        spheres = []
        for R in radii:
            d = min(0.3 * R, 0.003)
            (F,), _ = ref.press_sphere(organ, R, [d])
            spheres.append(F / float(ref.corrected_hertz(E, nu, R, d, h)))
        punches = []
        for a in PUNCHES:
            (F,), _ = ref.press_tool(organ, ref.punch_geoms(a), [0.0005], 0.0)
            punches.append(F / float(ref.corrected_punch(E, nu, a, 0.0005, h)))
        (small,), _ = ref.press_sphere(organ, 0.0025, [0.00075])
        (large,), _ = ref.press_sphere(organ, 0.02, [0.00075])
        analytic = (ref.corrected_hertz(E, nu, 0.02, 0.00075, h)
                    / ref.corrected_hertz(E, nu, 0.0025, 0.00075, h))
        rows.append((nu, spheres, punches, large / small / float(analytic)))
    return rows


def liver_rows(radii, depths, coarse_vertices=None):
    """Per radius: the dome press's forces (N) at ``depths`` and Hertz's."""
    import json

    from mjbem.models import MODELS_DIR
    from mjbem.reference import contact as ref

    material = json.loads((MODELS_DIR / "liver" / "organ.json").read_text())["material"]
    E, nu = material["young_modulus"], material["poisson_ratio"]
    keys = f"; coarse_vertices={coarse_vertices}" if coarse_vertices else ""
    rows = []
    for R in radii:
        F, _ = ref.press_sphere(MODELS_DIR / "liver", R, depths, site=ref.dome, steps=80, hold=20,
                                organ_keys=keys)
        hertz = 4.0 / 3.0 * E / (1.0 - nu**2) * np.sqrt(R) * np.asarray(depths) ** 1.5
        rows.append((R, F, hertz))
    return rows


#: Sites on the block's top (m, from its centre): near the centre point, 1.3 and 2.6 mm off points.
BETWEEN = ((0.0, 0.0), (0.0011, 0.0007), (0.0023, -0.0012))


def between_rows(resolutions=(600, 2400), R=0.01, depths=(0.0005, 0.001, 0.003), nu=0.48):
    """Per resolution and site: the 10 mm sphere's force over the corrected Hertz law."""
    from mjbem.reference import contact as ref

    h = ref.BLOCK_SIZE[2]
    rows = []
    for n in resolutions:
        organ = ref.block_organ(n, nu, 1.0)
        for off in BETWEEN:
            F, _ = ref.press_sphere(organ, R, depths,
                                    site=lambda rest: np.array([off[0], off[1], rest[:, 2].max()]))
            rows.append((n, off, F / ref.corrected_hertz(1.0, nu, R, np.asarray(depths), h)))
    return rows


def fem_rows(coarse_vertices=None):
    """Per site and radius: the depths (m), the mjbem forces and the contact FEM's (N); on the
    liver's shipped mesh, or rebuilt at ``coarse_vertices`` (conforming to its held region)."""
    from mjbem.models import MODELS_DIR
    from mjbem.reference import contact as ref
    from mjbem.reference import contact_fem as cf

    stored = cf.stored_reference()
    rows = []
    for site, (point, direction) in cf.liver_sites().items():
        for R in cf.LIVER_RADII:
            case = max((c for c in stored["cases"] if c["site"] == site and c["radius"] == R),
                       key=lambda c: c["level"])        # the finest level computed
            if not (np.allclose(case["press_site"], point)
                    and np.allclose(case["direction"], direction)):
                raise ValueError(f"the stored contact FEM pressed {site} elsewhere than "
                                 "contact_fem.liver_sites() does: rerun "
                                 "python -m mjbem.reference.contact_fem --write")
            keys = "" if coarse_vertices is None else f"; coarse_vertices={int(coarse_vertices)}"
            forces, _ = ref.press_sphere(MODELS_DIR / "liver", R, case["depths"], site=point,
                                         direction=direction, steps=80, hold=20, organ_keys=keys)
            rows.append((site, R, case["level"], case["depths"], forces, np.asarray(case["forces"])))
    return rows


def main(args) -> int:
    quick = args.quick
    start = time.perf_counter()
    radii = RADII[::3] if quick else RADII
    poisson = (0.49,) if quick else POISSON
    print("block 12 x 12 x 6 cm bonded on its bottom, E 100 kPa, 1200 coarse vertices: "
          "mjbem / analytic (corrected for the layer)")
    print("  nu      spheres at d = min(0.3 R, 3 mm), per R            flat punches 0.5 mm, per a   "
          "F(20 mm) / F(2.5 mm), d 0.75 mm")
    for nu, spheres, punches, ratio in block_rows(poisson, radii):
        cells = "  ".join(f"{R * 1e3:g} mm {x:.3f}" for R, x in zip(radii, spheres))
        flat = "  ".join(f"{a * 1e3:g} mm {x:.3f}" for a, x in zip(PUNCHES, punches))
        print(f"  {nu:<7g} {cells:<48s} {flat:<28s} {ratio:.3f}")
    print("\nthe block's 10 mm sphere between contact points (nu 0.48): mjbem / analytic at d 0.5 / 1 / 3 mm")
    for n, off, ratio in between_rows():
        print(f"  {n:5d} vertices, site ({off[0] * 1e3:.1f}, {off[1] * 1e3:.1f}) mm: "
              + " / ".join(f"{x:.3f}" for x in ratio))
    depths = DEPTHS[::3] if quick else DEPTHS
    print("\nliver (its model, E 100 kPa, nu 0.48), the right lobe's dome: force (N) and its ratio "
          "to Hertz's half-space law")
    for R, F, hertz in liver_rows(radii, depths):
        cells = "  ".join(f"d {d * 1e3:g} mm {f:6.3f} N ({f / hz:4.2f})"
                          for d, f, hz in zip(depths, F, hertz))
        print(f"  R {R * 1e3:4g} mm: {cells}")
    resolutions = RESOLUTIONS[:2] if quick else RESOLUTIONS
    print("\nthe dome press over the coarse mesh's resolution: force (N)")
    for n in resolutions:
        rows = liver_rows((0.0025, 0.01), (0.0005, 0.002), coarse_vertices=n)
        cells = "  ".join(f"R {R * 1e3:g} mm: {F[0]:.3f} / {F[1]:.3f} N" for R, F, _ in rows)
        print(f"  {n:5d} coarse vertices (d 0.5 / 2 mm)  {cells}")
    print("\nthe liver against its contact FEM (frictionless sphere, pushed along the inward "
          "normal; its finest level computed): mjbem N / FEM N (ratio)")
    for site, R, level, depths, F, fem in fem_rows():
        cells = "  ".join(f"d {d * 1e3:g} mm {f:.3f} / {g:.3f} ({f / g:.2f})"
                          for d, f, g in zip(depths, F, fem))
        print(f"  {site:6s} R {R * 1e3:4g} mm (level {level}): {cells}")
    if not quick:
        print("\nthe same presses over resolutions (600 and 2400: rebuilt, conforming to the held "
              "region; 1200: the shipped mesh): mjbem / FEM per depth")
        for n in RESOLUTIONS:
            for site, R, level, depths, F, fem in fem_rows(coarse_vertices=n):
                cells = " / ".join(f"{f / g:.3f}" for f, g in zip(F, fem))
                print(f"  {n:5d} vertices  {site:6s} R {R * 1e3:4g} mm: {cells}")
    print(f"\n({time.perf_counter() - start:.0f} s)")
    return 0
