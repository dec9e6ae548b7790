"""Benchmark scripts (run them as files: ``python benchmarks/<name>.py``); a package only so that
they share ``benchmarks._common``. Not installed with the project."""
