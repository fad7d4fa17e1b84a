"""Scripted drivers: named trajectories and waypoint files, followed by pure pursuit.

A driver turns (time, pose) into a cmd_vel (v, w). The scripted ones follow a polyline with a
pure-pursuit controller on the true pose: they are a test harness, so the path driven must not
depend on the localizer or on odometry noise. ``square`` and ``figure8`` are drawn relative to the
start pose; ``explore`` and other routes come from the world's ``<world>.routes.yaml``, in the
map frame. A waypoint file (YAML) has the same keys as one route (see ``Route``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from duckiesim import se2
from duckiesim.errors import ConfigError
from duckiesim.limits import MAX_COORDINATE_M, MAX_ROUTE_POINTS

NAMED = ("square", "figure8", "explore", "bump")


class Driver(Protocol):
    """What the run loop uses of a driver, all of it."""

    @property
    def finished(self) -> bool:
        """No more commands: the run ends (unless keep_running)."""

    @property
    def keep_running(self) -> bool:
        """Go on past ``finished``'s route end, until the user quits (teleop)."""

    def command(self, t: float, map_T_base: np.ndarray) -> tuple[float, float]:
        """cmd_vel (v m/s, w rad/s) for simulated time t at the true pose map_T_base."""

    def close(self) -> None:
        """Give back what it holds (a terminal)."""


@runtime_checkable
class RouteDriver(Driver, Protocol):
    """A driver along a known path: random starts and random kidnaps pick points of it."""

    def pose_at(self, index: int) -> np.ndarray: ...

    def random_index(self, rng: np.random.Generator, away_from=None, min_distance: float = 0.0) -> int: ...

    def resume_at(self, index: int) -> None: ...


@dataclass(frozen=True)
class Route:
    """A waypoint route; ``frame: start`` makes waypoints relative to the start pose."""

    waypoints: tuple[tuple[float, float], ...]
    speed: float = 0.3
    loop: bool = False
    frame: str = "map"
    lookahead: float = 0.4
    max_turn_rate: float = 1.2

    @staticmethod
    def from_dict(data: dict, source: str) -> "Route":
        if not isinstance(data, dict):
            raise ConfigError(f"{source}: a route must be a mapping with 'waypoints'")
        known = {f.name for f in fields(Route)}
        for key in data:
            if key not in known:
                raise ConfigError(f"{source}: unknown key '{key}' (known: {', '.join(sorted(known))})")
        if "waypoints" not in data:
            raise ConfigError(f"{source}: missing key 'waypoints'")
        raw = data["waypoints"]
        if not isinstance(raw, (list, tuple)):
            raise ConfigError(f"{source}: 'waypoints' must be a list of [x, y] pairs, not {type(raw).__name__}")
        waypoints = []
        for index, point in enumerate(raw):
            if not isinstance(point, (list, tuple)) or len(point) != 2 \
                    or not all(_is_number(v) for v in point):
                raise ConfigError(f"{source}: waypoints[{index}] must be an [x, y] pair of numbers, not {_show(point)}")
            x, y = (float(v) for v in point)
            if not all(math.isfinite(v) and abs(v) <= MAX_COORDINATE_M for v in (x, y)):
                raise ConfigError(f"{source}: waypoints[{index}] [{x:g}, {y:g}] must be finite and within "
                                  f"{MAX_COORDINATE_M:g} m of the origin")
            waypoints.append((x, y))
        if len(waypoints) < 2:
            raise ConfigError(f"{source}: a route needs at least 2 waypoints")
        if "loop" in data and not isinstance(data["loop"], bool):
            raise ConfigError(f"{source}: 'loop' must be true or false, not {_show(data['loop'])}")
        if "frame" in data and data["frame"] not in ("map", "start"):
            raise ConfigError(f"{source}: 'frame' must be 'map' or 'start', not {_show(data['frame'])}")
        limits = {"speed": (10.0, "m/s"), "lookahead": (100.0, "m"), "max_turn_rate": (20.0, "rad/s")}
        for name, (high, unit) in limits.items():
            if name not in data:
                continue
            value = data[name]
            if not _is_number(value) or not (math.isfinite(value) and 0 < value <= high):
                raise ConfigError(f"{source}: '{name}' must be a number in (0, {high:g}] {unit}, not {_show(value)}")
        route = Route(waypoints=tuple(waypoints), **{k: v for k, v in data.items() if k != "waypoints"})
        length = sum(math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in zip(waypoints, waypoints[1:] + waypoints[:1]))
        if length < DENSIFY_SPACING_M:
            raise ConfigError(f"{source}: the waypoints are all in one place: a route must go somewhere")
        if length / DENSIFY_SPACING_M > MAX_ROUTE_POINTS:
            raise ConfigError(f"{source}: the route is {length:.3g} m long, more than the "
                              f"{MAX_ROUTE_POINTS * DENSIFY_SPACING_M / 1000:g} km a route may have")
        return route


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _show(value) -> str:
    from duckiesim.config import show

    return show(value)


