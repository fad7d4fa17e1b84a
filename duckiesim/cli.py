"""The ``duckiesim`` command line: parses arguments and calls one library function per command.

A user's mistake exits with status 2 and one line ``duckiesim: error: <what, where>``.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import os
import re
import sys
from pathlib import Path

from duckiesim import interrupts
from duckiesim.errors import ConfigError, DuckiesimError, caused_by_interrupt

EXIT_USAGE = 2


class _Parser(argparse.ArgumentParser):
    def parse_known_args(self, args=None, namespace=None):
        words = sys.argv[1:] if args is None else list(args)
        return super().parse_known_args(_glue_pose_values(words), namespace)

    def error(self, message: str):  # one line, no usage block: scripts parse it
        message = re.sub(r"'([^']{60})[^']{20,}'", r"'\1...'", " ".join(message.split()))  # a huge value, cut
        command = self.prog.split(" ", 1)[1] if " " in self.prog else ""
        raise DuckiesimError(f"{command}: {message}" if command else message)


# A pose value may start with '-' (``--start -1,2,0``), which argparse takes for an option (only a
# bare number "looks negative" to it): the word after a pose option is glued to it first
# (``--start=-1,2,0``), so any value, -inf and -nan included, reaches _pose and its clear message.
POSE_OPTIONS = ("--start", "--initial-pose")


def _glue_pose_values(argv: list[str]) -> list[str]:
    glued, words = [], iter(argv)
    for word in words:
        if word == "--":
            glued += [word, *words]
            break
        value = next(words, None) if word in POSE_OPTIONS else None
        if value is None:
            glued.append(word)
        elif value.startswith("--"):  # a missing value: argparse says so
            glued += [word, value]
        else:
            glued.append(f"{word}={value}")
    return glued


def _numbers(text: str, names: str, finite: bool = True) -> tuple[float, ...]:
    """``names`` (e.g. "X,Y,YAW") numbers, comma-separated, finite unless told otherwise."""
    parts, count = text.split(","), len(names.split(","))
    words = {2: "two", 3: "three"}[count]
    try:
        if len(parts) != count:
            raise ValueError
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {names} ({words} numbers), got {text!r}") from None
    if finite and not all(math.isfinite(value) for value in values):
        raise argparse.ArgumentTypeError(f"expected {names} ({words} finite numbers), got {text!r}")
    return values


def _pose(text: str) -> tuple[float, float, float]:
    return _numbers(text, "X,Y,YAW")


def _point(text: str) -> tuple[float, float]:
    return _numbers(text, "X,Y")


def _pose_or_unknown(text: str):
    return "unknown" if text == "unknown" else _pose(text)


def _name_value(text: str) -> tuple[str, str]:
    """NAME=VALUE, or ROS's NAME:=VALUE."""
    name, _, value = text.partition(":=") if ":=" in text.split("=", 1)[0] + "=" else text.partition("=")
    if not _ or not name:
        raise argparse.ArgumentTypeError(f"expected NAME=VALUE, got {text!r}")
    return name, value


def _robot_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--arg", dest="robot_args", action="append", type=_name_value, default=None,
                        metavar="NAME=VALUE", help="xacro argument (repeatable)")
    parser.add_argument("--package", dest="packages", action="append", type=_name_value, default=None,
                        metavar="NAME=DIR", help="resolve $(find NAME) and package://NAME/ to DIR (repeatable)")
    parser.add_argument("--laser", default=None, metavar="NAME",
                        help="of a robot with several ray sensors: this one (sensor or link name)")


def _sensor_profile_option(parser: argparse.ArgumentParser) -> None:
    from duckiesim.laser_effects import PROFILES

    parser.add_argument("--sensor-profile", default=None, choices=list(PROFILES), metavar="NAME",
                        help=f"a named laser: {' | '.join(PROFILES)} (default ideal: the robot's own description, "
                             "no effects); laser_effects in --config tunes its effects")


