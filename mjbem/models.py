"""The organ models: ``mjbem.models.load(name_or_dir)`` and ``MODELS_DIR``.

The public face of :mod:`mjbem.organ.loader` (reading model folders) and
:mod:`mjbem.organ.anatomy` (the synthetic liver and kidney); ``python -m mjbem.models`` builds
the shipped models (see ``--help``).
"""

from mjbem.organ.loader import MODELS_DIR, OrganModel, fixed_vertices, held_points, load

__all__ = ["MODELS_DIR", "OrganModel", "load", "fixed_vertices", "held_points"]

if __name__ == "__main__":
    import sys

    from mjbem.organ.anatomy import main

    sys.exit(main())
