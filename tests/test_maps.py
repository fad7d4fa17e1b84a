"""Maps: map_server I/O against hand-made files, and grid geometry against analytic geometry."""

from __future__ import annotations

import dataclasses
import math
import os

import numpy as np
import pytest
from PIL import Image

from duckiesim import maps, se2
from duckiesim.errors import MapError
from duckiesim.maps import OccupancyGrid

# --- helpers ---------------------------------------------------------------------------------


def write_map(folder, name="m", pil_image=None, image_bytes=None, image_name=None, **meta):
    """Write NAME.yaml (keys in meta, map_server defaults otherwise) and its image bytes."""
    image_name = image_name or f"{name}.pgm"
    if image_bytes is not None:
        (folder / image_name).write_bytes(image_bytes)
    elif pil_image is not None:
        pil_image.save(folder / image_name)
    keys = {"image": image_name, "resolution": 0.05, "origin": [0.0, 0.0, 0.0], "negate": 0,
            "occupied_thresh": 0.65, "free_thresh": 0.196}
    keys.update(meta)
    lines = [f"{key}: {value}" for key, value in keys.items() if value is not None]
    path = folder / f"{name}.yaml"
    path.write_text("\n".join(lines) + "\n")
    return path


def p5(width, height, pixels, maxval=255, comment=b"# made by hand\n"):
    return b"P5\n" + comment + f"{width} {height}\n{maxval}\n".encode() + bytes(pixels)


def box(cx, cy, w, h, yaw=0.0):
    c, s = math.cos(yaw), math.sin(yaw)
    corners = np.array([[-w / 2, -h / 2], [w / 2, -h / 2], [w / 2, h / 2], [-w / 2, h / 2]])
    return corners @ np.array([[c, -s], [s, c]]).T + [cx, cy]


def random_world(seed=0, n=6, pitch=2.0):
    """Separate boxes (30% axis-aligned, the rest at random yaw) and discs on a jittered lattice."""
    rng = np.random.default_rng(seed)
    polygons, circles = [], []
    for i in range(n):
        for j in range(n):
            cx = pitch * (i + 0.5) + rng.uniform(-0.1, 0.1)
            cy = pitch * (j + 0.5) + rng.uniform(-0.1, 0.1)
            if rng.random() < 0.3:
                circles.append((cx, cy, rng.uniform(0.15, 0.6)))
            else:
                yaw = 0.0 if rng.random() < 0.3 else rng.uniform(-np.pi, np.pi)
                polygons.append(box(cx, cy, *rng.uniform(0.2, 1.2, 2), yaw))
    return polygons, circles, (0.0, 0.0, pitch * n, pitch * n)


# --- round trips -----------------------------------------------------------------------------


def random_grid(rng, shape, values, **kwargs):
    return OccupancyGrid(occupancy=rng.choice(values, size=shape).astype(np.int8), **kwargs)


@pytest.mark.parametrize("kwargs", [
    dict(mode="trinary"),
    dict(mode="trinary", negate=True),
    dict(mode="trinary", occupied_thresh=0.9, free_thresh=0.05),
    dict(mode="scale"),
    dict(mode="scale", negate=True, occupied_thresh=0.7, free_thresh=0.2),
    dict(mode="raw"),
])
def test_save_load_round_trip_is_identical(tmp_path, kwargs):
    rng = np.random.default_rng(3)
    values = [-1, 0, 100] if kwargs["mode"] == "trinary" else np.arange(-1, 101)
    grid = random_grid(rng, (37, 53), values, resolution=0.05, origin=(-3.25, 1.5e-5, 0.7),
                       **kwargs)
    yaml_path = maps.save_map(grid, tmp_path / "sub" / "map")
    loaded = maps.load_map(yaml_path)
    assert loaded == grid
    assert np.array_equal(loaded.occupancy, grid.occupancy)
    expected_image = "map.png" if kwargs["mode"] == "scale" else "map.pgm"
    written = sorted(p.name for p in (tmp_path / "sub").iterdir())
    assert written == sorted(["map.yaml", expected_image])


def test_saved_trinary_pgm_uses_map_saver_pixels(tmp_path):
    # Grid rows bottom-up: row 0 = [occupied, free, unknown], row 1 = [free, free, occupied].
    grid = OccupancyGrid(np.array([[100, 0, -1], [0, 0, 100]], dtype=np.int8), 0.1)
    maps.save_map(grid, tmp_path / "m")
    data = (tmp_path / "m.pgm").read_bytes()
    assert data.startswith(b"P5\n")
    # Image row 0 is the TOP of the map (grid row 1); occupied 0, free 254, unknown 205.
    assert data[-6:] == bytes([254, 254, 0, 0, 254, 205])
    text = (tmp_path / "m.yaml").read_text()
    for line in ("image: m.pgm", "mode: trinary", "occupied_thresh: 0.65", "free_thresh: 0.196"):
        assert line in text.splitlines()


def test_save_names_with_spaces_and_unwritable_folders(tmp_path):
    grid = OccupancyGrid(np.array([[100, 0]], dtype=np.int8), 0.05)
    assert maps.load_map(maps.save_map(grid, tmp_path / "my map: v2")) == grid
    (tmp_path / "file").write_text("not a folder")
    with pytest.raises(MapError, match="cannot"):
        maps.save_map(grid, tmp_path / "file" / "m")


