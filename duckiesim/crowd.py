"""People walking through the world, in no map (numpy and scipy only).

Each person is a cylinder (``radius_m``, 1.7 m tall) walking at ``speed_m_s`` in a heading that
wanders (a new one within +-60 deg every few seconds on average), in the free space the robot
starts in. A step that would bring a person within ``radius_m`` + 5 cm of a wall or obstacle, within
``keep_away_m`` of the robot's body or within 10 cm of another person is not taken: the person
turns to a random heading that is free instead (people give way to a robot; a person cornered by
it stands still, and the robot may then touch them: a collision, reported as any other).

Positions come from the world's true geometry (``world.reference_grid``), so people never stand in
a wall; their draws have a stream of their own (the same seed gives the same walks, and the same
sensor noise as a run without them).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

CROWD_STREAM = 0x70706C65  # "pple": the walkers draw from SeedSequence(seed, spawn_key=(this,))
WALL_MARGIN_M = 0.05
PERSON_GAP_M = 0.1
WANDER_EVERY_S = 4.0  # mean time between heading changes
WANDER_DEG = 60.0
HEADINGS_TRIED = 12
PERSON_HEIGHT_M = 1.7


@dataclass
class Crowd:
    """Where each person is and which way they walk; ``step`` moves them one period on."""

    positions: np.ndarray  # (N, 2)
    headings: np.ndarray  # (N,)
    speed: float
    radius: float
    keep_away: float
    clearance: np.ndarray  # distance to the nearest occupied or unknown cell, per cell (m)
    origin: np.ndarray  # the clearance grid's lower-left corner (x, y)
    resolution: float
    rng: np.random.Generator

    @staticmethod
    def place(grid, start_xy, count: int, speed: float, radius: float, keep_away: float,
              seed: int) -> "Crowd":
        """``count`` people at random free places of ``grid`` (an OccupancyGrid of the world's true
        geometry) in the region of ``start_xy``, ``keep_away`` + 1 m from it."""
        from duckiesim.errors import ConfigError

        rng = np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(CROWD_STREAM,)))
        free = grid.free
        labels, _ = ndimage.label(free)
        rows, cols = grid.world_to_cell(np.asarray(start_xy, dtype=float)[None, :2])
        if not grid.in_bounds(rows, cols)[0] or labels[rows[0], cols[0]] == 0:
            raise ConfigError("world_changes.people: the robot's start is not in the world's free space")
        region = labels == labels[rows[0], cols[0]]
        clearance = ndimage.distance_transform_edt(region) * grid.resolution
        origin = np.array(grid.origin[:2], dtype=float)
        crowd = Crowd(np.zeros((0, 2)), np.zeros(0), speed, radius, keep_away, clearance, origin,
                      grid.resolution, rng)
        spots = np.argwhere(clearance >= radius + WALL_MARGIN_M + 0.1)
        if not len(spots):
            raise ConfigError(f"world_changes.people: no place in the robot's part of the world fits a person "
                              f"of radius {radius:g} m")
        placed = []
        for _ in range(200 * max(count, 1)):
            if len(placed) == count:
                break
            row, col = spots[rng.integers(len(spots))]
            point = grid.cell_to_world(row, col)[0]
            if np.linalg.norm(point - start_xy[:2]) < keep_away + 1.0:
                continue
            if placed and np.linalg.norm(np.array(placed) - point, axis=1).min() < 2 * radius + PERSON_GAP_M + 0.2:
                continue
            placed.append(point)
        if len(placed) < count:
            raise ConfigError(f"world_changes.people: room for only {len(placed)} of {count} people away from "
                              f"the robot: give fewer or smaller ones")
        crowd.positions = np.array(placed, dtype=float).reshape(-1, 2)
        crowd.headings = rng.uniform(-math.pi, math.pi, count)
        return crowd

    def _clearance_at(self, points: np.ndarray) -> np.ndarray:
        cells = np.floor((points - self.origin) / self.resolution).astype(int)
        rows, cols = cells[:, 1], cells[:, 0]
        inside = (rows >= 0) & (cols >= 0) & (rows < self.clearance.shape[0]) & (cols < self.clearance.shape[1])
        found = np.zeros(len(points))
        found[inside] = self.clearance[rows[inside], cols[inside]]
        return found

    def _free(self, index: int, points: np.ndarray, robot_xy: np.ndarray) -> np.ndarray:
        good = self._clearance_at(points) >= self.radius + WALL_MARGIN_M
        good &= np.linalg.norm(points - robot_xy, axis=1) >= self.keep_away
        others = np.delete(self.positions, index, axis=0)
        if len(others):
            gaps = np.linalg.norm(points[:, None, :] - others[None], axis=-1).min(axis=1)
            good &= gaps >= 2 * self.radius + PERSON_GAP_M
        return good

    def step(self, dt: float, robot_xy: np.ndarray) -> np.ndarray:
        """Move everyone ``dt`` s on; returns the (N, 2) positions."""
        count = len(self.positions)
        if not count:
            return self.positions
        rng = self.rng
        wander = rng.random(count) < dt / WANDER_EVERY_S
        turns = rng.uniform(-1.0, 1.0, count) * math.radians(WANDER_DEG)
        tries = rng.uniform(-math.pi, math.pi, (count, HEADINGS_TRIED))  # the same draws every step
        self.headings = np.where(wander, self.headings + turns, self.headings)
        reach = self.speed * dt
        for index in range(count):
            heading = self.headings[index]
            step = reach * np.array([math.cos(heading), math.sin(heading)])
            target = self.positions[index] + step
            if self._free(index, target[None], robot_xy)[0]:
                self.positions[index] = target
                continue
            candidates = self.positions[index] + reach * np.column_stack([np.cos(tries[index]), np.sin(tries[index])])
            good = self._free(index, candidates, robot_xy)
            if good.any():
                first = int(np.argmax(good))
                self.headings[index] = tries[index, first]
                self.positions[index] = candidates[first]
        return self.positions
