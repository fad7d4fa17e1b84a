"""A hostile but fair user's corpus: every case is a mistake (or an attack) that must end with
exit status 2 and exactly one stderr line ``duckiesim: error: ...`` naming the file and the key
or element, no traceback, nothing on stdout and nothing written (the test folder holds exactly the
fixture files afterwards; outputs named elsewhere do not appear).

Cases are a table by category; their inputs are small files generated here. Most fail within
milliseconds because validation comes before any work. The resource bombs (YAML alias bombs,
deep nesting, XML entity bombs, runaway xacro macros) run in one child process under a 4 GB
address-space limit and a generous timeout: a bound on memory and time, not a speed test.
"""

from __future__ import annotations

import json
import logging
import os
import resource
import struct
import subprocess
import sys
import zlib
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from duckiesim import resources
from duckiesim.cli import main

ROOT = Path(__file__).resolve().parent.parent
FAST = ["--localizer", "none", "--duration", "0.5", "--no-progress"]
OUT = ["--out", "{tmp}/out"]
BOMB_MEMORY_BYTES = 4 * 1024**3
BOMB_TIMEOUT_S = 240  # all bomb cases together; each fails in well under a second when it should


@dataclass
class Case:
    category: str
    name: str
    argv: list[str]
    expect: str  # a fragment of the one error line ("{tmp}" stands for the case's folder)
    files: dict = field(default_factory=dict)  # relative path -> str | bytes
    bomb: bool = False  # run in the child process with bounded memory
    readonly: str | None = None  # a folder (relative) to make unwritable first
    absent: tuple[str, ...] = ()  # paths outside {tmp} that must not exist afterwards
    plugin: bool = False  # the example localizer plug-in importable (as with PYTHONPATH)

    @property
    def id(self) -> str:
        return f"{self.category}:{self.name}"


CASES: list[Case] = []
FIFO = b"<a named pipe: reading it would wait forever>"
PLUGIN = "odometry_localizer:OdometryLocalizer"


def case(category, name, argv, expect, files=None, **options):
    CASES.append(Case(category, name, list(argv), expect, dict(files or {}), **options))


# --- fixture builders -----------------------------------------------------------------------------

def _shipped_urdf() -> str:
    from duckiesim.robot import expand_xacro

    return expand_xacro(resources.default_robot())


URDF = _shipped_urdf()
DEFAULT_WORLD = (resources.worlds_dir() / "default.xml").read_text()


def robot(*replacements) -> str:
    """The shipped robot's URDF with (old, new) replacements (each old must be there)."""
    text = URDF
    for old, new in replacements:
        assert old in text, old
        text = text.replace(old, new)
    return text


def world(*replacements) -> str:
    text = DEFAULT_WORLD
    for old, new in replacements:
        assert old in text, old
        text = text.replace(old, new)
    return text


def pgm(occupancy: np.ndarray) -> bytes:
    """A P5 PGM (row 0 at the top) of a grid of 0 free / 1 occupied cells."""
    pixels = np.where(occupancy, 0, 254).astype(np.uint8)
    return f"P5\n{pixels.shape[1]} {pixels.shape[0]}\n255\n".encode() + pixels.tobytes()


def room(size: int = 60) -> np.ndarray:
    grid = np.zeros((size, size), dtype=bool)
    grid[0, :] = grid[-1, :] = grid[:, 0] = grid[:, -1] = True
    return grid


MAP_YAML = ("image: m.pgm\nresolution: 0.05\norigin: [0.0, 0.0, 0.0]\nnegate: 0\noccupied_thresh: 0.65\n"
            "free_thresh: 0.196\n")


def map_yaml(**changes) -> str:
    lines = dict(line.split(": ", 1) for line in MAP_YAML.strip().splitlines())
    for key, value in changes.items():
        if value is None:
            lines.pop(key)
        else:
            lines[key] = value
    return "".join(f"{key}: {value}\n" for key, value in lines.items())


def forged_png(width: int, height: int) -> bytes:
    """A valid 1 x 1 PNG whose header then claims width x height (a decompression bomb's header)."""
    import io

    from PIL import Image

    buffer = io.BytesIO()
    Image.new("L", (1, 1), 255).save(buffer, "PNG")
    data = bytearray(buffer.getvalue())
    data[16:24] = struct.pack(">II", width, height)
    data[29:33] = struct.pack(">I", zlib.crc32(bytes(data[12:29])))
    return bytes(data)