def test_interrupted_save_keeps_the_old_files_and_leaves_no_temporaries(tmp_path, monkeypatch):
    old = OccupancyGrid(np.full((4, 4), 100, dtype=np.int8), 0.05)
    maps.save_map(old, tmp_path / "m")
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}

    def fail(*_args):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(KeyboardInterrupt):
        maps.save_map(OccupancyGrid(np.zeros((9, 9), dtype=np.int8), 0.1), tmp_path / "m")
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before


# --- hand-made files: map_server's rules -----------------------------------------------------


def test_p5_odd_size_row_zero_is_top_and_origin(tmp_path):
    # 7 x 5 image, all free (254) except: top-left 0 (occupied), bottom-right 205 (unknown at
    # free_thresh 0.196: p = 50/255 = 0.19608 is not below it), (row 1, col 3) = 100:
    # p = 155/255 = 0.608, unknown under occupied_thresh 0.65.
    pixels = np.full((5, 7), 254, dtype=np.uint8)
    pixels[0, 0], pixels[4, 6], pixels[1, 3] = 0, 205, 100
    path = write_map(tmp_path, image_bytes=p5(7, 5, pixels.tobytes()), resolution=0.1,
                     origin=[2.0, -1.0, 0.0])
    grid = maps.load_map(path)
    assert grid.occupancy.shape == (5, 7) and (grid.width, grid.height) == (7, 5)
    assert grid.occupancy[4, 0] == 100          # image top-left = grid top row (max y)
    assert grid.occupancy[0, 6] == -1           # image bottom-right = grid row 0
    assert grid.occupancy[3, 3] == -1
    assert (grid.occupancy == 0).sum() == 32
    # Cell centres: origin + (col + 1/2, row + 1/2) * resolution.
    assert np.allclose(grid.cell_to_world([4], [0]), [[2.05, -0.55]])
    assert grid.world_to_cell([[2.05, -0.55]]) == (4, 0)
    assert math.isclose(grid.width_m, 0.7) and math.isclose(grid.height_m, 0.5)


def test_thresholds_are_strict_like_map_server(tmp_path):
    # occupied iff p > occupied_thresh, free iff p < free_thresh. pixel 89: p = 166/255 = 0.651;
    # pixel 90: p = 0.647; pixel 205: p = 0.19608; pixel 206: p = 0.19216.
    pixels = bytes([89, 90, 205, 206])
    path = write_map(tmp_path, image_bytes=p5(4, 1, pixels))
    assert maps.load_map(path).occupancy.tolist() == [[100, -1, -1, 0]]
    path = write_map(tmp_path, image_bytes=p5(4, 1, pixels), occupied_thresh=0.6, free_thresh=0.3)
    assert maps.load_map(path).occupancy.tolist() == [[100, 100, 0, 0]]


def test_negate_inverts_shades(tmp_path):
    # negate: p = value / 255. 255 -> 1 occupied, 0 -> 0 free, 100 -> 0.39 unknown.
    path = write_map(tmp_path, image_bytes=p5(3, 1, bytes([255, 0, 100])), negate=1)
    assert maps.load_map(path).occupancy.tolist() == [[100, 0, -1]]
    path = write_map(tmp_path, image_bytes=p5(3, 1, bytes([255, 0, 100])), negate="true")
    assert maps.load_map(path).occupancy.tolist() == [[100, 0, -1]]


def test_p2_with_comments_and_maxval_scale_mode(tmp_path):
    # maxval 15: shade = v / 15, p = 1 - shade. thresholds 0.65 / 0.196, scale mode:
    # v=0: p=1 -> 100; v=15: p=0 -> 0; v=8: p=7/15=0.4667 -> rint((0.4667-0.196)/0.454*100)=60;
    # v=5: p=0.6667 -> 100; v=12: p=0.2 -> rint(0.004/0.454*100) = rint(0.88) = 1.
    text = b"P2\n# comment\n3 2 # width height\n15\n0 15 8\n# mid-raster comment\n5 12 15\n"
    path = write_map(tmp_path, image_bytes=text, mode="scale")
    grid = maps.load_map(path)
    assert grid.mode == "scale"
    assert grid.occupancy.tolist() == [[100, 1, 0], [100, 0, 60]]
    # Trinary: in-between values are unknown, and v=12 (p = 0.2) is not below 0.196.
    path = write_map(tmp_path, image_bytes=text)
    assert maps.load_map(path).occupancy.tolist() == [[100, -1, 0], [100, 0, -1]]


def test_sixteen_bit_pgm(tmp_path):
    raster = np.array([[0, 65535, 32768]], dtype=">u2").tobytes()
    path = write_map(tmp_path, image_bytes=p5(3, 1, raster, maxval=65535))
    assert maps.load_map(path).occupancy.tolist() == [[100, 0, -1]]


def test_raw_mode_is_the_pixel_value(tmp_path):
    # nav2 raw: value = pixel if 0..100 else unknown (and negate is ignored).
    path = write_map(tmp_path, image_bytes=p5(4, 1, bytes([0, 37, 100, 200])), mode="raw",
                     negate=1)
    assert maps.load_map(path).occupancy.tolist() == [[0, 37, 100, -1]]