DENSIFY_SPACING_M = 0.05


def _densify(points: np.ndarray, spacing: float = DENSIFY_SPACING_M) -> np.ndarray:
    dense = [points[0]]
    for a, b in zip(points[:-1], points[1:]):
        count = max(1, int(math.ceil(np.linalg.norm(b - a) / spacing)))
        dense.extend(a + (b - a) * (i / count) for i in range(1, count + 1))
    return np.array(dense)


def figure8_points(radius: float = 1.2) -> np.ndarray:
    """Two circles tangent at the start, left loop then right loop, both leaving along +x."""
    s = np.linspace(0.0, 2.0 * np.pi, 200, endpoint=False)
    left = np.column_stack([radius * np.sin(s), radius * (1.0 - np.cos(s))])
    right = np.column_stack([radius * np.sin(s), -radius * (1.0 - np.cos(s))])
    return np.vstack([left, right, left[:1]])


def square_points(side: float = 2.0) -> np.ndarray:
    return np.array([[0.0, 0.0], [side, 0.0], [side, side], [0.0, side], [0.0, 0.0]])


END_TOLERANCE_M = 0.2  # a route without a loop ends this close to its last point (closer, it would circle it)
END_POINTS = int(END_TOLERANCE_M / DENSIFY_SPACING_M)  # ... once the path's closest point is this near its end


def random_path_index(path: np.ndarray, rng: np.random.Generator, away_from=None, min_distance: float = 0.0) -> int:
    """A random point of a polyline but its last (at least ``min_distance`` from ``away_from`` where any is)."""
    candidates = np.arange(len(path) - 1)
    if away_from is not None:
        far = np.linalg.norm(path[candidates] - np.asarray(away_from)[:2], axis=1) >= min_distance
        candidates = candidates[far] if far.any() else candidates
    return int(rng.choice(candidates))


class PurePursuit:
    """Follows a polyline at constant speed; turns in place when the target is behind it."""

    keep_running = False

    def __init__(self, path_map: np.ndarray, route: Route):
        self.path = _densify(np.asarray(path_map, dtype=float))
        self.route = route
        self.finished = False
        self._index = 0
        self._window = max(4, int(2.0 * route.lookahead / 0.05))
        # path indices from any point on, a window long (around the loop's end for a loop), and the
        # path as floats: the per-scan search runs over a few points
        self._indices_list = (np.arange(len(self.path) + self._window) % len(self.path)).tolist() if route.loop else \
            list(range(len(self.path) + self._window))
        self._points = [tuple(point) for point in self.path.tolist()]

    def pose_at(self, index: int) -> np.ndarray:
        """The path's point ``index`` with the heading of the path there."""
        path = self.path
        following = path[min(index + 1, len(path) - 1)] if index + 1 < len(path) or not self.route.loop \
            else path[0]
        previous = path[index] if not np.allclose(following, path[index]) else path[max(index - 1, 0)]
        direction = following - previous if not np.allclose(following, previous) else np.array([1.0, 0.0])
        return np.array([*path[index], math.atan2(direction[1], direction[0])])

    def random_index(self, rng: np.random.Generator, away_from=None, min_distance: float = 0.0) -> int:
        """A random point of the path (at least ``min_distance`` from ``away_from``)."""
        return random_path_index(self.path, rng, away_from, min_distance)

    def resume_at(self, index: int) -> None:
        """Carry on from point ``index`` (after the robot was put there)."""
        self._index = int(index)
        self.finished = False

    def close(self) -> None:
        pass

    def command(self, t: float, map_T_base: np.ndarray) -> tuple[float, float]:
        if self.finished:
            return 0.0, 0.0
        route, path = self.route, self.path
        x, y, yaw = (float(value) for value in map_T_base[:3])
        points, count = self._points, len(self._points)
        # Search the closest point only a little ahead of the last one: paths cross themselves.
        # (In floats: a window of a few points, 40 times a simulated second.)
        closest, nearest = self._index, math.inf
        for index in self._indices_list[self._index:self._index + self._window]:
            if not route.loop and index >= count:
                break
            px, py = points[index]
            gap = (px - x) * (px - x) + (py - y) * (py - y)
            if gap < nearest:
                closest, nearest = index, gap
        self._index = closest
        if not route.loop and self._index >= count - 1 - END_POINTS and \
                math.hypot(points[-1][0] - x, points[-1][1] - y) < END_TOLERANCE_M:
            self.finished = True
            return 0.0, 0.0
        target_index = self._lookahead_point(x, y)
        c, s = math.cos(yaw), math.sin(yaw)
        dx, dy = points[target_index][0] - x, points[target_index][1] - y
        ahead_m, left_m = c * dx + s * dy, c * dy - s * dx  # the target in the base frame
        distance = math.hypot(ahead_m, left_m)
        alpha = math.atan2(left_m, ahead_m)
        if abs(alpha) > math.pi / 2:
            return 0.0, math.copysign(route.max_turn_rate, alpha)
        curvature = 2.0 * math.sin(alpha) / max(distance, 1e-6)
        v = route.speed * max(0.2, math.cos(alpha))
        if not route.loop and target_index == len(path) - 1:
            v = min(v, max(0.05, distance))
        w = min(max(v * curvature, -route.max_turn_rate), route.max_turn_rate)
        return v, w

    def _lookahead_point(self, x: float, y: float) -> int:
        """The first path point from the closest one on that is at least the lookahead away (the
        path's end if none is, or the closest one again after a whole lap)."""
        points, count, lookahead2 = self._points, len(self._points), self.route.lookahead ** 2
        index = self._index
        for _ in range(count):
            px, py = points[index]
            if (px - x) * (px - x) + (py - y) * (py - y) >= lookahead2:
                return index
            if not self.route.loop and index == count - 1:
                return index
            index = (index + 1) % count
        return index


