"""Bring your own organ: a model folder from a segmentation, one command.

::

    python -m mjbem.models import SEGMENTATION --label L (--held-label H | --held-rule RULE) --out DIR
        [--coarse-vertices N] [--young-modulus E] [--poisson-ratio NU] [--density RHO] [--name NAME]
        [--held-distance VOXELS]

``SEGMENTATION`` is a NIfTI file (``.nii``, ``.nii.gz``) or a folder holding one DICOM series of
a label map (:func:`mjbem.surfaces.read_volume`). The organ is the voxels of label ``L``; its
surfaces come from :func:`mjbem.surfaces.from_volume`. ``DIR`` becomes a model folder like
``models/liver/`` (:mod:`mjbem.organ.folder`), read by :func:`mjbem.models.load` and usable as a
scene's ``model=DIR``.

Frame
    The organ frame of the shipped models: ``x`` towards the patient's left, ``y`` superior,
    ``z`` anterior (metres), origin at the centre of the organ's voxel bounding box. The file's
    world frame (RAS for NIfTI, LPS for DICOM) is rotated into it; ``organ.json``'s
    ``frame.to_organ`` (3 x 3) and ``frame.source_point_m`` give ``organ = to_organ @ (world -
    source_point)``.

Held region
    ``--held-label H``: the part of the organ's surface that touches label ``H`` (a support, a
    ligament): surface points within ``--held-distance`` (default 1) voxel of a voxel centre of
    ``H``, measured in voxel index space (one voxel along each axis, whatever its size), that
    distance smoothed by a Gaussian of :data:`~mjbem.surfaces.held.LABEL_SMOOTHING` voxel so
    that the region's edge is one smooth curve (:func:`mjbem.surfaces.held.label_rule`; unsmoothed
    it is a union of balls around the voxel centres, scalloped at the voxel scale).
    ``organ.json`` stores ``fixed.kind = "label"``, ``fixed.label``, ``fixed.distance_voxels``
    and ``fixed.smoothing_voxels``, and ``volume.npz`` the label's voxels (``held_bits``), so
    that ``mjbem.models.load(DIR, coarse_vertices=n)`` recomputes it at any resolution.

    ``--held-rule RULE``: a geometric rule, JSON text or a ``.json`` file, in the format of
    :func:`mjbem.surfaces.held.held_points` (a region or a list of regions, their union:
    ``halfspace``, ``ball``, ``slab``, ``box``, ``intersection`` of regions, ``all``, each
    optionally with a ``normal`` cone), in the organ frame above (metres). Stored as ``fixed.rule``, as for the shipped models.

    Either way the coarse mesh conforms to the region's boundary
    (:func:`mjbem.surfaces.conform.conforming_mesh`, so the BEM carries the clamp edge's singular
    reaction, :mod:`mjbem.bem.clamp`), with about ``--coarse-vertices`` vertices (within 8 %).

Material
    ``--young-modulus`` (Pa), ``--poisson-ratio``, ``--density`` (kg/m^3); unset values and the
    spring rates come from ``mjbem.Material.porcine_liver()``.

Bad input is refused with a :class:`ValueError` (the command prints it and exits with status 2):
a label that is absent (the labels present are listed), an organ of several separate pieces, a
held label that touches nothing, a held region that holds none or all of the coarse vertices.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from mjbem.organ.folder import FILES, quality_dict, sizes_table, write_model_folder
from mjbem.organ.loader import FORMAT_VERSION, fixed_vertices
from mjbem.surfaces.held import LABEL_SMOOTHING, check_rule, label_rule, rim_voxels, voxel_distance
from mjbem.organ.material import PRESETS, Material
from mjbem.surfaces import from_volume, read_volume

#: How imported segmentations are smoothed (``from_volume(smooth=...)``): anti-aliased, no voxel
#: staircase, volume kept and every vertex within half a voxel of the segmentation's boundary
#: (:func:`mjbem.surfaces.volume.smooth_surface`). Stored in ``organ.json`` (``fine.smooth``) so
#: that other resolutions are rebuilt the same way.
SMOOTHING = "antialias"

__all__ = ["import_organ", "parse_rule", "main",
           "DEFAULT_HELD_DISTANCE", "DEFAULT_COARSE_VERTICES",
           "RAS_TO_ORGAN", "LPS_TO_ORGAN"]

#: Held distance of ``--held-label``, in voxels (voxel index space).
DEFAULT_HELD_DISTANCE = 1.0
#: Coarse vertex count when ``--coarse-vertices`` is not given.
DEFAULT_COARSE_VERTICES = 1200
#: Material preset behind the defaults (and the spring rates).
DEFAULT_PRESET = "porcine_liver"

#: World (NIfTI RAS+: x right, y anterior, z superior) to organ frame (x left, y superior, z anterior).
RAS_TO_ORGAN = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
#: World (DICOM LPS: x left, y posterior, z superior) to organ frame.
LPS_TO_ORGAN = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])

_CONNECTIVITY_6 = ndimage.generate_binary_structure(3, 1)


# --------------------------------------------------------------------------------------------
# the held region of a label
# --------------------------------------------------------------------------------------------


# --------------------------------------------------------------------------------------------
# checks and parsing
# --------------------------------------------------------------------------------------------


def _present(data) -> list:
    labels = np.unique(data)
    return [int(v) for v in labels if v != 0]


def _check_label(what, value, present, source):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{what} must be an integer label, got {value!r}")
    if int(value) == 0:
        raise ValueError(f"{what} 0 is the background of {source}; labels present: {present}")
    if int(value) not in present:
        raise ValueError(f"{what} {int(value)} is absent from {source}: labels present: {present}")
    return int(value)


def parse_rule(rule) -> list:
    """A held rule from JSON text, a ``.json`` file, a dict (one region) or a list of dicts."""
    if isinstance(rule, (str, os.PathLike)):
        text = str(rule)
        if os.path.isfile(text):
            text = Path(text).read_text()
        try:
            rule = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"the held rule is not valid JSON (nor a .json file): {exc}: "
                             f"{text[:80]!r}") from None
    if isinstance(rule, dict):
        rule = [rule]
    return check_rule(rule)


def _material(young_modulus, poisson_ratio, density, preset=DEFAULT_PRESET) -> dict:
    changes = {k: float(v) for k, v in (("young_modulus", young_modulus), ("poisson_ratio", poisson_ratio),
                                        ("density", density)) if v is not None}
    material = Material.preset(preset).replace(**changes)   # checked (ValueError when out of range)
    return {"young_modulus": material.young_modulus, "poisson_ratio": material.poisson_ratio,
            "density": material.density, "preset": preset}


def _world(segmentation) -> tuple[str, np.ndarray]:
    if os.path.isdir(os.fspath(segmentation)):
        return "LPS (DICOM patient frame)", LPS_TO_ORGAN
    return "RAS (NIfTI world frame)", RAS_TO_ORGAN


# --------------------------------------------------------------------------------------------
# the import
# --------------------------------------------------------------------------------------------


def import_organ(segmentation, out_dir, *, label, held_label=None, held_rule=None,
                 coarse_vertices: int = DEFAULT_COARSE_VERTICES, young_modulus=None, poisson_ratio=None,
                 density=None, name=None, held_distance: float = DEFAULT_HELD_DISTANCE,
                 command: str | None = None) -> dict:
    """Build a model folder from a segmentation (see the module notes).

    Parameters
    ----------
    segmentation : path
        NIfTI file or DICOM series folder of a label map.
    out_dir : path
        The model folder to write (created; its files are overwritten).
    label : int
        The organ's label.
    held_label : int, optional
        Hold the surface that touches this label.
    held_rule : str, dict or list, optional
        Hold where this geometric rule selects (JSON text, a ``.json`` file, or the rule);
        exactly one of ``held_label`` and ``held_rule``.
    coarse_vertices : int
    young_modulus, poisson_ratio, density : float, optional
        Material (Pa, -, kg/m^3); default ``Material.porcine_liver()``'s.
    name : str, optional
        Default: the folder's name.
    held_distance : float
        For ``held_label``: held distance from the label's voxel centres, in voxels.
    command : str, optional
        The command line recorded as ``generator``.

    Returns
    -------
    dict
        The ``organ.json`` content, with ``timings_s`` added.

    Raises
    ------
    ValueError
        The input cannot make an organ model (the message says why).
    """
    start_all = time.perf_counter()
    if (held_label is None) == (held_rule is None):
        raise ValueError("give exactly one held region: held_label (--held-label H) or held_rule "
                         "(--held-rule RULE)")
    held_distance = float(held_distance)
    if not (math.isfinite(held_distance) and held_distance > 0):
        raise ValueError(f"held_distance must be a positive number of voxels, got {held_distance}")
    out = Path(out_dir)
    given_name, name = name, str(name or out.resolve().name)
    material = _material(young_modulus, poisson_ratio, density)
    rule = None if held_rule is None else parse_rule(held_rule)

    start = time.perf_counter()
    volume = read_volume(segmentation)
    source = os.path.basename(os.path.normpath(os.fspath(segmentation)))
    data = np.asarray(volume.data)
    if data.dtype == np.bool_:
        data = data.astype(np.uint8)
    present = _present(data)
    if not present:
        raise ValueError(f"{source} holds no label (every voxel is 0)")
    label = _check_label("label", label, present, source)
    if held_label is not None:
        held_label = _check_label("held label", held_label, present, source)
        if held_label == label:
            raise ValueError(f"the held label must differ from the organ's label ({label})")

    organ = data == label
    pieces, count = ndimage.label(organ, structure=_CONNECTIVITY_6)
    if count > 1:
        sizes = np.sort(np.bincount(pieces.ravel())[1:])[::-1]
        listed = ", ".join(str(s) for s in sizes[:6]) + (", ..." if count > 6 else "")
        raise ValueError(f"label {label} of {source} is {count} separate pieces (face-connected voxel "
                         f"counts {listed}): an organ must be one piece; remove the stray voxels or "
                         "give each piece its own label")

    spacing = np.asarray(volume.spacing, dtype=float)
    world, to_organ = _world(segmentation)
    # Crop to the organ's voxels with a margin that covers the held distance.
    idx = np.argwhere(organ)
    first, last = idx.min(axis=0), idx.max(axis=0)
    margin = int(math.ceil(held_distance)) + 2
    lo = np.maximum(first - margin, 0)
    hi = np.minimum(last + margin + 1, data.shape)
    crop = tuple(slice(a, b) for a, b in zip(lo, hi))
    mask = organ[crop]
    direction = to_organ @ np.asarray(volume.direction, dtype=float)
    centre_ijk = 0.5 * (first + last)
    source_point = (np.asarray(volume.origin, dtype=float)
                    + np.asarray(volume.direction, dtype=float) @ (centre_ijk * spacing))
    origin = direction @ ((lo - centre_ijk) * spacing)
    held_mask = None if held_label is None else data[crop] == held_label
    if held_mask is not None and not held_mask.any():
        far = rim_voxels(data == held_label) * spacing
        gap = cKDTree(far).query(rim_voxels(organ) * spacing)[0].min()     # voxel grid, m
        raise ValueError(f"held label {held_label} touches nothing: its nearest voxel is {1000 * gap:.3g} mm "
                         f"from label {label}'s voxels (held distance {held_distance:g} voxel)")
    t_read = time.perf_counter() - start

    start = time.perf_counter()
    # a held label's region is a rule too (its smoothed distance field): the coarse mesh
    # conforms to either
    region = rule if held_mask is None else label_rule(held_mask, spacing, origin, direction,
                                                       held_distance, name=f"label {held_label}")
    surf = from_volume(mask, spacing, int(coarse_vertices), origin=origin, direction=direction,
                       smooth=SMOOTHING, held=region)
    t_surfaces = time.perf_counter() - start
    fv, ff = np.asarray(surf.fine.vertices), np.asarray(surf.fine.faces)
    cv, cf = np.asarray(surf.coarse.vertices), np.asarray(surf.coarse.faces)
    n = len(cv)
    held = surf.fixed                     # the coarse mesh conforms to the region's boundary
    fine_fixed = fixed_vertices(fv, ff, region)
    if held_label is not None:
        if not fine_fixed.any():
            d_fine = voxel_distance(fv, held_mask, spacing, origin, direction)
            raise ValueError(f"held label {held_label} touches nothing: its nearest voxel is "
                             f"{d_fine.min():.3g} voxels from the organ's surface (held distance "
                             f"{held_distance:g} voxel)")
        description = (f"the surface touching label {held_label} (within {held_distance:g} voxel of its "
                       f"voxel centres, the distance smoothed over {LABEL_SMOOTHING:g} voxel)")
        fixed = {"kind": "label", "description": description, "label": held_label,
                 "distance_voxels": held_distance, "smoothing_voxels": LABEL_SMOOTHING}
    else:
        description = "where the geometric rule `fixed.rule` holds"
        fixed = {"kind": "rule", "description": description, "rule": rule}
    hint = ("raise --coarse-vertices or --held-distance" if held_label is not None
            else "check the rule against the organ frame (x left, y superior, z anterior, origin at the "
                 "centre of the organ's bounding box; extent "
                 + " x ".join(f"{100 * e:.1f}" for e in np.ptp(fv, axis=0)) + " cm)")
    if not held.any():
        raise ValueError(f"the held region holds none of the {n} coarse vertices ({int(fine_fixed.sum())} of "
                         f"{len(fv)} fine): nothing keeps the organ in place; {hint}")
    if held.all():
        raise ValueError(f"the held region holds all {n} coarse vertices: nothing is left free to deform")
    fixed.update(count=int(held.sum()), fine_count=int(fine_fixed.sum()),
                 vertices=np.flatnonzero(held).tolist())

    volume_m3 = surf.fine_quality.volume
    if command is None:
        command = _command(source, out, label, held_label, held_rule, coarse_vertices, young_modulus,
                           poisson_ratio, density, given_name, held_distance)
    meta = {
        "format": FORMAT_VERSION,
        "name": name,
        "units": "SI (m, kg, s, Pa)",
        "frame": {"x": "patient left", "y": "superior (cranial)", "z": "anterior",
                  "origin": "centre of the organ's voxel bounding box",
                  "source": world,
                  "to_organ": to_organ.tolist(),
                  "source_point_m": [round(float(x), 9) for x in source_point]},
        "approximates": f"label {label} of the segmentation {source} (imported)",
        "source": {"segmentation": source, "label": label, "labels_present": present,
                   "voxels": int(organ.sum()), "shape": [int(s) for s in data.shape]},
        "files": dict(FILES),
        "material": material,
        "volume_m3": round(volume_m3, 9),
        "voxel_volume_m3": round(surf.voxel_volume, 9),
        "mass_kg": round(volume_m3 * material["density"], 6),
        "extent_m": [round(float(e), 6) for e in np.ptp(fv, axis=0)],
        "voxel_spacing_m": [float(s) for s in spacing],
        "fine": {**quality_dict(surf.fine_quality), "smooth": SMOOTHING},
        "coarse": {**quality_dict(surf.coarse_quality), "conforming": True},
        "coarse_max_deviation_m": round(surf.max_deviation, 9),
        "fixed": fixed,
        "generator": command,
    }
    write_model_folder(out, meta, surf, mask, spacing, origin, readme=_readme(meta, out), direction=direction,
                       held_mask=held_mask, fine_fixed=fine_fixed)
    timings = {"read": t_read, "from_volume": t_surfaces, **surf.timings,
               "total": time.perf_counter() - start_all}
    return {**meta, "timings_s": timings}


def _command(source, out, label, held_label, held_rule, coarse_vertices, young_modulus, poisson_ratio,
             density, name, held_distance) -> str:
    parts = ["python -m mjbem.models import", source, f"--label {label}"]
    if held_label is not None:
        parts.append(f"--held-label {held_label}")
    else:
        parts.append("--held-rule '" + json.dumps(parse_rule(held_rule)) + "'")
    parts.append(f"--out {Path(out).name}")
    for flag, value in (("--coarse-vertices", coarse_vertices), ("--young-modulus", young_modulus),
                        ("--poisson-ratio", poisson_ratio), ("--density", density), ("--name", name)):
        if value is not None and not (flag == "--coarse-vertices" and value == DEFAULT_COARSE_VERTICES):
            parts.append(f"{flag} {value:g}" if isinstance(value, float) else f"{flag} {value}")
    if held_label is not None and held_distance != DEFAULT_HELD_DISTANCE:
        parts.append(f"--held-distance {held_distance:g}")
    return " ".join(parts)


def _readme(meta: dict, out: Path) -> str:
    fixed, coarse, mat = meta["fixed"], meta["coarse"], meta["material"]
    spacing = " x ".join(f"{1000 * s:g}" for s in meta["voxel_spacing_m"])
    if fixed["kind"] == "label":
        how = (f"The organ is held on {fixed['description']}: {fixed['count']} of {coarse['n_vertices']} "
               f"coarse vertices ({fixed['fine_count']} of {meta['fine']['n_vertices']} fine). `organ.json` "
               f"lists them (`fixed.vertices`); `volume.npz` keeps label {fixed['label']}'s voxels "
               "(`held_bits`), from which `mjbem.models.load(..., coarse_vertices=N)` recomputes the "
               "region at other resolutions. The coarse mesh's edges follow the region's boundary "
               "(`mjbem.surfaces.conform.conforming_mesh`).")
        how = textwrap.fill(how, 96)
    else:
        rules = "\n".join(f"- `{json.dumps(r)}`" for r in fixed["rule"])
        how = textwrap.fill(
            f"The organ is held {fixed['description']}: {fixed['count']} of {coarse['n_vertices']} coarse "
            f"vertices ({fixed['fine_count']} of {meta['fine']['n_vertices']} fine), listed in "
            "`organ.json` (`fixed.vertices`); the rule (organ frame, m; "
            "`mjbem.surfaces.held.held_points`) is evaluated again at other resolutions; the coarse "
            "mesh's edges follow its boundary (`mjbem.surfaces.conform.conforming_mesh`):", 96)
        how += "\n\n" + rules
    return f"""# {meta['name']} (imported)