def test_png_alpha_rules(tmp_path):
    # Grey+alpha pixels: (0, 255) black opaque, (255, 0) white transparent, (255, 255) white,
    # (0, 0) black transparent.
    pixels = np.array([[[0, 255], [255, 0], [255, 255], [0, 0]]], dtype=np.uint8)
    image = Image.fromarray(pixels, mode="LA")
    # Trinary averages alpha with R, G, B: white transparent shade (3 + 0)/4 -> p 0.25 unknown;
    # black transparent (0 + 0)/4 -> p 1 occupied.
    path = write_map(tmp_path, pil_image=image, image_name="a.png")
    assert maps.load_map(path).occupancy.tolist() == [[100, -1, 0, 100]]
    # Scale: any transparency is unknown.
    path = write_map(tmp_path, pil_image=image, image_name="a.png", mode="scale")
    assert maps.load_map(path).occupancy.tolist() == [[100, -1, 0, -1]]


def test_rgb_png_uses_the_channel_mean(tmp_path):
    # (255, 0, 0): mean 85, p = 170/255 = 0.667 > 0.65 occupied; (0, 255, 255): mean 170,
    # p = 0.333 unknown; (250, 250, 250): free.
    pixels = np.array([[[255, 0, 0], [0, 255, 255], [250, 250, 250]]], dtype=np.uint8)
    path = write_map(tmp_path, pil_image=Image.fromarray(pixels, mode="RGB"), image_name="c.png")
    assert maps.load_map(path).occupancy.tolist() == [[100, -1, 0]]


def test_image_path_relative_to_yaml_folder_or_absolute(tmp_path, monkeypatch):
    (tmp_path / "maps").mkdir()
    (tmp_path / "maps" / "img.pgm").write_bytes(p5(1, 1, bytes([0])))
    yaml_path = write_map(tmp_path / "maps", image_name="img.pgm")
    monkeypatch.chdir(tmp_path)
    assert maps.load_map("maps/m.yaml").occupancy.tolist() == [[100]]
    write_map(tmp_path / "maps", name="abs", image_name=str(tmp_path / "maps" / "img.pgm"))
    assert maps.load_map(tmp_path / "maps" / "abs.yaml").occupancy.tolist() == [[100]]
    assert yaml_path.exists()


# --- errors ----------------------------------------------------------------------------------


GOOD_PGM = p5(2, 2, bytes([0, 254, 254, 254]))


@pytest.mark.parametrize("case, meta, image_bytes, needle", [
    ("missing key", dict(resolution=None), GOOD_PGM, "missing key 'resolution'"),
    ("missing negate", dict(negate=None), GOOD_PGM, "missing key 'negate'"),
    ("image absent", dict(image="nowhere.pgm"), None, "not found"),
    ("zero resolution", dict(resolution=0), GOOD_PGM, "resolution"),
    ("negative resolution", dict(resolution=-0.05), GOOD_PGM, "resolution"),
    ("text resolution", dict(resolution="fine"), GOOD_PGM, "resolution"),
    ("bool resolution", dict(resolution="true"), GOOD_PGM, "resolution"),
    ("short origin", dict(origin=[1, 2]), GOOD_PGM, "origin"),
    ("text in origin", dict(origin="[1, a, 3]"), GOOD_PGM, "origin"),
    ("thresholds reversed", dict(occupied_thresh=0.2, free_thresh=0.6), GOOD_PGM, "threshold"),
    ("threshold above 1", dict(occupied_thresh=1.5), GOOD_PGM, "threshold"),
    ("threshold below 0", dict(free_thresh=-0.1), GOOD_PGM, "threshold"),
    ("unknown mode", dict(mode="fancy"), GOOD_PGM, "unknown mode"),
    ("bad negate", dict(negate="maybe"), GOOD_PGM, "negate"),
])
def test_bad_yaml_raises_map_error_naming_the_file(tmp_path, case, meta, image_bytes, needle):
    path = write_map(tmp_path, image_bytes=image_bytes, **meta)
    with pytest.raises(MapError) as error:
        maps.load_map(path)
    message = str(error.value)
    assert str(path) in message and needle in message and "\n" not in message


@pytest.mark.parametrize("case, image_bytes, needle", [
    ("truncated P5", p5(4, 4, bytes(10)), "truncated"),
    ("P5 without raster", b"P5\n4 4\n255", "truncated"),
    ("truncated P2", b"P2\n3 3\n255\n1 2 3\n", "truncated"),
    ("bad P2 value", b"P2\n2 1\n255\n1 x\n", "integers"),
    ("negative P2 value", b"P2\n2 1\n255\n1 -4\n", "integers"),
    ("bad header", b"P5\nfour 4\n255\n" + bytes(16), "header"),
    ("value above maxval", p5(2, 1, bytes([9, 200]), maxval=100), "maxval"),
    ("not an image", b"hello, I am a text file\n", "not a readable image"),
    ("truncated png", None, "not a readable image"),
])
def test_bad_image_raises_map_error_naming_the_image(tmp_path, case, image_bytes, needle):
    if image_bytes is None:
        buffer = tmp_path / "full.png"
        Image.fromarray(np.zeros((64, 64), dtype=np.uint8)).save(buffer)
        image_bytes = buffer.read_bytes()[:60]
    path = write_map(tmp_path, image_bytes=image_bytes)
    with pytest.raises(MapError) as error:
        maps.load_map(path)
    message = str(error.value)
    assert str(tmp_path / "m.pgm") in message and needle in message and "\n" not in message


