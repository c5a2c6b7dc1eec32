"""The step kernels compiled ahead on a fresh install (mjbem.compiling.precompile): the
signatures it compiles are the ones the runtime calls, so after it nothing compiles in the
process that steps."""

import inspect
import json
import os
import subprocess
import sys
import textwrap

import pytest
from numba.core.registry import CPUDispatcher

from mjbem.compiling import _kernel, _signatures


def test_signatures_name_cached_kernels_with_their_arity():
    names = set()
    for module, name, signature in _signatures():
        kernel = _kernel(module, name)
        assert isinstance(kernel, CPUDispatcher), f"{module}.{name} is not a numba kernel"
        assert kernel._cache.__class__.__name__ != "NullCache", f"{name} is not cache=True"
        params = inspect.signature(kernel.py_func).parameters
        assert len(signature) == len(params), (
            f"{name}: {len(signature)} argument types for {len(params)} parameters")
        names.add(name)
    assert len(names) == len(_signatures())


STEP = textwrap.dedent("""
    import json, sys
    from mjbem.compiling import _kernel, _signatures, missing_kernels, precompile
    if sys.argv[1] == "ahead":
        ahead = precompile()
        assert ahead is not None, "a fresh cache must start a background compile"
        ahead.wait()
        print(json.dumps(missing_kernels()))
    else:
        from mjbem.episode import run_press_and_grasp
        import io
        run_press_and_grasp(video=None, trace=None, out=io.StringIO())
        stats = {f: (sum(_kernel(m, f).stats.cache_hits.values()),
                     sum(_kernel(m, f).stats.cache_misses.values()))
                 for m, f, _ in _signatures()}
        print(json.dumps(stats))
""")


@pytest.mark.slow
def test_nothing_compiles_after_the_precompile(tmp_path):
    """A fresh numba cache (and a fresh operator cache, as on a fresh install: the organ's load
    then computes its hat table): the background compile leaves no step kernel missing, and the
    main job's press and grasp then loads every step kernel from the cache (a hit) and compiles
    none (no miss): the signatures in mjbem.compiling are the ones the runtime passes."""
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba"), MJBEM_QUIET="1",
               MJBEM_CACHE_DIR=str(tmp_path / "operators"))
    run = lambda what: subprocess.run(  # noqa: E731
        [sys.executable, "-c", STEP, what], env=env, capture_output=True, text=True,
        timeout=900, check=True).stdout.strip().splitlines()[-1]
    assert json.loads(run("ahead")) == []
    stats = json.loads(run("step"))
    for name, (hits, misses) in stats.items():
        assert misses == 0, f"{name} compiled in the stepping process"
        assert hits >= 1, f"{name} was not loaded from the cache"
