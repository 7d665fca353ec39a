"""Random-forest controller and visual feedback dictionary benchmark. See :mod:`rtdom.benchmarks.forest`.

.venv/bin/python tools/bench_forest.py --iterations 5000 --json out/bench_forest.json
.venv/bin/python tools/bench_forest.py --smoke            # seconds, for CI
"""

from __future__ import annotations

from rtdom.benchmarks.forest import main

if __name__ == "__main__":
    raise SystemExit(main())