@pytest.mark.parametrize("content, needle", [
    (None, "not found"),
    ("- a\n- list\n", "mapping"),
    ("image: [unclosed\n", "not valid YAML"),
])
def test_bad_yaml_file_raises_map_error(tmp_path, content, needle):
    path = tmp_path / "x.yaml"
    if content is not None:
        path.write_text(content)
    with pytest.raises(MapError) as error:
        maps.load_map(path)
    assert str(path) in str(error.value) and needle in str(error.value)


def test_map_without_occupied_cell(tmp_path):
    path = write_map(tmp_path, image_bytes=p5(2, 2, bytes([254] * 4)))
    grid = maps.load_map(path)  # fine unless asked
    with pytest.raises(MapError, match="no occupied cell") as error:
        maps.load_map(path, require_occupied=True)
    assert str(path) in str(error.value)
    with pytest.raises(MapError, match="m.yaml: map has no occupied cell"):
        maps.require_occupied(grid, "m.yaml")


# --- geometry --------------------------------------------------------------------------------


def test_rasterize_overlap_and_centre_rules():
    # Box x 0.12..0.33, y 0.12..0.27 at 0.1 m: overlapping cells cols 1..3, rows 1..2; centres
    # inside: x 0.15, 0.25 (0.35 > 0.33), y 0.15, 0.25.
    rectangle = [(0.12, 0.12), (0.33, 0.12), (0.33, 0.27), (0.12, 0.27)]
    grid = maps.rasterize_polygons([rectangle], [], 0.1, (0, 0, 0.5, 0.4))
    assert grid.occupancy.shape == (4, 5)
    assert set(zip(*np.nonzero(grid.occupied))) == {(r, c) for r in (1, 2) for c in (1, 2, 3)}
    grid = maps.rasterize_polygons([rectangle], [], 0.1, (0, 0, 0.5, 0.4), rule="centre")
    assert set(zip(*np.nonzero(grid.occupied))) == {(r, c) for r in (1, 2) for c in (1, 2)}
    # Disc at the corner (0.2, 0.2), r 0.07: overlaps the 4 cells around the corner (their
    # neighbours' nearest points are 0.1 away); no centre (0.0707 away) is inside it.
    corner = {(1, 1), (1, 2), (2, 1), (2, 2)}
    grid = maps.rasterize_polygons([], [(0.2, 0.2, 0.07)], 0.1, (0, 0, 0.5, 0.5))
    assert set(zip(*np.nonzero(grid.occupied))) == corner
    grid = maps.rasterize_polygons([], [(0.2, 0.2, 0.07)], 0.1, (0, 0, 0.5, 0.5), rule="centre")
    assert not grid.occupied.any()
    grid = maps.rasterize_polygons([], [(0.2, 0.2, 0.08)], 0.1, (0, 0, 0.5, 0.5), rule="centre")
    assert set(zip(*np.nonzero(grid.occupied))) == corner
    # Disc inside cell (2, 2), r 0.07: reaches its 4 side neighbours (0.05 away), not the
    # diagonal ones (0.0707 away).
    grid = maps.rasterize_polygons([], [(0.25, 0.25, 0.07)], 0.1, (0, 0, 0.5, 0.5))
    assert set(zip(*np.nonzero(grid.occupied))) == {(2, 2), (1, 2), (3, 2), (2, 1), (2, 3)}


def grid_point_errors(resolution, rule, convention):
    polygons, circles, bounds = random_world()
    grid = maps.rasterize_polygons(polygons, circles, resolution, bounds, rule=rule)
    points = maps.grid_to_points(grid, convention=convention)
    return maps.signed_distance(points, polygons, circles), grid, (polygons, circles)


@pytest.mark.parametrize("resolution, max_bias", [(0.05, 0.003), (0.02, 0.0015)])
def test_grid_to_points_is_unbiased_on_analytic_geometry(resolution, max_bias):
    errors, grid, (polygons, circles) = grid_point_errors(resolution, "overlap", "overlap")
    # Signed distance from the true surfaces, + = in free space. Measured (see docstring):
    # mean -0.4 mm at 0.05 m, +0.2 mm at 0.02 m; boundary-cell centres +6.3 mm and +3.0 mm.
    assert abs(errors.mean()) < max_bias and abs(np.median(errors)) < max_bias
    assert np.median(np.abs(errors)) < 0.22 * resolution
    assert np.all(np.abs(errors) < 1.2 * resolution)
    # Naive boundary-cell centres, for comparison, sit toward free space.
    rows, cols = np.nonzero(grid.occupied)
    keep = np.zeros(len(rows), dtype=bool)
    for dr, dc in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        r, c = rows + dr, cols + dc
        ok = grid.in_bounds(r, c)
        keep[ok] |= grid.free[r[ok], c[ok]]
    naive = maps.signed_distance(grid.cell_to_world(rows[keep], cols[keep]), polygons, circles)
    assert naive.mean() > 0.1 * resolution


