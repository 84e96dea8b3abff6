"""fleetd.gridmap: nav2 map_server's pixel rules, the map's frame, distances and sensing."""

from __future__ import annotations

import hashlib
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from PIL import Image
from scipy.spatial import cKDTree

from fleetd import gridmap as G
from fleetd.config import load_config, parse_config
from fleetd.errors import ConfigError
from tests.conftest import ROOT

MAPS = ROOT / "config" / "maps"
F32 = np.float32


def write_map(tmp: Path, pixels: Any, name: str = "m", fmt: str = "png", **fields: Any) -> Path:
    """An image (rows top first, as in the file) and its YAML; returns the YAML's path."""
    arr = np.asarray(pixels, dtype=np.uint8)
    img = tmp / f"{name}.{fmt}"
    Image.fromarray(arr).save(img)  # L, LA, RGB or RGBA by the last axis
    doc = {"image": img.name, "resolution": 0.1, "origin": [0.0, 0.0, 0.0], "negate": 0,
           "occupied_thresh": 0.65, "free_thresh": 0.196, "mode": "trinary"}
    doc.update(fields)
    doc = {k: v for k, v in doc.items() if v is not None}
    y = tmp / f"{name}.yaml"
    y.write_text(yaml.safe_dump(doc))
    return y


def occupancy(path: Path) -> np.ndarray:
    return G.decode(G.read_meta(path))


# -- the pixel rules (golden values) ----------------------------------------------------------


def test_trinary_0_205_254_with_the_two_usual_free_thresholds(tmp_path: Path) -> None:
    """0 is occupied, 254 free; 205 is unknown at free_thresh 0.196 and free at 0.25."""
    px = [[0, 205, 254]]
    assert occupancy(write_map(tmp_path, px, "a")).tolist() == [[100, -1, 0]]
    assert occupancy(write_map(tmp_path, px, "b", free_thresh=0.25)).tolist() == [[100, 0, 0]]


def test_thresholds_compare_with_ge_and_le_in_single_precision(tmp_path: Path) -> None:
    """A pixel is occupied at p >= occupied_thresh and free at p <= free_thresh (equal too)."""
    assert F32(1.0) - F32(51) / F32(255) == F32(0.8)  # the premise: p of gray 51 is 0.8f
    assert F32(1.0) - F32(255) / F32(255) == F32(0.0)
    y = write_map(tmp_path, [[51, 52, 255]], occupied_thresh=0.8, free_thresh=0.0)
    assert occupancy(y).tolist() == [[100, -1, 0]]


def test_negate_makes_white_occupied(tmp_path: Path) -> None:
    """negate: 1 reads p = gray / 255: white occupied, black free (trinary and scale)."""
    y = write_map(tmp_path, [[0, 255, 205]], negate=1)
    assert occupancy(y).tolist() == [[0, 100, 100]]  # 205/255 = 0.80 >= 0.65
    y = write_map(tmp_path, [[0, 255]], "t", negate=True)  # a YAML bool is read too
    assert occupancy(y).tolist() == [[0, 100]]


def test_alpha_below_255_is_unknown_except_in_raw(tmp_path: Path) -> None:
    """A pixel whose alpha is below 255 is unknown (trinary, scale); raw ignores alpha."""
    la = np.array([[[0, 255], [0, 254], [254, 0], [120, 255]]], dtype=np.uint8)
    p = F32(1.0) - F32(120) / F32(255)
    mid = int(np.floor((p - F32(0.196)) / (F32(0.65) - F32(0.196)) * F32(100) + F32(0.5)))
    assert mid == 73
    assert occupancy(write_map(tmp_path, la, "t")).tolist() == [[100, -1, -1, -1]]
    assert occupancy(write_map(tmp_path, la, "s", mode="scale")).tolist() == [[100, -1, -1, 73]]
    assert occupancy(write_map(tmp_path, la, "r", mode="raw")).tolist() == [[0, 0, -1, -1]]
    rgba = np.zeros((1, 2, 4), dtype=np.uint8)
    rgba[0, :, 3] = (255, 10)  # two black pixels, the second transparent
    assert occupancy(write_map(tmp_path, rgba, "c")).tolist() == [[100, -1]]