def _log_options(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("ROS bags")
    group.add_argument("--scan-topic", default=None, help="the LaserScan topic (default: the bag's only one)")
    group.add_argument("--odom-topic", default=None, help="the Odometry topic, or tf (default: the bag's only one)")
    group.add_argument("--odom-frame", default=None, help="odometry from tf: this frame (default odom)")
    group.add_argument("--base-frame", default=None, help="... to this one (default base_link)")


def _workers(text: str) -> int:
    from duckiesim import limits

    try:
        count = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if not 1 <= count <= limits.MAX_WORKERS:
        raise argparse.ArgumentTypeError(f"{count} is not from 1 to {limits.MAX_WORKERS}")
    return count


def _port(text: str) -> int:
    from duckiesim.webview import port_number

    return port_number(text)


def _stddev_pair(text: str) -> tuple[float, float]:
    return _numbers(text, "M,DEG", finite=False)  # the replay checks the values, naming its option


def _localizer_names() -> list[str]:
    from duckiesim.localization import registry

    return [registry.NONE, *registry.available()]


def _build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="duckiesim", description="MuJoCo testbed for 2D-laser localization against ground truth.")
    parser.add_argument("-v", "--verbose", action="store_true", help="log more")
    commands = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    urdf = commands.add_parser("urdf", help="expand a xacro robot description to URDF")
    urdf.add_argument("xacro", nargs="?", default=None, help="xacro or URDF file (default: shipped mybot)")
    urdf.add_argument("-o", "--output", default=None, help="write here instead of standard output")
    urdf.add_argument("--summary", action="store_true", help="print what duckiesim reads from it instead (as robots)")
    _robot_options(urdf)

    robots = commands.add_parser("robots", help="what duckiesim reads from robot descriptions: wheels, laser, fixes")
    robots.add_argument("xacro", nargs="*", default=None, help="xacro or URDF files (default: the shipped robots)")
    _robot_options(robots)

    run = commands.add_parser("run", help="simulate, localize and write results")
    run.add_argument("--config", default=None, help="YAML run configuration (options below override it)")
    run.add_argument("--world", default=None, help="shipped world name, MJCF file or ROS map yaml")
    run.add_argument("--robot", default=None, help="robot xacro (default: shipped mybot)")
    run.add_argument("--map", default=None, help="ROS map yaml for the localizer (default: the world's)")
    drivers = run.add_mutually_exclusive_group()
    drivers.add_argument("--trajectory", default=None, help="square | figure8 | explore | route | waypoint file")
    drivers.add_argument("--teleop", action="store_const", const=True, default=None, help="drive with the keyboard")
    drivers.add_argument("--goal", type=_point, default=None, metavar="X,Y",
                         help="drive to this point on a path planned for the robot")
    run.add_argument("--duration", type=float, default=None, help="simulated seconds (default 60)")
    run.add_argument("--seed", type=int, default=None, help="seed of the run's one random generator")
    run.add_argument("--start", type=_pose, default=None, metavar="X,Y,YAW", help="true start pose")
    run.add_argument("--localizer", default=None, metavar="NAME|module:Class",
                     help=f"{' | '.join(_localizer_names())} (default ekf-icp), or a plug-in's module:Class")
    run.add_argument("--initial-pose", type=_pose_or_unknown, default=None, metavar="X,Y,YAW|unknown",
                     help="start pose told to the localizer (default: the true start; unknown: no prior)")
    run.add_argument("--save-scans", action="store_const", const=True, default=None, help="write scans.npz")
    run.add_argument("--out", default=None, help="folder for the result files")
    run.add_argument("--overwrite", action="store_true", help="replace a previous run's results in --out")
    run.add_argument("--bag", default=None, metavar="DIR",
                     help="also write a ROS 2 bag (MCAP) there: scan, odom, tf, map, ground truth, estimate, clock "
                          "(a new folder: never overwritten)")
    views = run.add_mutually_exclusive_group()
    views.add_argument("--rrd", default=None, help="write a rerun recording")
    views.add_argument("--spawn", action="store_true", help="stream to a rerun viewer")
    run.add_argument("--web", nargs="?", const="", default=None, metavar="[ADDRESS:]PORT",
                     help="stream to rerun's web viewer, served on ADDRESS (default 127.0.0.1) and PORT (default "
                          "9090; the data on PORT + 1); prints the URL to open; a finished run keeps serving until "
                          "Ctrl-C; with --rrd, writes the file too")
    run.add_argument("--no-progress", action="store_true", help="no progress bar")
    _robot_options(run)
    _sensor_profile_option(run)

    mapping = commands.add_parser("map", help="drive a world and build its ROS map (pgm + yaml)")
    mapping.add_argument("--config", default=None,
                         help="YAML run configuration; its mapping section tunes the map (options below override it)")
    mapping.add_argument("--world", default=None, help="shipped world name or MJCF file (default: default)")
    mapping.add_argument("--start", type=_pose, default=None, metavar="X,Y,YAW", help="true start pose")
    map_drivers = mapping.add_mutually_exclusive_group()
    map_drivers.add_argument("--trajectory", default=None, help="explore (default) | square | figure8 | waypoint file")
    map_drivers.add_argument("--teleop", action="store_const", const=True, default=None, help="drive with the keyboard")
    mapping.add_argument("--duration", type=float, default=None, help="simulated seconds (default 120)")
    mapping.add_argument("--resolution", type=float, default=None, help="cell size in m (default 0.02; 0.05 with --log)")
    mapping.add_argument("--poses", default=None, metavar="slam|truth|REF",
                         help="scan-matching front end (default) or the true poses (a reference map); with --log: "
                              "a reference to place the scans at (a corrected CARMEN log or a TUM file; default: "
                              "the front end driven by the log)")
    mapping.add_argument("--robot", default=None, help="robot xacro (default: shipped mybot)")
    _robot_options(mapping)
    _sensor_profile_option(mapping)
    mapping.add_argument("--seed", type=int, default=None)
    mapping.add_argument("--out", required=True, metavar="PREFIX", help="writes PREFIX.pgm/.yaml/.tum/.json")
    mapping.add_argument("--bag", default=None, metavar="DIR",
                         help="also write a ROS 2 bag (MCAP) of the mapping run there: /estimate the front end's "
                              "poses, /map the map built (a new folder: never overwritten)")
    mapping.add_argument("--rrd", default=None, metavar="FILE",
                         help="write a rerun recording of the pose graph as it grows: nodes, loop closures, the map")
    mapping.add_argument("--no-progress", action="store_true")
    mapping.add_argument("--log", default=None, metavar="SOURCE",
                         help="map a recorded log (CARMEN .log/.gz/.xz, ROS 1 .bag, ROS 2 bag folder) instead of a "
                              "world; returns beyond 15 m only clear")
    mapping.add_argument("--scans", choices=("all", "even", "odd"), default=None,
                         help="with --log: only the scans whose reference pose index is even / odd (a held-out "
                              "replay scores the others: replay --score-on)")
    mapping.add_argument("--relations", default=None, metavar="FILE",
                         help="with --log: score the map's poses on these relations (into PREFIX.json)")
    mapping.add_argument("--first-scans", type=int, default=None, metavar="N", help="with --log: the log's first N scans")
    mapping.add_argument("--every", type=int, default=None, metavar="N", help="with --log: every N-th scan")
    _log_options(mapping)

    replaying = commands.add_parser("replay", help="localize on a recorded log, scored against a reference")
    replaying.add_argument("source", nargs="?", default=None, metavar="SOURCE",
                           help="CARMEN log (.log/.gz/.xz), ROS 1 .bag, ROS 2 bag folder (.mcap/.db3)")
    replaying.add_argument("--map", default=None, metavar="MAP.yaml", help="ROS map yaml to localize in (required)")
    replaying.add_argument("--reference", default=None, metavar="REF",
                           help="reference poses: a corrected CARMEN log (matched by identical ranges) or a TUM file "
                                "(by stamps)")
    replaying.add_argument("--relations", default=None, metavar="FILE",
                           help="relations (t1 t2 x y z roll pitch yaw) to score the estimate and the reference on")
    replaying.add_argument("--localizer", default=None, metavar="NAME|module:Class",
                           help=f"{' | '.join(_localizer_names()[1:])} (default ekf-icp), or a plug-in's module:Class")
    replaying.add_argument("--config", default=None, help="YAML configuration (a replay's config.yaml; options "
                                                          "override it)")
    replaying.add_argument("--initial-pose", type=_pose_or_unknown, default=None, metavar="X,Y,YAW|unknown",
                           help="start pose told to the localizer (default: the reference's at the first scan, "
                                "else unknown)")
    replaying.add_argument("--seed", type=int, default=None, help="seed of the localizer's random generator")
    replaying.add_argument("--every", type=int, default=None, metavar="N", help="replay every N-th scan (default 1)")
    replaying.add_argument("--first-scans", type=int, default=None, metavar="N", help="replay the log's first N scans")
    replaying.add_argument("--score-on", choices=("all", "even", "odd"), default=None,
                           help="score only the reference poses of that index parity (held out from a map built "
                                "with map --scans)")
    replaying.add_argument("--reference-stddev", type=_stddev_pair, default=None, metavar="M,DEG",
                           help="the reference's own 1-sigma error, added to the covariance for the NEES "
                                "(default 0.02,0.5: a GMapping solution)")
    replaying.add_argument("--reference-tolerance", type=float, default=None, metavar="S",
                           help="matching a reference by stamps: within this (default 0.01 s)")
    replaying.add_argument("--out", default=None, help="folder for the result files")
    replaying.add_argument("--overwrite", action="store_true", help="replace previous results in --out")
    replaying.add_argument("--bag", default=None, metavar="DIR",
                           help="also write a ROS 2 bag (MCAP) of the replay there (a new folder: never overwritten)")
    replaying.add_argument("--rrd", default=None, help="write a rerun recording")
    replaying.add_argument("--no-progress", action="store_true", help="no progress bar")
    _log_options(replaying)

    experiment = commands.add_parser("experiment", help="run a scenario (or all) and summarize it")
    experiment.add_argument("name", nargs="?", default=None, help="scenario name, file, or 'all'")
    experiment.add_argument("--list", action="store_true", help="list the scenarios")
    experiment.add_argument("--out", default="out/experiments", help="output folder (default out/experiments)")
    experiment.add_argument("--no-progress", action="store_true")
    experiment.add_argument("--workers", type=_workers, default=None, metavar="N",
                            help="runs in N worker processes at once (default: every core; 1: one after another, "
                                 "in this process)")
    experiment.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                            help="run on a Ray cluster (ADDRESS: its head, as ray start printed it; none: "
                                 "RAY_ADDRESS or a local one); needs the ray extra")
    experiment.add_argument("--fresh", action="store_true",
                            help="rerun every run (by default runs whose files are whole from the same settings "
                                 "are kept)")

    view = commands.add_parser("view", help="serve rerun's web viewer for a recording (no display needed)")
    view.add_argument("source", metavar="RUN_DIR|FILE.rrd", help="a run's --out folder (the .rrd in it) or a recording")
    view.add_argument("--port", type=_port, default=None,
                      help="the viewer's page on this port (default 9090; 0: a free one)")
    view.add_argument("--grpc-port", type=_port, default=None, help="the data on this port (default: --port + 1)")
    view.add_argument("--bind", default=None, metavar="ADDRESS",
                      help="listen on this address only (default 127.0.0.1: this machine; 0.0.0.0: every interface)")

    calibrate = commands.add_parser("calibrate", help="the simulated laser against a real log at the same poses: "
                                                      "residuals, return rates, a fit of the static effects")
    calibrate.add_argument("--log", required=True, help="the raw log (CARMEN .log/.gz/.xz)")
    calibrate.add_argument("--reference", required=True, help="its corrected poses (e.g. intel.gfs.log.xz)")
    calibrate.add_argument("--map", required=True, help="a map of the place (duckiesim map --log ... --poses ...)")
    calibrate.add_argument("--out", required=True, metavar="PREFIX", help="writes PREFIX.png and PREFIX.md")
    calibrate.add_argument("--every", type=_workers_like_count, default=1, help="every n-th reference pose (default 1)")
    calibrate.add_argument("--seed", type=int, default=0)
    calibrate.add_argument("--rounds", type=_workers_like_count, default=6, help="rounds of the fit's search")
    calibrate.add_argument("--no-refine", action="store_true", help="keep the reference poses as they are")
    calibrate.add_argument("--compare-run", default=None, metavar="RUN_DIR",
                           help="a duckiesim run (say, along the log's reference: --trajectory REF) whose odometry "
                                "errors go beside the log's")

    bench = commands.add_parser("bench", help="measure speed ratios in one process")
    bench.add_argument("--json", default=None, help="also write the figures as JSON")
    bench.add_argument("--quick", action="store_true", help="fewer repetitions (for tests)")
    return parser


