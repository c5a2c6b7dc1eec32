"""The progress reporter is silent for short work and informative for long work."""

import io

from mjbem.progress import Progress


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def _run(monkeypatch, step, quiet=False, n=10):
    if quiet:
        monkeypatch.setenv("MJBEM_QUIET", "1")
    else:
        monkeypatch.delenv("MJBEM_QUIET", raising=False)
    clock, out = FakeClock(), io.StringIO()
    with Progress("assembly", total=n, stream=out, delay=2.0, clock=clock) as bar:
        for _ in range(n):
            clock.t += step
            bar.advance()
    return out.getvalue()


def test_silent_when_short(monkeypatch):
    assert _run(monkeypatch, step=0.1) == ""  # 1 s of work < 2 s delay


def test_reports_when_long(monkeypatch):
    text = _run(monkeypatch, step=0.4)  # 4 s of work, updates from 2 s on, >= 0.5 s apart
    lines = text.splitlines()
    assert lines[-1] == "assembly: done (10/10) after 4.0 s"
    updates = lines[:-1]
    assert 2 <= len(updates) <= 5
    assert updates[0].startswith("assembly:  50% (5/10), elapsed 2.0 s, ETA 2.0 s")


def test_quiet_env(monkeypatch):
    assert _run(monkeypatch, step=0.4, quiet=True) == ""


def test_interrupted(monkeypatch):
    monkeypatch.delenv("MJBEM_QUIET", raising=False)
    clock, out = FakeClock(), io.StringIO()
    try:
        with Progress("solve", total=4, stream=out, clock=clock) as bar:
            clock.t = 3.0
            bar.advance()
            raise KeyboardInterrupt
    except KeyboardInterrupt:
        pass
    assert "solve: interrupted (KeyboardInterrupt) at 1/4 after 3.0 s" in out.getvalue()