def laughs(levels: int = 9, width: int = 9) -> str:
    """A billion-laughs YAML value: ``width ** levels`` strings from a few hundred bytes."""
    lines = ['  - &l0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    for level in range(1, levels + 1):
        lines.append(f"  - &l{level} [" + ", ".join([f"*l{level - 1}"] * width) + "]")
    return "\n".join(lines) + "\n"


def route(**keys) -> str:
    keys.setdefault("waypoints", "[[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]]")
    return "".join(f"{key}: {value}\n" for key, value in keys.items())


SCENARIO = "description: a test\nrun:\n  duration: 0.5\n  localizer: none\nseeds: [0]\n"


def scenario(text: str) -> dict:
    return {"s.yaml": text}


EXPERIMENT = ["experiment", "{tmp}/s.yaml", "--out", "{tmp}/exp", "--no-progress"]
RUN_ROBOT = ["run", "--robot", "{tmp}/r.urdf", *FAST, *OUT]
URDF_ROBOT = ["urdf", "{tmp}/r.urdf", "-o", "{tmp}/out.urdf"]
RUN_CONFIG = ["run", "--config", "{tmp}/c.yaml", "--no-progress", *OUT]
RUN_ROUTE = ["run", "--trajectory", "{tmp}/w.yaml", *FAST, *OUT]
RANDOM_BYTES = bytes(np.random.default_rng(7).integers(0, 256, 4000, dtype=np.uint8))


# --- the command line -----------------------------------------------------------------------------
C = "cli"
for value in ("nan", "inf", "-inf", "NaN"):
    case(C, f"duration {value}", ["run", f"--duration={value}", "--localizer", "none", *OUT],
         "--duration: expected a finite number")
case(C, "duration 1e308", ["run", "--duration", "1e308", *OUT], "--duration must be in (0, 864000] s")
case(C, "duration 11 days", ["run", "--duration", str(11 * 86400), *OUT], "at most 10 days")
case(C, "duration 0", ["run", "--duration", "0", *OUT], "--duration must be in")
case(C, "duration negative", ["run", "--duration=-5", *OUT], "--duration must be in")
case(C, "duration below a laser period", ["run", "--duration", "0.001", "--localizer", "none", *OUT],
     "duration 0.001 s is shorter than one laser period (0.025 s at 40 Hz)")
case(C, "duration text", ["run", "--duration", "long", *OUT], "argument --duration: invalid float value")
case(C, "seed -1", ["run", "--seed", "-1", *FAST, *OUT], "--seed: expected an integer in [0, 2**64 - 1]")
case(C, "seed 2**64", ["run", "--seed", str(2**64), *FAST, *OUT], "--seed: expected an integer")
case(C, "seed 1.5", ["run", "--seed", "1.5", *FAST, *OUT], "argument --seed: invalid int value")
case(C, "seed of 5000 digits", ["run", "--seed", "9" * 5000, *FAST, *OUT], "argument --seed: invalid int value: '999")
for text in ("nan,0,0", "inf,0,0", "0,-inf,0", "0,0,nan"):
    case(C, f"start {text}", ["run", "--start", text, *FAST, *OUT], "--start: expected X,Y,YAW (three finite numbers)")
case(C, "start 1e6 m away", ["run", "--start", "1e6,0,0", *FAST, *OUT], "--start x must be in [-100000, 100000], not 1e+06")
case(C, "start yaw 1e300", ["run", "--start", "0,0,1e300", *FAST, *OUT], "--start yaw must be in")
case(C, "start two numbers", ["run", "--start", "1,2", *FAST, *OUT], "expected X,Y,YAW (three numbers)")
case(C, "start inside an obstacle", ["run", "--start", "2.6,2.4,0", *FAST, *OUT],
     "default.xml: start 2.6,2.4,0 puts the robot inside obstacle 'box_ne'")
case(C, "initial pose nan", ["run", "--initial-pose", "nan,nan,nan", *FAST, *OUT], "--initial-pose")
case(C, "initial pose 1e9", ["run", "--initial-pose", "1e9,0,0", "--duration", "0.5", *OUT], "--initial-pose x must be in [-100000, 100000], not 1e+09")
case(C, "initial pose word", ["run", "--initial-pose", "sideways", *FAST, *OUT], "expected X,Y,YAW")
case(C, "world empty", ["run", "--world=", *FAST, *OUT], "--world must name a shipped world")
case(C, "world blank", ["run", "--world", "   ", *FAST, *OUT], "--world must name a shipped world")
case(C, "world unknown", ["run", "--world", "nosuch", *FAST, *OUT], "unknown world 'nosuch'")
case(C, "world is a folder", ["run", "--world", "{tmp}/sub", *FAST, *OUT], "{tmp}/sub: is a folder",
     {"sub/keep": ""})
case(C, "world file missing", ["run", "--world", "{tmp}/nosuch.xml", *FAST, *OUT], "nosuch.xml: world file not found")
case(C, "trajectory unknown", ["run", "--trajectory", "zigzag", *FAST, *OUT], "unknown trajectory 'zigzag'")
case(C, "trajectory file missing", ["run", "--trajectory", "{tmp}/gone.yaml", *FAST, *OUT], "gone.yaml: file not found")
case(C, "trajectory empty", ["run", "--trajectory=", *FAST, *OUT], "--trajectory must name")
case(C, "localizer unknown", ["run", "--localizer", "kalman", "--duration", "0.5", *OUT], "unknown localizer 'kalman'")
case(C, "localizer module missing", ["run", "--localizer", "no_such_module_x:Filter", "--duration", "0.5", *OUT],
     "cannot import 'no_such_module_x'")
case(C, "localizer colon", ["run", "--localizer", ":", "--duration", "0.5", *OUT], "expected module:Class")
case(C, "localizer class missing", ["run", "--localizer", "json:NoSuchClass", "--duration", "0.5", *OUT],
     "'json' has no 'NoSuchClass'")
case(C, "map missing", ["run", "--map", "{tmp}/gone.yaml", "--duration", "0.5", *OUT], "gone.yaml: map yaml not found")
case(C, "robot missing", ["run", "--robot", "{tmp}/gone.xacro", *FAST, *OUT], "gone.xacro: robot description not found")
case(C, "robot empty", ["run", "--robot=", *FAST, *OUT], "--robot must name a file")
case(C, "robot is a folder", ["run", "--robot", "{tmp}/sub", *FAST, *OUT], "sub: is a folder", {"sub/keep": ""})
for arg, expect in (("samples=nan", "<samples> must be finite"),
                    ("samples=1000000", "<samples> must be a whole number in [1, 100,000]"),
                    ("samples=0", "<samples> must be a whole number"), ("samples=12.5", "<samples> must be a whole"),
                    ("samples=many", "<samples> is not a number"), ("samples=1e400", "<samples> must be finite"),
                    ("samples=60000", "60000 <samples> at 40 Hz is 2.4e+06 beams/s"),
                    ("laser_rate=1e9", "<update_rate> 1e+09 must be in [0.1, 200] Hz"),
                    ("laser_rate=0.001", "<update_rate> 0.001 must be in [0.1, 200] Hz"),
                    ("laser_rate=0", "<update_rate> 0 must be in"), ("laser_rate=-40", "<update_rate> -40 must be in"),
                    ("laser_rate=inf", "<update_rate> must be finite"),
                    ("laser_stddev=nan", "<stddev> must be finite"), ("laser_stddev=-1", "noise <stddev> -1 must be in"),
                    ("laser_stddev=1e9", "noise <stddev> 1e+09 must be in [0, 30] m")):
    case(C, f"--arg {arg}", ["run", "--arg", arg, *FAST, *OUT], f"mybot.xacro: ray sensor 'head_hokuyo_sensor' on 'hokuyo': {expect}")
case(C, "--arg without a name", ["run", "--arg", "=5", *FAST, *OUT], "expected NAME=VALUE")
case(C, "--arg without a value", ["run", "--arg", "samples", *FAST, *OUT], "expected NAME=VALUE")
case(C, "--package to a missing folder", ["run", "--package", "mybot={tmp}/gone", *FAST, *OUT],
     "package 'mybot': folder {tmp}/gone not found")
case(C, "laser rate 0.5 Hz, 0.5 s", ["run", "--arg", "laser_rate=0.5", *FAST, *OUT],
     "duration 0.5 s is shorter than one laser period (2 s at 0.5 Hz)")
case(C, "map duration nan", ["map", "--duration", "nan", "--out", "{tmp}/m"], "--duration: expected a finite number")
case(C, "map duration below a scan", ["map", "--duration", "0.01", "--out", "{tmp}/m"], "shorter than one laser period")
case(C, "map resolution inf", ["map", "--resolution", "inf", "--out", "{tmp}/m"], "--resolution: resolution: expected a finite")
case(C, "map resolution nan", ["map", "--resolution", "nan", "--out", "{tmp}/m"], "--resolution: resolution: expected a finite")
case(C, "map resolution 1e-3", ["map", "--resolution", "1e-3", "--out", "{tmp}/m"],
     "raise --resolution (mapping.resolution) to at least")
case(C, "map resolution 0", ["map", "--resolution", "0", "--out", "{tmp}/m"], "mapping.resolution must be a positive number")
case(C, "map resolution 5", ["map", "--resolution", "5", "--out", "{tmp}/m"], "mapping.resolution must be at most 1 m")
case(C, "map poses", ["map", "--poses", "guess", "--out", "{tmp}/m"], "argument --poses: invalid choice")
case(C, "map 10 days keeps too many returns", ["map", "--duration", "800000", "--trajectory", "square", "--out", "{tmp}/m"],
     "returns to measure the map")
case(C, "experiment unknown", ["experiment", "nosuch", "--out", "{tmp}/exp"], "unknown scenario 'nosuch'")
case(C, "experiment unnamed", ["experiment", "--out", "{tmp}/exp"], "name a scenario or 'all'")
case(C, "teleop with a trajectory", ["run", "--teleop", "--trajectory", "square", *OUT], "not allowed with argument")
case(C, "rrd with spawn", ["run", "--rrd", "{tmp}/r.rrd", "--spawn", *OUT], "not allowed with argument")
case(C, "unknown option", ["run", "--fast", *OUT], "unrecognized arguments: --fast")

# --- configuration files --------------------------------------------------------------------------
F = "config"
QUICK = "localizer: none\nduration: 0.5\n"
for key_text, expect in (
        ("duration: .nan", "c.yaml: duration: expected a finite number, got nan"),
        ("duration: .inf", "c.yaml: duration: expected a finite number, got inf"),
        ("duration: -.inf", "c.yaml: duration: expected a finite number"),
        ("duration: 1e308", "c.yaml: duration must be in (0, 864000] s"),
        ("duration: '60'", "c.yaml: duration: expected a number, got '60'"),
        ("duration: [1]", "c.yaml: duration: expected a number"),
        ("duration: 0.001", "duration 0.001 s is shorter than one laser period")):
    case(F, key_text, RUN_CONFIG, expect, {"c.yaml": "localizer: none\n" + key_text + "\n"})
for key_text, expect in (
        ("seed: -1", "c.yaml: seed: expected an integer in [0, 2**64 - 1]"),
        ("seed: 1.5", "c.yaml: seed: expected an integer, got 1.5"),
        ("seed: true", "c.yaml: seed: expected an integer, got True"),
        ("seed: 18446744073709551616", "c.yaml: seed: expected an integer in"),
        ("seed: " + "7" * 5000, "c.yaml: not valid YAML: Exceeds the limit (4300 digits)"),
        ("start: [.nan, 0, 0]", "c.yaml: start[0]: expected a finite number"),
        ("start: [0, 0]", "c.yaml: start: expected 3 values"),
        ("start: '0,0,0'", "c.yaml: start: expected 3 values, got '0,0,0'"),
        ("start: [1.0e6, 0, 0]", "c.yaml: start x must be in [-100000, 100000]"),
        ("start: [0, 0, 1e999]", "c.yaml: start[2]: expected a finite number"),
        ("initial_pose: [.inf, 0, 0]", "c.yaml: initial_pose[0]: expected a finite number"),
        ("initial_pose: somewhere", "c.yaml: initial_pose must be X,Y,YAW or 'unknown'"),
        ("kidnap: {at: .nan}", "c.yaml: kidnap: at: expected a finite number, got nan"),
        ("kidnap: {at: -1}", "c.yaml: kidnap: at must be in [0, 864000] s"),
        ("kidnap: {at: 100}", "c.yaml: kidnap.at 100 s is not within the run's duration 0.5 s"),
        ("kidnap: {to: [0, 0, 0]}", "c.yaml: kidnap: missing key 'at'"),
        ("kidnap: {at: 0.1, to: [.nan, 0, 0]}", "c.yaml: kidnap: to[0]: expected a finite number"),
        ("kidnap: {at: 0.1, min_distance_m: -1}", "c.yaml: kidnap: min_distance_m must be in [0, 100000] m"),
        ("kidnap: {at: 0.1, when: 2}", "c.yaml: kidnap: unknown key 'when'"),
        ("simulation: {max_timestep: 1.0e-9}", "c.yaml: simulation.max_timestep must be in [1e-05, 0.1] s"),
        ("simulation: {wheel_acceleration: .nan}", "c.yaml: simulation: wheel_acceleration: expected a finite number"),
        ("simulation: {wheel_acceleration: 0}", "c.yaml: simulation.wheel_acceleration must be in (0, 1e+06]"),
        ("simulation: {encoders: {slip: 2}}", "c.yaml: simulation: encoders: encoders.slip must be in [-0.5, 0.5]"),
        ("simulation: {encoders: {noise_stddev_per_rad: -0.1}}", "encoders.noise_stddev_per_rad must be in [0, 1]"),
        ("localization: {gate_probability: 1.5}", "c.yaml: localization: localization.gate_probability must be"),
        ("localization: {initial_stddev: [0, 0, 0]}", "c.yaml: localization: localization.initial_stddev must be"),
        ("localization: {initial_stddev: [1, 1]}", "c.yaml: localization: initial_stddev: expected 3 values"),
        ("localization: {registration: {fine_kernel_m2: .nan}}",
         "c.yaml: localization: registration: fine_kernel_m2: expected a finite number"),
        ("localization: {registration: {refine_max_iterations: 1000000000}}",
         "registration.refine_max_iterations: 1000000000 must be an integer in [1, 10,000]"),
        ("localization: {registration: {min_inlier_share: 2}}", "registration.min_inlier_share: 2.0 must be in [0, 1]"),
        ("localization: {global_search: {levels: 40}}", "global_search.levels must be an integer of at most 16"),
        ("localization: {global_search: {coarse_resolution_m: 1.0e-6}}",
         "global_search.coarse_resolution_m must be in [0.005, 10] m"),
        ("localization: {global_search: {refine_kernel_m: []}}", "refine_kernel_m must be a non-empty tuple"),
        ("localization: {recovery: {max_hypotheses: 0}}", "recovery.max_hypotheses must be an integer in [1, 1000]"),
        ("localization: {recovery: {enabled: 1}}", "c.yaml: localization: recovery: enabled: expected true or false"),
        ("localization: {motion_noise: {alpha1: -1}}", "motion noise alpha1 must be a finite number >= 0"),
        ("localization: {lost_min_failed_scans: 10000000000}", "lost_min_failed_scans: expected an integer in"),
        ("amcl: {max_particles: 100000000}", "amcl.max_particles must be at most 1,000,000"),
        ("amcl: {pf_z: 2}", "c.yaml: amcl: amcl.pf_z must be in (0, 1)"),
        ("amcl: {sigma_hit: .inf}", "c.yaml: amcl: sigma_hit: expected a finite number"),
        ("amcl: {min_particles: 10, max_particles: 5}", "amcl.max_particles must be >= min_particles"),
        ("mapping: {resolution: .nan}", "c.yaml: mapping: resolution: expected a finite number"),
        ("mapping: {scan_stride: 0}", "mapping.scan_stride must be an integer in [1, 1,000,000]"),
        ("mapping: {front_end: {max_iterations: 0}}", "mapping.front_end.max_iterations must be an integer in"),
        ("mapping: {front_end: {normal_baseline_m: [0.5, 0.1]}}", "normal_baseline_m must be (shortest, longest)"),
        ("mapping: {poses: magic}", "mapping.poses must be slam or truth"),
        ("world_changes: {add: [{name: b, x: .nan, y: 0}]}", "c.yaml: world_changes: add[0]: x: expected a finite"),
        ("world_changes: {add: [{name: b, x: 0, y: 3, size: [1.0e9, 1]}]}", "obstacle 'b': size must be in (0, 1000] m"),
        ("world_changes: {add: [{name: b, x: 1.0e7, y: 0}]}", "obstacle 'b': x must be in [-100000, 100000]"),
        ("world_changes: {add: [{name: b, x: 0, y: 3, kind: sphere}]}", "obstacle 'b': kind must be box or cylinder"),
        ("world_changes: {add: [{name: '', x: 0, y: 3}]}", "obstacle: name must not be empty"),
        ("world_changes: {add: [{x: 0, y: 3}]}", "c.yaml: world_changes: add[0]: missing key 'name'"),
        ("world_changes: {remove: [nosuch]}", "default.xml: no geom named 'nosuch' to remove"),
        ("world_changes: {remove: nosuch}", "c.yaml: world_changes: remove: expected a list"),
        ("speeed: 1", "c.yaml: unknown key 'speeed'"),
        ("robot_args: {samples: [1, 2]}", "c.yaml: robot_args: samples: expected a single value"),
        ("robot_args: {samples: {a: 1}}", "c.yaml: robot_args: samples: expected a single value"),
        ("robot_args: [samples]", "c.yaml: robot_args: expected a mapping"),
        ("robot_args: {samples: 1e9}", "<samples> must be a whole number in [1, 100,000]"),
        ("packages: {mybot: /nonexistent/folder}", "package 'mybot': folder /nonexistent/folder not found"),
        ("random_start: maybe", "c.yaml: random_start: expected true or false, got 'maybe'"),
        ("teleop: 1", "c.yaml: teleop: expected true or false, got 1"),
        ("save_scans: 'no'", "c.yaml: save_scans: expected true or false, got 'no'"),
        ("localizer_options: 5", "c.yaml: localizer_options: expected a mapping"),
        ("trajectory: 5", "c.yaml: trajectory: expected a string, got 5"),
        ("world: ''", "c.yaml: world must name a shipped world"),
        ("map: ''", "c.yaml: map must name a file"),
        ("random_start: true\nstart: [0, 0, 0]", "c.yaml: give either start or random_start, not both"),
        ("random_start: true\ntrajectory: square", "random_start needs a route in the map frame"),
        ("teleop: true", "--teleop needs an interactive terminal")):
    base = "" if key_text.split(":")[0] in ("duration", "localizer") else QUICK
    case(F, key_text.replace("\n", "; ")[:60], RUN_CONFIG, expect, {"c.yaml": base + key_text + "\n"})
case(F, "a list at the top", RUN_CONFIG, "c.yaml: expected a mapping at the top level, got list", {"c.yaml": "- 1\n- 2\n"})
case(F, "a number at the top", RUN_CONFIG, "c.yaml: expected a mapping at the top level, got int", {"c.yaml": "42\n"})
case(F, "random bytes", RUN_CONFIG, "c.yaml: file is not UTF-8 text", {"c.yaml": RANDOM_BYTES})
case(F, "NUL bytes", RUN_CONFIG, "c.yaml: file is binary, not text", {"c.yaml": "duration: 1\n\x00\x00\n"})
case(F, "broken YAML", RUN_CONFIG, "c.yaml: not valid YAML: did not find expected ',' or ']'", {"c.yaml": "start: [1, 2\n"})
case(F, "tab indentation", RUN_CONFIG, "c.yaml: not valid YAML", {"c.yaml": "simulation:\n\tmax_timestep: 1\n"})
case(F, "python tag", RUN_CONFIG, "c.yaml: not valid YAML", {"c.yaml": "duration: !!python/object:os.system x\n"})
case(F, "duplicate anchors undefined alias", RUN_CONFIG, "c.yaml: not valid YAML: found undefined alias",
     {"c.yaml": "duration: *nothing\n"})
case(F, "unhashable key", RUN_CONFIG, "c.yaml: not valid YAML", {"c.yaml": "? [a, b]\n: 1\n"})
case(F, "config is a folder", ["run", "--config", "{tmp}/sub", *OUT], "{tmp}/sub: is a folder", {"sub/keep": ""})
case(F, "config missing", ["run", "--config", "{tmp}/gone.yaml", *OUT], "gone.yaml: file not found")
case(F, "config 5 MB", RUN_CONFIG, "c.yaml: file larger than 4 MB", {"c.yaml": "# " + "x" * (5 * 1024 * 1024) + "\n"})
case(F, "config is a device", ["run", "--config", "/dev/zero", *OUT], "/dev/zero: not a regular file")
case(F, "map config bad", ["map", "--config", "{tmp}/c.yaml", "--out", "{tmp}/m"], "c.yaml: mapping: beam_stride",
     {"c.yaml": "mapping: {beam_stride: 0.5}\n"})

# --- robot descriptions ---------------------------------------------------------------------------
R = "robot"
RAY = "ray sensor 'head_hokuyo_sensor' on 'hokuyo'"
for name, replacements, expect in (
        ("samples nan", [("<samples>720", "<samples>nan")], f"{RAY}: <samples> must be finite, not 'nan'"),
        ("samples text", [("<samples>720", "<samples>many")], f"{RAY}: <samples> is not a number: 'many'"),
        ("samples missing", [("<samples>720</samples>", "")], f"{RAY} lacks <samples>"),
        ("samples 0", [("<samples>720", "<samples>0")], f"{RAY}: <samples> must be a whole number"),
        ("samples 10 million", [("<samples>720", "<samples>10000000")], f"{RAY}: <samples> must be a whole number"),
        ("beams per second", [("<samples>720", "<samples>100000")], "beams/s, above the 2e+06"),
        ("rate 1e9", [("<update_rate>40", "<update_rate>1e9")], f"{RAY}: <update_rate> 1e+09 must be in [0.1, 200] Hz"),
        ("rate nan", [("<update_rate>40", "<update_rate>NaN")], f"{RAY}: <update_rate> must be finite"),
        ("min angle nan", [("<min_angle>-1.5707963267948966", "<min_angle>nan")], f"{RAY}: <min_angle> must be finite"),
        ("angles swapped", [("<min_angle>-1.5707963267948966", "<min_angle>2.0")], "<max_angle> must be above <min_angle>"),
        ("max angle 100 rad", [("<max_angle>1.5707963267948966", "<max_angle>100")], f"{RAY}: <max_angle> 100 must be in"),
        ("range max 1e9", [("<max>30.0", "<max>1e9")], f"{RAY}: range <max> 1e+09 must be in [0, 1000] m"),
        ("range min negative", [("<min>0.10", "<min>-1")], f"{RAY}: range <min> -1 must be >= 0"),
        ("range min above max", [("<min>0.10", "<min>50")], f"{RAY}: range <min> 50 must be >= 0 and below <max> 30"),
        ("noise stddev negative", [("<stddev>0.01", "<stddev>-0.01")], f"{RAY}: noise <stddev> -0.01 must be in"),
        ("noise stddev inf", [("<stddev>0.01", "<stddev>inf")], f"{RAY}: <stddev> must be finite"),
        ("noise mean huge", [("<mean>0.0", "<mean>1e6")], f"{RAY}: noise <mean> 1e+06 must be in"),
        ("range resolution negative", [("<resolution>0.01", "<resolution>-0.01")], "range <resolution> -0.01 must be"),
        ("sensor pose 3 numbers", [("<pose>0 0 0 0 0 0</pose>", "<pose>0 0 0</pose>")],
         f"{RAY}: <pose> must be 6 numbers (x y z roll pitch yaw), got 3"),
        ("sensor pose words", [("<pose>0 0 0 0 0 0</pose>", "<pose>a b c d e f</pose>")], f"{RAY}: <pose> is not a number"),
        ("sensor pose nan", [("<pose>0 0 0 0 0 0</pose>", "<pose>0 0 nan 0 0 0</pose>")], f"{RAY}: <pose> must be finite"),
        ("torque text", [("<torque>20</torque>", "<torque>strong</torque>")], "diff-drive plugin: <torque> is not a number"),
        ("torque negative", [("<torque>20</torque>", "<torque>-5</torque>")], "diff-drive plugin: <torque> -5 must be in"),
        ("torque inf", [("<torque>20</torque>", "<torque>inf</torque>")], "diff-drive plugin: <torque> must be finite"),
        ("wheel separation text", [("<wheelSeparation>0.3", "<wheelSeparation>wide")],
         "diff-drive plugin: <wheelSeparation> is not a number"),
        ("wheel radius negative", [('<cylinder length="0.05" radius="0.1"/>', '<cylinder length="0.05" radius="-0.1"/>')],
         "r.urdf: link 'left_wheel': <cylinder radius='-0.1'> must be positive"),
        ("wheel radius nan", [('<cylinder length="0.05" radius="0.1"/>', '<cylinder length="0.05" radius="nan"/>')],
         "link 'left_wheel': <cylinder radius='nan'> must be finite"),
        ("laser origin nan", [('xyz="0.15 0 0.1"', 'xyz="nan 0 0.1"')],
         "r.urdf: joint 'hokuyo_joint': <origin xyz='nan 0 0.1'> must be finite"),
        ("joint origin 2 numbers", [('xyz="0.15 0 0.1"', 'xyz="0.15 0"')], "joint 'hokuyo_joint': <origin xyz='0.15 0'> must be 3"),
        ("joint rpy text", [('<origin rpy="0 0 0" xyz="0.15 0 0.1"/>', '<origin rpy="up 0 0" xyz="0.15 0 0.1"/>')],
         "joint 'hokuyo_joint': <origin rpy='up 0 0'> is not a number"),
        ("box 2 numbers", [('<box size="0.1 0.1 0.1"/>', '<box size="0.1 0.1"/>')], "link 'hokuyo': <box size='0.1 0.1'> must be 3"),
        ("box size zero", [('<box size="0.1 0.1 0.1"/>', '<box size="0.1 0 0.1"/>')], "<box size='0.1 0 0.1'> must be positive"),
        ("mass negative", [('<mass value="0.1"/>', '<mass value="-1"/>')], "<mass value='-1'> must not be negative"),
        ("inertia nan", [('ixx="0.00016666666666666672"', 'ixx="nan"')], "<inertia ixx='nan'> must be finite"),
        ("friction text", [("<mu1>0.0</mu1>", "<mu1>slippery</mu1>")], "<gazebo reference='caster_wheel'> <mu1> is not a number"),
        ("no ray sensor", [('type="ray"', 'type="camera"')], "r.urdf: no Gazebo ray sensor"),
        ("sensor on a missing link", [('<gazebo reference="hokuyo">', '<gazebo reference="nolink">')],
         "ray sensor 'head_hokuyo_sensor' references unknown link 'nolink'"),
        ("diff drive joint missing", [("<leftJoint>left_wheel_hinge", "<leftJoint>nohinge")],
         "diff-drive left joint 'nohinge' is not a joint of the URDF"),
        ("missing collision mesh", [('<box size="0.1 0.1 0.1"/>', '<mesh filename="/nonexistent/hokuyo.stl"/>')],
         "r.urdf: link 'hokuyo': collision mesh /nonexistent/hokuyo.stl not found"),
        ("wheel joint not continuous", [('<joint name="left_wheel_hinge" type="continuous">',
                                         '<joint name="left_wheel_hinge" type="revolute">')],
         "r.urdf: joint 'left_wheel_hinge' (diff-drive left wheel) is revolute, not continuous"),
        ("laser of 0 samples", [("<samples>720</samples>", "<samples>0</samples>")],
         "r.urdf: ray sensor 'head_hokuyo_sensor' on 'hokuyo': <samples> must be a whole number in [1, 100,000], not 0"),
        ("laser of 10^6 samples", [("<samples>720</samples>", "<samples>1000000</samples>")],
         "r.urdf: ray sensor 'head_hokuyo_sensor' on 'hokuyo': <samples> must be a whole number in [1, 100,000]"),
        ("wheel axis along x", [('<origin rpy="0 0 0" xyz="0.1 0.15 0"/>\n    <axis rpy="0 0 0" xyz="0 1 0"/>', '<origin rpy="0 0 0" xyz="0.1 0.15 0"/>\n    <axis rpy="0 0 0" xyz="1 0 0"/>')],
         "r.urdf: joint 'left_wheel_hinge': its axis points (1.00, 0.00, 0.00) in 'footprint', not across the robot"),
        ("skid steer plugin", [("<leftJoint>left_wheel_hinge</leftJoint>",
                                "<leftFrontJoint>left_wheel_hinge</leftFrontJoint><leftRearJoint>camera_joint</leftRearJoint>")],
         "r.urdf: 3 driven wheel joints (left_wheel_hinge, camera_joint, right_wheel_hinge): a skid steer; duckiesim "
         "simulates differential drives (two driven wheels, casters free) only"),
        ("wheel axis zero", [('<origin rpy="0 0 0" xyz="0.1 0.15 0"/>\n    <axis rpy="0 0 0" xyz="0 1 0"/>', '<origin rpy="0 0 0" xyz="0.1 0.15 0"/>\n    <axis rpy="0 0 0" xyz="0 0 0"/>')],
         "r.urdf: joint 'left_wheel_hinge': <axis xyz> must not be zero"),
        ("laser tilted", [('<origin rpy="0 0 0" xyz="0.15 0 0.1"/>', '<origin rpy="0 0.5 0" xyz="0.15 0 0.1"/>')],
         "r.urdf: ray sensor 'head_hokuyo_sensor' is tilted 29 degrees from the floor's plane")):
    case(R, name, RUN_ROBOT, expect, {"r.urdf": robot(*replacements)})
case(R, "urdf command: samples nan", URDF_ROBOT, f"{RAY}: <samples> must be finite",
     {"r.urdf": robot(("<samples>720", "<samples>nan"))})
case(R, "urdf command: wheel radius", URDF_ROBOT, "link 'left_wheel': <cylinder radius='-0.1'> must be positive",
     {"r.urdf": robot(('<cylinder length="0.05" radius="0.1"/>', '<cylinder length="0.05" radius="-0.1"/>'))})
case(R, "not XML", RUN_ROBOT, "r.urdf: XML error", {"r.urdf": "this is not <xml"})
case(R, "random bytes", RUN_ROBOT, "r.urdf: robot description is not UTF-8 text", {"r.urdf": RANDOM_BYTES})
case(R, "NUL bytes", RUN_ROBOT, "r.urdf: robot description is binary", {"r.urdf": "<robot>\x00</robot>"})
case(R, "wrong root", RUN_ROBOT, "r.urdf: not a URDF (root element <robott>", {"r.urdf": "<robott name='x'/>"})
case(R, "empty robot", RUN_ROBOT, "r.urdf: needs two continuous wheel joints", {"r.urdf": "<robot name='x'><link name='a'/></robot>"})
XACRO = '<?xml version="1.0"?>\n<robot name="r" xmlns:xacro="http://www.ros.org/wiki/xacro">\n{}\n</robot>\n'
case(R, "xacro macro recursion", ["run", "--robot", "{tmp}/r.xacro", *FAST, *OUT],
     "r.xacro: xacro failed: includes or macros recurse without end",
     {"r.xacro": XACRO.format('<xacro:macro name="m"><xacro:m/></xacro:macro><xacro:m/>')})
case(R, "xacro includes itself", ["urdf", "{tmp}/r.xacro"], "r.xacro: xacro failed: includes or macros recurse without end",
     {"r.xacro": XACRO.format('<xacro:include filename="$(dirname)/r.xacro"/>')})
case(R, "xacro circular property", ["urdf", "{tmp}/r.xacro"], "r.xacro: xacro failed: circular variable definition",
     {"r.xacro": XACRO.format('<xacro:property name="a" value="${a}"/><link name="${a}"/>')})
case(R, "xacro unknown package", ["urdf", "{tmp}/r.xacro"], "unknown package 'nosuchpkg'",
     {"r.xacro": XACRO.format('<xacro:include filename="$(find nosuchpkg)/x.xacro"/>')})
case(R, "xacro bad expression", ["urdf", "{tmp}/r.xacro"], "r.xacro: xacro failed",
     {"r.xacro": XACRO.format('<link name="${1/0}"/>')})
case(R, "xacro undefined arg", ["urdf", "{tmp}/r.xacro"], "r.xacro: xacro failed",
     {"r.xacro": XACRO.format('<link name="$(arg nothing)"/>')})

# --- worlds ---------------------------------------------------------------------------------------
W = "world"
RUN_WORLD = ["run", "--world", "{tmp}/w.xml", *FAST, *OUT]
EMPTY_WORLD = '<mujoco model="empty"><worldbody><geom type="plane" size="0 0 1"/></worldbody></mujoco>'
case(W, "not XML", RUN_WORLD, "w.xml: not an MJCF world (XML error", {"w.xml": "<mujoco"})
case(W, "random bytes", RUN_WORLD, "w.xml: not an MJCF world", {"w.xml": RANDOM_BYTES})
case(W, "wrong root", RUN_WORLD, "w.xml: not an MJCF world (root element <robot>", {"w.xml": "<robot/>"})
case(W, "MJCF error", RUN_WORLD, "w.xml: MJCF error", {"w.xml": world(('size="6 5 0.1"', 'size="6 5 0.1" colour="red"'))})
case(W, "empty world with a localizer", ["run", "--world", "{tmp}/w.xml", "--duration", "0.5", *OUT],
     "w.xml: no obstacle at the laser's height", {"w.xml": EMPTY_WORLD})
case(W, "empty world mapped", ["map", "--world", "{tmp}/w.xml", "--duration", "1", "--trajectory", "square",
                               "--out", "{tmp}/m"], "w.xml: no obstacle at the laser's height: nothing to map",
     {"w.xml": EMPTY_WORLD})
case(W, "a 1e6 m box", RUN_WORLD, "w.xml: geom 'box_ne' reaches 1e+06 m from the origin",
     {"w.xml": world(('size="0.4 0.3 0.3" euler="0 0 20"', 'size="1e6 0.3 0.3" euler="0 0 20"'))})
case(W, "a box 1e9 m away", RUN_WORLD, "w.xml: geom 'box_nw' reaches 1e+09 m",
     {"w.xml": world(('pos="-3.4 2.6 0.3"', 'pos="-3.4 1e9 0.3"'))})
case(W, "a 100 km box with a localizer", ["run", "--world", "{tmp}/w.xml", "--duration", "0.5", *OUT],
     "w.xml: the world spans", {"w.xml": world(('pos="-3.4 2.6 0.3" size="0.3 0.5 0.3"',
                                                'pos="-3.4 2.6 0.3" size="0.3 50000 0.3"'))})
case(W, "NaN position", RUN_WORLD, "w.xml: <geom name='box_nw'> pos='-3.4 nan 0.3' must be finite",
     {"w.xml": world(('pos="-3.4 2.6 0.3"', 'pos="-3.4 nan 0.3"'))})
case(W, "inf size", RUN_WORLD, "w.xml: <geom name='box_s'> size='inf 0.25 0.3' must be finite",
     {"w.xml": world(('size="0.25 0.25 0.3" euler="0 0 45"', 'size="inf 0.25 0.3" euler="0 0 45"'))})
case(W, "zero size box", RUN_WORLD, "w.xml: does not compile with the robot",
     {"w.xml": world(('size="0.25 0.25 0.3" euler="0 0 45"', 'size="0 0.25 0.3" euler="0 0 45"'))})
case(W, "10,001 geoms", RUN_WORLD, "w.xml: more than the 10,000 geoms a world may have",
     {"w.xml": '<mujoco><worldbody><geom type="plane" size="0 0 1"/>' + "".join(
         f'<geom type="box" pos="{i % 100} {i // 100 + 5} 0.2" size="0.1 0.1 0.2"/>' for i in range(10001))
      + "</worldbody></mujoco>"})
case(W, "replicated a million times", RUN_WORLD, "w.xml: more than the 10,000 geoms",
     {"w.xml": '<mujoco><worldbody><geom type="plane" size="0 0 1"/><replicate count="1000" offset="0.1 0 0">'
               '<replicate count="1000" offset="0 0.1 0"><geom type="box" pos="3 3 0.2" size="0.01 0.01 0.2"/>'
               '</replicate></replicate></worldbody></mujoco>'})
case(W, "start inside an obstacle", ["run", "--world", "{tmp}/w.xml", "--start", "-3.4,2.6,0", *FAST, *OUT],
     "w.xml: start -3.4,2.6,0 puts the robot inside obstacle 'box_nw'", {"w.xml": DEFAULT_WORLD})
case(W, "spawn inside an obstacle", RUN_WORLD, "w.xml: start -3,-2.6,0 puts the robot inside obstacle 'cylinder_sw'",
     {"w.xml": world(('<site name="spawn" pos="0 0 0"', '<site name="spawn" pos="-3.0 -2.6 0"'))})
case(W, "routes file broken", ["run", "--world", "{tmp}/w.xml", "--trajectory", "explore", *FAST, *OUT],
     "w.routes.yaml: not valid YAML", {"w.xml": DEFAULT_WORLD, "w.routes.yaml": "explore: [\n"})
case(W, "routes file a list", ["run", "--world", "{tmp}/w.xml", *FAST, *OUT], "w.routes.yaml: expected a mapping of route names",
     {"w.xml": DEFAULT_WORLD, "w.routes.yaml": "- 1\n"})
case(W, "route speed nan", ["run", "--world", "{tmp}/w.xml", "--trajectory", "explore", *FAST, *OUT],
     "w.xml routes: explore: 'speed' must be a number in (0, 10] m/s, not nan",
     {"w.xml": DEFAULT_WORLD, "w.routes.yaml": "explore:\n" + "".join("  " + line + "\n" for line in route(speed=".nan").splitlines())})
case(W, "routes file random bytes", ["run", "--world", "{tmp}/w.xml", *FAST, *OUT], "w.routes.yaml: routes file is not UTF-8",
     {"w.xml": DEFAULT_WORLD, "w.routes.yaml": RANDOM_BYTES})
case(W, "remove a missing geom", ["run", "--world", "{tmp}/w.xml", "--config", "{tmp}/c.yaml", *FAST, *OUT],
     "w.xml: no geom named 'ghost' to remove", {"w.xml": DEFAULT_WORLD, "c.yaml": "world_changes: {remove: [ghost]}\n"})
case(W, "map world random bytes", ["run", "--world", "{tmp}/m.yaml", *FAST, *OUT], "m.yaml: map yaml is not UTF-8",
     {"m.yaml": RANDOM_BYTES})

# --- maps -----------------------------------------------------------------------------------------
M = "map"
RUN_MAP = ["run", "--map", "{tmp}/m.yaml", "--duration", "0.5", "--no-progress", *OUT]
WORLD_MAP = ["run", "--world", "{tmp}/m.yaml", *FAST, *OUT]
ROOM = pgm(room())
for name, yaml_text, expect in (
        ("missing key", map_yaml(negate=None), "m.yaml: missing key 'negate'"),
        ("resolution nan", map_yaml(resolution=".nan"), "m.yaml: 'resolution' must be finite"),
        ("resolution negative", map_yaml(resolution="-0.05"), "m.yaml: 'resolution' must be > 0"),
        ("resolution 1e-9", map_yaml(resolution="1.0e-9"), "m.yaml: 'resolution' 1e-09 m is below 0.1 mm"),
        ("resolution text", map_yaml(resolution="fine"), "m.yaml: 'resolution' must be a number"),
        ("origin two numbers", map_yaml(origin="[0, 0]"), "m.yaml: 'origin' must be three numbers"),
        ("origin far away", map_yaml(origin="[1.0e9, 0, 0]"), "m.yaml: 'origin' must lie within 100000 m"),
        ("origin inf", map_yaml(origin="[.inf, 0, 0]"), "m.yaml: 'origin' must be finite"),
        ("cells reach too far", map_yaml(resolution="5000.0"), "m.yaml: 60 x 60 cells of 5000 m reach beyond"),
        ("thresholds inverted", map_yaml(free_thresh="0.9"), "m.yaml: thresholds must satisfy"),
        ("negate text", map_yaml(negate="maybe"), "m.yaml: 'negate' must be 0, 1 or a boolean"),
        ("mode unknown", map_yaml(mode="fancy"), "m.yaml: unknown mode 'fancy'"),
        ("image not a name", map_yaml(image="[1, 2]"), "m.yaml: 'image' must be a non-empty file name"),
        ("image missing", map_yaml(image="gone.pgm"), "m.yaml: image file {tmp}/gone.pgm not found"),
        ("not a mapping", "- image\n", "m.yaml: map yaml must be a mapping"),
        ("broken YAML", "image: [m.pgm\n", "m.yaml: not valid YAML")):
    case(M, name, RUN_MAP, expect, {"m.yaml": yaml_text, "m.pgm": ROOM})
case(M, "image random bytes", RUN_MAP, "m.pgm: not a readable image", {"m.yaml": MAP_YAML, "m.pgm": RANDOM_BYTES})
case(M, "PGM truncated", RUN_MAP, "m.pgm: truncated PGM", {"m.yaml": MAP_YAML, "m.pgm": ROOM[:-100]})
case(M, "PGM 10000 x 10000", RUN_MAP, "m.pgm: 10000 x 10000 pixels, more than the 25,000,000 cells",
     {"m.yaml": MAP_YAML, "m.pgm": b"P5\n10000 10000\n255\n" + bytes(1000)})
case(M, "PNG claiming 6000 x 6000", RUN_MAP, "m.png: 6000 x 6000 pixels, more than the 25,000,000 cells",
     {"m.yaml": map_yaml(image="m.png"), "m.png": forged_png(6000, 6000)})
case(M, "PNG claiming 12000 x 12000", RUN_MAP, "m.png: more pixels than the 25,000,000 cells",
     {"m.yaml": map_yaml(image="m.png"), "m.png": forged_png(12000, 12000)})
case(M, "PNG claiming 20000 x 20000", RUN_MAP, "m.png: more pixels than the 25,000,000 cells",
     {"m.yaml": map_yaml(image="m.png"), "m.png": forged_png(20000, 20000)})
case(M, "PGM bad header", RUN_MAP, "m.pgm: bad PGM header", {"m.yaml": MAP_YAML, "m.pgm": b"P5\nwide tall\n255\n"})
case(M, "no occupied cell", RUN_MAP, "m.yaml: map has no occupied cell",
     {"m.yaml": MAP_YAML, "m.pgm": pgm(np.zeros((40, 40), dtype=bool))})
case(M, "map yaml is a folder", ["run", "--map", "{tmp}/sub", "--duration", "0.5", *OUT], "sub: is a folder, not a map yaml",
     {"sub/keep": ""})
speckled = np.zeros((300, 300), dtype=bool)
speckled[::2, ::2] = True
speckled |= room(300)
case(M, "speckled map as a world", WORLD_MAP, "m.yaml: its occupied cells make",
     {"m.yaml": MAP_YAML, "m.pgm": pgm(speckled)})
case(M, "solid map as a world", WORLD_MAP, "m.yaml: no free cell to start in",
     {"m.yaml": MAP_YAML, "m.pgm": pgm(np.ones((40, 40), dtype=bool))})
case(M, "empty map as a world", WORLD_MAP, "m.yaml: map has no occupied cell",
     {"m.yaml": MAP_YAML, "m.pgm": pgm(np.zeros((40, 40), dtype=bool))})
case(M, "map world start outside", ["run", "--world", "{tmp}/m.yaml", "--start", "1e6,0,0", *FAST, *OUT],
     "--start x must be in", {"m.yaml": MAP_YAML, "m.pgm": ROOM})

# --- waypoint files -------------------------------------------------------------------------------
P = "waypoints"
for name, text, expect in (
        ("speed nan", route(speed=".nan"), "w.yaml: 'speed' must be a number in (0, 10] m/s, not nan"),
        ("speed negative", route(speed="-1"), "w.yaml: 'speed' must be a number in (0, 10] m/s, not -1"),
        ("speed 100", route(speed="100"), "w.yaml: 'speed' must be a number in (0, 10] m/s, not 100"),
        ("speed text", route(speed="fast"), "w.yaml: 'speed' must be a number in (0, 10] m/s, not 'fast'"),
        ("speed bool", route(speed="true"), "w.yaml: 'speed' must be a number"),
        ("loop 'no'", route(loop="'no'"), "w.yaml: 'loop' must be true or false, not 'no'"),
        ("loop 1", route(loop="1"), "w.yaml: 'loop' must be true or false, not 1"),
        ("frame world", route(frame="world"), "w.yaml: 'frame' must be 'map' or 'start', not 'world'"),
        ("lookahead 0", route(lookahead="0"), "w.yaml: 'lookahead' must be a number in (0, 100] m"),
        ("turn rate inf", route(max_turn_rate=".inf"), "w.yaml: 'max_turn_rate' must be a number in (0, 20] rad/s"),
        ("one waypoint", route(waypoints="[[0, 0]]"), "w.yaml: a route needs at least 2 waypoints"),
        ("waypoint nan", route(waypoints="[[0, 0], [1, .nan]]"), "w.yaml: waypoints[1] [1, nan] must be finite"),
        ("waypoint 1e12", route(waypoints="[[0, 0], [1.0e12, 0]]"), "w.yaml: waypoints[1] [1e+12, 0] must be finite and within 100000 m"),
        ("route 400 km", route(waypoints="[[0, 0], [99999, 0], [-99999, 0], [99999, 0]]"),
         "w.yaml: the route is 6e+05 m long, more than the 100 km"),
        ("waypoints text", route(waypoints="abc"), "w.yaml: 'waypoints' must be a list of [x, y] pairs, not str"),
        ("waypoint triple", route(waypoints="[[0, 0, 0], [1, 1, 1]]"), "w.yaml: waypoints[0] must be an [x, y] pair"),
        ("waypoint bool", route(waypoints="[[0, true], [1, 1]]"), "w.yaml: waypoints[0] must be an [x, y] pair"),
        ("waypoint text", route(waypoints="[[0, 0], [a, b]]"), "w.yaml: waypoints[1] must be an [x, y] pair"),
        ("waypoints mapping", route(waypoints="{a: 1}"), "w.yaml: 'waypoints' must be a list"),
        ("unknown key", route(spede="1"), "w.yaml: unknown key 'spede'"),
        ("missing waypoints", "speed: 0.3\n", "w.yaml: missing key 'waypoints'"),
        ("a list", "- [0, 0]\n- [1, 1]\n", "w.yaml: expected a mapping at the top level, got list"),
        ("empty file", "", "w.yaml: missing key 'waypoints'")):
    case(P, name, RUN_ROUTE, expect, {"w.yaml": text})
case(P, "random bytes", RUN_ROUTE, "w.yaml: file is not UTF-8", {"w.yaml": RANDOM_BYTES})
case(P, "start frame with random start", ["run", "--trajectory", "{tmp}/w.yaml", "--config", "{tmp}/c.yaml", *FAST, *OUT],
     "random_start needs a route in the map frame", {"w.yaml": route(frame="start"), "c.yaml": "random_start: true\n"})
case(P, "route through a wall start", ["run", "--trajectory", "{tmp}/w.yaml", "--config", "{tmp}/c.yaml", *FAST, *OUT],
     "puts the robot inside obstacle 'box_ne'", {"w.yaml": route(waypoints="[[2.5, 2.35], [2.7, 2.45]]"),
                                        "c.yaml": "random_start: true\n"})
case(P, "map command speed nan", ["map", "--trajectory", "{tmp}/w.yaml", "--out", "{tmp}/m"], "w.yaml: 'speed' must be",
     {"w.yaml": route(speed=".nan")})

# --- scenarios ------------------------------------------------------------------------------------
S = "scenario"
for name, variants, expect in (
        ("variant ../../x", "[{name: ../../x}]", "variants[0]: name '../../x' is not a safe folder name"),
        ("variant /abs", "[{name: /abs}]", "variants[0]: name '/abs' is not a safe folder name"),
        ("variant .hidden", "[{name: .hidden}]", "variants[0]: name '.hidden' is not a safe folder name"),
        ("variant a/../b", "[{name: a/../b}]", "name 'a/../b' is not a safe folder name"),
        ("variant a//b", "[{name: a//b}]", "name 'a//b' is not a safe folder name"),
        ("variant with a space", "[{name: 'a b'}]", "name 'a b' is not a safe folder name"),
        ("variant backslash", "[{name: 'a\\\\b'}]", "is not a safe folder name"),
        ("variant too deep", "[{name: a/b/c/d/e}]", "up to 4 parts"),
        ("variant too long", "[{name: " + "x" * 65 + "}]", "is not a safe folder name"),
        ("variant empty", "[{name: ''}]", "name '' is not a safe folder name"),
        ("variant number", "[{name: 5}]", "variants[0]: name must be text, not 5"),
        ("variant unnamed", "[{run: {duration: 1}}]", "variants[0]: a variant is a mapping with a 'name'"),
        ("variant unknown key", "[{name: a, runs: {}}]", "variants[0]: unknown key 'runs'"),
        ("variant run not a mapping", "[{name: a, run: 5}]", "variants[0] (a): 'run' must be a mapping"),
        ("variant sets a seed", "[{name: a, run: {seed: 3}}]", "variants[0] (a): run: seed is set by 'seeds'"),
        ("variants twice", "[{name: a}, {name: a}]", "variant names must be unique"),
        ("variant folders nest", "[{name: a}, {name: a/seed0}]", "variant folder a/seed0 would hold another run's folder"),
        ("variants not a list", "5", "'variants' must be a list"),
        ("second variant's world is missing", "[{name: a}, {name: b, run: {world: nosuch}}]",
         "s.yaml: variant 'b', seed 0: unknown world 'nosuch'"),
        ("last variant's robot arg", "[{name: a}, {name: b}, {name: c, run: {robot_args: {samples: '0'}}}]",
         "variant 'c', seed 0: {ROOT}/models/mybot/mybot.xacro: ray sensor 'head_hokuyo_sensor' on 'hokuyo': <samples> must be a whole"),
        ("variant start in an obstacle", "[{name: a}, {name: b, run: {start: [2.6, 2.4, 0]}}]",
         "variant 'b', seed 0: {ROOT}/worlds/default.xml: start 2.6,2.4,0 puts the robot inside obstacle 'box_ne'"),
        ("variant duration below a scan", "[{name: a}, {name: b, run: {duration: 0.001}}]",
         "variant 'b', seed 0: duration 0.001 s is shorter than one laser period"),
        ("variant kidnap never", "[{name: a, run: {kidnap: {at: 5.0}}}]", "kidnap.at 5 s is not within the run's duration"),
        ("variant duration nan", "[{name: a, run: {duration: .nan}}]", "variants[0] (a): duration: expected a finite number"),
        ("variant missing map", "[{name: a, run: {localizer: ekf-icp, map: gone.yaml}}]", "gone.yaml: map yaml not found")):
    case(S, name, EXPERIMENT, expect, scenario(SCENARIO + "variants: " + variants + "\n"))
for name, text, expect in (
        ("duplicate seeds", SCENARIO.replace("seeds: [0]", "seeds: [0, 1, 0]"), "s.yaml: seeds: 0 is given more than once"),
        ("seed -1", SCENARIO.replace("seeds: [0]", "seeds: [-1]"), "seed: expected an integer in [0, 2**64 - 1]"),
        ("seeds empty", SCENARIO.replace("seeds: [0]", "seeds: []"), "'seeds' must be a non-empty list of integers"),
        ("seeds text", SCENARIO.replace("seeds: [0]", "seeds: '0'"), "'seeds' must be a non-empty list of integers"),
        ("seeds float", SCENARIO.replace("seeds: [0]", "seeds: [1.5]"), "'seeds' must be a non-empty list of integers"),
        ("seed in run", SCENARIO.replace("localizer: none\n", "localizer: none\n  seed: 4\n"),
         "run: seed is set by 'seeds'"),
        ("unknown key", SCENARIO + "repeat: 3\n", "s.yaml: unknown key 'repeat'"),
        ("run not a mapping", "description: x\nrun: 5\n", "s.yaml: 'run' must be a mapping"),
        ("description a list", "description: [1]\n", "s.yaml: 'description' must be one line of text"),
        ("columns unknown", SCENARIO + "columns: [score]\n", "s.yaml: columns: unknown 'score' (known: ate_rmse_m"),
        ("isolate text", SCENARIO + "isolate: 'yes'\n", "s.yaml: 'isolate' must be true or false"),
        ("10,001 runs", SCENARIO.replace("seeds: [0]", "seeds: [" + ", ".join(map(str, range(10001))) + "]"),
         "s.yaml: 1 variants x 10001 seeds is more than the 10,000 runs"),
        ("shared run bad", SCENARIO.replace("duration: 0.5", "duration: -1"), "variants[0] (default): duration must be in"),
        ("random bytes", RANDOM_BYTES, "s.yaml: file is not UTF-8"),
        ("a list", "- 1\n", "s.yaml: expected a mapping at the top level")):
    case(S, name, EXPERIMENT, expect, scenario(text))
case(S, "file named ...yaml", ["experiment", "{tmp}/...yaml", "--out", "{tmp}/exp"],
     "...yaml: a scenario's file name must be a safe folder name", {"...yaml": SCENARIO})
case(S, "file named .x.yaml", ["experiment", "{tmp}/.x.yaml", "--out", "{tmp}/exp"],
     ".x.yaml: a scenario's file name must be a safe folder name", {".x.yaml": SCENARIO})
case(S, "scenario file missing", ["experiment", "{tmp}/gone.yaml", "--out", "{tmp}/exp"], "gone.yaml: file not found")

# --- output paths ---------------------------------------------------------------------------------
O = "outputs"
LONG = "n" * 300
case(O, "--out is a file", ["run", *FAST, "--out", "{tmp}/afile"], "--out {tmp}/afile: exists and is not a folder",
     {"afile": "x"})
case(O, "--out below a file", ["run", *FAST, "--out", "{tmp}/afile/sub"], "--out {tmp}/afile/sub: {tmp}/afile is a file",
     {"afile": "x"})
case(O, "--out in /proc", ["run", *FAST, "--out", "/proc/duckiesim-x"], "--out /proc/duckiesim-x: cannot write in /proc (",
     absent=("/proc/duckiesim-x",))
case(O, "--out read-only", ["run", *FAST, "--out", "{tmp}/ro/x"], "--out {tmp}/ro/x: folder {tmp}/ro is not writable",
     {"ro/keep": ""}, readonly="ro")
case(O, "--out name too long", ["run", *FAST, "--out", "{tmp}/" + LONG], "a name longer than 255 bytes")
case(O, "--rrd is a folder", ["run", *FAST, "--rrd", "{tmp}/sub"], "--rrd {tmp}/sub: is a folder, not a file", {"sub/keep": ""})
case(O, "--rrd ends in /", ["run", *FAST, "--rrd", "{tmp}/new/"], "--rrd {tmp}/new/: names a folder, not a file")
case(O, "--rrd in /proc", ["run", *FAST, "--rrd", "/proc/x.rrd"], "--rrd /proc/x.rrd: cannot write in /proc", absent=("/proc/x.rrd",))
case(O, "--rrd below a file", ["run", *FAST, "--rrd", "{tmp}/afile/r.rrd"], "{tmp}/afile is a file, not a folder", {"afile": "x"})
case(O, "--rrd read-only", ["run", *FAST, "--rrd", "{tmp}/ro/r.rrd"], "--rrd {tmp}/ro/r.rrd: folder {tmp}/ro is not writable",
     {"ro/keep": ""}, readonly="ro")
case(O, "--rrd a device", ["run", *FAST, "--rrd", "/dev/null"], "--rrd /dev/null: exists and is not a regular file")
case(O, "--rrd with a missing world", ["run", "--world", "nosuch", *FAST, "--rrd", "{tmp}/r.rrd"], "unknown world 'nosuch'")
case(O, "--rrd with a bad robot", ["run", "--arg", "samples=0", *FAST, "--rrd", "{tmp}/new/r.rrd", *OUT], "<samples> must be")
case(O, "--rrd with a start in a wall", ["run", "--start", "2.6,2.4,0", *FAST, "--rrd", "{tmp}/r.rrd"], "inside obstacle")
case(O, "urdf -o folder", ["urdf", "-o", "{tmp}/sub"], "-o {tmp}/sub: is a folder, not a file", {"sub/keep": ""})
case(O, "urdf -o /proc", ["urdf", "-o", "/proc/mybot.urdf"], "-o /proc/mybot.urdf: cannot write in /proc",
     absent=("/proc/mybot.urdf",))
case(O, "urdf -o below a file", ["urdf", "-o", "{tmp}/afile/r.urdf"], "{tmp}/afile is a file", {"afile": "x"})
case(O, "urdf -o /dev/null", ["urdf", "-o", "/dev/null"], "-o /dev/null: exists and is not a regular file")
case(O, "urdf -o read-only", ["urdf", "-o", "{tmp}/ro/r.urdf"], "-o {tmp}/ro/r.urdf: folder {tmp}/ro is not writable",
     {"ro/keep": ""}, readonly="ro")
case(O, "map --out read-only", ["map", "--out", "{tmp}/ro/m"], "--out {tmp}/ro/m.pgm: folder {tmp}/ro is not writable",
     {"ro/keep": ""}, readonly="ro")
case(O, "experiment --out read-only", ["experiment", "nominal", "--out", "{tmp}/ro/exp"],
     "--out {tmp}/ro/exp: folder {tmp}/ro is not writable", {"ro/keep": ""}, readonly="ro")
case(O, "map --out a folder prefix", ["map", "--out", "{tmp}/maps/"], "PREFIX must end in a file name")
case(O, "map --out empty", ["map", "--out", ""], "PREFIX must end in a file name")
case(O, "map --out in /proc", ["map", "--out", "/proc/m"], "--out /proc/m.pgm: cannot write in /proc", absent=("/proc/m.pgm",))
case(O, "map --out below a file", ["map", "--out", "{tmp}/afile/m"], "{tmp}/afile is a file", {"afile": "x"})
case(O, "map --out where PREFIX.yaml is a folder", ["map", "--out", "{tmp}/m"], "--out {tmp}/m.yaml: is a folder",
     {"m.yaml/keep": ""})
case(O, "experiment --out is a file", ["experiment", "nominal", "--out", "{tmp}/afile"],
     "--out {tmp}/afile: exists and is not a folder", {"afile": "x"})
case(O, "experiment --out in /proc", ["experiment", "nominal", "--out", "/proc/exp"], "--out /proc/exp: cannot write in /proc",
     absent=("/proc/exp",))
case(O, "experiment run folder is a file", ["experiment", "{tmp}/s.yaml", "--out", "{tmp}/exp"],
     "--out {tmp}/exp/s/default/seed0: exists and is not a folder",
     {"s.yaml": SCENARIO, "exp/s/default/seed0": "x"})
case(O, "bench --json folder", ["bench", "--quick", "--json", "{tmp}/sub"], "--json {tmp}/sub: is a folder", {"sub/keep": ""})

# --- resource bombs (a child process with 4 GB of address space) ---------------------------------
B = "bombs"
BOMB_CONFIG = ["run", "--config", "{tmp}/c.yaml", *FAST, *OUT]
case(B, "alias bomb in robot_args", BOMB_CONFIG, "c.yaml: YAML more than 500,000 nodes with its aliases expanded",
     {"c.yaml": "laughs:\n" + laughs() + "robot_args: {samples: *l9}\n"}, bomb=True)
case(B, "alias bomb in start", BOMB_CONFIG, "c.yaml: YAML more than 500,000 nodes",
     {"c.yaml": "x:\n" + laughs() + "start: *l9\n"}, bomb=True)
case(B, "alias bomb, small", BOMB_CONFIG, "c.yaml: unknown key 'x'", {"c.yaml": "x:\n" + laughs(levels=4) + "start: *l4\n"},
     bomb=True)
case(B, "alias bomb in a waypoint file", ["run", "--trajectory", "{tmp}/w.yaml", *FAST, *OUT], "w.yaml: YAML more than 500,000",
     {"w.yaml": "x:\n" + laughs() + "waypoints: *l9\n"}, bomb=True)
case(B, "alias bomb in a map yaml", ["run", "--map", "{tmp}/m.yaml", "--duration", "0.5", *OUT], "m.yaml: YAML more than",
     {"m.yaml": MAP_YAML.replace("origin: [0.0, 0.0, 0.0]", "x:\n" + laughs() + "origin: *l9"), "m.pgm": ROOM}, bomb=True)
case(B, "alias bomb in a scenario", EXPERIMENT, "s.yaml: YAML more than 500,000",
     {"s.yaml": "description: x\nseeds: [0]\nvariants:\n" + laughs() + "  - {name: a, run: {robot_args: {a: *l9}}}\n"}, bomb=True)
case(B, "alias bomb in a routes file", ["run", "--world", "{tmp}/w.xml", "--trajectory", "explore", *FAST, *OUT],
     "w.routes.yaml: YAML more than", {"w.xml": DEFAULT_WORLD, "w.routes.yaml": "x:\n" + laughs() + "explore: *l9\n"}, bomb=True)
case(B, "merge-key bomb", BOMB_CONFIG, "c.yaml: YAML more than 500,000 nodes",
     {"c.yaml": "a0: &a0 {" + ", ".join(f"k{i}: {i}" for i in range(10)) + "}\n" + "".join(
         f"a{n}: &a{n} [" + ", ".join([f"*a{n - 1}"] * 10) + "]\n" for n in range(1, 8)) + "localization: {<<: *a7}\n"},
     bomb=True)
case(B, "alias that holds itself in start", BOMB_CONFIG, "c.yaml: YAML alias *a at line 1 is inside the node it names",
     {"c.yaml": "start: &a [*a, 0, 0]\n"}, bomb=True)
case(B, "alias that holds itself in localizer_options", BOMB_CONFIG, "c.yaml: YAML alias *o",
     {"c.yaml": "localizer_options: &o {a: *o}\n"}, bomb=True)
case(B, "100,000 nested brackets", BOMB_CONFIG, "c.yaml: YAML nested more than 64 levels deep",
     {"c.yaml": "start: " + "[" * 100000 + "]" * 100000 + "\n"}, bomb=True)
case(B, "100,000 nested mappings", BOMB_CONFIG, "c.yaml: YAML nested more than 64 levels deep",
     {"c.yaml": "start: " + "{a: " * 100000 + "1" + "}" * 100000 + "\n"}, bomb=True)
case(B, "deep block nesting", BOMB_CONFIG, "c.yaml: YAML nested more than 64 levels deep",
     {"c.yaml": "".join(" " * i + "a:\n" for i in range(200)) + " " * 200 + "1\n"}, bomb=True)
case(B, "nested brackets in a scenario", EXPERIMENT, "s.yaml: YAML nested more than",
     {"s.yaml": "seeds: " + "[" * 50000 + "]" * 50000 + "\n"}, bomb=True)
case(B, "1,000,000 elements", BOMB_CONFIG, "c.yaml: YAML more than 500,000 nodes",
     {"c.yaml": "x: [" + "0," * 1_000_001 + "0]\n"}, bomb=True)
ENTITIES = ('<?xml version="1.0"?>\n<!DOCTYPE lolz [\n<!ENTITY lol0 "lollollollollollollollollollol">\n'
            + "".join(f'<!ENTITY lol{i} "' + f"&lol{i - 1};" * 10 + '">\n' for i in range(1, 10)) + "]>\n")
case(B, "XML entity bomb robot", RUN_ROBOT, "r.urdf: XML error: limit on input amplification factor",
     {"r.urdf": ENTITIES + '<robot name="&lol9;"/>\n'}, bomb=True)
case(B, "XML entity bomb world", RUN_WORLD, "w.xml: not an MJCF world (XML error: limit on input amplification",
     {"w.xml": ENTITIES + '<mujoco model="&lol9;"/>\n'}, bomb=True)
case(B, "xacro macros doubling 40 times", ["run", "--robot", "{tmp}/r.xacro", *FAST, *OUT],
     "r.xacro: xacro still expanding after 2 s",
     {"r.xacro": XACRO.format('<xacro:macro name="m0"><link name="l"/></xacro:macro>' + "".join(
         f'<xacro:macro name="m{i}"><xacro:m{i - 1}/><xacro:m{i - 1}/></xacro:macro>' for i in range(1, 41))
         + "<xacro:m40/>")}, bomb=True)
case(B, "map of 5100 x 5100 pixels", RUN_MAP, "m.pgm: 5100 x 5100 pixels, more than",
     {"m.yaml": MAP_YAML, "m.pgm": b"P5\n5100 5100\n255\n" + bytes(5100 * 5100)}, bomb=True)
case(B, "samples 1,000,000", ["run", "--arg", "samples=1000000", *FAST, *OUT], "<samples> must be a whole number",
     bomb=True)
case(B, "laser rate 1e9", ["run", "--arg", "laser_rate=1e9", *FAST, *OUT], "<update_rate> 1e+09 must be in", bomb=True)
case(B, "resolution 1e-3", ["map", "--resolution", "1e-3", "--out", "{tmp}/m"], "raise --resolution", bomb=True)
case(B, "waypoint at 1e12 m", RUN_ROUTE, "waypoints[1] [1e+12, 0] must be finite and within",
     {"w.yaml": route(waypoints="[[0, 0], [1.0e12, 0]]")}, bomb=True)


# --- found after the table above was green: other keys, other files ------------------------------
case(W, "physics step 1e-9 s", RUN_WORLD, "w.xml: <option timestep> 1e-09 s must be at least 1e-05 s",
     {"w.xml": world(('<option timestep="0.002"/>', '<option timestep="1e-9"/>'))})
case(W, "physics step 0", RUN_WORLD, "w.xml: <option timestep> 0 s must be at least 1e-05 s",
     {"w.xml": world(('<option timestep="0.002"/>', '<option timestep="0"/>'))})
case(W, "physics step negative", RUN_WORLD, "w.xml: <option timestep> -1 s must be at least",
     {"w.xml": world(('<option timestep="0.002"/>', '<option timestep="-1"/>'))})
case(W, "includes itself", RUN_WORLD, "w.xml: MJCF error: XML Error: File 'w.xml' already included",
     {"w.xml": world(("<worldbody>", '<include file="w.xml"/><worldbody>'))})
case(W, "includes a text file", RUN_WORLD, "w.xml: MJCF error", {"w.xml": world(("<worldbody>", '<include file="n.txt"/><worldbody>')),
                                                                  "n.txt": "not xml at all\n"})
case(W, "texture of 60000 x 60000", RUN_WORLD, "w.xml: <texture name='t'> makes 3.6e+09 texels, more than",
     {"w.xml": world(("<worldbody>", '<asset><texture name="t" builtin="checker" width="60000" height="60000" '
                                     'rgb1="1 1 1" rgb2="0 0 0"/></asset><worldbody>'))})
case(W, "height field of 60000 x 60000", RUN_WORLD, "w.xml: <hfield name='h'> makes 3.6e+09 cells",
     {"w.xml": world(("<worldbody>", '<asset><hfield name="h" nrow="60000" ncol="60000" size="1 1 1 1"/></asset><worldbody>'))})
case(W, "flexcomp of 200^3", RUN_WORLD, "w.xml: <flexcomp name='f'> makes 8e+06 elements",
     {"w.xml": world(("<worldbody>", '<worldbody><flexcomp name="f" type="grid" count="200 200 200" '
                                     'spacing="0.01 0.01 0.01" pos="3 3 1"/>'))})
case(W, "an added obstacle named like a wall", ["run", "--world", "{tmp}/w.xml", "--config", "{tmp}/c.yaml", *FAST, *OUT],
     "w.xml: world_changes.add: obstacle 'wall_north': the world has a geom of that name already",
     {"w.xml": DEFAULT_WORLD, "c.yaml": "world_changes: {add: [{name: wall_north, x: 3, y: 3}]}\n"})
case(W, "two added obstacles of one name", ["run", "--config", "{tmp}/c.yaml", *FAST, *OUT],
     "obstacle 'crate': the world has a geom of that name already",
     {"c.yaml": "world_changes: {add: [{name: crate, x: 3, y: 0}, {name: crate, x: -3, y: 0}]}\n"})
case(W, "world is a named pipe", ["run", "--world", "{tmp}/w.xml", *FAST, *OUT], "w.xml: not a regular file", {"w.xml": FIFO})
case(W, "map world is a named pipe", ["run", "--world", "{tmp}/m.yaml", *FAST, *OUT], "m.yaml: not a regular file",
     {"m.yaml": FIFO})
case(M, "image is a named pipe", RUN_MAP, "m.yaml: image {tmp}/m.pgm is not a regular file", {"m.yaml": MAP_YAML, "m.pgm": FIFO})
case(P, "waypoints in one place", RUN_ROUTE, "w.yaml: the waypoints are all in one place",
     {"w.yaml": route(waypoints="[[1, 1], [1, 1], [1, 1]]")})
case(P, "looping route in one place", RUN_ROUTE, "w.yaml: the waypoints are all in one place",
     {"w.yaml": route(waypoints="[[0, 0], [0.001, 0]]", loop="true")})
case(P, "waypoint file is a named pipe", RUN_ROUTE, "w.yaml: not a regular file", {"w.yaml": FIFO})
case(F, "a key given twice", RUN_CONFIG, "c.yaml: YAML key 'duration' given twice in one mapping (line 3)",
     {"c.yaml": QUICK + "duration: 2\n"})
case(F, "a nested key given twice", RUN_CONFIG, "c.yaml: YAML key 'slip' given twice",
     {"c.yaml": QUICK + "simulation: {encoders: {slip: 0.1, slip: 0.2}}\n"})
case(F, "config is a named pipe", RUN_CONFIG, "c.yaml: not a regular file", {"c.yaml": FIFO})
case(F, "plug-in option nan", RUN_CONFIG, "c.yaml: localizer_options: alpha1: expected a finite number, got nan",
     {"c.yaml": f"localizer: '{PLUGIN}'\nduration: 0.5\nlocalizer_options: {{alpha1: .nan}}\n"}, plugin=True)
case(F, "plug-in option unknown", RUN_CONFIG, "c.yaml: localizer_options: unknown key 'alpha9'",
     {"c.yaml": f"localizer: '{PLUGIN}'\nduration: 0.5\nlocalizer_options: {{alpha9: 1}}\n"}, plugin=True)
case(F, "plug-in option text", RUN_CONFIG, "c.yaml: localizer_options: alpha1: expected a number, got 'x'",
     {"c.yaml": f"localizer: '{PLUGIN}'\nduration: 0.5\nlocalizer_options: {{alpha1: x}}\n"}, plugin=True)
case(S, "plug-in option in a variant", EXPERIMENT, "s.yaml: variants[1] (b): localizer_options: alpha1: expected a finite",
     scenario(f"description: x\nrun: {{duration: 0.5, localizer: '{PLUGIN}'}}\nseeds: [0]\nvariants: [{{name: a}}, "
              f"{{name: b, run: {{localizer_options: {{alpha1: -.inf}}}}}}]\n"), plugin=True)
case(C, "--arg with a typo", ["run", "--arg", "sample=100", *FAST, *OUT],
     "mybot.xacro: no xacro argument 'sample' (it has: laser_rate, laser_stddev, samples)")
case(F, "robot_args with a typo", RUN_CONFIG, "mybot.xacro: no xacro argument 'laser_stdev'",
     {"c.yaml": QUICK + "robot_args: {laser_stdev: '0.02'}\n"})
case(R, "xacro argument for a URDF", ["run", "--robot", "{tmp}/r.urdf", "--arg", "samples=100", *FAST, *OUT],
     "r.urdf: no xacro argument 'samples' (it has none)", {"r.urdf": URDF})
case(R, "laser 1e300 m away", RUN_ROBOT, "joint 'hokuyo_joint': <origin xyz='1e300 0 0.1'> must be within +-1000",
     {"r.urdf": robot(('xyz="0.15 0 0.1"', 'xyz="1e300 0 0.1"'))})
case(R, "a link of 1e300 kg", RUN_ROBOT, "link 'camera': <mass value='1e300'> must be within +-1e+06",
     {"r.urdf": robot(('<mass value="0.1"/>', '<mass value="1e300"/>'))})
case(R, "xacro includes /dev/zero", ["urdf", "{tmp}/r.xacro"], "r.xacro: XML error: not well-formed",
     {"r.xacro": XACRO.format('<xacro:include filename="/dev/zero"/>')})
case(R, "robot is a named pipe", RUN_ROBOT, "r.urdf: not a regular file (a robot description must be one)", {"r.urdf": FIFO})
case(C, "10 days at 200 Hz", ["run", "--duration", "864000", "--arg", "laser_rate=200", "--localizer", "none", *OUT],
     "duration 864000 s at 200 Hz is 1.73e+08 scans, more than 3.5e+07")
case(C, "saving a day of scans", ["run", "--duration", "86400", "--save-scans", "--localizer", "none", *OUT],
     "save_scans: 3.46e+06 scans of 720 beams are 10.0 GB of ranges, more than 2 GB")
case(C, "map start 99 km away", ["map", "--start", "99999,0,0", "--out", "{tmp}/m"], "map: a 0.02 m grid over 1e+05 x 12.2 m")
TIGHT_ROOM = """<mujoco><worldbody><geom name="floor" type="plane" size="2 2 0.1"/>
  <geom name="n" type="box" pos="0 0.45 0.25" size="0.5 0.1 0.25"/><geom name="s" type="box" pos="0 -0.45 0.25" size="0.5 0.1 0.25"/>
  <geom name="e" type="box" pos="0.45 0 0.25" size="0.1 0.5 0.25"/><geom name="w" type="box" pos="-0.45 0 0.25" size="0.1 0.5 0.25"/>
</worldbody></mujoco>"""
case(C, "map of a world too tight to explore", ["map", "--world", "{tmp}/w.xml", "--out", "{tmp}/m"],
     "trajectory explore in {tmp}/w.xml: no place in the map is 0.47 m from every wall (the robot's reach 0.42 m "
     "+ 0.05 m)", {"w.xml": TIGHT_ROOM})
case(C, "goal unreachable", ["run", "--goal", "2.6,2.4", "--localizer", "none", "--out", "{tmp}/o"],
     "goal (2.6, 2.4) is not reachable by a robot reaching 0.42 m (+0.05 m): -0.03 m from a wall there")
case(C, "goal not a point", ["run", "--goal", "2.6", "--out", "{tmp}/o"], "argument --goal: expected X,Y")
case(F, "kidnap into a wall", RUN_CONFIG, "kidnap.to -3.4,2.6,0 puts the robot inside obstacle 'box_nw'",
     {"c.yaml": QUICK + "kidnap: {at: 0.1, to: [-3.4, 2.6, 0]}\n"})


# --- the checks -----------------------------------------------------------------------------------

def _fill(text: str, tmp: Path) -> str:
    return text.replace("{tmp}", str(tmp)).replace("{ROOT}", str(ROOT))


def _materialize(item: Case, tmp: Path) -> list[str]:
    for name, content in item.files.items():
        path = tmp / name
        path.parent.mkdir(parents=True, exist_ok=True)
        if content is FIFO:
            os.mkfifo(path)
        elif isinstance(content, bytes):
            path.write_bytes(content)
        else:
            path.write_text(content)
    return [_fill(word, tmp) for word in item.argv]


def _listing(tmp: Path) -> dict:
    return {str(path.relative_to(tmp)): (path.is_dir(), path.stat().st_size if path.is_file() else 0)
            for path in sorted(tmp.rglob("*"))}


class _LockedFolder:
    """Make a folder unwritable: chattr +i as root (who ignores permissions), chmod otherwise."""

    def __init__(self, path: Path):
        self.path, self.how = path, None

    def __enter__(self):
        if os.geteuid() == 0:
            if subprocess.run(["chattr", "+i", str(self.path)], capture_output=True).returncode == 0:
                self.how = "chattr"
        else:
            self.path.chmod(0o555)
            self.how = "chmod"
        if self.how is None:
            pytest.skip("cannot make a read-only folder here (no chattr)")
        return self

    def __exit__(self, *exc):
        if self.how == "chattr":
            subprocess.run(["chattr", "-i", str(self.path)], check=True)
        elif self.how == "chmod":
            self.path.chmod(0o755)


class _CurrentStderr(logging.Handler):
    """What cli.main's logging.basicConfig does in a real process: warnings on (the current) stderr."""

    def emit(self, record):
        sys.stderr.write(f"duckiesim: {record.getMessage()}\n")


def _check(item: Case, tmp: Path, code, out: str, err: str, before: dict) -> None:
    lines = err.splitlines()
    assert code == 2, f"exit {code}, stderr:\n{err[-3000:]}"
    assert "Traceback" not in err, err[-3000:]
    assert len(lines) == 1, f"{len(lines)} stderr lines:\n{err[-3000:]}"
    assert lines[0].startswith("duckiesim: error: "), lines[0]
    assert _fill(item.expect, tmp) in lines[0], f"expected {_fill(item.expect, tmp)!r} in\n{lines[0]}"
    assert len(lines[0]) < 1000, f"{len(lines[0])} characters: {lines[0][:1000]}"
    assert out == "", out[:2000]
    assert _listing(tmp) == before, "files were written"
    for path in item.absent:
        assert not Path(path).exists(), path


INLINE = [item for item in CASES if not item.bomb]
BOMBS = [item for item in CASES if item.bomb]


@pytest.mark.parametrize("item", INLINE, ids=[item.id for item in INLINE])
def test_hostile_input(item, tmp_path, capfd, monkeypatch):
    tmp = tmp_path / "case"
    tmp.mkdir()
    argv = _materialize(item, tmp)
    monkeypatch.chdir(tmp)  # outputs with default or relative names would land here
    if item.plugin:
        monkeypatch.syspath_prepend(str(ROOT / "examples" / "odometry_localizer"))
    handler = _CurrentStderr(logging.WARNING)
    logging.getLogger().addHandler(handler)
    locked = _LockedFolder(tmp / item.readonly) if item.readonly else None
    try:
        if locked:
            locked.__enter__()
        before = _listing(tmp)
        capfd.readouterr()
        code = main(argv)
        out, err = capfd.readouterr()
    finally:
        logging.getLogger().removeHandler(handler)
        if locked:
            locked.__exit__()
    _check(item, tmp, code, out, err, before)


CHILD = r"""
import contextlib, io, json, logging, os, sys, time, traceback

class CurrentStderr(logging.Handler):
    def emit(self, record):
        sys.stderr.write("duckiesim: " + record.getMessage() + "\n")

logging.basicConfig(level=logging.WARNING, handlers=[CurrentStderr()])
import duckiesim.limits
duckiesim.limits.XACRO_SECONDS = 2.0  # the production deadline is 30 s
from duckiesim.cli import main

results = {}
for name, folder, argv in json.load(sys.stdin):
    os.chdir(folder)
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        began = time.perf_counter()
        try:
            code = main(argv)
        except BaseException as error:
            code = "crash"
            err.write(traceback.format_exc())
    results[name] = [code, out.getvalue(), err.getvalue(), time.perf_counter() - began]
print(json.dumps(results))
"""


def _bounded_memory():
    resource.setrlimit(resource.RLIMIT_AS, (BOMB_MEMORY_BYTES, BOMB_MEMORY_BYTES))


@pytest.fixture(scope="module")
def bomb_results(tmp_path_factory):
    base = tmp_path_factory.mktemp("bombs")
    jobs, folders, befores = [], {}, {}
    for index, item in enumerate(BOMBS):
        tmp = base / f"case{index}"
        tmp.mkdir()
        argv = _materialize(item, tmp)
        folders[item.id], befores[item.id] = tmp, _listing(tmp)
        jobs.append([item.id, str(tmp), argv])
    completed = subprocess.run([sys.executable, "-c", CHILD], input=json.dumps(jobs), capture_output=True, text=True,
                               timeout=BOMB_TIMEOUT_S, preexec_fn=_bounded_memory, cwd=base)
    assert completed.returncode == 0, completed.stderr[-3000:]
    return json.loads(completed.stdout), folders, befores


@pytest.mark.parametrize("item", BOMBS, ids=[item.id for item in BOMBS])
def test_resource_bomb(item, bomb_results):
    results, folders, befores = bomb_results
    code, out, err, seconds = results[item.id]
    print(f"{item.id}: {seconds:.2f} s")
    _check(item, folders[item.id], code, out, err, befores[item.id])


def test_corpus_size():
    counts = Counter(item.category for item in CASES)
    print("\nhostile-input cases per category: " + ", ".join(f"{name} {count}" for name, count in counts.items())
          + f"; total {len(CASES)}")
    assert len(CASES) >= 150
    assert len({item.id for item in CASES}) == len(CASES), "case names must be unique"
    assert set(counts) == {"cli", "config", "robot", "world", "map", "waypoints", "scenario", "outputs", "bombs"}
