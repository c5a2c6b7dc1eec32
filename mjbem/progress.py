"""A tiny progress reporter for long precomputations.

Silent for short work: it prints only once the work has run longer than ``delay`` seconds, then
one line at most every :data:`INTERVAL` seconds (overwritten in place on a terminal), and a final
line. ``MJBEM_QUIET=1`` silences it.

Example
-------
>>> with Progress("assembling H and G", total=len(blocks)) as bar:   # doctest: +SKIP
...     for block in blocks:
...         work(block)
...         bar.advance()
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable
from typing import TextIO

__all__ = ["Progress", "INTERVAL", "ENV_QUIET"]

#: Smallest time between two printed updates (s).
INTERVAL = 0.5

#: Environment variable: set to ``1`` (or any value other than ``""``/``0``) to silence progress.
ENV_QUIET = "MJBEM_QUIET"


def _quiet() -> bool:
    return os.environ.get(ENV_QUIET, "") not in ("", "0")


def _seconds(t: float) -> str:
    if t < 60.0:
        return f"{t:.1f} s"
    minutes, seconds = divmod(int(round(t)), 60)
    return f"{minutes} min {seconds:02d} s"


class Progress:
    """Context manager reporting the progress of ``total`` units of work.

    Parameters
    ----------
    label : str
        What is being done, e.g. ``"BEM assembly"``.
    total : int
        Number of units of work (``advance`` calls with k=1); 0 if unknown.
    stream : text stream, optional
        Where to print; ``None`` means ``sys.stderr`` at the time of entering.
    delay : float
        Print nothing until the work has run this long (s).
    clock : callable
        Monotonic clock in seconds (replaceable in tests).
    """

    def __init__(
        self,
        label: str,
        total: int,
        stream: TextIO | None = None,
        delay: float = 2.0,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.label = str(label)
        self.total = max(int(total), 0)
        self.stream = stream
        self.delay = float(delay)
        self.clock = clock
        self.done = 0
        self.start = None
        self._last_print = None
        self._printed = False
        self._quiet = False

    def __enter__(self) -> "Progress":
        if self.stream is None:
            self.stream = sys.stderr
        self._quiet = _quiet()
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.start = self.clock()
        return self

    def _line(self, now: float, final: str | None = None) -> str:
        elapsed = now - self.start
        if final is not None:
            return f"{self.label}: {final} after {_seconds(elapsed)}"
        if self.total:
            frac = min(self.done / self.total, 1.0)
            eta = elapsed * (1.0 - frac) / frac if frac > 0 else float("nan")
            eta_text = _seconds(eta) if frac > 0 else "?"
            return (
                f"{self.label}: {100 * frac:3.0f}% ({self.done}/{self.total}), "
                f"elapsed {_seconds(elapsed)}, ETA {eta_text}"
            )
        return f"{self.label}: {self.done} done, elapsed {_seconds(elapsed)}"

    def _emit(self, text: str, end: bool) -> None:
        if self._tty:
            self.stream.write("\r\x1b[K" + text + ("\n" if end else ""))
        else:
            self.stream.write(text + "\n")
        self.stream.flush()
        self._printed = True

    def advance(self, k: int = 1) -> None:
        """Record ``k`` more units done; print an update if due."""
        self.done += int(k)
        if self._quiet or self.start is None:
            return
        now = self.clock()
        if now - self.start < self.delay:
            return
        if self._last_print is not None and now - self._last_print < INTERVAL:
            return
        self._last_print = now
        self._emit(self._line(now), end=False)

    def __exit__(self, exc_type, exc, tb) -> None:
        if self._quiet:
            return
        now = self.clock()
        if not self._printed and now - self.start < self.delay:
            return
        if exc_type is None:
            count = f"{self.done}/{self.total}" if self.total else f"{self.done}"
            text = self._line(now, final=f"done ({count})")
        else:
            text = self._line(now, final=f"interrupted ({exc_type.__name__}) at {self.done}/{self.total}")
        self._emit(text, end=True)
