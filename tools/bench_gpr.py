"""FO-GPR vs scikit-learn vs standard GPR latency benchmark. See :mod:`rtdom.benchmarks.gpr`.

.venv/bin/python tools/bench_gpr.py --iterations 3000 --json out/bench_gpr.json
.venv/bin/python tools/bench_gpr.py --smoke            # seconds, for CI
"""

from __future__ import annotations

from rtdom.benchmarks.gpr import main

if __name__ == "__main__":
    raise SystemExit(main())
