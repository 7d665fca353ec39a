"""Transport latency benchmark (shm seqlock channel, Zenoh loopback); see rtdom.benchmarks.channel.

.venv/bin/python tools/bench_channel.py --iterations 2000 --json out/bench/channel.json
"""

from rtdom.benchmarks.channel import main

if __name__ == "__main__":
    raise SystemExit(main())