def _cmd_urdf(args) -> int:
    from duckiesim import outputs, resources
    from duckiesim.robot import expand_xacro, parse_urdf

    path = Path(args.xacro) if args.xacro else resources.default_robot()
    if args.output:
        from duckiesim.paths import check_out_file

        check_out_file(args.output, "-o")
    urdf = expand_xacro(path, dict(args.robot_args or []), {k: Path(v) for k, v in (args.packages or [])})
    robot = parse_urdf(urdf, str(path), laser=args.laser)  # the same checks as a run, so a bad robot fails here too
    if args.summary:
        from duckiesim.robot_summary import summary
        from duckiesim.world import check_robot

        check_robot(robot)
        text = summary(robot)
        if args.output:
            outputs.atomic_write_text(args.output, text)
        else:
            sys.stdout.write(text)
        return 0
    if args.output:
        outputs.atomic_write_text(args.output, urdf)
    else:
        sys.stdout.write(urdf)
    return 0


def _cmd_robots(args) -> int:
    from duckiesim import resources
    from duckiesim.robot import load_robot
    from duckiesim.robot_summary import summary

    paths = [Path(p) for p in args.xacro] if args.xacro else [resources.default_robot()]
    packages = {k: Path(v) for k, v in (args.packages or [])}
    from duckiesim.world import check_robot

    robots = [load_robot(path, dict(args.robot_args or []), packages, args.laser) for path in paths]
    for robot in robots:
        check_robot(robot)  # what a run would refuse, refused here too
    sys.stdout.write("\n".join(summary(robot) for robot in robots))  # every one read before any is printed
    return 0


