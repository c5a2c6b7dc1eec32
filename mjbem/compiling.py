"""How long numba compiles (or loads kernels from its cache) while a block of code runs; the step
kernels compiled ahead, in background processes, on a fresh install."""

from __future__ import annotations

import time

__all__ = ["CompileWatch", "Precompile", "precompile", "missing_kernels", "ENV_PRECOMPILE"]


class CompileWatch:
    """Seconds numba holds its compiler lock (compiling, or loading a kernel from its cache) while
    the block runs, from numba's ``numba:compiler_lock`` events: the steps that compiled are
    told apart from the steady state."""

    def __init__(self):
        self.seconds = 0.0
        self._depth = 0
        self._start = 0.0

    def on_start(self, event):
        if self._depth == 0:
            self._start = time.perf_counter()
        self._depth += 1

    def on_end(self, event):
        self._depth -= 1
        if self._depth == 0:
            self.seconds += time.perf_counter() - self._start

    def __enter__(self):
        from numba.core import event

        self._listener = type("_Listener", (event.Listener,),
                              {"on_start": lambda _, e: self.on_start(e),
                               "on_end": lambda _, e: self.on_end(e)})()
        event.register("numba:compiler_lock", self._listener)
        return self

    def __exit__(self, *exc):
        from numba.core import event

        event.unregister("numba:compiler_lock", self._listener)
        return False


# --- the step kernels, compiled ahead on a fresh install ----------------------------------------

#: Environment variable: set to ``0`` to compile the step kernels in-process, at their first call
#: (as numba does by default), instead of in background processes while a scene loads.
ENV_PRECOMPILE = "MJBEM_PRECOMPILE"


def _signatures() -> list:
    """The step kernels, longest compile first (the background processes take them in this
    order: longest-first keeps them equally busy; the hat table's kernel, needed while the organ
    loads, before them): [(module, function, argument types)], the
    types the runtime calls them with (a test runs the liver scene after :func:`precompile` and
    finds nothing compiled)."""
    from numba import types as T

    def array(dtype, ndim, readonly=False):
        return T.Array(dtype, ndim, "C", readonly=readonly)

    f8, i8, i4, b1, f4 = T.float64, T.int64, T.int32, T.boolean, T.float32
    f8_1, f8_2, f8_3 = array(f8, 1), array(f8, 2), array(f8, 3)
    i8_1, i8_2, b1_1 = array(i8, 1), array(i8, 2), array(b1, 1)
    unit = array(f4, 2, readonly=True)               # the unit compliance, mapped from the cache
    fixed_2 = array(f8, 2, readonly=True)            # coarse rest / targets, read only
    detect = (
        T.Tuple((i8_1, i8_1, f8_2, f8_2, i8_1)),                     # geom_table
        T.UniTuple(f8_2, 2),                                         # poses
        T.Tuple((f8_1, f8_2)),                                       # frame
        T.Tuple((b1, f8_2, f8_3, f8_2, f8_3)),                       # history
        T.Tuple((fixed_2, b1, f8_1)),                                # targets
        T.Tuple((f8_2, f8_1, f8, i8_1, i8_1, i8_1)),                 # grid
        T.Tuple((array(i4, 1), i8_1, i8_2, f8_2, f8_2, f8_2, b1_1, f8_2)),  # points
        T.Tuple((f8_2, i8_1, i8_1, b1_1, b1_1, b1_1, b1_1, f8_2)),   # state
        T.Tuple((f8_2, i8_2)),                                       # surface
        T.Tuple((i8_1,) * 6 + (f8_1, f8_1, f8_2, i8_1)),             # scratch
        T.UniTuple(f8, 5))                                           # limits
    return [  # compile seconds measured alone on the 2-core CI machine
        # first: the organ's load needs it (its contact patches' hat table), the steps the rest
        ("mjbem.plugin.patch_kernels", "hat_rows",                                       # 4
         (f8_2, i8_2, i8_1, i8_1, i8_1, i8_1, i8_1, f8_1, f8_1, f8)),
        ("mjbem.plugin.kernels", "detect", detect),                                      # 11
        ("mjbem.plugin.solve_kernels", "contacts",                                       # 7
         (f8_2, f8_1, b1_1, b1_1, b1, f8, f8, i8, i8, f8)),
        ("mjbem.plugin.solve_kernels", "assemble",                                       # 3.7
         (i8_1, f8_1, i8_1, f8_2, f8_2, i8_1, i8_1, f8_2, f8_2, f8_2, i8_1, b1_1, i8_1,
          fixed_2, i8_2, f8_2, f8_2, f8_1, f8_2)),
        ("mjbem.plugin.patch_kernels", "pairs",                                          # 2.4
         (i8_1, f8_2, f8_2, f8_2, i8_2, f8_2, i8_1, i8_1, f8_1, f8, f8, f8, f8, f8)),
        ("mjbem.plugin.patch_kernels", "radii",                                          # 2.0
         (f8_1, i8_1, i8_1, f8_1, f8_1, f8_2, i8, f8, f8)),
        ("mjbem.plugin.solve_kernels", "loads",                                          # 1.9
         (i8_1, i8_1, f8_2, i8_1, i8_1, i8_1, f8_1, i8_1, i8_1, i8_1, i8_2, f8_2, i8)),
        ("mjbem.plugin.patch_kernels", "corrected", (f8_2, f8_2, f8_2, f8_2, i8_1, f8_1)),  # 1.2
        ("mjbem.plugin.patch_kernels", "apexes",
         (i8_1, f8_1, i8_1, f8_2, f8_2, i8_1, f8_2, f8_2, f8_3, i8_1, f8_2, f8_2, i8_1, i8_1,
          f8_3, f8_2, f8, f8, i8_1)),
        ("mjbem.plugin.solve_kernels", "capacitance",                                    # 1.1
         (unit, i8_1, i8_2, f8_2, i8_1, f8_2, f8, i8_1, i8_1, i8_1)),
        ("mjbem.organ.loads", "targets_kernel",                                          # 0.6
         (unit, i8_1, f8, i8_1, f8_2, i8_1, i8_1, f8_1, fixed_2, f8_2)),
        ("mjbem.organ.springs", "_exact_kernel",                                         # 0.3
         (f8_2, f8_2, f8_2, f8, f8, f8, f8, f8_2, f8_2)),
    ]


