"""Optional dependencies that fail only when used, with the install command in the message.

Example
-------
>>> skfem = require("skfem", "fem")          # doctest: +SKIP
"""

from __future__ import annotations

import importlib
from types import ModuleType

__all__ = ["require"]

# Import name -> distribution name, where they differ (for the message only).
_DISTRIBUTIONS = {
    "skfem": "scikit-fem",
    "skimage": "scikit-image",
    "fast_simplification": "fast-simplification",
}


def require(module: str, extra: str) -> ModuleType:
    """Import an optional dependency or explain how to install it.

    Parameters
    ----------
    module : str
        Import name, e.g. ``"skfem"``, ``"tetgen"``, ``"gymnasium"``, ``"matplotlib.pyplot"``.
    extra : str
        The mjbem extra that provides it, e.g. ``"fem"``, ``"image"``, ``"gym"``, ``"render"``.

    Returns
    -------
    module : types.ModuleType
        The imported module.

    Raises
    ------
    ImportError
        If the module cannot be imported; the message names the module (and its distribution)
        and the command ``pip install 'mjbem[<extra>]'``.
    """
    try:
        return importlib.import_module(module)
    except ImportError as exc:
        top = module.split(".")[0]
        dist = _DISTRIBUTIONS.get(top, top)
        named = top if dist == top else f"{top} (distribution {dist})"
        raise ImportError(
            f"optional dependency {named} is missing; install it with "
            f"pip install 'mjbem[{extra}]'  (or: pip install {dist})"
        ) from exc
