"""The organ models: ``mjbem.models.load(name_or_dir)`` and ``MODELS_DIR``.

The public face of :mod:`mjbem.organ.loader` (reading model folders), :mod:`mjbem.organ.anatomy`
(the synthetic liver and kidney) and :mod:`mjbem.organ.importer` (a model from your own
segmentation). Command line (see ``--help``)::

    python -m mjbem.models [--small] [--out DIR] [--organ NAME ...]     # the shipped models
    python -m mjbem.models import SEGMENTATION --label L (--held-label H | --held-rule RULE) --out DIR
"""

from mjbem.organ.loader import MODELS_DIR, OrganModel, fixed_vertices, held_points, load

__all__ = ["MODELS_DIR", "OrganModel", "load", "fixed_vertices", "held_points"]

_COMMANDS = """commands:
  python -m mjbem.models [--small] [--out DIR] [--organ NAME]
      build the shipped synthetic models (models/liver, models/kidney); options below
  python -m mjbem.models import SEGMENTATION --label L (--held-label H | --held-rule RULE) --out DIR
          [--coarse-vertices N] [--young-modulus E] [--poisson-ratio NU] [--density RHO] [--name NAME]
      a model folder from your own segmentation (NIfTI file or DICOM series folder);
      see `python -m mjbem.models import --help`
"""


def main(argv=None) -> int:
    """``python -m mjbem.models``: ``import ...`` imports a segmentation
    (:func:`mjbem.organ.importer.main`), anything else builds the synthetic models
    (:func:`mjbem.organ.anatomy.main`)."""
    import sys

    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["import"]:
        from mjbem.organ.importer import main as import_main

        return import_main(argv[1:])
    from mjbem.organ.anatomy import main as build_main

    if any(a in ("-h", "--help") for a in argv):
        print(_COMMANDS)
    return build_main(argv)


if __name__ == "__main__":
    raise SystemExit(main())
