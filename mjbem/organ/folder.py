"""The organ model folder's files, written and read in one place.

:func:`write_model_folder` writes what :mod:`mjbem.organ.anatomy` (the synthetic liver and
kidney) and :mod:`mjbem.organ.importer` (``python -m mjbem.models import``) build;
:func:`mjbem.organ.loader.load` reads it back (with :func:`read_volume_npz` for the volume).

A folder holds:

- ``organ.json``: name, frame, material, sizes, mesh quality, the held region (``fixed``);
- ``surfaces.npz``: ``fine_vertices`` (float32, m), ``fine_faces``, ``coarse_vertices``
  (float64, m), ``coarse_faces`` and, for imported organs, ``fine_fixed`` (the held region on
  the fine surface, bool);
- ``volume.npz``: the organ's voxels (``bits`` = :func:`numpy.packbits` of the boolean mask,
  ``shape``, ``spacing``, ``origin``: centre of voxel ``(0, 0, 0)`` in the organ frame, and
  optionally ``direction``: column ``a`` is the organ-frame direction of array axis ``a``, the
  identity when absent) and, for an organ held by a label, ``held_bits`` (that label's voxels on
  the same grid), to rebuild other resolutions;
- ``coarse.obj``: the coarse mesh for viewing;
- ``README.md``.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

__all__ = ["write_model_folder", "read_volume_npz", "quality_dict", "organ_json", "sizes_table",
           "FILES"]

#: The file names written by :func:`write_model_folder` (``organ.json``'s ``files``).
FILES = {"surfaces": "surfaces.npz", "volume": "volume.npz", "coarse_obj": "coarse.obj"}


def quality_dict(quality) -> dict:
    """A :class:`mjbem.surfaces.MeshQuality` as the JSON dict of ``organ.json`` (9 decimals)."""
    return {k: (round(v, 9) if isinstance(v, float) else v) for k, v in dataclasses.asdict(quality).items()}


def organ_json(meta: dict) -> str:
    """Indented JSON with the (long) held vertex index list kept on one line."""
    listed = meta["fixed"]["vertices"]
    marker = "@@FIXED_VERTICES@@"
    text = json.dumps({**meta, "fixed": {**meta["fixed"], "vertices": marker}}, indent=1)
    return text.replace(json.dumps(marker), json.dumps(listed)) + "\n"


def sizes_table(meta: dict) -> str:
    """The README's table of sizes and mesh quality, from ``organ.json``'s fields."""
    fine, coarse = meta["fine"], meta["coarse"]
    ext = " x ".join(f"{100 * e:.1f}" for e in meta["extent_m"])
    return f"""| quantity | value |
|---|---|
| extent x, y, z (cm) | {ext} |
| volume (L) | {1000 * meta['volume_m3']:.3f} (voxels: {1000 * meta['voxel_volume_m3']:.3f}) |
| mass at {meta['material']['density']:g} kg/m^3 (kg) | {meta['mass_kg']:.3f} |
| fine mesh | {fine['n_vertices']} vertices, {fine['n_faces']} faces |
| coarse mesh | {coarse['n_vertices']} vertices, {coarse['n_faces']} faces |
| coarse minimum angle (deg) | {coarse['min_angle_deg']:.1f} |
| coarse mean edge (mm) | {1000 * coarse['mean_edge']:.2f} |
| coarse to fine max distance (mm) | {1000 * meta['coarse_max_deviation_m']:.2f} |"""


def _pack(mask) -> np.ndarray:
    return np.packbits(np.asarray(mask, dtype=bool).ravel())


def write_model_folder(out_dir, meta: dict, surfaces, mask, spacing, origin, *, readme: str,
                       direction=None, held_mask=None, fine_fixed=None) -> Path:
    """Write a model folder (see the module notes); files in it are overwritten.

    Parameters
    ----------
    out_dir : path
        The folder (created).
    meta : dict
        The ``organ.json`` content (``fixed.vertices`` is written on one line).
    surfaces : mjbem.surfaces.OrganSurfaces
        Its ``fine`` and ``coarse`` meshes are stored.
    mask : (n0, n1, n2) bool
        The organ's voxels.
    spacing, origin : (3,) float
        Voxel size (m) and the organ-frame centre of voxel ``(0, 0, 0)`` (m).
    readme : str
        ``README.md``'s text.
    direction : (3, 3) float, optional
        Organ-frame directions of the array axes (columns); stored only when given.
    held_mask : (n0, n1, n2) bool, optional
        The held label's voxels on the same grid (``held_bits``).
    fine_fixed : (N,) bool, optional
        The held region on the fine surface (``surfaces.npz``'s ``fine_fixed``).

    Returns
    -------
    Path
        The folder.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    mask = np.asarray(mask, dtype=bool)
    arrays = dict(
        fine_vertices=np.asarray(surfaces.fine.vertices, dtype=np.float32),
        fine_faces=np.asarray(surfaces.fine.faces, dtype=np.int32),
        coarse_vertices=np.asarray(surfaces.coarse.vertices, dtype=np.float64),
        coarse_faces=np.asarray(surfaces.coarse.faces, dtype=np.int32),
    )
    if fine_fixed is not None:
        arrays["fine_fixed"] = np.asarray(fine_fixed, dtype=bool)
    np.savez_compressed(out / FILES["surfaces"], **arrays)
    volume = dict(bits=_pack(mask), shape=np.array(mask.shape), spacing=np.asarray(spacing, dtype=float),
                  origin=np.asarray(origin, dtype=float))
    if direction is not None:
        volume["direction"] = np.asarray(direction, dtype=float)
    if held_mask is not None:
        held_mask = np.asarray(held_mask, dtype=bool)
        if held_mask.shape != mask.shape:
            raise ValueError(f"held_mask has shape {held_mask.shape}, the organ's mask {mask.shape}")
        volume["held_bits"] = _pack(held_mask)
    np.savez_compressed(out / FILES["volume"], **volume)
    surfaces.coarse.export(out / FILES["coarse_obj"], include_normals=False)
    (out / "organ.json").write_text(organ_json(meta))
    (out / "README.md").write_text(readme)
    return out


def read_volume_npz(path) -> dict:
    """A folder's ``volume.npz``.

    Returns
    -------
    dict
        ``mask`` (bool array), ``spacing`` (3,), ``origin`` (3,), ``direction`` (3, 3, or None
        when not stored: the identity) and ``held`` (bool array like ``mask``, or None).
    """
    with np.load(path) as data:
        shape = tuple(int(s) for s in data["shape"])
        count = int(np.prod(shape))

        def unpack(key):
            return np.unpackbits(data[key], count=count).astype(bool).reshape(shape)

        return {
            "mask": unpack("bits"),
            "spacing": data["spacing"].copy(),
            "origin": data["origin"].copy(),
            "direction": data["direction"].copy() if "direction" in data.files else None,
            "held": unpack("held_bits") if "held_bits" in data.files else None,
        }