class TimedDriver:
    """Commands held for set times, whatever happens (a bump test pushes against a wall on purpose:
    it is not a route, and the run does not stop at the contact)."""

    keep_running = False

    def __init__(self, segments: list[tuple[float, float, float]]):
        self.segments = [(float(duration), float(v), float(w)) for duration, v, w in segments]
        self.ends = np.cumsum([duration for duration, _, _ in self.segments])
        self.finished = False

    def command(self, t: float, map_T_base: np.ndarray) -> tuple[float, float]:
        index = int(np.searchsorted(self.ends, t, side="right"))
        if index >= len(self.segments):
            self.finished = True
            return 0.0, 0.0
        return self.segments[index][1], self.segments[index][2]

    def close(self) -> None:
        pass


BUMP_SPEED = 0.2  # m/s, towards the obstacle ahead and back
BUMP_PUSH_S = 3.0  # pushing against it after the contact
BUMP_BACK_S = 2.0
BUMP_RAMP_S = 0.5  # allowance for the wheels' acceleration ramp


def bump_driver(clear_ahead_m: float) -> TimedDriver:
    """Drive straight at the obstacle ``clear_ahead_m`` ahead of the robot's front, push against
    it for BUMP_PUSH_S while the wheels slip (the odometry runs on, the scans do not), back off,
    stop."""
    approach = max(clear_ahead_m, 0.0) / BUMP_SPEED + BUMP_RAMP_S
    return TimedDriver([(approach + BUMP_PUSH_S, BUMP_SPEED, 0.0), (BUMP_BACK_S, -BUMP_SPEED, 0.0), (1.0, 0.0, 0.0)])


