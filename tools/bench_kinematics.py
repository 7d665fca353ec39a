"""YuMi FK / Jacobian / IK latency benchmark. See :mod:`rtdom.benchmarks.kinematics`.

.venv/bin/python tools/bench_kinematics.py --iterations 2000 --json out/bench_kinematics.json
"""

from __future__ import annotations

from rtdom.benchmarks.kinematics import main

if __name__ == "__main__":
    raise SystemExit(main())