def test_scale_mode_maps_the_band_between_the_thresholds_to_1_to_99(tmp_path: Path) -> None:
    """scale: round(100 (p - free) / (occupied - free)) between the thresholds, in float32."""
    gray = np.array([[0, 153, 128, 204, 254]], dtype=np.uint8)
    p = F32(1.0) - gray.astype(F32) / F32(255)
    mid = np.floor((p - F32(0.196)) / (F32(0.65) - F32(0.196)) * F32(100) + F32(0.5))
    occ = occupancy(write_map(tmp_path, gray, mode="scale"))
    assert occ[0, 0] == 100 and occ[0, 4] == 0
    assert occ[0, 1:4].tolist() == mid[0, 1:4].astype(int).tolist() == [45, 67, 1]
    assert occupancy(write_map(tmp_path, gray, "tri")).tolist() == [[100, -1, -1, -1, 0]]


def test_raw_mode_keeps_0_to_100_and_makes_the_rest_unknown(tmp_path: Path) -> None:
    """raw: the gray level itself where it is 0..100 (negate ignored), else unknown."""
    gray = [[0, 1, 50, 100, 101, 127, 128, 255]]
    for neg in (0, 1):
        y = write_map(tmp_path, gray, f"r{neg}", mode="RAW", negate=neg)  # case-insensitive
        assert occupancy(y).tolist() == [[0, 1, 50, 100, -1, -1, -1, -1]]


def test_rows_are_flipped_and_the_origin_is_the_lower_left_corner(tmp_path: Path) -> None:
    """The image's first row is the map's top; cell (r, c) is centred at origin + (c, r) + 1/2."""
    px = np.full((3, 4), 254, dtype=np.uint8)
    px[0, 0] = 0  # top-left pixel of the image
    y = write_map(tmp_path, px, origin=[2.0, -3.0, 0.0], resolution=0.5)
    occ = occupancy(y)
    assert occ.shape == (3, 4) and occ[2, 0] == 100 and int((occ == 100).sum()) == 1
    grid = G.GridMap(G.read_meta(y), occ, "obstacle")
    assert grid.bounds == (2.0, 4.0, -3.0, -1.5)
    assert grid.centres(2, 0).tolist() == [2.25, -1.75]
    hits = grid.blocked_at(np.array([[2.25, -1.75], [2.25, -2.75], [3.9, -1.6], [1.9, -2.0]]))
    assert hits.tolist() == [True, False, False, True]  # the last is outside: blocked


def test_pgm_png_rgb_and_16_bit_images_read_alike(tmp_path: Path) -> None:
    """A gray map reads the same from PGM, PNG, gray RGB and 16-bit PNG (levels scaled / 257)."""
    gray = np.array([[0, 205, 254], [254, 100, 0]], dtype=np.uint8)
    want = occupancy(write_map(tmp_path, gray, "png"))
    assert want.tolist() == [[0, -1, 100], [100, -1, 0]]  # row 0 = the image's last row
    assert occupancy(write_map(tmp_path, gray, "pgm", fmt="pgm")).tolist() == want.tolist()
    rgb = np.repeat(gray[..., None], 3, axis=2)
    assert occupancy(write_map(tmp_path, rgb, "rgb")).tolist() == want.tolist()
    img16 = tmp_path / "w16.png"
    Image.fromarray(gray.astype(np.uint16) * 257).save(img16)
    y16 = write_map(tmp_path, gray, "w16_meta")
    doc = yaml.safe_load(y16.read_text())
    doc["image"] = img16.name
    y16.write_text(yaml.safe_dump(doc))
    assert occupancy(y16).tolist() == want.tolist()


def test_colour_pixels_use_rec709_luma() -> None:
    """A colour pixel's gray level is ImageMagick 7's default intensity (Rec. 709 luma)."""
    meta = G.MapMeta(Path("/x.yaml"), Path("/x.png"), 0.1, (0.0, 0.0, 0.0), False, 0.65,
                     0.196, "raw")
    rgb = np.array([[[100, 0, 0], [0, 100, 0], [0, 0, 100]]], dtype=np.uint8)
    gray = np.floor(rgb.astype(float) @ np.array(G.REC709) + 0.5)
    assert gray.tolist() == [[21.0, 72.0, 7.0]]
    assert G.occupancy_of(gray.astype(np.uint8), None, meta).tolist() == [[21, 72, 7]]


