"""Build the synthetic organ models in ``models/`` (liver, kidney).

Usage::

    python scripts/make_models.py [--small] [--out DIR] [--organ liver]

A thin wrapper of ``python -m mjbem.models``; see :mod:`mjbem.models` for what is built.
"""

import sys

from mjbem.models import main

if __name__ == "__main__":
    sys.exit(main())
