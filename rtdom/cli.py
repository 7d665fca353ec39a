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
from typing import NoReturn

from rtdom.config import Config, ConfigError, load

#: ``rtdom bench NAME`` → module in rtdom.benchmarks (each has ``main(argv) -> int``).
BENCHMARKS: dict[str, str] = {
    "kinematics": "rtdom.benchmarks.kinematics",
    "sim": "rtdom.benchmarks.sim",
    "gpr": "rtdom.benchmarks.gpr",
    "features": "rtdom.benchmarks.features",
    "channel": "rtdom.benchmarks.channel",
    "egm": "rtdom.benchmarks.egm",
    "forest": "rtdom.benchmarks.forest",
    "loop": "rtdom.benchmarks.loop",
}

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_CONFIG = 2
EXIT_REFUSED = 2  # rtdom robot: the controller refused, or did not answer


def _load_or_exit(path: str | None) -> Config:
    try:
        return load(path)
    except ConfigError as exc:
        print(f"rtdom: config error: {exc}", file=sys.stderr)
        raise SystemExit(EXIT_CONFIG) from None


def _cmd_demo(args: argparse.Namespace) -> int:
    cfg = _load_or_exit(args.config)
    from rtdom.tasks.demo import run_closed_loop_demo, run_demo

    if args.scripted:
        return run_demo(cfg, seconds=args.seconds or 8.0, out_dir=Path(args.out))
    return run_closed_loop_demo(cfg, seconds=args.seconds or 30.0, out_dir=Path(args.out))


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


def _setup_logging(verbose: bool = False) -> None:
    import logging

    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s: %(message)s",
    )
    if not verbose:  # PyOpenGL says at import, at INFO, that an optional speed-up is absent
        logging.getLogger("OpenGL").setLevel(logging.WARNING)


def _run_dir(cfg: Config, given: str | None) -> Path | None:
    if given:
        return Path(given)
    if not cfg.daemon.telemetry:
        return None
    import time as _time

    return Path(cfg.daemon.runs_dir) / _time.strftime("run-%Y%m%d-%H%M%S")


def _cmd_run(args: argparse.Namespace) -> int:
    cfg = _load_or_exit(args.config)
    _setup_logging(args.verbose)
    from rtdom.runtime.daemon import run_daemon

    return run_daemon(cfg, seconds=args.seconds, run_dir=_run_dir(cfg, args.run_dir))


def _cmd_servo(args: argparse.Namespace) -> int:
    cfg = _load_or_exit(args.config)
    _setup_logging(args.verbose)
    from rtdom.runtime.servo import run_servo

    return run_servo(cfg, seconds=args.seconds, stats_path=args.stats)


def _cmd_sim(args: argparse.Namespace) -> int:
    cfg = _load_or_exit(args.config)
    _setup_logging(args.verbose)
    from rtdom.runtime.sim_process import run_sim

    return run_sim(
        cfg,
        egm=args.egm,
        seconds=args.seconds,
        sensor_host=args.sensor_host,
        left_port=args.left_port,
        right_port=args.right_port,
        stats_path=args.stats,
        board_arm=args.board,
    )


def _cmd_perception(args: argparse.Namespace) -> int:
    cfg = _load_or_exit(args.config)
    _setup_logging(args.verbose)
    from rtdom.runtime.perception_process import run_perception

    return run_perception(cfg, seconds=args.seconds)


def _cmd_camera(args: argparse.Namespace) -> int:
    cfg = _load_or_exit(args.config)
    _setup_logging(args.verbose)
    from rtdom.runtime.camera_process import run_camera

    return run_camera(cfg, seconds=args.seconds)