# -- the YAML's fields ------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("change", "field", "words"),
    [
        ({"image": None}, "image", "missing"),
        ({"image": ""}, "image", "non-empty"),
        ({"image": "nope.png"}, "image", "does not exist"),
        ({"resolution": None}, "resolution", "missing"),
        ({"resolution": 0}, "resolution", "> 0"),
        ({"resolution": "fine"}, "resolution", "finite number"),
        ({"origin": None}, "origin", "missing"),
        ({"origin": [0, 0]}, "origin", "3 numbers"),
        ({"origin": [0, 0, 0.3]}, "origin", "AMCL"),
        ({"negate": None}, "negate", "missing"),
        ({"negate": 0.5}, "negate", "0 / 1"),
        ({"occupied_thresh": None}, "occupied_thresh", "missing"),
        ({"free_thresh": 1.5}, "free_thresh", "[0, 1]"),
        ({"free_thresh": 0.7}, "free_thresh", "above occupied_thresh"),
        ({"mode": "fancy"}, "mode", "trinary, scale, raw"),
    ],
)
def test_every_bad_field_is_named_with_the_file(
    tmp_path: Path, change: dict[str, Any], field: str, words: str
) -> None:
    """A missing or invalid field raises a ConfigError naming the YAML file and the field."""
    y = write_map(tmp_path, [[0, 254]], **change)
    with pytest.raises(ConfigError) as err:
        G.check(y)
    msg = str(err.value)
    assert msg.startswith(f"{y}: {field}: ") and words in msg, msg


def test_unreadable_image_and_non_mapping_yaml_are_named(tmp_path: Path) -> None:
    """An image that is not an image, and a YAML that is not a mapping, name the file."""
    y = write_map(tmp_path, [[0, 254]])
    (tmp_path / "m.png").write_bytes(b"not a png")
    with pytest.raises(ConfigError, match=r"m\.yaml: image: cannot read .*m\.png"):
        G.load(y)
    bad = tmp_path / "list.yaml"
    bad.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match=r"list\.yaml: file: a map YAML is a mapping"):
        G.read_meta(bad)


def test_image_paths_are_relative_to_the_yaml_folder_unless_absolute(tmp_path: Path) -> None:
    """``image: x.png`` is next to the YAML; ``image: /abs/x.png`` is itself."""
    sub = tmp_path / "maps"
    sub.mkdir()
    y = write_map(sub, [[0, 254]])
    assert G.read_meta(y).image == sub / "m.png"
    doc = yaml.safe_load(y.read_text())
    doc["image"] = str(sub / "m.png")
    other = tmp_path / "elsewhere.yaml"
    other.write_text(yaml.safe_dump(doc))
    assert G.read_meta(other).image == sub / "m.png"
    assert occupancy(other).tolist() == [[100, 0]]


# -- the config's map field -------------------------------------------------------------------


def _fleet(map_value: Any) -> dict[str, Any]:
    return {
        "robots": [{"id": "a"}, {"id": "b"}, {"id": "c"}],
        "formation": {"shape": [[0.5, 0], [-0.5, 0.5], [-0.5, -0.5]]},
        "map": map_value,
    }


def test_config_map_is_a_file_or_file_and_unknown_relative_to_the_config(tmp_path: Path) -> None:
    """``map: FILE`` and ``map: {file, unknown}``; a relative FILE is in the config's folder."""
    sub = tmp_path / "site"
    sub.mkdir()
    write_map(sub, [[0, 205, 254]])
    for value, unknown in (("m.yaml", "obstacle"), ({"file": "m.yaml", "unknown": "free"}, "free")):
        cfg_path = sub / "fleet.yaml"
        cfg_path.write_text(yaml.safe_dump(_fleet(value)))
        cfg = load_config(cfg_path)
        assert cfg.map is not None and cfg.map.file == str(sub / "m.yaml")
        assert cfg.map.unknown == unknown
        grid = cfg.grid_map()
        assert grid is not None
        assert grid.blocked.tolist() == [[True, unknown == "obstacle", False]]
    assert parse_config(_fleet(None)).map is None
    with pytest.raises(ConfigError, match=r"map\.unknown"):
        parse_config(_fleet({"file": "m.yaml", "unknown": "maybe"}))
    with pytest.raises(ConfigError, match=r"map\.colour"):
        parse_config(_fleet({"file": "m.yaml", "colour": "red"}))


