"""How long numba compiles (or loads kernels from its cache) while a block of code runs."""

from __future__ import annotations

import time

__all__ = ["CompileWatch"]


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
