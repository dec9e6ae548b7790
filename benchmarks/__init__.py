"""Benchmark scripts, run from the checkout as ``python -m benchmarks.<name>``; a package so that
they share ``benchmarks._common`` and import each other. Not installed with the project."""
