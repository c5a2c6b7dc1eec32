"""``python -m mjbem.bench <name> [options]``: run one benchmark and print its table."""

from __future__ import annotations

import argparse
import importlib
import sys

#: Benchmark name -> module in this package with ``add_arguments(parser)`` and ``main(args)``.
BENCHMARKS = {
    "bem": "mjbem.bench.bem",
    "dynamics": "mjbem.bench.dynamics",
    "plugin": "mjbem.bench.plugin",
    "envs": "mjbem.bench.envs",
    "flex": "mjbem.bench.flex",
    "hardcases": "mjbem.bench.hardcases",
    "report": "mjbem.bench.report",
    "costs": "mjbem.bench.costs",
    "latency": "mjbem.bench.latency",
    "contact": "mjbem.bench.contact",
}


def main(argv=None) -> int:
    from mjbem.gl import select_backend

    select_backend()        # an offscreen GL backend (EGL, OSMesa) before any import of MuJoCo
    parser = argparse.ArgumentParser(prog="python -m mjbem.bench", description=__doc__)
    sub = parser.add_subparsers(dest="name", required=True)
    modules = {}
    for name, module_name in BENCHMARKS.items():
        module = importlib.import_module(module_name)
        modules[name] = module
        module.add_arguments(sub.add_parser(name, help=module.__doc__.splitlines()[0]))
    args = parser.parse_args(argv)
    return modules[args.name].main(args) or 0


if __name__ == "__main__":
    sys.exit(main())
