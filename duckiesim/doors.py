"""Doors that open and close (numpy only): sliding panels on a timetable, in no map.

A door is a panel ``width_m`` wide across its doorway, centred at (x, y) and turned by ``yaw``
when closed; it slides along its own length by its width to open (into a wall pocket, as sliding
doors do: a swinging leaf would sweep the doorway the robot drives through). Each cycle it stays
closed ``closed_s``, slides open in ``travel_s``, stays open ``open_s`` and slides shut, starting
``phase_s`` into the cycle. Like a real automatic door it does not close on the robot: while the
robot's body is within ``hold_open_m`` of the doorway a closing door waits open.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

DOOR_THICKNESS_M = 0.04
DOOR_HEIGHT_M = 2.0


@dataclass
class DoorTimetable:
    """The doors' closed poses and timings, and how far each is open now (0 shut, 1 open)."""

    names: tuple[str, ...]  # each door's mocap body is door_NAME
    centres: np.ndarray  # (N, 2) closed
    yaws: np.ndarray  # (N,)
    widths: np.ndarray  # (N,)
    closed_s: np.ndarray
    open_s: np.ndarray
    travel_s: np.ndarray
    phase_s: np.ndarray
    hold_open_m: float
    opening: np.ndarray = None  # (N,) 0..1

    def __post_init__(self):
        self.opening = np.array([self._scheduled(i, 0.0) for i in range(len(self.centres))])

    @staticmethod
    def of(doors, hold_open_m: float) -> "DoorTimetable":
        """From ``config.Door`` entries."""
        def column(key):
            return np.array([getattr(door, key) for door in doors], dtype=float)

        return DoorTimetable(tuple(door.name for door in doors), np.column_stack([column("x"), column("y")]),
                             column("yaw"), column("width_m"), column("closed_s"), column("open_s"),
                             column("travel_s"), column("phase_s"), hold_open_m=hold_open_m)

    def _scheduled(self, index: int, time: float) -> float:
        closed, opened, travel = self.closed_s[index], self.open_s[index], self.travel_s[index]
        t = (time + self.phase_s[index]) % (closed + opened + 2 * travel)
        if t < closed:
            return 0.0
        if t < closed + travel:
            return (t - closed) / travel
        if t < closed + travel + opened:
            return 1.0
        return 1.0 - (t - closed - travel - opened) / travel

    def step(self, time: float, dt: float, robot_xy: np.ndarray) -> np.ndarray:
        """How far each door is open at ``time``; a door never closes further while the robot is in
        its doorway."""
        for index in range(len(self.centres)):
            wanted = self._scheduled(index, time)
            if wanted < self.opening[index] and self._in_doorway(index, robot_xy):
                continue  # held open
            limit = dt / self.travel_s[index]  # no faster than its travel
            self.opening[index] += float(np.clip(wanted - self.opening[index], -limit, limit))
        return self.opening

    def _in_doorway(self, index: int, robot_xy: np.ndarray) -> bool:
        c, s = math.cos(self.yaws[index]), math.sin(self.yaws[index])
        dx, dy = np.asarray(robot_xy, dtype=float) - self.centres[index]
        across, through = dx * c + dy * s, -dx * s + dy * c  # along the doorway's width, and through it
        return abs(across) <= self.widths[index] / 2 + self.hold_open_m and abs(through) <= self.hold_open_m

    def panel_centres(self) -> np.ndarray:
        """(N, 2) where each panel's centre is now."""
        along = np.column_stack([np.cos(self.yaws), np.sin(self.yaws)])
        return self.centres + (self.opening * self.widths)[:, None] * along