def test_grid_to_points_centre_convention():
    errors, _, _ = grid_point_errors(0.05, "centre", "centre")
    assert abs(errors.mean()) < 0.003
    mismatched, _, _ = grid_point_errors(0.05, "centre", "overlap")
    assert mismatched.mean() < -0.02  # the wrong convention costs more than half a cell


def test_grid_to_points_axis_aligned_wall_keeps_sub_cell_offset():
    # A wall face at x = 1.013 with 0.05 m cells: the cell [1.00, 1.05) holds it, the best a
    # binary grid can say is its centre 1.025: 12 mm behind the face, never more than res/2.
    wall = [(1.013, 0.0), (2.0, 0.0), (2.0, 2.0), (1.013, 2.0)]
    grid = maps.rasterize_polygons([wall], [], 0.05, (0.0, 0.0, 3.0, 2.0))
    points = maps.grid_to_points(grid)
    face = points[(points[:, 1] > 0.3) & (points[:, 1] < 1.7) & (points[:, 0] < 1.5)]
    assert len(face) == 28 and np.allclose(face[:, 0], 1.025)


def test_grid_to_points_respects_origin_and_samples():
    occupancy = np.zeros((5, 5), dtype=np.int8)
    occupancy[2, 2] = 100  # a lone occupied cell: four faces
    grid = OccupancyGrid(occupancy, 0.1, origin=(1.0, 2.0, np.pi / 2))
    points = maps.grid_to_points(grid, convention="centre", samples_per_face=2)
    assert len(points) == 8
    # Grid-frame face midpoints of cell [0.2, 0.3]^2, rotated by 90 deg about (1, 2).
    grid_points = se2.transform_points(se2.inverse(grid.origin), points)
    assert np.all(np.isclose(grid_points, 0.2) | np.isclose(grid_points, 0.3)
                  | np.isclose(grid_points, 0.225) | np.isclose(grid_points, 0.275))


def _cell_union_distance(grid, points):
    """Distance (grid frame, m) of map points to the boundary of the union of occupied cells,
    computed from the cells themselves: the nearest occupied-cell face bordering a non-occupied
    cell."""
    res = grid.resolution
    uv = se2.transform_points(se2.inverse(grid.origin), points) / res
    occupied = np.pad(grid.occupied, 1)
    segments = []  # faces between an occupied and a non-occupied cell, grid units (unpadded)
    rows, cols = np.nonzero(occupied[:, 1:] != occupied[:, :-1])
    segments += [((c, r - 1), (c, r)) for r, c in zip(rows, cols)]
    rows, cols = np.nonzero(occupied[1:, :] != occupied[:-1, :])
    segments += [((c - 1, r), (c, r)) for r, c in zip(rows, cols)]
    a, b = (np.array([seg[k] for seg in segments], dtype=float) for k in (0, 1))
    rel = uv[:, None, :] - a[None]
    t = np.clip((rel * (b - a)).sum(-1) / ((b - a) ** 2).sum(-1), 0.0, 1.0)
    return np.linalg.norm(rel - t[..., None] * (b - a), axis=-1).min(axis=1) * res


