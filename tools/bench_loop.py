"""The real deployment's 30 Hz loop: jitter, compute, feature-to-command latency, misses.

See :mod:`rtdom.benchmarks.loop`.

.venv/bin/python tools/bench_loop.py --seconds 600 --json out/bench_loop.json   # reported
.venv/bin/python tools/bench_loop.py --smoke                                   # CI, 10 s
"""

from __future__ import annotations

from rtdom.benchmarks.loop import main

if __name__ == "__main__":
    raise SystemExit(main())