def test_config_load_names_the_config_map_file_and_the_map_field(tmp_path: Path) -> None:
    """A bad map YAML fails load_config, naming the config, map.file, the map YAML, the field."""
    y = write_map(tmp_path, [[0, 254]], origin=[1.0, 2.0, 0.5])
    cfg_path = tmp_path / "fleet.yaml"
    cfg_path.write_text(yaml.safe_dump(_fleet("m.yaml")))
    with pytest.raises(ConfigError) as err:
        load_config(cfg_path)
    msg = str(err.value)
    assert str(cfg_path) in msg and "map.file" in msg and f"{y}: origin:" in msg
    assert err.value.errors[0][0] == "map.file"
    cfg_path.write_text(yaml.safe_dump(_fleet("missing.yaml")))
    with pytest.raises(ConfigError, match=r"map\.file: .*missing\.yaml: file: cannot read"):
        load_config(cfg_path)


# -- the real maps ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("name", "size", "sha"),
    [
        ("warehouse", (1006, 1674),
         "819addd8f66c1d77878a5211343c2c529db2c6a35b4933b7c36f5f320cc3b010"),
        ("depot", (604, 307), "58f271ba2bac8b340197942214e856b6c54d1e8554e6f43a67345a9c4c781ef7"),
    ],
)
def test_shipped_nav2_maps_keep_the_original_pixels(name: str, size: tuple[int, int],
                                                    sha: str) -> None:
    """The PNGs hold the pixels of nav2_bringup's PGMs (SHA-256 of the gray levels)."""
    with Image.open(MAPS / f"{name}.png") as im:
        assert im.size == size and im.mode == "L"
        assert hashlib.sha256(np.asarray(im).tobytes()).hexdigest() == sha


def test_shipped_maps_read_as_nav2_reads_them() -> None:
    """The warehouse (free_thresh 0.1) reads 205 as unknown, the depot (0.25) as free."""
    for name, unknown_gray in (("warehouse", True), ("depot", False)):
        meta = G.read_meta(MAPS / f"{name}.yaml")
        with Image.open(meta.image) as im:
            gray = np.asarray(im)[::-1]
        occ = G.decode(meta)
        assert occ.shape == gray.shape
        assert np.array_equal(occ == 100, gray == 0)
        assert np.array_equal(occ == -1, (gray == 205) if unknown_gray else np.zeros_like(gray))
        assert np.array_equal(occ == 0, gray >= (254 if unknown_gray else 205))


# -- distances and sensing --------------------------------------------------------------------


def _random_grid(seed: int, rows: int = 60, cols: int = 80, res: float = 0.05) -> G.GridMap:
    rng = np.random.default_rng(seed)
    occ = np.zeros((rows, cols), dtype=np.int8)
    for _ in range(12):  # random boxes
        r, c = rng.integers(0, rows - 4), rng.integers(0, cols - 4)
        occ[r: r + rng.integers(1, 8), c: c + rng.integers(1, 8)] = 100
    occ[rng.random((rows, cols)) < 0.01] = -1
    meta = G.MapMeta(Path("/r.yaml"), Path("/r.png"), res, (-1.0, 2.0, 0.0), False, 0.65, 0.2,
                     "trinary")
    return G.GridMap(meta, occ, "obstacle")


def _exact_distance(grid: G.GridMap, pts: np.ndarray) -> np.ndarray:
    """Independent: distance of each point to the union of the blocked squares (and outside)."""
    r, c = np.nonzero(grid.blocked)
    centres = grid.centres(r, c)
    half = grid.resolution / 2.0
    tree = cKDTree(centres)
    _, idx = tree.query(pts, k=min(16, len(centres)))
    d = np.abs(pts[:, None, :] - centres[idx]) - half
    sq = np.hypot(np.maximum(d[..., 0], 0.0), np.maximum(d[..., 1], 0.0)).min(axis=1)
    x0, x1, y0, y1 = grid.bounds  # outside the image is blocked too
    edge = np.minimum.reduce([pts[:, 0] - x0, x1 - pts[:, 0], pts[:, 1] - y0, y1 - pts[:, 1]])
    return np.asarray(np.minimum(sq, np.maximum(edge, 0.0)))