def _hand_made_grid(resolution, origin):
    """A room with a staircase (a diagonal wall), an L-shaped block, a lone cell, an unknown
    outside and unknown pockets one and two cells deep in a wall face."""
    n = int(round(3.0 / resolution))
    occupancy = np.full((n, n), maps.UNKNOWN, dtype=np.int8)
    occupancy[2:-2, 2:-2] = maps.FREE
    occupancy[2:5, 2:-2] = occupancy[-5:-2, 2:-2] = 100  # walls 3 cells thick
    occupancy[2:-2, 2:5] = occupancy[2:-2, -5:-2] = 100
    k = n // 3
    for i in range(k):  # staircase
        occupancy[k + i, k + i] = 100
    occupancy[2 * k:2 * k + 3, k:k + 6] = occupancy[2 * k:2 * k + 6, k:k + 2] = 100  # L
    occupancy[n // 2, 2 * k] = 100  # a lone cell
    occupancy[-5, n // 2] = occupancy[-5:-3, n // 2 + 3] = maps.UNKNOWN  # pockets in the north wall
    return OccupancyGrid(occupancy, resolution, origin=origin)


@pytest.mark.parametrize("resolution, origin", [(0.01, (0.0, 0.0, 0.0)), (0.05, (-3.3, 7.21, 0.0)),
                                                (0.1, (-12.5, -4.0, 0.7)), (0.02, (4.0, -6.5, -2.6))])
def test_grid_to_points_cells_convention_lies_on_the_cell_faces(resolution, origin):
    # A world built from the grid is its occupied cells: "cells" points lie on their faces,
    # unknown pockets at a wall face included (a laser sees through them), back faces not.
    grid = dataclasses.replace(_hand_made_grid(resolution, origin), convention="cells")
    dense = maps.grid_to_points(grid)
    assert np.all(_cell_union_distance(grid, dense) < 1e-9 * max(1.0, abs(origin[0]) + abs(origin[1])))
    assert np.array_equal(dense, maps.grid_to_points(grid, convention="cells"))
    points = maps.grid_to_points(grid, samples_per_face=1)  # the face midpoints
    # by default about 1 cm apart, at least two a face
    assert len(dense) == len(points) * max(2, int(np.ceil(resolution / 0.01 - 1e-9)))
    # every face between an occupied and a free cell has its point, and the pockets' faces too
    occupied, free = grid.occupied, grid.free
    faces = int((occupied[:, :-1] & free[:, 1:]).sum() + (free[:, :-1] & occupied[:, 1:]).sum()
                + (occupied[:-1, :] & free[1:, :]).sum() + (free[:-1, :] & occupied[1:, :]).sum())
    assert len(points) == faces + 3 + 5  # pockets: their far faces and their sides (1 + 2, 1 + 4)
    # the outer walls' back faces (toward the unknown outside) have no points
    uv = se2.transform_points(se2.inverse(grid.origin), points) / resolution
    assert uv.min() > 2.5 and uv.max() < grid.width - 2.5  # the outer faces are at 2 and width - 2
    # The overlap pull-back (a laser-built map's) moves an axis-aligned wall half a cell into it.
    overlap = maps.grid_to_points(dataclasses.replace(grid, convention="overlap"))
    west_face = np.abs(se2.transform_points(se2.inverse(grid.origin), overlap)[:, 0] / resolution - 5.0) < 0.6
    pulled = se2.transform_points(se2.inverse(grid.origin), overlap)[west_face, 0] / resolution
    assert np.median(pulled) == pytest.approx(4.5, abs=0.01)


def test_grid_convention_defaults_and_checks():
    grid = maps.rasterize_polygons([box(0.5, 0.5, 0.3, 0.3)], [], 0.1, (0, 0, 1, 1), rule="centre")
    assert grid.convention == "centre"
    assert np.array_equal(maps.grid_to_points(grid), maps.grid_to_points(grid, convention="centre"))
    assert maps.rasterize_polygons([box(0.5, 0.5, 0.3, 0.3)], [], 0.1, (0, 0, 1, 1)).convention == "overlap"
    assert OccupancyGrid(np.zeros((2, 2)), 0.1).convention == "overlap"
    assert OccupancyGrid(np.zeros((2, 2)), 0.1) != OccupancyGrid(np.zeros((2, 2)), 0.1, convention="cells")
    with pytest.raises(ValueError, match="convention"):
        OccupancyGrid(np.zeros((2, 2)), 0.1, convention="corner")
    with pytest.raises(ValueError, match="convention"):
        maps.grid_to_points(grid, convention="corner")


def box_room_grid(origin=(0.0, 0.0, 0.0)):
    """10 x 8 m at 0.1 m: walls fill x < 0.5, x >= 9.5, y < 0.5, y >= 7.5, a pillar cell block
    x 6.0..6.5, y 2.0..2.5."""
    occupancy = np.zeros((80, 100), dtype=np.int8)
    occupancy[:, :5] = occupancy[:, 95:] = occupancy[:5, :] = occupancy[75:, :] = 100
    occupancy[20:25, 60:65] = 100
    return OccupancyGrid(occupancy, 0.1, origin=origin)


def test_raycast_grid_against_hand_computed_ranges():
    grid = box_room_grid()
    sensor = (3.0, 2.2, 0.0)
    angles = np.array([0.0, np.pi / 2, np.pi, -np.pi / 2, np.pi / 6, 3 * np.pi / 4])
    expected = [
        3.0,                          # east: the pillar's face x = 6.0 (y = 2.2 is in 2.0..2.5)
        5.3,                          # north: y = 7.5
        2.5,                          # west: x = 0.5
        1.7,                          # south: y = 0.5
        6.5 / math.cos(np.pi / 6),    # 30 deg: x = 9.5 at y = 5.95 (passes the pillar at 3.93)
        2.5 * math.sqrt(2.0),         # 135 deg: x = 0.5 at y = 4.7
    ]
    ranges = maps.raycast_grid(grid, sensor, angles, range_max=20.0)
    assert np.allclose(ranges, expected, atol=1e-9)
    # Beyond range_max: no return.
    assert np.all(np.isinf(maps.raycast_grid(grid, sensor, angles, range_max=1.0)))
    # The same room under a rotated origin, seen from the same place relative to it.
    moved = box_room_grid(origin=(5.0, -2.0, 0.4))
    sensor_moved = se2.compose(moved.origin, sensor)
    assert np.allclose(maps.raycast_grid(moved, sensor_moved, angles, 20.0), expected, atol=1e-9)
    # Inside an obstacle: range 0.
    assert maps.raycast_grid(grid, (0.2, 4.0, 0.0), [0.0], 20.0)[0] == 0.0


def test_raycast_grid_matches_analytic_circle():
    # A disc of radius 1 at the origin, rasterized at 0.02 m (overlap rule, so the cells cover
    # the disc): every beam from (3, 0.3) that meets the disc stops no later than the analytic
    # intersection, at a point within one cell diagonal of the circle. (Along the beam the
    # difference grows as 1 / cos(incidence) toward grazing beams.)
    grid = maps.rasterize_polygons([], [(0.0, 0.0, 1.0)], 0.02, (-2, -2, 4, 2))
    sensor = np.array([3.0, 0.3, np.pi])
    angles = np.linspace(-0.3, 0.3, 61)
    d = np.column_stack([np.cos(np.pi + angles), np.sin(np.pi + angles)])
    b = (d @ sensor[:2])
    disc = b ** 2 - (sensor[:2] @ sensor[:2] - 1.0)
    analytic = np.where(disc >= 0, -b - np.sqrt(np.maximum(disc, 0)), np.inf)
    ranges = maps.raycast_grid(grid, sensor, angles, 10.0)
    hit = np.isfinite(analytic)
    assert hit.sum() > 30 and np.all(ranges[hit] <= analytic[hit] + 1e-9)
    ends = sensor[:2] + ranges[hit, None] * d[hit]
    assert np.all(np.abs(np.hypot(ends[:, 0], ends[:, 1]) - 1.0) <= 0.02 * math.sqrt(2))


def paint(rectangles, grid):
    """Count how often each cell is covered by the rectangles (given in map, yaw 0)."""
    count = np.zeros(grid.occupancy.shape, dtype=np.int32)
    cells = np.rint((rectangles - np.array(grid.origin[:2] * 2)) / grid.resolution).astype(int)
    for c0, r0, c1, r1 in cells:
        count[r0:r1, c0:c1] += 1
    return count


def test_occupied_rectangles_cover_exactly():
    rng = np.random.default_rng(5)
    occupancy = np.where(rng.random((60, 70)) < 0.4, 100, 0).astype(np.int8)
    occupancy[10:30, 20:40] = 100
    occupancy[0, 0] = -1
    grid = OccupancyGrid(occupancy, 0.05, origin=(-1.0, 2.0, 0.0))
    rectangles = maps.occupied_rectangles(grid)
    assert np.array_equal(paint(rectangles, grid), grid.occupied.astype(np.int32))
    assert np.all(rectangles[:, 2:] > rectangles[:, :2])
    # The solid block is merged: a 20 x 20 run block gives far fewer rectangles than cells.
    assert len(rectangles) < grid.occupied.sum() / 2
    # Rotated origin: rectangles are in the grid frame.
    rotated = OccupancyGrid(occupancy, 0.05, origin=(-1.0, 2.0, 0.5))
    local = maps.occupied_rectangles(rotated)
    assert np.allclose(local, rectangles - [-1.0, 2.0, -1.0, 2.0])


def building(size=2000, resolution=0.05):
    """A 100 x 100 m floor: 0.2 m walls every 5 m with 1 m doors, pillars, crates."""
    occupancy = np.zeros((size, size), dtype=np.int8)
    wall, room, door = 4, 100, 20
    for k in range(0, size, room):
        occupancy[:, k:k + wall] = 100
        occupancy[k:k + wall, :] = 100
    for k in range(0, size, room):
        for j in range(0, size, room):
            occupancy[j + 40:j + 40 + door, k:k + wall] = 0          # door in each vertical wall
            occupancy[k:k + wall, j + 60:j + 60 + door] = 0          # and in each horizontal one
            occupancy[j + 30:j + 36, k + 30:k + 36] = 100            # a square pillar
            occupancy[j + 70:j + 80, k + 50:k + 65] = 100            # a crate
    occupancy[:, -wall:] = occupancy[-wall:, :] = 100
    return OccupancyGrid(occupancy, resolution)


def test_occupied_rectangles_building_map_count():
    grid = building()
    rectangles = maps.occupied_rectangles(grid)
    assert np.array_equal(paint(rectangles, grid), grid.occupied.astype(np.int32))
    # 400 rooms, each with a pillar, a crate and ~6 wall pieces between doors and crossings.
    assert len(rectangles) < 4000


def test_free_spot_keeps_clearance():
    grid = box_room_grid()
    x, y = maps.free_spot(grid, 0.5)
    # The true free space is x in [0.5, 9.5], y in [0.5, 7.5] minus the pillar [6, 6.5]x[2, 2.5].
    gap = min(x - 0.5, 9.5 - x, y - 0.5, 7.5 - y,
              math.hypot(max(6.0 - x, 0, x - 6.5), max(2.0 - y, 0, y - 2.5)))
    assert gap >= 0.5
    # Nearest to the room's corner: cell centres are 0.05 + k 0.1; the 0.85 one has 0.35 m
    # true clearance, 0.329 m counted (centre to wall-cell centre 0.4, minus 0.1 / sqrt 2).
    near = maps.free_spot(grid, 0.3, near=(0.0, 0.0))
    assert math.isclose(near[0], 0.85) and math.isclose(near[1], 0.85)
    assert maps.free_spot(grid, 0.5) == (x, y)  # deterministic
    with pytest.raises(MapError, match="no free cell to start in"):
        maps.free_spot(grid, 5.0, source="room.yaml")
    unknown = OccupancyGrid(np.where(grid.free, -1, grid.occupancy), 0.1)
    with pytest.raises(MapError, match="no free cell"):
        maps.free_spot(unknown, 0.0)


def test_beams_through_walls_hand_computed():
    # a 10 x 10 m grid of 0.1 m cells with one wall: the column of cells at x in [5.0, 5.1)
    occupancy = np.zeros((100, 100), dtype=np.int8)
    occupancy[:, 50] = 100
    grid = OccupancyGrid(occupancy=occupancy, resolution=0.1, origin=(0.0, 0.0, 0.0))
    from duckiesim.maps import beams_through_walls

    laser = np.array([2.0, 5.0, 0.0])
    angles = np.array([0.0, 0.0, 0.0, np.pi, np.pi / 2, 0.1])
    # beam 0 returns at the wall (3.0 m): not through; beam 1 returns 1 m behind it: through;
    # beam 2 returns 0.15 m behind the wall face, inside the 0.2 m margin: not through; beam 3
    # points away from the wall; beam 4 runs along y, parallel to it; beam 5 (0.1 rad) reaches
    # x = 2 + 4 cos(0.1) = 5.98: through
    ranges = np.array([3.0, 4.0, 3.15, 1.5, 4.0, 4.0])
    np.testing.assert_array_equal(beams_through_walls(grid, laser, ranges, angles, margin_m=0.2),
                                  [False, True, False, False, False, True])
    # beams with no return are not judged
    assert beams_through_walls(grid, laser, np.array([np.inf, np.nan]), np.zeros(2)).shape == (0,)


def test_beams_through_walls_on_a_rotated_grid():
    # The same wall and beams as above, the grid and everything in it turned and moved: the
    # cells a beam crosses are found through the grid's frame.
    from duckiesim.maps import beams_through_walls

    occupancy = np.zeros((100, 100), dtype=np.int8)
    occupancy[:, 50] = 100
    origin = (-3.0, 4.5, 2.2)
    grid = OccupancyGrid(occupancy=occupancy, resolution=0.1, origin=origin)
    laser = se2.compose(origin, np.array([2.0, 5.0, 0.0]))
    angles = np.array([0.0, 0.0, 0.0, np.pi, np.pi / 2, 0.1])
    ranges = np.array([3.0, 4.0, 3.15, 1.5, 4.0, 4.0])
    np.testing.assert_array_equal(beams_through_walls(grid, laser, ranges, angles, margin_m=0.2),
                                  [False, True, False, False, False, True])


def _signed_distance_one_polygon_at_a_time(points, polygons, circles):
    """The plain loop signed_distance replaced, kept as the reference it must equal."""
    points = np.asarray(points, dtype=float).reshape(-1, 2)
    best = np.full(len(points), np.inf)
    for polygon in polygons:
        corners = np.asarray(polygon, dtype=float).reshape(-1, 2)
        starts, edges = corners, np.roll(corners, -1, axis=0) - corners
        relative = points[:, None, :] - starts[None, :, :]
        s = np.clip((relative * edges).sum(-1) / (edges ** 2).sum(-1), 0.0, 1.0)
        distance = np.linalg.norm(relative - s[..., None] * edges, axis=-1).min(axis=1)
        cross = edges[None, :, 0] * relative[..., 1] - edges[None, :, 1] * relative[..., 0]
        inside = np.all(cross > 0, axis=1) | np.all(cross < 0, axis=1)
        candidate = np.where(inside, -distance, distance)
        best = np.where(np.abs(candidate) < np.abs(best), candidate, best)
    for cx, cy, radius in circles:
        candidate = np.hypot(points[:, 0] - cx, points[:, 1] - cy) - radius
        best = np.where(np.abs(candidate) < np.abs(best), candidate, best)
    return best


def test_signed_distance_near_polygons_only_equals_one_polygon_at_a_time(monkeypatch):
    rng = np.random.default_rng(4)
    polygons = []
    for k in range(300):  # boxes, triangles and hexagons, some sharing edges (ties)
        cx, cy = rng.uniform(-10, 10, 2) if k % 7 else (float(k % 5), 0.0)
        corners = 3 + (k % 3) * 1 + (k % 2) * 2
        angle = rng.uniform(0, 2 * np.pi) + 2 * np.pi * np.arange(corners) / corners
        radius = rng.uniform(0.1, 1.0) if k % 7 else 0.5
        polygons.append(np.column_stack([cx + radius * np.cos(angle), cy + radius * np.sin(angle)]))
    circles = [tuple(rng.uniform(-10, 10, 2)) + (float(rng.uniform(0.1, 0.5)),) for _ in range(20)]
    points = np.vstack([rng.uniform(-12, 12, (500, 2)), np.column_stack([np.arange(6) - 0.5, np.zeros(6)])])
    expected = _signed_distance_one_polygon_at_a_time(points, polygons, circles)
    for nearest in (1, 8, 300):  # the bound from one polygon, from eight, from all
        monkeypatch.setattr(maps, "NEAREST_POLYGONS", nearest)
        np.testing.assert_array_equal(maps.signed_distance(points, polygons, circles), expected)
        np.testing.assert_array_equal(maps.signed_distance(points, polygons, ()),
                                      _signed_distance_one_polygon_at_a_time(points, polygons, ()))
    assert maps.signed_distance(np.zeros((0, 2)), polygons, circles).shape == (0,)