RUN_OPTIONS = ("world", "robot", "map", "trajectory", "teleop", "duration", "seed", "start", "localizer",
               "initial_pose", "save_scans", "laser", "goal", "sensor_profile")
MAP_DEFAULTS = {"trajectory": "explore", "duration": 120.0}  # a map drives its world's exploration


def _run_config(args, defaults: dict | None = None):
    """The configuration file (if any), then the options given; ``defaults`` apply where neither says."""
    from duckiesim import config as configuration

    data = configuration.load_yaml(Path(args.config)) if args.config else {}
    data = {**(defaults or {}), **data}
    base = configuration.from_dict(configuration.RunConfig, data, args.config or "defaults")
    overrides, names = {}, {}  # converted and checked as a file's values are, named by their option
    for key in RUN_OPTIONS:
        value = getattr(args, key, None)
        if value is not None:
            overrides[key], names[key] = value, "--" + key.replace("_", "-")
    mapping = {key: getattr(args, key) for key in ("resolution", "poses") if getattr(args, key, None) is not None}
    if mapping:
        overrides["mapping"], names["mapping"] = mapping, "/".join(f"--{key}" for key in mapping)
    if getattr(args, "robot_args", None):
        overrides["robot_args"], names["robot_args"] = {**base.robot_args, **dict(args.robot_args)}, "--arg"
    if getattr(args, "packages", None):
        overrides["packages"], names["packages"] = {**base.packages, **dict(args.packages)}, "--package"
    return configuration.override(base, overrides, names)


def _cmd_run(args) -> int:
    with contextlib.ExitStack() as serving:  # a web viewer (--web) lives until the command ends
        return _run(args, serving)


