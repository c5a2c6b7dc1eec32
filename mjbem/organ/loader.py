"""Organ model folders: ``models/<organ>/`` (or a folder of the user's) read back as an
:class:`OrganModel` (meshes, held region, material); ``mjbem.models.load`` is :func:`load`.

A folder holds ``organ.json`` (material defaults, fixed region as coarse vertex indices and as
a geometric rule, sizes, quality), ``surfaces.npz`` (fine and coarse meshes), ``volume.npz``
(the segmentation, bit-packed, to rebuild other resolutions), ``coarse.obj`` (for viewing) and
``README.md``. :mod:`mjbem.organ.anatomy` builds the shipped ones.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mjbem.organ.folder import read_volume_npz
from mjbem.surfaces.build import OrganSurfaces, from_meshes, from_volume
from mjbem.surfaces.held import fixed_vertices, held_points

__all__ = ["OrganModel", "fixed_vertices", "held_points", "load", "MODELS_DIR", "FORMAT_VERSION"]

#: Version of the folder format written by :func:`mjbem.organ.anatomy.build`.
FORMAT_VERSION = 1


def _models_dir() -> Path:
    """The repository's ``models/`` folder in a source checkout (editable install), else the
    copy installed with the package (``mjbem/_models/``, package data of a wheel)."""
    source = Path(__file__).resolve().parents[2] / "models"
    if (source / "scenes").is_dir():
        return source
    return Path(__file__).resolve().parents[1] / "_models"


#: Folder of the organ models, instruments and scenes (``models/`` of the repository).
MODELS_DIR = _models_dir()


@dataclass(frozen=True, eq=False)
class OrganModel:
    """An organ model read from ``models/<name>/``.

    Attributes
    ----------
    name : str
    surfaces : mjbem.surfaces.build.OrganSurfaces
        With ``surfaces.fixed`` set.
    fixed : (n_coarse,) bool
        Held coarse vertices.
    material : dict
        ``young_modulus`` (Pa), ``poisson_ratio``, ``density`` (kg/m^3), ``preset``.
    meta : dict
        The folder's ``organ.json``.
    """

    name: str
    surfaces: OrganSurfaces
    fixed: np.ndarray
    material: dict
    meta: dict

def _held_rule(meta, volume):
    """The held region as a rule: ``fixed.rule``, or for an organ held by a label (``python -m
    mjbem.models import --held-label``) the rule of that label's stored voxels
    (:func:`mjbem.surfaces.held.label_rule`); None for a bare vertex list."""
    fixed = meta["fixed"]
    if fixed.get("kind") != "label":
        return fixed.get("rule")
    from mjbem.surfaces.held import LABEL_SMOOTHING, label_rule

    if volume is None or volume["held"] is None:
        raise ValueError(f"{meta['name']}: held by label {fixed['label']} but volume.npz has no held_bits")
    return label_rule(volume["held"], volume["spacing"], volume["origin"], volume["direction"],
                      fixed["distance_voxels"], fixed.get("smoothing_voxels", LABEL_SMOOTHING),
                      name=f"label {fixed['label']}")

def load(name_or_dir, *, coarse_vertices: int | None = None, particle_density: float = 1.0,
         seed: int = 0, root=None, conform_held: bool | None = None) -> OrganModel:
    """Read an organ model folder.

    Parameters
    ----------
    name_or_dir : str or path
        An organ name (``"liver"``, ``"kidney"``: the folder under ``root``) or a folder.
    coarse_vertices : int, optional
        Another coarse resolution: rebuilt from the stored volume (seconds), with the fixed
        region recomputed from its rule (or, for an organ held by a label, from that label's
        stored voxels). Default: the stored coarse mesh.
    particle_density : float
        rho of the particle surface (>= 1).
    seed : int
        Particle sampling seed.
    root : path, optional
        Folder holding the organ folders; default :data:`MODELS_DIR`.
    conform_held : bool, optional
        Whether the coarse mesh conforms to the held region's boundary
        (:func:`mjbem.surfaces.conform.conforming_mesh`: edges along the boundary, held = on it or
        inside; the BEM then carries the clamp edge's singular reaction, :mod:`mjbem.bem.clamp`).
        Default: the stored mesh as stored at the stored resolution; a rebuilt one conforms
        (to a geometric rule, ``fixed.rule``, or to a held label's smoothed distance,
        :func:`mjbem.surfaces.held.label_rule`). True: conforming at the stored resolution too
        (rebuilt unless stored so); False: a plain mesh held where the region selects its
        vertices.

    Returns
    -------
    OrganModel
    """
    folder = Path(name_or_dir)
    if not (folder / "organ.json").is_file():
        folder = Path(root or MODELS_DIR) / str(name_or_dir)
    if not (folder / "organ.json").is_file():
        raise FileNotFoundError(
            f"no organ model at {folder}: build it with `python -m mjbem.models --out {folder.parent}`"
        )
    meta = json.loads((folder / "organ.json").read_text())
    by_label = meta["fixed"].get("kind") == "label"
    rule = meta["fixed"].get("rule")
    if conform_held and rule is None and not by_label:
        raise ValueError(f"conform_held needs a held rule or label; {meta['name']} is held by "
                         f"{meta['fixed'].get('kind', 'its vertex list')} (fixed.description: "
                         f"{meta['fixed'].get('description')!r})")
    stored = int(meta["coarse"]["n_vertices"])
    stored_conforms = bool(meta["coarse"].get("conforming", False))
    at_stored = coarse_vertices is None or int(coarse_vertices) == stored
    if conform_held is None:
        conform = stored_conforms if at_stored else (rule is not None or by_label)
    else:
        conform = bool(conform_held)
    if at_stored and conform == stored_conforms:
        with np.load(folder / meta["files"]["surfaces"]) as data:
            fv, ff = data["fine_vertices"].astype(np.float64), data["fine_faces"].astype(np.int64)
            cv, cf = data["coarse_vertices"], data["coarse_faces"].astype(np.int64)
        surf = from_meshes(fv, ff, cv, cf, particle_density=particle_density, seed=seed)
        held = np.zeros(cv.shape[0], dtype=bool)
        held[np.asarray(meta["fixed"]["vertices"], dtype=np.int64)] = True
    else:
        volume = read_volume_npz(folder / meta["files"]["volume"])
        region = _held_rule(meta, volume)
        surf = from_volume(volume["mask"], volume["spacing"], int(coarse_vertices or stored),
                           origin=volume["origin"], direction=volume["direction"],
                           particle_density=particle_density, seed=seed,
                           smooth=meta["fine"].get("smooth", "taubin"), held=region if conform else None)
        held = surf.fixed if conform else fixed_vertices(surf.coarse.vertices, surf.coarse.faces, region)
    surf = dataclasses.replace(surf, fixed=held)
    return OrganModel(name=meta["name"], surfaces=surf, fixed=held, material=dict(meta["material"]), meta=meta)
