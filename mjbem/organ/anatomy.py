"""Synthetic organ models: segmentation volumes of a liver and a kidney, their surfaces, and the
``models/<organ>/`` folders built from them.

Each organ is an implicit function (smooth unions and differences of ellipsoids and half-spaces,
distances in metres) sampled on a voxel grid like a segmented CT: the volume then goes through
:func:`mjbem.surfaces.build.from_volume` exactly as a real segmentation would. No data is downloaded.

Frame (all organs, metres): ``x`` towards the patient's left, ``y`` superior (cranial), ``z``
anterior, so that a supine patient's anterior side faces ``+z`` (up in a MuJoCo scene with the
patient on a table). The origin is the centre of the implicit shape's grid.

Command line (writes ``models/liver`` and ``models/kidney``)::

    python -m mjbem.models [--small] [--out DIR] [--organ liver --organ kidney]

``--small`` uses coarse voxels and few vertices (seconds; used by the tests).

A folder holds ``organ.json`` (material defaults, fixed region as coarse vertex indices and as
a geometric rule, sizes, quality), ``surfaces.npz`` (fine and coarse meshes), ``volume.npz``
(the segmentation, bit-packed, to rebuild other resolutions), ``coarse.obj`` (for viewing) and
``README.md`` (what the model approximates). :func:`mjbem.models.load` reads a folder back.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from mjbem.organ.folder import quality_dict as _quality_dict
from mjbem.organ.folder import sizes_table, write_model_folder
from mjbem.organ.loader import FORMAT_VERSION, MODELS_DIR
from mjbem.organ.material import PRESETS
from mjbem.surfaces import build as _surfaces
from mjbem.surfaces.held import fixed_vertices

__all__ = ["ORGANS", "OrganSpec", "synthetic_volume", "liver_field", "kidney_field", "build", "main"]

_CM = 0.01

# --------------------------------------------------------------------------------------------
# implicit modelling (signed-distance-like fields, negative inside, metres)
# --------------------------------------------------------------------------------------------


def _ellipsoid(p, centre_cm, axes_cm):
    """Approximate signed distance (m) to an ellipsoid (Quilez' first-order bound)."""
    a = np.asarray(axes_cm, dtype=float) * _CM
    q = (p - np.asarray(centre_cm, dtype=float) * _CM) / a
    k0 = np.linalg.norm(q, axis=-1)
    k1 = np.linalg.norm(q / a, axis=-1)
    return k0 * (k0 - 1.0) / np.maximum(k1, 1e-12)


def _plane(p, normal, offset_cm):
    """Signed distance (m) to the plane ``n . x = offset``, positive on the normal's side."""
    n = np.asarray(normal, dtype=float)
    return p @ (n / np.linalg.norm(n)) - offset_cm * _CM


def _smooth_union(a, b, k_cm):
    """Polynomial smooth minimum with blending width ``k`` (cm)."""
    k = k_cm * _CM
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b * (1.0 - h) + a * h - k * h * (1.0 - h)


def _smooth_intersection(a, b, k_cm):
    return -_smooth_union(-a, -b, k_cm)


def liver_field(p):
    """Signed-distance-like field of the synthetic liver (m, negative inside).

    A large right lobe (ellipsoid, centre at the patient's right) blended with a flatter,
    higher left lobe reaching to the left and a central bridge (caudate/quadrate region); the
    visceral (inferior-posterior, left-facing) side is cut by a smooth plane, which makes the
    sagittal section wedge-shaped with a rounded inferior border anteriorly, and a shallow renal
    impression is pressed into the right lobe's underside.

    Parameters
    ----------
    p : (..., 3) float
        Points in the organ frame (m).

    Returns
    -------
    (...,) float
    """
    right = _ellipsoid(p, (-5.0, -1.0, -0.5), (6.8, 7.2, 7.4))
    left = _ellipsoid(p, (4.0, 2.0, 1.0), (6.0, 2.8, 4.2))
    bridge = _ellipsoid(p, (-0.5, 1.0, 0.0), (4.0, 4.5, 5.5))
    body = _smooth_union(_smooth_union(right, bridge, 2.0), left, 2.0)
    body = _smooth_intersection(body, _plane(p, (0.3, -1.0, -0.6), 2.6), 1.5)
    return _smooth_intersection(body, -_ellipsoid(p, (-7.0, -9.0, -4.0), (4.0, 4.0, 3.5)), 1.0)


def kidney_field(p):
    """Signed-distance-like field of the synthetic (left) kidney (m, negative inside).

    An ellipsoid of 11.2 x 6 x 3.2 cm (long axis superior-inferior, width medio-lateral,
    thickness antero-posterior) bent into a bean whose medial border (towards the midline,
    ``-x``) is concave, with the renal hilum as a smooth indentation in the middle of the medial
    border, opening slightly anteriorly.

    Parameters
    ----------
    p : (..., 3) float
        Points in the organ frame (m).

    Returns
    -------
    (...,) float
    """
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    bend = -0.9 * _CM * (y / (5.6 * _CM)) ** 2  # the poles curve 0.9 cm medially
    body = _ellipsoid(np.stack([x - bend, y, z], axis=-1), (0.0, 0.0, 0.0), (3.0, 5.6, 1.6))
    hilum = _ellipsoid(p, (-3.0, 0.0, 0.3), (1.4, 1.9, 0.9))
    return _smooth_intersection(body, -hilum, 0.5)


# --------------------------------------------------------------------------------------------
# organ specifications
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class OrganSpec:
    """How one synthetic organ is built.

    Attributes
    ----------
    name : str
    field : callable
        ``field(points (..., 3) m) -> (...,)``, negative inside.
    lower, upper : (3,) float
        Grid bounds (m) in the organ frame; the shape must lie strictly inside.
    spacing, small_spacing : (3,) float
        Voxel size (m) of the full and the ``--small`` model.
    coarse_vertices, small_coarse_vertices : int
    material : dict
        ``young_modulus`` (Pa), ``poisson_ratio``, ``density`` (kg/m^3), and the
        :class:`mjbem.organ.material.Material` preset name.
    fixed_rule : list of dict
        Geometric rule of the held region (see :func:`mjbem.surfaces.held.held_points`).
    fixed_description : str
    summary : str
        What the model approximates (for README.md).
    conforming : bool
        Whether the stored coarse mesh conforms to the held region's boundary
        (:func:`mjbem.surfaces.conform.conforming_mesh`; the BEM then carries the clamp edge's
        singular reaction). Other resolutions (``models.load(..., coarse_vertices=n)``) conform
        either way.
    """

    name: str
    field: Callable
    lower: tuple
    upper: tuple
    spacing: tuple
    small_spacing: tuple
    coarse_vertices: int
    small_coarse_vertices: int
    material: dict
    fixed_rule: list
    fixed_description: str
    summary: str
    conforming: bool = True


def _material(preset: str) -> dict:
    """An organ's material entry in ``organ.json``: the preset's elastic constants and density
    (:data:`mjbem.organ.material.PRESETS`) and its name."""
    values = PRESETS[preset]
    return {key: values[key] for key in ("young_modulus", "poisson_ratio", "density")} | {"preset": preset}


_LIVER = OrganSpec(
    name="liver",
    field=liver_field,
    lower=(-0.14, -0.11, -0.10),
    upper=(0.12, 0.10, 0.10),
    spacing=(2.0e-3, 2.5e-3, 2.0e-3),
    small_spacing=(5.0e-3, 5.0e-3, 5.0e-3),
    coarse_vertices=1200,
    small_coarse_vertices=300,
    material=_material("porcine_liver"),
    # Each region cut by a plane (until 2026-12-25 by a normal cone, n . N > 0.3, whose boundary
    # followed the fine surface's noisy normals: ragged at its scale, and the conforming BEM
    # 2.7 / 3.4 % off the FEM at 2467 vertices, nu 0.3 / 0.45, against 1.1 / 0.7 % now); the
    # planes were placed for about the same held area (measured on the fine surface: 1 % less).
    fixed_rule=[
        {"kind": "intersection", "regions": [
            {"kind": "ball", "centre": [-0.05, 0.035, -0.055], "radius": 0.05},
            {"kind": "halfspace", "point": [0.0, 0.0302, -0.0403], "direction": [0.0, 0.6, -0.8]}],
         "name": "coronary ligaments / bare area (posterior-superior right lobe, against the diaphragm)"},
        {"kind": "intersection", "regions": [
            {"kind": "slab", "point": [0.01, 0.0, 0.0], "direction": [1.0, 0.0, 0.0],
             "half_width": 0.012},
            {"kind": "halfspace", "point": [0.0, 0.0166, 0.0166], "direction": [0.0, 0.7071, 0.7071]}],
         "name": "falciform ligament (superior-anterior surface between the lobes)"},
    ],
    fixed_description=(
        "held at its ligaments: the coronary ligaments and bare area on the posterior-superior "
        "surface of the right lobe (against the diaphragm), and a strip along the falciform "
        "ligament on the superior-anterior surface between the right and left lobes"
    ),
    summary=(
        "An adult human-sized liver (the paper's porcine values are used for the material): "
        "a large right lobe and a smaller, thinner left lobe extending to the patient's left, "
        "about 21-22 cm wide, 15 cm antero-posterior and 13 cm supero-inferior, about 1.5 L "
        "(1.6 kg at 1050 kg/m^3). The convex diaphragmatic dome is an ellipsoid blend; the "
        "visceral surface (facing inferiorly, posteriorly and to the left) is a smooth plane "
        "cut, so sagittal sections are wedge-shaped with a rounded inferior border anteriorly; "
        "a shallow renal impression is pressed into the right lobe's underside. Not modelled: "
        "gallbladder fossa, porta hepatis, fissures, caudate lobe detail, vessels."
    ),
)

_KIDNEY = OrganSpec(
    name="kidney",
    field=kidney_field,
    lower=(-0.045, -0.07, -0.025),
    upper=(0.045, 0.07, 0.025),
    spacing=(1.0e-3, 1.25e-3, 1.0e-3),
    small_spacing=(2.5e-3, 2.5e-3, 2.5e-3),
    coarse_vertices=800,
    small_coarse_vertices=200,
    material=_material("porcine_kidney"),
    fixed_rule=[
        {"kind": "ball", "centre": [-0.03, 0.0, 0.003], "radius": 0.02,
         "name": "renal hilum (renal artery, vein and ureter)"},
        {"kind": "halfspace", "point": [0.0, 0.0, -0.010], "direction": [0.0, 0.0, -1.0],
         "name": "posterior surface (lies on psoas and quadratus lumborum)"},
    ],
    fixed_description=(
        "held at its hilum (vessels and ureter) and on its posterior surface, which lies on the "
        "posterior abdominal wall muscles: the surface behind the coronal plane 10 mm posterior "
        "of the kidney's centre (a third of its area; a plane, so the region's edge is one smooth "
        "curve, not the ragged one a normal condition on the surface's normals gives)"
    ),
    summary=(
        "An adult left kidney: a bean about 11 x 6 x 3 cm (supero-inferior x medio-lateral x "
        "antero-posterior), about 105 mL, with a convex lateral border, a concave medial border "
        "and the renal hilum as an indentation in the middle of the medial border, opening "
        "slightly anteriorly. Not modelled: renal sinus cavity, vessels, ureter, lobulation."
    ),
)

#: The synthetic organs by name.
ORGANS = {spec.name: spec for spec in (_LIVER, _KIDNEY)}


def _spec(name) -> OrganSpec:
    if name not in ORGANS:
        raise ValueError(f"unknown organ {name!r}; known: {sorted(ORGANS)}")
    return ORGANS[name]


def synthetic_volume(name: str, spacing=None):
    """Segmentation volume of a synthetic organ.

    Parameters
    ----------
    name : {"liver", "kidney"}
    spacing : float or (3,) float, optional
        Voxel size (m); default the organ's full-resolution spacing.

    Returns
    -------
    mask : (nx, ny, nz) bool
        ``True`` inside the organ; axes in ``x, y, z`` order.
    spacing : (3,) float
        Voxel size (m).
    origin : (3,) float
        Centre of voxel ``(0, 0, 0)`` (m) in the organ frame.
    """
    spec = _spec(name)
    h = np.broadcast_to(np.asarray(spec.spacing if spacing is None else spacing, dtype=float), (3,))
    lower, upper = np.asarray(spec.lower), np.asarray(spec.upper)
    axes = [np.arange(lo, hi + 0.5 * d, d) for lo, hi, d in zip(lower, upper, h)]
    mask = np.empty([a.size for a in axes], dtype=bool)
    grid_yz = np.stack(np.meshgrid(axes[1], axes[2], indexing="ij"), axis=-1)
    for i, x in enumerate(axes[0]):  # slice by slice: bounded memory
        points = np.concatenate([np.full(grid_yz.shape[:-1] + (1,), x), grid_yz], axis=-1)
        mask[i] = spec.field(points) < 0.0
    border = mask[[0, -1]].any() or mask[:, [0, -1]].any() or mask[:, :, [0, -1]].any()
    if border:
        raise RuntimeError(f"the {name} touches its grid bounds; enlarge OrganSpec.lower/upper")
    return mask, np.array(h), np.array([a[0] for a in axes])


def build(name: str, out_dir, *, small: bool = False, coarse_vertices: int | None = None) -> dict:
    """Build one organ folder from its synthetic volume.

    Parameters
    ----------
    name : {"liver", "kidney"}
    out_dir : path
        Folder to write (created; files in it are overwritten).
    small : bool
        Coarse voxels and few vertices (quick; for tests).
    coarse_vertices : int, optional
        Override the coarse vertex count.

    Returns
    -------
    dict
        The ``organ.json`` content.
    """
    spec = _spec(name)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    spacing = spec.small_spacing if small else spec.spacing
    n_coarse = coarse_vertices or (spec.small_coarse_vertices if small else spec.coarse_vertices)
    start = time.perf_counter()
    mask, spacing, origin = synthetic_volume(name, spacing)
    t_volume = time.perf_counter() - start
    start = time.perf_counter()
    surf = _surfaces.from_volume(mask, spacing, n_coarse, origin=origin,
                                 held=spec.fixed_rule if spec.conforming else None)
    t_surfaces = time.perf_counter() - start
    held = surf.fixed if spec.conforming else fixed_vertices(
        np.asarray(surf.coarse.vertices), np.asarray(surf.coarse.faces), spec.fixed_rule)

    volume = surf.fine_quality.volume
    meta = {
        "format": FORMAT_VERSION,
        "name": name,
        "small": bool(small),
        "units": "SI (m, kg, s, Pa)",
        "frame": {"x": "patient left", "y": "superior (cranial)", "z": "anterior",
                  "origin": "centre of the synthetic grid (organ frame)"},
        "approximates": spec.summary,
        "files": {"surfaces": "surfaces.npz", "volume": "volume.npz", "coarse_obj": "coarse.obj"},
        "material": dict(spec.material),
        "volume_m3": round(volume, 9),
        "voxel_volume_m3": round(surf.voxel_volume, 9),
        "mass_kg": round(volume * spec.material["density"], 6),
        "extent_m": [round(float(e), 6) for e in np.ptp(np.asarray(surf.fine.vertices), axis=0)],
        "voxel_spacing_m": [float(s) for s in spacing],
        "fine": _quality_dict(surf.fine_quality),
        "coarse": {**_quality_dict(surf.coarse_quality), "conforming": spec.conforming},
        "coarse_max_deviation_m": round(surf.max_deviation, 9),
        "fixed": {
            "description": spec.fixed_description,
            "rule": spec.fixed_rule,
            "count": int(held.sum()),
            "vertices": np.flatnonzero(held).tolist(),
        },
        "generator": "python -m mjbem.models" + (" --small" if small else ""),
    }
    write_model_folder(out, meta, surf, mask, spacing, origin, readme=_readme(spec, meta))
    # Timings vary from run to run: returned, not written (the files stay reproducible).
    return {**meta, "timings_s": {"volume": t_volume, "from_volume": t_surfaces, **surf.timings}}


def _held_text(spec: OrganSpec) -> str:
    if spec.conforming:
        return ("The coarse mesh's edges follow the region's\nboundary on the fine surface "
                "(`mjbem.surfaces.conform.conforming_mesh`); the held vertices are\nthose on it "
                "and inside, so the BEM carries the clamp edge's singular reaction\n"
                "(`mjbem.bem.clamp`). `mjbem.models.load(name, coarse_vertices=N)` builds other "
                "resolutions the\nsame way.")
    return ("Held where the rule selects the stored mesh's\nvertices (with the mesh's own "
            "normals). `mjbem.models.load(name, coarse_vertices=N)` builds other\nresolutions "
            "with edges along the region's boundary (`mjbem.surfaces.conform.conforming_mesh`), "
            "as\n`conform_held=True` does at this one.")


def _readme(spec: OrganSpec, meta: dict) -> str:
    coarse = meta["coarse"]
    rules = "\n".join(f"- {r['name']}: `{ {k: v for k, v in r.items() if k != 'name'} }`" for r in spec.fixed_rule)
    return f"""# {spec.name} (synthetic)

Generated by `{meta['generator']}` from a synthetic segmentation volume (no patient data, no
downloads). Regenerate rather than edit.

## What it approximates

{spec.summary}

Built as an implicit function (`mjbem.organ.anatomy.{spec.field.__name__}`) sampled on voxels of
{' x '.join(f'{1000 * s:g}' for s in meta['voxel_spacing_m'])} mm, then the pipeline of
`mjbem.surfaces.build.from_volume` (largest component, filled, marching cubes, Taubin smoothing,
isotropic coarse remesh{" conforming to the held region's boundary" if spec.conforming else ""}).

{sizes_table(meta)}

Frame: x patient left, y superior, z anterior (m); origin at the centre of the synthetic grid.

## Material (porcine, Zhu & Gu 2012, Table 1)

E = {meta['material']['young_modulus'] / 1e3:g} kPa, nu = {meta['material']['poisson_ratio']:g},
density = {meta['material']['density']:g} kg/m^3 (`mjbem.Material.{meta['material']['preset']}()`).

## Fixed region

The organ is {spec.fixed_description}: {meta['fixed']['count']} of {coarse['n_vertices']} coarse
vertices, listed in `organ.json` (`fixed.vertices`) and given there as a geometric rule
(`fixed.rule`, `mjbem.surfaces.held.held_points`). {_held_text(spec)}

{rules}

## Files

- `organ.json`: material, fixed region, sizes, quality, timings.
- `surfaces.npz`: `fine_vertices` (float32, m), `fine_faces`, `coarse_vertices` (float64, m),
  `coarse_faces`.
- `volume.npz`: the segmentation (`bits` = `numpy.packbits` of the boolean mask, `shape`,
  `spacing`, `origin`), for `mjbem.models.load(..., coarse_vertices=N)` at other resolutions.
- `coarse.obj`: the coarse mesh for viewing.
"""


def main(argv=None) -> int:
    """Command line: build the organ folders (see the module notes)."""
    parser = argparse.ArgumentParser(prog="python -m mjbem.models", description=__doc__.split("\n")[0])
    parser.add_argument("--small", action="store_true", help="coarse voxels and few vertices (quick)")
    parser.add_argument("--out", default=str(MODELS_DIR), help="folder for the organ folders (default: models/)")
    parser.add_argument("--organ", action="append", choices=sorted(ORGANS), help="organ(s) to build (default: all)")
    args = parser.parse_args(argv)
    for name in args.organ or sorted(ORGANS):
        start = time.perf_counter()
        meta = build(name, Path(args.out) / name, small=args.small)
        c = meta["coarse"]
        print(f"{name}: fine {meta['fine']['n_vertices']} vertices, coarse {c['n_vertices']} vertices "
              f"(min angle {c['min_angle_deg']:.1f} deg), volume {1000 * meta['volume_m3']:.3f} L, "
              f"fixed {meta['fixed']['count']} vertices, from_volume {meta['timings_s']['from_volume']:.2f} s, "
              f"total {time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
