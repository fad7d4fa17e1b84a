"""The laser-cost measurement: its buildings, its walls, and its exactness check."""

import numpy as np
import pytest

from duckiesim import laser_cost
from duckiesim.maps import OCCUPIED, UNKNOWN, OccupancyGrid, free_spot, occupied_rectangles
from duckiesim.world import ROBOT_GEOM_GROUP, build_world


@pytest.mark.parametrize("rectangles", [40, 243, 1293])
def test_synthetic_buildings_have_the_rectangles_asked_for(rectangles):
    grid = laser_cost.synthetic_building(rectangles, seed=1)
    assert len(occupied_rectangles(grid)) == rectangles
    assert 0.05 < grid.occupied.mean() < 0.4  # rooms and furniture, not a solid block
    x, y = free_spot(grid, 0.35)
    assert np.hypot(x, y) < 60.0  # somewhere for the robot, inside the building


def test_cell_faces_are_the_outline_of_the_occupied_cells():
    rng = np.random.default_rng(0)
    occupancy = np.where(rng.random((40, 50)) < 0.3, OCCUPIED, UNKNOWN).astype(np.int8)
    grid = OccupancyGrid(occupancy, 0.1, origin=(2.0, -1.0, 0.4))
    faces = laser_cost.cell_faces(grid)
    # the outline's length: every side of an occupied cell that is not shared with another
    occupied = np.pad(grid.occupied, 1)
    sides = (occupied[:, 1:] != occupied[:, :-1]).sum() + (occupied[1:, :] != occupied[:-1, :]).sum()
    assert np.isclose(np.hypot(*(faces[:, 2:] - faces[:, :2]).T).sum(), sides * 0.1)
    assert np.all((faces[:, 0] == faces[:, 2]) | (faces[:, 1] == faces[:, 3]))  # along the grid lines
    # merged: no two faces on one line touch end to end
    vertical = faces[faces[:, 0] == faces[:, 2]]
    ends = {(x, y1) for x, _, _, y1 in vertical.round(6).tolist()}
    assert not any((x, y0) in ends for x, y0, _, _ in vertical.round(6).tolist())


def test_scan_cost_table_measures_every_walls_variant_exactly(mybot):
    # Timing is not asserted (shared machines); the table's rows and the exactness check are.
    default = build_world(mybot, "default").model
    robot_geoms = int(np.sum(default.geom_group == ROBOT_GEOM_GROUP))
    result = laser_cost.scan_cost_table(geom_counts=(90,), walls=("boxes", "bodies", "meshes"), quick=True)
    rows = {row["walls"]: row for row in result["rows"]}
    assert set(rows) == {"boxes", "bodies", "meshes"}
    assert result["default"]["geoms"] == default.ngeom
    for row in rows.values():
        assert row["rectangles"] == 90 - 1 - robot_geoms and row["scan_us"] > 0 and row["step_us"] > 0
        assert row["max_range_error_m"] < 1e-5
    assert rows["boxes"]["world_geoms"] == rows["bodies"]["world_geoms"] == 90
    assert "| 90 |" in result["markdown"] and f"{default.ngeom} (default world)" in result["markdown"]


def test_a_speckled_map_is_refused_as_a_world_quickly():
    result = laser_cost.speckle_build_seconds(speckle_cells=30_000, size=600)
    assert result["outcome"].startswith("refused: ") and "walls, more than the 10,000" in result["outcome"]
