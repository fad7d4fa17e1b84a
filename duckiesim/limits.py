"""Limits on what a user's input may ask for, checked before any work starts (one place, so that
messages and documentation agree). Each is far beyond what a real robot, lidar or building needs
and far below what would exhaust a laptop's memory or patience; a message that cites one says
which option or key to change.
"""

from __future__ import annotations

# --- files ---
MAX_YAML_BYTES = 4 * 1024 * 1024  # a 100,000-waypoint route is ~2 MB; configs are a few KB
MAX_YAML_DEPTH = 64  # nesting of lists and mappings (configs nest 5 deep)
MAX_YAML_NODES = 500_000  # scalars, lists and mappings, with every alias (*name) expanded: ~3 s to load
MAX_XML_BYTES = 50 * 1024 * 1024  # an MJCF world or a URDF, as read or as expanded
MAX_JSON_BYTES = 10 * 1024 * 1024  # the figures a map carries beside it (PREFIX.json)
XACRO_SECONDS = 30.0  # expanding the shipped mybot takes 0.2 s; runaway macros take forever

# --- time and numbers ---
MAX_DURATION_S = 10 * 24 * 3600.0  # 10 days of simulated time
MAX_SEED = 2**64 - 1  # one 64-bit word of numpy's SeedSequence
MAX_COORDINATE_M = 1e5  # poses, waypoints, obstacles: 100 km from the map origin
MAX_ROUTE_POINTS = 2_000_000  # a route densified every 5 cm: 100 km of path
MAX_RUN_SCANS = 35_000_000  # 10 days at 40 Hz: ~7 GB of TUM files, ~10 GB of per-scan log
MAX_SAVED_RANGES = 500_000_000  # --save-scans: 2 GB of float32 ranges, held whole to write scans.npz
MAX_SCENARIO_RUNS = 10_000  # variants x seeds of one scenario (all shipped ones: 278)
MAX_WORKERS = 1024  # experiment --workers

# --- the laser (real 2D lidars: 180-25,000 beams, 1-100 Hz, 4-250 m, 50k-250k beams/s) ---
MAX_LASER_SAMPLES = 100_000
MIN_LASER_RATE_HZ = 0.1
MAX_LASER_RATE_HZ = 200.0
MAX_LASER_BEAMS_PER_S = 2_000_000  # 10,000 beams at 200 Hz: ~0.4 s of ray casting per simulated s
MAX_LASER_RANGE_M = 1000.0

# --- worlds and maps ---
MAX_GRID_CELLS = 25_000_000  # 100 x 100 m at 2 cm, 250 x 250 m at 5 cm (0.1-1 GB while working)
MAX_WORLD_GEOMS = 10_000  # MuJoCo takes 0.25 s to add 10,000 geoms and 1 s for 20,000 (it grows)
MAP_GRID_MARGIN_M = 2.0  # a map's grid spans the world's obstacles, route and start plus this
MAX_MAP_RETURNS = 40_000_000  # laser returns `map` keeps to measure its map (~1.3 GB at 32 B each)