def _run(args, serving: contextlib.ExitStack) -> int:
    from duckiesim import paths
    from duckiesim.runner import prepare, run_setup
    from duckiesim.viz import RerunViz

    config = _run_config(args)
    if args.out:  # every output checked, and the whole run built once, before any file is made
        paths.check_out_dir(args.out, "--out")
    if args.rrd:
        paths.check_out_file(args.rrd, "--rrd")
    if args.bag:
        from duckiesim.bagwriter import check_bag_path

        check_bag_path(args.bag)
    web = _web_address(args)  # None without --web
    driver = None
    if config.teleop:
        from duckiesim.teleop import KeyboardTeleop

        driver = KeyboardTeleop()
    try:
        setup = prepare(config, driver)  # every fault found before the recording is opened
        server = _web_viewer(web, serving) if web else None
        viz = (RerunViz(Path(args.rrd) if args.rrd else None, web_url=server.address.sdk_url) if server
               else RerunViz(Path(args.rrd)) if args.rrd else RerunViz(spawn=True) if args.spawn else None)
        result = run_setup(setup, Path(args.out) if args.out else None, viz,
                           progress=not (args.no_progress or config.teleop), realtime=config.teleop,
                           overwrite=args.overwrite, bag=Path(args.bag) if args.bag else None)
    finally:
        if driver is not None:
            driver.close()
    _print_summary(result)
    if result.interrupted:
        where = f"; the files of the part that ran are in {result.out}" if result.out else ""
        print(f"duckiesim: interrupted at {result.metrics['sim_seconds']:.2f} s simulated{where}", file=sys.stderr)
        return interrupts.exit_status()
    if server is not None:
        from duckiesim.webview import serve_after_run

        serve_after_run(server)  # until Ctrl-C: the run is whole, so its status stays 0
    return 0


def _web_address(args):
    """``run --web``'s address, checked (and its ports free) before any work; None without --web."""
    if args.web is None:
        return None
    if args.spawn:
        raise DuckiesimError("run: --web and --spawn: choose one viewer")
    from duckiesim.webview import parse_web_option, web_address

    bind, port = parse_web_option(args.web) if args.web else (None, None)
    return web_address(bind, port, None, "run", ("--web", "--web", "--web"))


def _web_viewer(address, serving: contextlib.ExitStack):
    from duckiesim.webview import WebViewer

    viewer = serving.enter_context(WebViewer(address))  # listening when it returns
    print(viewer.url, flush=True)  # the one line on standard output: what to open
    print(f"duckiesim: open {viewer.url} in a browser to watch the run (the page on port {address.port}, its data on "
          f"{address.grpc_port})", file=sys.stderr, flush=True)
    return viewer


def _print_summary(result) -> None:
    metrics = result.metrics
    parts = [f"{metrics['sim_seconds']:.1f} s simulated in {metrics['wall_seconds']:.1f} s "
             f"({metrics['realtime_factor'] or 0:.0f}x realtime)"]
    if "odometry_drift_m" in metrics:
        parts.append(f"odometry drift {100 * metrics['odometry_drift_m']:.1f} cm")
    if "ate_rmse_m" in metrics:
        parts.append(f"ATE {100 * metrics['ate_rmse_m']:.2f} cm (max {100 * metrics['ate_max_m']:.2f} cm), "
                     f"yaw RMSE {metrics['yaw_rmse_deg']:.2f} deg, NEES {metrics['nees_mean']:.2f}")
    if result.out:
        parts.append(f"results in {result.out}")
    print("; ".join(parts), file=sys.stderr)
    if metrics.get("collisions"):
        print(f"duckiesim: warning: the robot touched obstacles {metrics['collisions']} time(s), "
              f"{metrics['collision_s']:.2f} s in all; first '{metrics['first_collision_obstacle']}' at "
              f"{metrics['first_collision_s']:.2f} s" + ("; the run stopped there (on_collision: stop; continue "
                                                         "drives on)" if metrics.get("ended_by_collision") else ""),
              file=sys.stderr)
    elif metrics.get("ended_early") and not result.interrupted:
        from duckiesim.trajectories import RECORDED_SUFFIXES

        recorded = Path(str(result.config.trajectory)).suffix in RECORDED_SUFFIXES
        print(f"duckiesim: note: the {'recording' if recorded else 'route'} ended after {metrics['sim_seconds']:.1f} s "
              f"of the {metrics['requested_seconds']:g} s asked for"
              + ("" if recorded else " (a looping route drives on: loop: true)"), file=sys.stderr)


LOG_MAP_REFUSES = ("world", "start", "trajectory", "teleop", "duration", "seed")  # a world's options, not a log's


MAP_OUTPUTS = (".pgm", ".png", ".yaml", ".tum", ".json", ".config.yaml", ".graph.json")  # PREFIX.<these>