def test_clearance_is_a_lower_bound_within_a_fifth_of_a_cell() -> None:
    """The clearance is at most the exact distance to the blocked squares, and 0.21 cell less."""
    for seed in range(3):
        grid = _random_grid(seed)
        x0, x1, y0, y1 = grid.bounds
        rng = np.random.default_rng(seed)
        pts = np.column_stack([rng.uniform(x0, x1, 3000), rng.uniform(y0, y1, 3000)])
        pts = pts[~grid.blocked_at(pts)]
        ours = grid.clearance(pts)
        exact = _exact_distance(grid, pts)
        assert np.all(ours <= exact + 1e-9)
        slack = (1 / math.sqrt(2) - 0.5) * grid.resolution
        assert np.quantile(exact - ours, 0.99) <= slack + 1e-9
        field = grid.clearance_field()
        free_r, free_c = np.nonzero(~grid.blocked)
        cen = grid.centres(free_r, free_c)
        assert np.all(field[free_r, free_c] <= _exact_distance(grid, cen) + 1e-6)


def test_sensing_gives_conservative_points_the_nearest_first_per_sector() -> None:
    """Every sensed point is no farther than its cell's square; the nearest is always in."""
    grid = _random_grid(7)
    rng = np.random.default_rng(7)
    x0, x1, y0, y1 = grid.bounds
    sectors, rng_m = 16, 1.2
    for _ in range(40):
        q = np.column_stack([rng.uniform(x0, x1, 5), rng.uniform(y0, y1, 5)])
        q = q[~grid.blocked_at(q)]
        pts = grid.sense(q, rng_m, sectors)
        assert len(pts) <= len(q) * sectors
        d_all = np.hypot(*(pts[:, None, :] - q[None, :, :]).transpose(2, 0, 1))  # (k, q)
        exact = _exact_distance(grid, q)
        for j in range(len(q)):
            if exact[j] <= rng_m - 0.1:
                # the nearest blocked area is sensed, never farther than it truly is
                assert d_all[:, j].min() <= exact[j] + 1e-9
                assert d_all[:, j].min() >= exact[j] - 0.21 * grid.resolution - 1e-9 - 0.02
        assert np.all(d_all.min(axis=1) <= rng_m + 1e-9)


def _beam_profile(grid: G.GridMap, q: np.ndarray, sectors: int, rng_m: float) -> np.ndarray:
    """Brute force: the first blocked sample on each sector's bisector, every 1/20 cell [m]."""
    ts = np.arange(0.0, rng_m, grid.resolution / 20.0)
    out = np.full(sectors, np.inf)
    for s in range(sectors):
        ang = -np.pi + (s + 0.5) * 2 * np.pi / sectors
        hit = np.flatnonzero(grid.blocked_at(q + ts[:, None] * np.array([np.cos(ang),
                                                                          np.sin(ang)])))
        if len(hit):
            out[s] = ts[hit[0]]
    return out


