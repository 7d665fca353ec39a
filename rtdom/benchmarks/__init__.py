"""Benchmarks. Each module has ``main(argv) -> int``; ``tools/bench_*.py`` and ``rtdom bench``
call them. Conventions (DESIGN.md): ``--json PATH``, a size flag, a printed table, the same
figures as JSON, exit 0 when the benchmark ran (benchmarks report, they do not pass or fail).
"""