def _cmd_map(args) -> int:
    from duckiesim import paths, preflight

    if args.log is not None:
        return _cmd_map_log(args)
    for name in ("scans", "relations", "first_scans", "every", "scan_topic", "odom_topic", "odom_frame", "base_frame"):
        if getattr(args, name, None) is not None:
            raise DuckiesimError(f"map: --{name.replace('_', '-')} applies to a log's map (--log SOURCE)")
    if args.poses is not None and args.poses not in ("slam", "truth"):
        raise DuckiesimError(f"map: argument --poses: invalid choice: {args.poses!r} (choose from 'slam', 'truth'; "
                             "a reference file needs --log SOURCE)")
    from duckiesim.mapmaker import build_map

    config = _run_config(args, MAP_DEFAULTS)
    paths.check_prefix(args.out, MAP_OUTPUTS, "--out")
    if args.rrd:
        paths.check_out_file(args.rrd, "--rrd")
    if args.bag:
        from duckiesim.bagwriter import check_bag_path

        check_bag_path(args.bag)
    driver = None
    if config.teleop:
        from duckiesim.teleop import KeyboardTeleop

        driver = KeyboardTeleop()
    try:
        preflight.check_map(config, driver)
    except BaseException:
        if driver is not None:
            driver.close()
        raise
    try:
        figures = build_map(config, Path(args.out), progress=not (args.no_progress or config.teleop), driver=driver,
                            realtime=config.teleop, bag=Path(args.bag) if args.bag else None,
                            rrd=Path(args.rrd) if args.rrd else None)
    finally:
        if driver is not None:
            driver.close()
    back_end = figures.get("back_end")
    closures = "" if not back_end else (
        f" ({back_end['closures_accepted']} loop closures; the front end alone: ATE "
        f"{100 * back_end['front_end_only_ate_rmse_m']:.2f} cm)")
    print(f"map {args.out}.pgm/.yaml: {figures['occupied_on_surface'] * 100:.1f}% of occupied cells within a cell "
          f"of a true surface, {figures['surface_covered'] * 100:.1f}% of the seen surface covered; the map's poses "
          f"{100 * figures['front_end_end_drift_m']:.2f} cm off at the end (max "
          f"{100 * figures['front_end_max_error_m']:.2f} cm, ATE {100 * figures['ate_rmse_m']:.2f} cm){closures}; "
          f"{figures['wall_seconds']:.1f} s wall", file=sys.stderr)
    return interrupts.exit_status() if figures["interrupted"] else 0


def _cmd_map_log(args) -> int:
    from duckiesim import config as configuration
    from duckiesim import paths
    from duckiesim.logmap import LogMapOptions, build_log_map, log_mapping_defaults

    for name in LOG_MAP_REFUSES:
        if getattr(args, name, None) is not None:
            raise DuckiesimError(f"map: --{name} applies to a world's map, not to a log's (--log)")
    if args.poses in ("slam", "truth"):
        raise DuckiesimError(f"map: --poses {args.poses} applies to a world's map; with --log, --poses names a "
                             "reference (a corrected CARMEN log or a TUM file), or leave it out for the front end")
    data = configuration.load_yaml(Path(args.config)) if args.config else {}
    unknown = set(data) - {"mapping"}
    if unknown:
        raise DuckiesimError(f"{args.config}: a log's map reads only the mapping section, not {', '.join(sorted(unknown))}")
    mapping = configuration.from_dict(type(log_mapping_defaults()),
                                      configuration.merged(configuration.to_dict(log_mapping_defaults()), data.get("mapping") or {}),
                                      f"{args.config}: mapping" if args.config else "mapping")
    if args.resolution is not None:
        mapping = configuration.override(mapping, {"resolution": args.resolution}, {"resolution": "--resolution"})
    topics = {name: getattr(args, name) for name in ("scan_topic", "odom_topic", "odom_frame", "base_frame")
              if getattr(args, name) is not None}
    options = configuration.from_dict(LogMapOptions, {
        "source": args.log, "poses": args.poses, "scans": args.scans or "all", "relations": args.relations,
        "log_options": topics, **{key: getattr(args, key) for key in ("first_scans", "every")
                                  if getattr(args, key) is not None}}, "map --log")
    prefix = paths.check_prefix(args.out, MAP_OUTPUTS, "--out")
    if args.rrd:
        paths.check_out_file(args.rrd, "--rrd")
    if args.bag:
        from duckiesim.bagwriter import check_bag_path

        check_bag_path(args.bag)
    figures = build_log_map(options, mapping, prefix, progress=not args.no_progress,
                            bag=Path(args.bag) if args.bag else None, rrd=Path(args.rrd) if args.rrd else None)
    spread = figures["surface_points_stddev_m"]
    print(f"map {args.out}.pgm/.yaml from {figures['scans_used']} of {figures['scans_considered']} scans "
          f"({figures['scans_without_pose']} without a pose, {figures['scans_left_out']} left out by --scans); "
          f"{figures['occupied_cells']} occupied cells of {figures['resolution']:g} m; surface spread "
          f"{'?' if spread is None else f'{100 * spread:.1f} cm'}; {figures['wall_seconds']:.1f} s wall"
          + (f"; {figures['back_end']['closures_accepted']} loop closures" if figures.get("back_end") else "")
          + (f"; relations ({figures['relations']['relations_used']}): {figures['relations']['translational_mean_m']:.3f} "
             f"m, {figures['relations']['rotational_mean_deg']:.2f} deg"
             if (figures.get("relations") or {}).get("relations_used") else ""),
          file=sys.stderr)
    return interrupts.exit_status() if figures["interrupted"] else 0


