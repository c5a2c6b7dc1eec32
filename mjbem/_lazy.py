"""Package attributes imported on first use (PEP 562), so that importing one module of a package
does not import all of it (the background compile imports single kernel modules)."""

from __future__ import annotations

import importlib
import sys

__all__ = ["lazy_attributes"]


def lazy_attributes(package: str, names: dict):
    """``__getattr__`` and ``__dir__`` for ``package``, whose public ``names`` (name -> module)
    are imported from their modules on first use and kept."""

    def __getattr__(name: str):
        module = names.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(module), name)
        setattr(sys.modules[package], name, value)
        return value

    def __dir__():
        return sorted(set(vars(sys.modules[package])) | set(names))

    return __getattr__, __dir__