class RecordedPathDriver:
    """Drives a recorded trajectory in time (a TUM file or a corrected CARMEN log, map frame): at
    simulated time t the robot is steered onto the recording's pose at its first stamp + t, with the
    recording's own speeds as feed-forward (Kanayama et al. 1990's tracking law: stops, turns in place
    and speed changes happen when they happened). The recording's poses are taken as the robot's
    centre of rotation, its axle's midpoint (``axle_x`` ahead of base_link): a robot whose base_link
    sits elsewhere then turns in place where the recording did. Its path is a polyline too, so
    random starts and kidnaps work on it."""

    keep_running = False
    GAIN_ALONG = 2.0  # 1/s
    GAIN_ACROSS = 8.0  # 1/m^2
    GAIN_HEADING = 3.0  # 1/m

    def __init__(self, stamps: np.ndarray, map_T_base: np.ndarray, label: str, max_speed: float = 1.5,
                 max_turn_rate: float = 3.0):
        order = np.argsort(stamps, kind="stable")
        stamps, poses = np.asarray(stamps, dtype=float)[order], np.asarray(map_T_base, dtype=float)[order]
        keep = np.concatenate([[True], np.diff(stamps) > 1e-6])  # repeated stamps: the first pose
        self.stamps, self.poses = stamps[keep] - stamps[keep][0], poses[keep]
        if len(self.stamps) < 2:
            raise ConfigError(f"trajectory {label}: a recorded path needs at least two poses at distinct stamps")
        self.yaw = np.unwrap(self.poses[:, 2])
        self.label = label
        self.max_speed, self.max_turn_rate = max_speed, max_turn_rate
        self.path = self.poses[:, :2]
        self.route = Route(waypoints=((0.0, 0.0), (1.0, 1.0)), loop=False, frame="map")
        self.finished = False
        self._offset = 0.0  # s into the recording at simulated time 0 (resume_at moves it)
        self.axle_x = 0.0  # the driven robot's axle midpoint, ahead of its base_link (runner sets it)

    @property
    def duration(self) -> float:
        return float(self.stamps[-1])

    @property
    def offset(self) -> float:
        """s into the recording at simulated time 0."""
        return self._offset

    def reference_at(self, t: float) -> tuple[np.ndarray, float, float]:
        """(pose, v, w) of the recording at ``t`` s after its start (pose interpolated, velocities of
        the segment t falls in)."""
        stamps = self.stamps
        index = int(np.clip(np.searchsorted(stamps, t, side="right") - 1, 0, len(stamps) - 2))
        span = stamps[index + 1] - stamps[index]
        fraction = float(np.clip((t - stamps[index]) / span, 0.0, 1.0))
        a, b = self.poses[index], self.poses[index + 1]
        yaw = self.yaw[index] + fraction * (self.yaw[index + 1] - self.yaw[index])
        pose = np.array([a[0] + fraction * (b[0] - a[0]), a[1] + fraction * (b[1] - a[1]), se2.wrap_angle(yaw)])
        motion = se2.between(a, b)
        return pose, float(motion[0] / span), float((self.yaw[index + 1] - self.yaw[index]) / span)

    def pose_at(self, index: int) -> np.ndarray:
        """The base_link pose that puts the robot's axle on the recording's pose ``index``."""
        return se2.compose(self.poses[int(index)], np.array([-self.axle_x, 0.0, 0.0]))

    def random_index(self, rng: np.random.Generator, away_from=None, min_distance: float = 0.0) -> int:
        return random_path_index(self.path, rng, away_from, min_distance)

    def resume_at(self, index: int) -> None:
        self._offset = float(self.stamps[int(index)])
        self.finished = False

    def close(self) -> None:
        pass

    def command(self, t: float, map_T_base: np.ndarray) -> tuple[float, float]:
        t = t + self._offset
        if self.finished or t > self.duration:
            self.finished = True
            return 0.0, 0.0
        reference, v_ref, w_ref = self.reference_at(t)
        map_T_axle = se2.compose(map_T_base, np.array([self.axle_x, 0.0, 0.0]))
        ex, ey, _ = se2.between(map_T_axle, reference)
        heading = se2.wrap_angle(reference[2] - map_T_base[2])
        v = v_ref * math.cos(heading) + self.GAIN_ALONG * ex
        w = w_ref + v_ref * (self.GAIN_ACROSS * ey + self.GAIN_HEADING * math.sin(heading)) \
            + (self.GAIN_HEADING * heading if abs(v_ref) < 0.05 else 0.0)  # standing: turn onto its heading
        return (float(np.clip(v, -self.max_speed, self.max_speed)),
                float(np.clip(w, -self.max_turn_rate, self.max_turn_rate)))


RECORDED_SUFFIXES = (".tum", ".txt", ".gz", ".xz", ".log")


def recorded_path(trajectory: str) -> RecordedPathDriver | None:
    """A TUM file or a corrected CARMEN log given as a trajectory (None: not one)."""
    path = Path(trajectory)
    if path.suffix not in RECORDED_SUFFIXES or not path.is_file():
        return None
    from duckiesim.reference import load_reference

    try:
        reference = load_reference(path)
    except ConfigError as error:
        raise ConfigError(f"trajectory {path}: {str(error).removeprefix(f'--reference {path}: ')}") from None
    return RecordedPathDriver(reference.stamps, reference.map_T_base, str(path))


def load_route_file(path: Path) -> Route:
    from duckiesim.config import load_yaml

    return Route.from_dict(load_yaml(path), str(path))


def make_driver(trajectory: str, start_map_T_base: np.ndarray, world_routes: dict, world_source: str) -> PurePursuit:
    """A named trajectory, a route of the world, or a waypoint file's path."""
    if trajectory == "square":
        route, points = Route(waypoints=tuple(map(tuple, square_points())), loop=True, frame="start"), square_points()
    elif trajectory == "figure8":
        route, points = Route(waypoints=((0, 0), (1, 1)), loop=True, frame="start"), figure8_points()
    elif trajectory in world_routes:
        route = Route.from_dict(world_routes[trajectory], f"{world_source} routes: {trajectory}")
        points = np.array(route.waypoints)
    elif (recorded := recorded_path(trajectory)) is not None:
        return recorded
    elif trajectory.endswith((".yaml", ".yml")) or Path(trajectory).exists():
        route = load_route_file(Path(trajectory))
        points = np.array(route.waypoints)
    else:
        known = sorted(set(NAMED[:2]) | set(world_routes))
        raise ConfigError(f"unknown trajectory '{trajectory}' for world {world_source} "
                          f"(known: {', '.join(known)}; or a waypoint .yaml file)")
    if route.frame == "start":
        points = se2.transform_points(start_map_T_base, points)
    return PurePursuit(points, route)