REPLAY_RUN_OPTIONS = ("map", "localizer", "initial_pose", "seed")
REPLAY_OPTIONS = ("source", "reference", "relations", "every", "first_scans", "score_on", "scan_topic", "odom_topic",
                  "odom_frame", "base_frame")


def _replay_config(args):
    """(RunConfig, ReplayOptions): the configuration file (a replay's config.yaml: the run sections
    and ``replay``), then the options given, each checked as a file's value is and named by its option."""
    from duckiesim import config as configuration
    from duckiesim.replay import ReplayOptions

    data = configuration.load_yaml(Path(args.config)) if args.config else {}
    source = args.config or "defaults"
    replay_data = data.pop("replay", None) or {}
    base = configuration.from_dict(configuration.RunConfig, data, source)
    overrides = {key: getattr(args, key) for key in REPLAY_RUN_OPTIONS if getattr(args, key) is not None}
    config = configuration.override(base, overrides, {key: "--" + key.replace("_", "-") for key in overrides})
    options = configuration.from_dict(ReplayOptions, replay_data, f"{source}: replay")
    values = {key: getattr(args, key) for key in REPLAY_OPTIONS if getattr(args, key) is not None}
    names = {key: "SOURCE" if key == "source" else "--" + key.replace("_", "-") for key in values}
    if args.reference_stddev is not None:
        values["reference_stddev_m"], values["reference_stddev_deg"] = args.reference_stddev
        names["reference_stddev_m"] = names["reference_stddev_deg"] = "--reference-stddev"
    if args.reference_tolerance is not None:
        values["reference_tolerance_s"], names["reference_tolerance_s"] = args.reference_tolerance, "--reference-tolerance"
    return config, configuration.override(options, values, names)


def _cmd_replay(args) -> int:
    from duckiesim import paths
    from duckiesim.replay import prepare_replay, run_replay

    config, options = _replay_config(args)
    if args.out:  # every output checked, and the whole replay read and built, before any file is made
        paths.check_out_dir(args.out, "--out")
    if args.rrd:
        paths.check_out_file(args.rrd, "--rrd")
    if args.bag:
        from duckiesim.bagwriter import check_bag_path

        check_bag_path(args.bag)
    setup = prepare_replay(config, options)
    viz = None
    if args.rrd:
        from duckiesim.viz import RerunViz

        viz = RerunViz(Path(args.rrd))
    result = run_replay(setup, Path(args.out) if args.out else None, viz, progress=not args.no_progress,
                        overwrite=args.overwrite, bag=Path(args.bag) if args.bag else None)
    metrics = result.metrics
    parts = [f"{metrics['scans']} scans ({metrics['log_seconds']:.1f} s of log) in {metrics['wall_seconds']:.1f} s "
             f"({metrics['realtime_factor'] or 0:.0f}x realtime)"]
    if metrics.get("scored_poses"):
        parts.append(f"against the reference at {metrics['scored_poses']} scans: median {100 * metrics['ate_median_m']:.2f} "
                     f"cm, RMSE {100 * metrics['ate_rmse_m']:.2f} cm, max {100 * metrics['ate_max_m']:.1f} cm, "
                     f"{100 * metrics['within_10cm_share']:.1f}% within 10 cm, yaw RMSE {metrics['yaw_rmse_deg']:.2f} deg, "
                     f"NEES {metrics['nees_mean']:.2f}")
    relations = metrics.get("relations_estimate")
    if relations and relations.get("relations_used"):
        parts.append(f"relations ({relations['relations_used']}): {relations['translational_mean_m']:.3f} m, "
                     f"{relations['rotational_mean_deg']:.2f} deg")
    if metrics.get("beyond_10cm_checked_by_relations"):
        parts.append(f"of the {metrics['beyond_10cm']} poses beyond 10 cm, the relations agree with the estimate at "
                     f"{metrics['beyond_10cm_relations_agree_with_estimate']} of the "
                     f"{metrics['beyond_10cm_checked_by_relations']} they reach")
    if metrics.get("map_at_reference_scans"):
        parts.append(f"the map at the reference's poses: {metrics['map_at_reference_beyond_10cm']} of "
                     f"{metrics['map_at_reference_scans']} scans beyond 10 cm ({metrics['map_at_reference_failed']} "
                     f"not registered), {metrics.get('beyond_10cm_where_map_at_reference_is_too', 0)} of them where "
                     "the estimate is beyond 10 cm too")
    if result.out:
        parts.append(f"results in {result.out}")
    print("; ".join(parts), file=sys.stderr)
    if result.interrupted:
        where = f"; the files of the part that ran are in {result.out}" if result.out else ""
        print(f"duckiesim: interrupted after {metrics['scans']} scans{where}", file=sys.stderr)
        return interrupts.exit_status()
    return 0


