"""Benchmarks for ``make bench``: each ``bench_*.py`` module has ``run() -> list[dict]``."""

# Imported before any benchmark imports numpy, so the benchmarks run with the controller's
# BLAS settings (one OpenBLAS thread, see controller/__init__.py), as `headsync` does.
import headsync.controller  # noqa: F401
