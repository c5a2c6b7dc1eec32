"""Benchmarks: ``python -m mjbem.bench <name>``. Timings, not tests; the README quotes their output."""
