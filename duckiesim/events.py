"""Scenario events: things that happen to the simulated world during a run, at a simulated time,
without the localizer being told. The run loop fires each before the scan interval that holds it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from duckiesim.errors import ConfigError

class RunEvent(Protocol):
    at: float  # simulated seconds

    def apply(self, simulation, driver) -> None: ...


@dataclass(frozen=True)
class KidnapEvent:
    """Carry the robot to ``to`` (or, None, to a random point of its route at least
    ``min_distance_m`` away)."""

    at: float
    to: tuple[float, float, float] | None = None
    min_distance_m: float = 2.0

    def apply(self, simulation, driver) -> None:
        if self.to is not None:
            target = np.array(self.to, dtype=float)
        else:
            from duckiesim.trajectories import RouteDriver

            if not isinstance(driver, RouteDriver):
                raise ConfigError("a random kidnap needs a scripted trajectory")
            index = driver.random_index(simulation.rng, simulation.map_T_base(), self.min_distance_m)
            driver.resume_at(index)
            target = driver.pose_at(index)
        simulation.teleport(target)


def events_from_config(config) -> list:
    """The timed events a run configuration asks for, in time order."""
    events = []
    if config.kidnap is not None:
        events.append(KidnapEvent(config.kidnap.at, config.kidnap.to, config.kidnap.min_distance_m))
    return sorted(events, key=lambda event: event.at)