Imported from label {meta['source']['label']} of the segmentation `{meta['source']['segmentation']}`
({meta['source']['voxels']} voxels of {spacing} mm; labels present: {meta['source']['labels_present']}) by

    {meta['generator']}

Regenerate rather than edit.

Pipeline: `mjbem.surfaces.from_volume` (largest component, filled, anti-aliased marching cubes, Taubin
smoothing, isotropic coarse remesh).

{sizes_table(meta)}

Frame: x patient left, y superior, z anterior (m); origin at the centre of the organ's voxel
bounding box. From the file's {meta['frame']['source']}: `organ = frame.to_organ @ (world -
frame.source_point_m)` (`organ.json`).

## Material

E = {mat['young_modulus'] / 1e3:g} kPa, nu = {mat['poisson_ratio']:g}, density = {mat['density']:g} kg/m^3
(spring rates of `mjbem.Material.{mat['preset']}()`).

## Held region

{how}

## Use

```python
from mjbem.organ import Organ
organ = Organ.from_model("path/to/{out.name}")     # the model: mjbem.models.load("path/to/{out.name}")
```

In a scene: `<text name="mjbem:organ:{meta['name']}" data="model={out.name}; pos=0 0 0.1"/>` (the path
relative to the scene file).

## Files

- `organ.json`: material, frame, held region, sizes, quality.
- `surfaces.npz`: `fine_vertices` (float32, m), `fine_faces`, `coarse_vertices` (float64, m),
  `coarse_faces`, `fine_fixed` (the held region on the fine surface).
- `volume.npz`: the organ's voxels (`bits` = `numpy.packbits` of the mask, `shape`, `spacing`,
  `origin`, `direction`{', `held_bits`' if fixed['kind'] == 'label' else ''}), for other resolutions.
- `coarse.obj`: the coarse mesh for viewing.
"""


# --------------------------------------------------------------------------------------------
# command line
# --------------------------------------------------------------------------------------------


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m mjbem.models import",
        description="Build an organ model folder (like models/liver/) from a segmentation: a NIfTI "
                    "file or a DICOM series folder of a label map.",
    )
    parser.add_argument("segmentation", metavar="SEGMENTATION",
                        help="NIfTI file (.nii, .nii.gz) or DICOM series folder")
    parser.add_argument("--label", type=int, required=True, metavar="L", help="the organ's label")
    held = parser.add_mutually_exclusive_group(required=True)
    held.add_argument("--held-label", type=int, metavar="H",
                      help="hold the organ's surface that touches label H (a support, a ligament)")
    held.add_argument("--held-rule", metavar="RULE",
                      help="hold where a geometric rule selects: JSON text or a .json file "
                           "(mjbem.surfaces.held.held_points: the union of halfspace, ball, slab, box, "
                           "intersection or all regions, optional normal cone), organ frame: x left, "
                           "y superior, z anterior, m, origin at the centre of the organ's bounding box")
    parser.add_argument("--out", required=True, metavar="DIR", help="the model folder to write")
    parser.add_argument("--coarse-vertices", type=int, default=DEFAULT_COARSE_VERTICES, metavar="N",
                        help=f"vertices of the physics mesh (default {DEFAULT_COARSE_VERTICES})")
    defaults = PRESETS[DEFAULT_PRESET]
    parser.add_argument("--young-modulus", type=float, metavar="E",
                        help=f"Young's modulus, Pa (default {defaults['young_modulus']:g})")
    parser.add_argument("--poisson-ratio", type=float, metavar="NU",
                        help=f"Poisson's ratio (default {defaults['poisson_ratio']:g})")
    parser.add_argument("--density", type=float, metavar="RHO",
                        help=f"density, kg/m^3 (default {defaults['density']:g})")
    parser.add_argument("--name", help="the organ's name (default: the folder's name)")
    parser.add_argument("--held-distance", type=float, default=DEFAULT_HELD_DISTANCE, metavar="VOXELS",
                        help="with --held-label: held distance from the label's voxel centres, in "
                             f"voxels (default {DEFAULT_HELD_DISTANCE:g})")
    return parser


def main(argv=None) -> int:
    """``python -m mjbem.models import ...`` (see the module notes); 2 on bad input."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = _parser().parse_args(argv)
    try:
        meta = import_organ(args.segmentation, args.out, label=args.label, held_label=args.held_label,
                            held_rule=args.held_rule, coarse_vertices=args.coarse_vertices,
                            young_modulus=args.young_modulus, poisson_ratio=args.poisson_ratio,
                            density=args.density, name=args.name, held_distance=args.held_distance)
    except (ValueError, ImportError) as exc:
        print(f"python -m mjbem.models import: error: {exc}", file=sys.stderr)
        return 2
    f, c, m, fx = meta["fine"], meta["coarse"], meta["material"], meta["fixed"]
    t = meta["timings_s"]
    src = meta["source"]
    print(f"{meta['name']}: label {src['label']} of {src['segmentation']} ({src['voxels']} voxels of "
          + " x ".join(f"{1000 * s:g}" for s in meta["voxel_spacing_m"]) + " mm) -> " + str(args.out))
    print(f"  extent {' x '.join(f'{100 * e:.1f}' for e in meta['extent_m'])} cm, volume "
          f"{1e6 * meta['volume_m3']:.1f} mL (voxels {1e6 * meta['voxel_volume_m3']:.1f} mL), mass "
          f"{1000 * meta['mass_kg']:.1f} g")
    print(f"  fine {f['n_vertices']} vertices; coarse {c['n_vertices']} vertices, min angle "
          f"{c['min_angle_deg']:.1f} deg, mean edge {1000 * c['mean_edge']:.2f} mm, max distance to fine "
          f"{1000 * meta['coarse_max_deviation_m']:.2f} mm")
    print(f"  held: {fx['description']}: {fx['count']} of {c['n_vertices']} coarse vertices "
          f"({fx['fine_count']} of {f['n_vertices']} fine)")
    print(f"  material E {m['young_modulus'] / 1e3:g} kPa, nu {m['poisson_ratio']:g}, "
          f"density {m['density']:g} kg/m^3")
    print(f"  from_volume {t['from_volume']:.2f} s, total {t['total']:.2f} s; "
          f"load with mjbem.models.load({str(args.out)!r})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