def _kernel(module: str, name: str):
    import importlib

    return getattr(importlib.import_module(module), name)


def _cached(dispatcher, signature) -> bool:
    """Whether numba's on-disk cache holds ``dispatcher`` compiled for ``signature`` (numba's
    own index key; True where this numba's cache cannot be read that way: then nothing is
    compiled ahead and the kernels compile at their first call, as they would without this)."""
    try:
        cache = dispatcher._cache
        key = cache._index_key(tuple(signature), dispatcher.targetctx.codegen())
        return key in cache._cache_file._load_index()
    except Exception:  # noqa: BLE001 - a numba without this cache layout: compile in-process
        return True


def missing_kernels() -> list[str]:
    """The step kernels not in numba's cache (a fresh install: all of them), by name."""
    return [f for m, f, sig in _signatures() if not _cached(_kernel(m, f), sig)]


class Precompile:
    """Background processes compiling the step kernels into numba's cache (:func:`precompile`).

    :meth:`wait` returns when they are done; the kernels then load from the cache at their first
    call (tens of ms) instead of compiling in the process that steps (~25 s on a 2-core machine).
    A process that fails costs nothing but the time: the kernel compiles at its first call.
    """

    def __init__(self, processes: int):
        import os
        import subprocess
        import sys
        from pathlib import Path

        import mjbem

        # the same mjbem as this process's, wherever it was found
        env = dict(os.environ)
        root = str(Path(mjbem.__file__).resolve().parent.parent)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH", "")) if p)
        self._procs = [subprocess.Popen([sys.executable, "-m", "mjbem.compiling"], env=env,
                                        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                        stderr=subprocess.DEVNULL) for _ in range(processes)]

    def wait(self) -> None:
        global _RUNNING
        from mjbem.progress import Progress

        with Progress(f"numba: step kernels compiling ahead in {len(self._procs)} background "
                      "processes (first run after install)", total=len(self._procs),
                      delay=0.0) as bar:
            for p in self._procs:
                p.wait()
                bar.advance()
        if _RUNNING is self:
            _RUNNING = None


#: The background compile this process started and has not waited for yet.
_RUNNING: Precompile | None = None


def precompile() -> Precompile | None:
    """Start compiling the step kernels that numba's cache lacks in background processes
    (all cores but the caller's, at least two), while the caller goes on (a scene's BEM
    precompute): None when all are cached (or ``MJBEM_PRECOMPILE=0``)."""
    global _RUNNING
    import os

    if _RUNNING is not None:          # started earlier (the main job starts it first thing)
        return _RUNNING
    if os.environ.get(ENV_PRECOMPILE, "1") == "0":
        return None
    missing = missing_kernels()
    if missing:
        _RUNNING = Precompile(min(len(missing), max(2, (os.cpu_count() or 2) - 1)))
    return _RUNNING


def _lock_path(name: str, cache_path: str):
    import hashlib
    import tempfile
    from pathlib import Path

    where = str(Path(cache_path).resolve()) + "/" + name
    return Path(tempfile.gettempdir()) / (
        f"mjbem-compile-{name}-{hashlib.sha256(where.encode()).hexdigest()[:16]}.lock")


def _compile_missing() -> None:
    """One background process: take each kernel not yet taken (an exclusive lock per kernel,
    shared by every process on this machine: concurrent scene loads, such as vectorized envs,
    compile each kernel once), compile it unless cached, then wait until the kernels the others
    took are done too."""
    try:
        import fcntl
    except ImportError:  # no POSIX locks (Windows): compile them all here
        for module, name, signature in _signatures():
            _kernel(module, name).compile(tuple(signature))
        return
    taken = []
    for module, name, signature in _signatures():
        kernel = _kernel(module, name)
        try:
            f = open(_lock_path(name, kernel._cache.cache_path), "a")
        except OSError:  # not ours to write (another user's lock): compile without it
            kernel.compile(tuple(signature))
            continue
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:  # another process compiles it
            taken.append(f)
            continue
        try:
            if not _cached(kernel, signature):
                kernel.compile(tuple(signature))
        finally:
            f.close()
    for f in taken:
        with f:
            fcntl.flock(f, fcntl.LOCK_EX)


if __name__ == "__main__":
    import os

    try:  # behind the caller's own work: its BEM precompute runs on BLAS threads that lose
        os.nice(10)  # much more than their share when they must wait for a core
    except (AttributeError, OSError):
        pass
    _compile_missing()