def test_every_wall_seen_from_a_point_is_sensed_at_its_closest() -> None:
    """The closest part of every wall or post seen from a point is sensed (98 % or more).

    Brute force over every cell: each local minimum over the sectors of the exact nearest
    blocked cell per sector has a sensed point at most a cell farther within 1.5 sectors of
    it; and far fewer points than sectors are given.
    """
    sectors, rng_m = 16, 1.5
    width = 2 * np.pi / sectors
    covered = total = 0
    for seed in range(4):
        grid = _random_grid(seed, rows=80, cols=80)
        rng = np.random.default_rng(seed)
        res = grid.resolution
        pad = np.ones((grid.rows + 2, grid.cols + 2), dtype=bool)  # outside: blocked
        pad[1:-1, 1:-1] = grid.blocked
        r, c = np.nonzero(pad)
        cells = grid.centres(r - 1, c - 1)
        x0, x1, y0, y1 = grid.bounds
        for _ in range(40):
            q = np.array([rng.uniform(x0 + 0.5, x1 - 0.5), rng.uniform(y0 + 0.5, y1 - 0.5)])
            if grid.blocked_at(q[None])[0]:
                continue
            pts = grid.sense(q[None], rng_m, sectors)
            assert len(pts) <= sectors // 2
            rel = pts - q
            p_ang, p_dist = np.arctan2(rel[:, 1], rel[:, 0]), np.hypot(rel[:, 0], rel[:, 1])
            rc = cells - q
            d = np.hypot(rc[:, 0], rc[:, 1]) - res / math.sqrt(2)  # as the sensor pulls
            sec = np.minimum(((np.arctan2(rc[:, 1], rc[:, 0]) + np.pi) / width).astype(int),
                             sectors - 1)
            prof = np.full(sectors, np.inf)
            np.minimum.at(prof, sec[d <= rng_m], d[d <= rng_m])
            for s in range(sectors):
                t = prof[s]
                if not (t < prof[s - 1] and t <= prof[(s + 1) % sectors]) or t > rng_m - 0.15:
                    continue
                total += 1
                bis = -np.pi + (s + 0.5) * width
                off = np.abs((p_ang - bis + np.pi) % (2 * np.pi) - np.pi)
                covered += bool(np.any((off <= 1.5 * width) & (p_dist <= t + res)))
    assert total > 500
    assert covered / total >= 0.98, (covered, total)


def test_every_sector_is_reported_without_the_minima_filter() -> None:
    """minima=False: every sector's first blocked cell on its bisector, or a nearer one."""
    grid = _random_grid(5, rows=60, cols=60)
    rng = np.random.default_rng(5)
    x0, x1, y0, y1 = grid.bounds
    sectors, rng_m, res = 16, 1.2, grid.resolution
    checked = 0
    for _ in range(30):
        q = np.array([rng.uniform(x0 + 0.5, x1 - 0.5), rng.uniform(y0 + 0.5, y1 - 0.5)])
        if grid.blocked_at(q[None])[0]:
            continue
        pts = grid.sense(q[None], rng_m, sectors, minima=False)
        rel = pts - q
        psec = np.minimum(((np.arctan2(rel[:, 1], rel[:, 0]) + np.pi) * sectors / (2 * np.pi))
                          .astype(int), sectors - 1)
        pd = np.hypot(rel[:, 0], rel[:, 1])
        prof = _beam_profile(grid, q, sectors, rng_m)
        for s in range(sectors):
            if prof[s] > rng_m - 3 * res:
                continue
            checked += 1
            ang = -np.pi + (s + 0.5) * 2 * np.pi / sectors
            first = q + prof[s] * np.array([np.cos(ang), np.sin(ang)])
            at_hit = np.hypot(*(pts - first).T).min() <= 1.5 * res  # the return itself
            got = pd[psec == s]
            nearer = len(got) and got.min() <= prof[s] + res  # or a nearer cell that way
            assert at_hit or nearer, (q, s, prof[s])
    assert checked > 100


def test_load_reads_a_map_once_and_again_after_a_change(tmp_path: Path) -> None:
    """load() returns the same map for the same files, a new one when the image changed."""
    y = write_map(tmp_path, [[0, 254, 254]])
    a, b = G.load(y), G.load(y)
    assert a is b
    assert G.load(y, "free") is not a
    Image.fromarray(np.array([[254, 254, 0, 254]], dtype=np.uint8)).save(tmp_path / "m.png")
    c = G.load(y)
    assert c is not a and c.blocked.tolist() == [[False, False, True, False]]


def test_the_kernels_constants_agree_and_a_config_check_needs_no_numba(tmp_path: Path) -> None:
    """The compiled kernels' half diagonal is gridmap's; checking a map imports no numba."""
    import subprocess
    import sys

    from fleetd import gridmap_kernels as K

    assert K.HALF_DIAGONAL == G.HALF_DIAGONAL
    y = write_map(tmp_path, [[0, 254]])
    code = ("import sys, fleetd.gridmap as G; G.check(sys.argv[1]); "
            "print('numba' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code, str(y)], capture_output=True, text=True,
                         cwd=ROOT, timeout=120, check=True)
    assert out.stdout.strip() == "False", out.stderr
