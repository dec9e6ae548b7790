"""The benchmark of one split (``rgm-benchmark``): build a :class:`BenchmarkRequest`, pass it to
:func:`run_benchmark`.

    run.py      the request, the run's identities, the out folder's lock, the summary
    cache.py    stage 1: the network on each pair into <out>/cache/ (RGM methods)
    rows.py     stage 2: the rows, from the cache (RGM) or the fragments (FPFH), into pairs.jsonl
    context.py  what both stages share: the run, its records and their files
    per_scene.py  one run scored by several checkpoints, each scene by the one that never saw it
"""
from rgm_scene.benchmark.cache import cache_path
from rgm_scene.benchmark.context import BenchmarkRun, benchmark_records, load_pair, read_rows, results_dir
from rgm_scene.benchmark.run import BenchmarkRequest, run_benchmark
from rgm_scene.benchmark.per_scene import assign_checkpoints, run_per_scene_checkpoints

__all__ = ["BenchmarkRequest", "BenchmarkRun", "assign_checkpoints", "run_per_scene_checkpoints", "benchmark_records", "cache_path", "load_pair", "read_rows",
           "results_dir", "run_benchmark"]