def _cmd_credentials(args: argparse.Namespace) -> int:
    """``rtdom credentials init|path``: the deployment's Zenoh users file (rtdom.transport.auth)."""
    cfg = _load_or_exit(args.config)
    from rtdom.runtime.identity import IdentityError, robot_processes
    from rtdom.transport.auth import CredentialsError, DeploymentUsers, users_path

    try:
        path = users_path(cfg.zenoh.credentials_dir, cfg.robot)
        if args.action == "path":
            print(path)
            return EXIT_OK
        if path.exists() and not args.force:
            print(
                f"rtdom credentials: {path} exists already; --force makes new passwords (every "
                "process of the deployment, on every host, then needs the new file)",
                file=sys.stderr,
            )
            return EXIT_FAILURE
        held = robot_processes(cfg.robot)
        if held:
            who = ", ".join(f"{r.value} {h.describe()}" for r, h in held)
            print(
                f"rtdom credentials: robot {cfg.robot!r} is running on this host ({who}); "
                "stop it before replacing its users",
                file=sys.stderr,
            )
            return EXIT_FAILURE
        DeploymentUsers.create(path, replace=True)
    except (CredentialsError, IdentityError) as exc:
        print(f"rtdom credentials: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    print(f"wrote {path} (Zenoh users daemon, perception, sim and client; mode 0600)")
    return EXIT_OK


def _cmd_robot(args: argparse.Namespace) -> int:
    """``rtdom robot status|start|stop``: the YuMi controller over RWS (rtdom.hal.rws)."""
    cfg = _load_or_exit(args.config)
    from rtdom.hal.rws import RobotController, RobotRefused

    robot = RobotController(cfg.rws, cfg.egm.arms)
    try:
        if args.action == "status":
            print("\n".join(robot.status().lines()))
        else:
            print(robot.start() if args.action == "start" else robot.stop())
    except RobotRefused as exc:
        print(f"rtdom robot {args.action}: {exc}", file=sys.stderr)
        return EXIT_REFUSED
    return EXIT_OK


def _cmd_calibrate_camera(args: argparse.Namespace) -> int:
    """``rtdom calibrate camera``: eye-to-hand calibration, in-process on the simulated cell,
    or with ``--live`` on the running servo and camera (rtdom.tasks.calibration and
    rtdom.tasks.calibration_live)."""
    cfg = _load_or_exit(args.config)
    _setup_logging(False)
    import datetime

    import numpy as np

    from rtdom.hal.scene import TABLE_TOP_Z_M, BoardMount
    from rtdom.tasks.calibration import (
        CalibrationRefused,
        Rig,
        SimRig,
        calibrate_camera,
        pose_error,
        with_overrides,
        write_fragment,
    )
    from rtdom.tasks.calibration_live import LiveRig

    try:
        cal = with_overrides(cfg.calibration, arm=args.arm, poses=args.poses)
    except ConfigError as exc:
        print(f"rtdom: config error: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    base = Path(args.config).parent if args.config else Path()
    out = Path(args.out) if args.out else base / cal.fragment
    rig: Rig
    truth: np.ndarray | None = None
    try:
        if args.live:
            rig = LiveRig(cfg, cal.arm, settle_s=cal.settle_s)
        else:
            sim = SimRig(
                cfg.world,
                BoardMount(cal.board, cal.arm, cal.hang_m),
                cfg.servo.smoother,
                settle_s=cal.settle_s,
            )
            rig, truth = sim, sim.T_base_camera_truth
        try:
            result = calibrate_camera(
                rig,
                cal,
                envelope=cfg.envelope,
                ik=cfg.ik,
                table_z_base_m=TABLE_TOP_Z_M - cfg.world.robot_base_pos_m[2],
            )
        finally:
            rig.close()
    except CalibrationRefused as exc:
        print(f"rtdom calibrate camera: refused: {exc}", file=sys.stderr)
        return EXIT_FAILURE
    stamp = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    write_fragment(result, out, stamp=stamp)
    p = result.T_base_camera[:3, 3]
    where = "the running servo and camera" if args.live else "simulated cell"
    print(f"rtdom calibrate camera: {where}, {cal.arm} arm holds the board")
    print(f"  {result.summary()}")
    print(f"  T_base_camera position [m]: ({', '.join(f'{v:.4f}' for v in p)})")
    if truth is not None:
        dp, da = pose_error(result.T_base_camera, truth)
        print(
            f"  against the simulated camera's known pose: position error {1000.0 * dp:.3f} "
            f"mm, angle error {np.degrees(da):.4f} deg"
        )
    print(f'  wrote {out}; add  include = ["{out.name}"]  to the config')
    return EXIT_OK


def _parse_target(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.replace(" ", "").split(",") if v]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--target: not a comma-separated list of numbers: {text!r}"
        ) from None
    if not values:
        raise argparse.ArgumentTypeError("--target: empty")
    return values


def _cmd_goal(args: argparse.Namespace) -> int:
    cfg = _load_or_exit(args.config)
    from rtdom.runtime.client import send_goal

    return send_goal(
        cfg,
        targets=args.target,
        mode=args.mode,
        tolerance=args.tolerance,
        timeout_s=args.timeout,
        feature=args.feature,
        wait=args.wait,
        request_timeout_s=args.request_timeout,
    )


def _cmd_command(args: argparse.Namespace) -> int:
    cfg = _load_or_exit(args.config)
    from rtdom.runtime.client import send_command

    return send_command(cfg, args.name, request_timeout_s=args.request_timeout)


def _cmd_view(args: argparse.Namespace) -> int:
    cfg = _load_or_exit(args.config)
    from rtdom.runtime.client import view

    return view(cfg, host=args.host, port=args.port, record=args.record, seconds=args.seconds)


def _cmd_train(args: argparse.Namespace) -> int:
    if args.kind == "dictionary":
        from rtdom.tasks.recorder import main_build_dictionary

        return main_build_dictionary(list(args.rest))
    from rtdom.tasks.dagger import main_train

    return main_train(list(args.rest))


def _cmd_record(args: argparse.Namespace) -> int:
    from rtdom.tasks.recorder import run_record

    return run_record(args)


def _cmd_eval(args: argparse.Namespace) -> int:
    if args.kind == "control":
        from rtdom.tasks.eval_control import main as main_control

        return main_control(list(args.rest))
    if args.kind == "dictionary":
        from rtdom.tasks.eval_dictionary import main as main_dictionary

        return main_dictionary(list(args.rest))
    from rtdom.tasks.dagger import main_eval

    return main_eval(list(args.rest))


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
    demo.add_argument(
        "--seconds",
        type=float,
        default=None,
        help="time allowed to reach the goal [s] (default 30; scripted: simulated time, default 8)",
    )
    demo.add_argument(
        "--scripted",
        action="store_true",
        help="the first demo: lockstep, scripted stretch-and-relax through the IK, no controller",
    )
    demo.add_argument("--out", default="runs/demo", help="folder for the picture and summary")
    demo.set_defaults(func=_cmd_demo)

    run = sub.add_parser(
        "run", help="the controller daemon (30 Hz loop, Zenoh goals and telemetry)"
    )
    run.add_argument("--config", help="TOML config (default: embedded simulated world)")
    run.add_argument("--seconds", type=float, default=None, help="stop after this long [s]")
    run.add_argument(
        "--run-dir", default=None, help="run folder for recording.mcap (default: runs/run-<time>)"
    )
    run.add_argument("-v", "--verbose", action="store_true")
    run.set_defaults(func=_cmd_run)

    servo = sub.add_parser("servo", help="the servo process: Ruckig at the backend's rate")
    servo.add_argument("--config", help="TOML config")
    servo.add_argument("--seconds", type=float, default=None)
    servo.add_argument(
        "--stats",
        metavar="FILE",
        default=None,
        help="EGM backend: record a mark on each SIGUSR1, write reply latencies and counters "
        "to FILE (npz) at exit",
    )
    servo.add_argument("-v", "--verbose", action="store_true")
    servo.set_defaults(func=_cmd_servo)

    sim = sub.add_parser("sim", help="the simulated world process (MuJoCo), optionally behind EGM")
    sim.add_argument("--config", help="TOML config")
    sim.add_argument("--egm", action="store_true", help="play the YuMi controller over EGM (UDP)")
    sim.add_argument("--sensor-host", default=None, help="EGM sensor address (overrides config)")
    sim.add_argument(
        "--left-port", type=int, default=None, help="EGM left-arm port (overrides config)"
    )
    sim.add_argument(
        "--right-port", type=int, default=None, help="EGM right-arm port (overrides config)"
    )
    sim.add_argument("--seconds", type=float, default=None)
    sim.add_argument(
        "--stats",
        metavar="FILE",
        default=None,
        help="record statistics windows: each SIGUSR1 takes a mark of the counters; at exit "
        "the marks and the final counters are written to FILE as JSON",
    )
    sim.add_argument(
        "--board",
        choices=("left", "right"),
        default=None,
        help="that gripper holds the [calibration.board] ChArUco board (to try `rtdom "
        "calibrate camera --live` on the simulated cell; the object is not grasped)",
    )
    sim.add_argument("-v", "--verbose", action="store_true")
    sim.set_defaults(func=_cmd_sim)

    perc = sub.add_parser("perception", help="the perception process: frames in, features out")
    perc.add_argument("--config", help="TOML config")
    perc.add_argument("--seconds", type=float, default=None)
    perc.add_argument("-v", "--verbose", action="store_true")
    perc.set_defaults(func=_cmd_perception)

    camera = sub.add_parser(
        "camera", help="a RealSense D4xx (or a .bag recording) as the camera: frames over Zenoh"
    )
    camera.add_argument("--config", required=True, help="TOML config ([camera] section)")
    camera.add_argument("--seconds", type=float, default=None)
    camera.add_argument("-v", "--verbose", action="store_true")
    camera.set_defaults(func=_cmd_camera)

    goal = sub.add_parser("goal", help="send a goal to the daemon and print the reply")
    goal.add_argument(
        "--target",
        type=_parse_target,
        action="append",
        required=True,
        help="feature target, comma-separated; repeat for a set or a sequence",
    )
    goal.add_argument(
        "--mode",
        choices=("single", "set", "sequence"),
        default=None,
        help="default: single for one target, set for several",
    )
    goal.add_argument("--tolerance", type=float, required=True, help="reach radius (feature units)")
    goal.add_argument("--timeout", type=float, default=0.0, help="time allowed [s]; 0 = none")
    goal.add_argument("--feature", default=None, help="feature name (default: the config's)")
    goal.add_argument("--wait", action="store_true", help="wait until the goal is reached or ends")
    goal.add_argument("--request-timeout", type=float, default=3.0, help="reply timeout [s]")
    goal.add_argument("--config", help="TOML config")
    goal.set_defaults(func=_cmd_goal)

    status = sub.add_parser("status", help="print the daemon's status")
    status.add_argument("--config", help="TOML config")
    status.add_argument("--request-timeout", type=float, default=3.0, help="reply timeout [s]")
    status.set_defaults(func=_cmd_command, name="status")

    cmd = sub.add_parser("cmd", help="send a command to the daemon: start, stop, hold, reset")
    cmd.add_argument("name", choices=("start", "stop", "hold", "reset", "status"))
    cmd.add_argument("--config", help="TOML config")
    cmd.add_argument("--request-timeout", type=float, default=3.0, help="reply timeout [s]")
    cmd.set_defaults(func=_cmd_command)

    viewp = sub.add_parser(
        "view",
        help="live Foxglove view of the deployment (WebSocket server; read-only: never "
        "sends goals or commands)",
    )
    viewp.add_argument("--config", help="TOML config")
    viewp.add_argument(
        "--host", default=None, help="address to serve on (default: [view] host, loopback)"
    )
    viewp.add_argument("--port", type=int, default=None, help="port (default: [view] port, 8765)")
    viewp.add_argument(
        "--record", default=None, help="also write what is served (camera included) to this MCAP"
    )
    viewp.add_argument("--seconds", type=float, default=None, help="stop after S seconds")
    viewp.set_defaults(func=_cmd_view)

    creds = sub.add_parser(
        "credentials",
        help="the deployment's Zenoh users file: init makes it (mode 0600), path prints where",
    )
    creds.add_argument("action", choices=("init", "path"))
    creds.add_argument("--config", help="TOML config ([zenoh].credentials_dir and robot)")
    creds.add_argument(
        "--force", action="store_true", help="init: replace an existing file (new passwords)"
    )
    creds.set_defaults(func=_cmd_credentials)

    robot = sub.add_parser(
        "robot",
        help="the YuMi controller over RWS: status, start or stop the EGM routine (robot/rapid/)",
    )
    robot.add_argument("action", choices=("status", "start", "stop"))
    robot.add_argument("--config", help="TOML config ([rws] address and credentials)")
    robot.set_defaults(func=_cmd_robot)

    calib = sub.add_parser("calibrate", help="calibrations: the camera against the robot base")
    calsub = calib.add_subparsers(dest="calibrate_command", required=True)
    calcam = calsub.add_parser(
        "camera",
        help="eye-to-hand: a gripper shows a ChArUco board in N poses; writes a TOML fragment "
        "with [camera] position_base_m / quat_base_wxyz (simulated cell)",
    )
    calcam.add_argument("--config", help="TOML config ([calibration], [envelope], [ik], [world])")
    calcam.add_argument("--arm", choices=("left", "right"), help="the arm holding the board")
    calcam.add_argument("--poses", type=int, help="poses to visit ([calibration].poses)")
    calcam.add_argument(
        "--out", help="fragment to write (default: [calibration].fragment beside the config)"
    )
    calcam.add_argument(
        "--live",
        action="store_true",
        help="on the running deployment: the servo moves the arm, the camera process (or "
        "`rtdom sim --board ARM`) gives the images; the daemon must be stopped",
    )
    calcam.set_defaults(func=_cmd_calibrate_camera)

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
    lat.add_argument("run", help="run folder (holds recording.mcap)")
    lat.add_argument("--out", help="output folder (default: the run folder)")
    lat.set_defaults(func=_cmd_report_latency)

    train = sub.add_parser(
        "train",
        help="train an offline controller (forest: DAgger in the sim; dictionary: from a "
        "recording)",
    )
    train.add_argument("kind", choices=("forest", "dictionary"))
    train.add_argument(
        "rest",
        nargs=argparse.REMAINDER,
        help="forest: --task T --seed S -o MODEL ...; dictionary: RECORDING -o MODEL ...",
    )
    train.set_defaults(func=_cmd_train)
    from rtdom.tasks.recorder import RECORD_DESCRIPTION, add_record_arguments

    record = sub.add_parser(
        "record",
        help="record random end-effector motion in the sim (for the dictionary)",
        description=RECORD_DESCRIPTION,
    )
    add_record_arguments(record)
    record.set_defaults(func=_cmd_record)
    evaluate = sub.add_parser(
        "eval",
        help="evaluate: 'control' runs the paper's online-control suite; 'forest' a saved "
        "forest on fresh problems; 'dictionary' the visual-feedback-dictionary experiments "
        "(features table, sparsity figure)",
    )
    evaluate.add_argument("kind", choices=("control", "forest", "dictionary"))
    evaluate.add_argument(
        "rest",
        nargs=argparse.REMAINDER,
        help="control: --task T --controller C --seeds N ...; forest: MODEL --task T ...; "
        "dictionary: --task T --features F --seeds N ...",
    )
    evaluate.set_defaults(func=_cmd_eval)

    bench = sub.add_parser("bench", help="run a benchmark (same as tools/bench_NAME.py)")
    bench.add_argument("name", choices=sorted(BENCHMARKS))
    bench.add_argument("rest", nargs=argparse.REMAINDER, help="the benchmark's own flags")
    bench.set_defaults(func=_cmd_bench)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    rc: int = args.func(args)
    return rc


def entry(argv: Sequence[str] | None = None) -> NoReturn:
    """The process entry point (the ``rtdom`` console script, ``python -m rtdom.cli``): runs
    :func:`main` and exits with its status, the heap frozen first so that the interpreter's
    last collection does not delay the exit (:func:`rtdom.runtime.rt.freeze_for_exit`).
    """
    from rtdom.runtime.rt import freeze_for_exit

    rc = main(argv)
    freeze_for_exit()
    raise SystemExit(rc)


if __name__ == "__main__":  # pragma: no cover
    entry()
