"""The ``rtdom`` command line.

Every command loads its config first (``--config FILE``; without it the embedded default, the
simulated world) and validates it completely before anything starts: a bad config prints one
line naming the file and the field and exits with status 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from pathlib import Path

from rtdom.config import Config, ConfigError, load

#: ``rtdom bench NAME`` → module in rtdom.benchmarks (each has ``main(argv) -> int``).
BENCHMARKS: dict[str, str] = {
    "kinematics": "rtdom.benchmarks.kinematics",
    "sim": "rtdom.benchmarks.sim",
    "gpr": "rtdom.benchmarks.gpr",
    "features": "rtdom.benchmarks.features",
    "channel": "rtdom.benchmarks.channel",
    "egm": "rtdom.benchmarks.egm",
}

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_CONFIG = 2


def _load_or_exit(path: str | None) -> Config:
    try:
        return load(path)
    except ConfigError as exc:
        print(f"rtdom: config error: {exc}", file=sys.stderr)
        raise SystemExit(EXIT_CONFIG) from None


def _cmd_demo(args: argparse.Namespace) -> int:
    cfg = _load_or_exit(args.config)
    from rtdom.runtime.demo import run_demo

    return run_demo(cfg, seconds=args.seconds, out_dir=Path(args.out))


def _cmd_model_export(args: argparse.Namespace) -> int:
    cfg = _load_or_exit(args.config)
    if args.format == "urdf":
        from rtdom.motion.description import urdf_xml

        text = urdf_xml()
    else:
        from rtdom.hal.scene import build_scene_xml

        text = build_scene_xml(cfg.world)
    out = Path(args.output)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text, encoding="utf-8")
    print(f"wrote {args.format.upper()} to {out}")
    return EXIT_OK


def _cmd_config_check(args: argparse.Namespace) -> int:
    for path in args.files:
        _load_or_exit(path)
        print(f"{path}: ok")
    return EXIT_OK


def _cmd_config_show(args: argparse.Namespace) -> int:
    import tomli_w

    from rtdom.schema import to_dict

    cfg = _load_or_exit(args.config)
    sys.stdout.write(tomli_w.dumps(to_dict(cfg)))
    return EXIT_OK


def _cmd_report_latency(args: argparse.Namespace) -> int:
    from rtdom.runtime.report import format_table, write_report

    try:
        metrics = write_report(args.run, args.out)
    except (FileNotFoundError, ValueError) as exc:
        print(f"rtdom report: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    out = Path(args.out or args.run)
    print(f"latency report for {args.run}")
    print(format_table(metrics))
    print(
        f"wrote {out / 'latency.html'} (plots: jitter_hist.png, stage_latency.png, compute_error.png)"
    )
    return EXIT_OK


def _cmd_bench(args: argparse.Namespace) -> int:
    module = importlib.import_module(BENCHMARKS[args.name])
    rc: int = module.main(list(args.rest))
    return rc


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rtdom",
        description="Real-time shape controller for deformable objects on a dual-arm ABB YuMi.",
    )
    sub = p.add_subparsers(dest="command", required=True)

    demo = sub.add_parser("demo", help="run the simulated demo (the README's `make demo`)")
    demo.add_argument("--config", help="TOML config (default: embedded simulated world)")
    demo.add_argument("--seconds", type=float, default=8.0, help="simulated time [s]")
    demo.add_argument("--out", default="runs/demo", help="folder for the picture and summary")
    demo.set_defaults(func=_cmd_demo)

    model = sub.add_parser("model", help="robot and scene models")
    msub = model.add_subparsers(dest="model_command", required=True)
    export = msub.add_parser("export", help="write the robot URDF or the full scene MJCF")
    export.add_argument("--format", choices=("urdf", "mjcf"), required=True)
    export.add_argument("-o", "--output", required=True, help="output file")
    export.add_argument("--config", help="TOML config (selects the scene's object)")
    export.set_defaults(func=_cmd_model_export)

    config = sub.add_parser("config", help="check or show configs")
    csub = config.add_subparsers(dest="config_command", required=True)
    check = csub.add_parser("check", help="load and validate TOML files")
    check.add_argument("files", nargs="+")
    check.set_defaults(func=_cmd_config_check)
    show = csub.add_parser("show", help="print the effective config as TOML")
    show.add_argument("--config", help="TOML config (default: embedded)")
    show.set_defaults(func=_cmd_config_show)

    report = sub.add_parser("report", help="reports from recorded runs")
    rsub = report.add_subparsers(dest="report_command", required=True)
    lat = rsub.add_parser("latency", help="HTML page, PNG plots and p50/p99/max table of a run")
    lat.add_argument("run", help="run folder (holds telemetry.json and telemetry.bin)")
    lat.add_argument("--out", help="output folder (default: the run folder)")
    lat.set_defaults(func=_cmd_report_latency)

    bench = sub.add_parser("bench", help="run a benchmark (same as tools/bench_NAME.py)")
    bench.add_argument("name", choices=sorted(BENCHMARKS))
    bench.add_argument("rest", nargs=argparse.REMAINDER, help="the benchmark's own flags")
    bench.set_defaults(func=_cmd_bench)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    rc: int = args.func(args)
    return rc


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
