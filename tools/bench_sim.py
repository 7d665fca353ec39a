"""Simulated-world benchmark (physics and RGB-D real-time factor). See :mod:`rtdom.benchmarks.sim`.

MUJOCO_GL=egl .venv/bin/python tools/bench_sim.py --seconds 20 --json out/bench_sim.json
"""

from __future__ import annotations

from rtdom.benchmarks.sim import main

if __name__ == "__main__":
    raise SystemExit(main())