def _cmd_experiment(args) -> int:
    from duckiesim.experiments import known_scenarios, load_scenario, run_scenarios

    known = known_scenarios()
    if args.list:
        for name in known:
            print(f"{name:20s} {load_scenario(name).description}")
        return 0
    if args.name is None:
        raise DuckiesimError(f"experiment: name a scenario or 'all' (known: {', '.join(known)})")
    from duckiesim.experiments import check_scenario
    from duckiesim.paths import check_out_dir

    names = list(known) if args.name == "all" else [args.name]
    out = check_out_dir(args.out, "--out")
    scenarios = [load_scenario(name) for name in names]  # every file checked before any run ...
    for scenario in scenarios:  # ... and every run of every scenario built as it would start
        check_scenario(scenario, out)
    out = Path(args.out)
    results, figures = run_scenarios(scenarios, out, progress=not args.no_progress, workers=args.workers,
                                     ray_address=args.ray, fresh=args.fresh)
    for scenario, (summary, _) in zip(scenarios, results):
        print(f"{scenario.name}: {len(summary['runs'])} of {len(scenario.runs)} runs; summary in "
              f"{out / scenario.name / 'summary.md'}", file=sys.stderr)
    resumed = f", {figures['resumed']} kept from before" if figures["resumed"] else ""
    if figures["maps"]:
        resumed += f", {figures['maps']} map{'' if figures['maps'] == 1 else 's'} built from logs"
    print(f"duckiesim: {figures['runs']} run{'' if figures['runs'] == 1 else 's'}{resumed} in {figures['wall_seconds']:.1f} s ({figures['executor']})",
          file=sys.stderr)
    if figures["interrupted"]:
        print(f"duckiesim: interrupted; the finished runs' files are whole in {out}", file=sys.stderr)
        return interrupts.exit_status()
    return 0


def _cmd_view(args) -> int:
    from duckiesim import webview

    recording = webview.find_recording(args.source)
    address = webview.web_address(args.bind, args.port, args.grpc_port, "view")

    def announce(viewer):
        print(viewer.url, flush=True)  # the one line on standard output: what to open
        print(f"duckiesim: serving {recording} at {viewer.url} (the page on port {address.port}, its data on "
              f"{address.grpc_port}); Ctrl-C stops", file=sys.stderr, flush=True)

    try:
        webview.serve(recording, address, announce)
    except KeyboardInterrupt:
        print("duckiesim: stopped serving", file=sys.stderr)
    return interrupts.exit_status()


def _workers_like_count(text: str) -> int:
    try:
        count = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if not 1 <= count <= 10_000:
        raise argparse.ArgumentTypeError(f"{count} is not from 1 to 10000")
    return count


def _cmd_calibrate(args) -> int:
    from duckiesim import calibration
    from duckiesim.paths import check_prefix

    check_prefix(args.out, (".png", ".md"))
    for option in ("log", "reference", "map"):
        if not Path(getattr(args, option)).is_file():
            raise ConfigError(f"--{option}: no such file: {getattr(args, option)}")
    run_odometry = None
    if args.compare_run is not None:
        for name in ("groundtruth.tum", "odometry.tum"):
            if not (Path(args.compare_run) / name).is_file():
                raise ConfigError(f"--compare-run {args.compare_run}: no {name} there (a duckiesim run's folder)")
        run_odometry = calibration.run_odometry_errors(args.compare_run)  # a bad file: one line, its own
    result = calibration.calibrate(args.log, args.reference, args.map, every=args.every, seed=args.seed,
                                   rounds=args.rounds, refine=not args.no_refine,
                                   progress=lambda message: logging.getLogger("duckiesim").info("%s", message))
    if run_odometry is not None:
        result.meta["run_odometry"] = run_odometry
    png, md = calibration.write_comparison(result, args.out)
    print(calibration.odometry_table(result.meta["odometry"], run_odometry))
    print(f"wrote {png} and {md} ({result.meta['seconds']['total']:.1f} s)")
    return 0


def _cmd_bench(args) -> int:
    from duckiesim.bench import run_bench

    if args.json:
        from duckiesim.paths import check_out_file

        check_out_file(args.json, "--json")
    run_bench(Path(args.json) if args.json else None, quick=args.quick)
    return 0


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.WARNING, format="duckiesim: %(message)s")
    interrupts.reset()
    interrupts.install()
    try:
        args = _build_parser().parse_args(argv)
        if args.verbose:
            logging.getLogger("duckiesim").setLevel(logging.INFO)
        handler = {"urdf": _cmd_urdf, "robots": _cmd_robots, "run": _cmd_run, "map": _cmd_map, "replay": _cmd_replay,
                   "experiment": _cmd_experiment, "bench": _cmd_bench, "view": _cmd_view,
                   "calibrate": _cmd_calibrate}[args.command]
        return handler(args)
    except DuckiesimError as error:
        print(f"duckiesim: error: {error}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("duckiesim: interrupted", file=sys.stderr)
        return interrupts.exit_status()
    except Exception as error:  # a signal inside a C extension's import arrives as its ImportError
        if not (caused_by_interrupt(error) or interrupts.last_signal() is not None):
            raise
        print("duckiesim: interrupted", file=sys.stderr)
        return interrupts.exit_status()


def console_main() -> int:
    """The `duckiesim` command: ``main``, then out at once with its status. Its files are whole
    and closed by then; a late signal, or one that landed inside an import early on (which can
    leave a half-imported module behind to fail at shutdown), must not change the exit status."""
    status = main()
    interrupts.ignore()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(status)


if __name__ == "__main__":
    sys.exit(console_main())
