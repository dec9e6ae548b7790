"""The benchmark of one split (``rgm-benchmark``): build a :class:`BenchmarkRequest`, pass it to
:func:`run_benchmark`.

    run.py      the request, the run's identities, the out folder's lock, the summary
    cache.py    stage 1: the network on each pair into <out>/cache/ (RGM methods)
    rows.py     stage 2: the rows, from the cache (RGM) or the fragments (FPFH), into pairs.jsonl
    context.py  what both stages share: the run, its records and their files
"""
from rgm_scene.benchmark.cache import cache_path
from rgm_scene.benchmark.context import BenchmarkRun, benchmark_records, load_pair, read_rows, results_dir
from rgm_scene.benchmark.run import BenchmarkRequest, run_benchmark

__all__ = ["BenchmarkRequest", "BenchmarkRun", "benchmark_records", "cache_path", "load_pair", "read_rows",
           "results_dir", "run_benchmark"]
