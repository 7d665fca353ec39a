"""Per-frame latency of the perception feature extractors at 640x480 (see rtdom.benchmarks.features)."""

from rtdom.benchmarks.features import main

if __name__ == "__main__":
    raise SystemExit(main())
