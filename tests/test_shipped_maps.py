"""Shipped maps: reproducible with `make maps`, and good against the worlds' true geometry."""

import json

import pytest

from duckiesim import resources
from duckiesim.config import RunConfig
from duckiesim.maps import load_map
from duckiesim.mapmaker import build_map


@pytest.mark.parametrize("world", ["default", "corridor", "office"])
def test_shipped_map_quality(world):
    figures = json.loads((resources.maps_dir() / f"{world}.json").read_text())
    assert figures["poses"] == "slam"
    assert figures["occupied_on_surface"] >= 0.95
    assert figures["surface_covered"] >= 0.90
    assert figures["front_end_end_drift_m"] < 0.05
    load_map(resources.maps_dir() / f"{world}.yaml", require_occupied=True)


def test_rebuilt_default_map_is_the_shipped_one(tmp_path):
    figures = build_map(RunConfig(world="default", trajectory="explore", duration=120.0),
                        tmp_path / "default", progress=False)
    assert load_map(tmp_path / "default.yaml") == load_map(resources.maps_dir() / "default.yaml")
    assert figures["occupied_on_surface"] >= 0.95 and figures["surface_covered"] >= 0.90
    assert figures["front_end_end_drift_m"] < 0.05
