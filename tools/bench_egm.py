"""EGM reply latency benchmark (see rtdom/benchmarks/egm.py): --seconds S, --json PATH."""

from rtdom.benchmarks.egm import main

if __name__ == "__main__":
    raise SystemExit(main())
