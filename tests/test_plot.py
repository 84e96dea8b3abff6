"""Figures from records: files are written, readable and not blank; errors are clean."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fleetd.config import load_config
from fleetd.errors import FleetError
from fleetd.geometry import convex_hull
from fleetd.plot import STAGE_COLOURS, _distance_field, load_series, plot_records
from fleetd.runtime.record import RecordWriter, open_record
from fleetd.sim import FleetGeometry
from tests.conftest import child_env

ROOT = Path(__file__).resolve().parents[1]
PENTAGON6 = ROOT / "config" / "pentagon6.yaml"
FIGURES = ("trajectories.png", "formation_error.png", "heading_error.png", "wheels.png")


def synthetic_record(path: Path, shift: float = 0.0) -> Path:
    """A made-up run of pentagon6: S1 (error decays), S2 (the formation slides and turns).

    Written as JSON lines or MCAP, by the extension of ``path``.
    """
    cfg = load_config(PENTAGON6)
    geo = FleetGeometry(cfg)
    rng = np.random.default_rng(0)
    scatter = rng.normal(0.0, 0.3, size=(geo.n, 2))
    w = open_record(path, cfg, source="test", keep=False)
    try:
        for k in range(400):
            t = k * 0.05
            if t < 5.0:
                stage, s, th = "S1", 0.0, 0.0
                decay = math.exp(-t)
            else:
                stage, s, th = ("S2" if t < 19.0 else "ARRIVED"), (t - 5.0) * 0.8, -0.08 * (t - 5)
                decay = 0.002 * math.sin(t)
            pts = geo.goal_points((s, shift, th)) + decay * scatter
            theta = np.full(geo.n, th)
            centres = pts - geo.offset[:, None] * np.stack([np.cos(theta), np.sin(theta)], 1)
            poses = np.column_stack([centres, theta])
            w.tick({
                "t": t, "stage": stage, "poses": poses, "u": np.zeros((geo.n, 2)),
                "wheels": np.column_stack([np.full(geo.n, 5 * math.sin(t)),
                                           np.full(geo.n, 5 * math.cos(t))]),
                "formation_error": geo.formation_error(pts), "centroid": pts.mean(0),
                "heading": th, "goal": [11.2, shift, -1.12], "step_us": 100.0, "late": False,
            })
    finally:
        w.close()
    return path


def image_stats(path: Path) -> tuple[tuple[int, int], float, int, np.ndarray]:
    import matplotlib.image as mpimg

    img = mpimg.imread(path)[:, :, :3]
    inked = float(np.mean(np.any(img < 0.9, axis=2)))
    colours = len(np.unique((img * 31).astype(int).reshape(-1, 3), axis=0))
    return img.shape[:2], inked, colours, img


def has_colour(img: np.ndarray, hex_colour: str, alpha: float = 0.45, tol: float = 0.03) -> bool:
    rgb = np.array([int(hex_colour[i:i + 2], 16) / 255 for i in (1, 3, 5)])
    blended = alpha * rgb + (1 - alpha) * 1.0
    return bool(np.any(np.all(np.abs(img - blended) < tol, axis=2)))


@pytest.mark.slow  # 14 s of rendering; test_cli_plot_writes_the_files draws the four files
def test_one_record_gives_four_readable_figures(tmp_path):
    """One record -> the four PNGs, each sized, inked and colourful; stage bands are drawn."""
    rec = synthetic_record(tmp_path / "run.jsonl")
    files = plot_records([rec], tmp_path / "out")
    assert [f.name for f in files] == list(FIGURES)
    for f in files:
        (h, w), inked, colours, img = image_stats(f)
        assert w >= 800 and h >= 400, f.name
        assert inked > 0.03, f"{f.name} is nearly blank ({inked:.3f})"
        assert colours > 40, f"{f.name} has {colours} colours"
    _, _, _, img = image_stats(tmp_path / "out" / "formation_error.png")
    assert has_colour(img, STAGE_COLOURS["S1"]) and has_colour(img, STAGE_COLOURS["S2"])


@pytest.mark.slow  # 12 s of rendering; the comparison is also drawn by test_sim's baseline run
def test_two_records_give_a_comparison(tmp_path):
    """Two records -> each one's figures with its label, and comparison.png."""
    a = synthetic_record(tmp_path / "hqp.jsonl")
    b = synthetic_record(tmp_path / "other.jsonl", shift=0.5)
    files = plot_records([a, b], tmp_path / "out")
    names = {f.name for f in files}
    assert "comparison.png" in names
    for label in ("hqp", "other"):
        assert {f"{label}-{fig}" for fig in FIGURES} <= names
    (h, w), inked, _, _ = image_stats(tmp_path / "out" / "comparison.png")
    assert h > 900 and w > 1200 and inked > 0.05


def test_series_recomputes_offset_points_and_heading_error(tmp_path):
    """The series rebuilds the offset points, formation errors and heading errors from the poses."""
    rec = synthetic_record(tmp_path / "run.jsonl")
    s = load_series(rec)
    assert s.points.shape == (400, 6, 2) and s.formation_error.shape == (400, 15)
    assert np.abs(s.formation_error[-1]).max() < 0.003
    assert s.heading_error[100] == pytest.approx(1.12, abs=0.01)  # t = 5 s, heading 0
    assert s.goals == [(11.2, 0.0, -1.12)]
    assert s.stages[0] == "S1" and s.stages[-1] == "ARRIVED"


def record_with_a_missing_robot(path: Path) -> Path:
    """:func:`synthetic_record` with a daemon's first tick before it: HOLD, null poses."""
    rec = synthetic_record(path)
    lines = rec.read_text().splitlines()
    n = len(load_config(PENTAGON6).robots)
    hold = {"t": -0.1, "stage": "HOLD", "poses": [[None, None, None]] * n, "goal": None}
    rec.write_text("\n".join([lines[0], json.dumps(hold), *lines[1:]]) + "\n")
    return rec


def test_ticks_with_a_missing_robot_are_skipped(tmp_path):
    """A daemon record's first ticks (HOLD, a driver not seen: null poses) are left out.

    That such a record is also drawn (the four figures) is checked by
    test_cli_plot_writes_the_files, which plots this record (one rendering for both).
    """
    rec = record_with_a_missing_robot(tmp_path / "run.jsonl")
    s = load_series(rec)
    assert len(s.t) == 400 and np.isfinite(s.points).all()


def test_bad_records_are_clean_errors(tmp_path):
    """A missing file, a file without ticks, or garbage -> FleetError; the CLI exits 1."""
    with pytest.raises(FleetError):
        plot_records([tmp_path / "missing.jsonl"], tmp_path / "out")
    empty = tmp_path / "empty.jsonl"
    RecordWriter(empty, load_config(PENTAGON6), source="test").close()
    with pytest.raises(FleetError, match="no tick"):
        plot_records([empty], tmp_path / "out")
    junk = tmp_path / "junk.jsonl"
    junk.write_text("not json\n")
    proc = subprocess.run(
        [sys.executable, "-m", "fleetd", "plot", str(junk), "--out", str(tmp_path / "o")],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )
    assert proc.returncode == 1 and "fleetd plot" in proc.stderr
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())


def test_cli_plot_writes_the_files(tmp_path):
    """The CLI `fleetd plot RECORD --out DIR` prints and writes the figures.

    The record starts with a tick whose poses are null (a driver not seen yet), as a daemon's
    does: it is skipped and the four figures are drawn.
    """
    rec = record_with_a_missing_robot(tmp_path / "run.jsonl")
    out = tmp_path / "figs"
    proc = subprocess.run(
        [sys.executable, "-m", "fleetd", "plot", str(rec), "--out", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.name for p in out.iterdir()) == sorted(FIGURES)
    assert all(str(out / f) in proc.stdout for f in FIGURES)


def test_matplotlib_is_imported_only_to_draw():
    """Importing the CLI (and fleetd.plot) does not import matplotlib (an optional extra)."""
    code = "import sys, fleetd.cli, fleetd.plot; fleetd.cli.build_parser(); " \
           "print('matplotlib' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def test_distance_field_matches_the_geometry():
    """The vectorised distance used for the safety contours equals Circle/Polygon.distance."""
    cfg = load_config(PENTAGON6)
    rng = np.random.default_rng(5)
    xx = rng.uniform(0, 20, size=(20, 10))
    yy = rng.uniform(-5, 5, size=(20, 10))
    for o in cfg.obstacle_shapes():
        field = _distance_field(o, xx, yy)
        ref = np.array([o.distance(np.array([x, y])) for x, y in zip(xx.ravel(), yy.ravel(),
                                                                    strict=True)])
        assert np.allclose(field.ravel(), ref, atol=1e-12)


def test_hull_leaves_the_centre_robot_inside():
    """The formation polygon of the pentagon is its five vertices; the centre robot is inside."""
    shape = np.asarray(load_config(PENTAGON6).formation.shape)
    hull = convex_hull(shape)
    assert sorted(hull) == [0, 1, 2, 3, 4]


def test_both_record_formats_give_the_same_series(tmp_path):
    """One reader for .jsonl and .mcap: the same run gives the same series, so the same figures."""
    pytest.importorskip("foxglove", reason="the view extra (foxglove-sdk) is not installed")
    a = load_series(synthetic_record(tmp_path / "run.jsonl"), label="x")
    b = load_series(synthetic_record(tmp_path / "run.mcap"), label="x")
    assert a.stages == b.stages and a.goals == b.goals and a.config == b.config
    for name in ("t", "poses", "points", "wheels", "formation_error", "centroid",
                 "heading_error"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


def test_cli_sim_records_mcap_and_plot_draws_it(tmp_path):
    """`fleetd sim --record run.mcap`: a /fleet/telemetry message a tick; `fleetd plot` draws it."""
    pytest.importorskip("foxglove", reason="the view extra (foxglove-sdk) is not installed")
    from mcap.reader import make_reader

    rec = tmp_path / "run.mcap"
    sim = subprocess.run(
        [sys.executable, "-m", "fleetd", "sim", str(ROOT / "config" / "square4.yaml"),
         "--goal", "4", "-2", "0", "--duration", "20", "--record", str(rec), "--json"],
        cwd=ROOT, capture_output=True, text=True, timeout=120, env=child_env(),
    )
    assert sim.returncode == 0, sim.stderr
    ticks = json.loads(sim.stdout)["ticks"]
    with rec.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        tel = [c.id for c in summary.channels.values() if c.topic == "/fleet/telemetry"]
        assert summary.statistics.channel_message_counts[tel[0]] == ticks
        seq = [json.loads(m.data)["tick"]
               for _s, _c, m in reader.iter_messages(topics=["/fleet/telemetry"])]
    assert seq == list(range(ticks))
    out = tmp_path / "figs"
    plot = subprocess.run(
        [sys.executable, "-m", "fleetd", "plot", str(rec), "--out", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=120, env=child_env(),
    )
    assert plot.returncode == 0, plot.stderr
    assert sorted(p.name for p in out.iterdir()) == sorted(FIGURES)
    for f in FIGURES:
        _shape, inked, colours, _img = image_stats(out / f)
        assert inked > 0.01 and colours > 8, f


def test_geometry_lives_in_a_leaf_module():
    """fleetd.team (FleetGeometry) imports none of sim, plot, baseline; sim re-exports it."""
    code = ("import sys, fleetd.team; "
            "print(sorted(m for m in ('fleetd.sim', 'fleetd.plot', 'fleetd.baseline') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
    import fleetd.sim
    import fleetd.team

    assert fleetd.sim.FleetGeometry is fleetd.team.FleetGeometry


@pytest.fixture(scope="module")
def map_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A short simulated run on a generated walled map; its JSON-lines record."""
    from fleetd.config import parse_config
    from fleetd.sim import simulate
    from tests import maps

    d = tmp_path_factory.mktemp("maprun")
    path = maps.Canvas(12.0, 8.0, res=0.1, origin=(-2.0, -1.0)).border().box(4, 2, 5, 6).save(d)
    rec = d / "run.jsonl"
    res = simulate(parse_config(maps.fleet(path, (1.0, 3.0, 0.0))), (1.5, 4.0, 0.0),
                   duration=20.0, record=rec)
    assert res.arrived, res.detail
    return rec


def test_trajectories_are_drawn_on_the_map(map_run: Path) -> None:
    """With a map, trajectories.png draws the occupancy grid at the map's bounds, under all."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from fleetd.plot import draw_trajectories

    s = load_series(map_run)
    fig, ax = plt.subplots()
    try:
        draw_trajectories(ax, s)
        assert len(ax.images) == 1
        img = ax.images[0]
        assert tuple(img.get_extent()) == (-2.0, 10.0, -1.0, 7.0)
        assert img.get_zorder() < min(line.get_zorder() for line in ax.lines)
        shade = np.asarray(img.get_array())
        assert shade.shape == (80, 120) and shade[0, 0] < 0.5 and shade[30, 20] == 1.0
        labels = [t.get_text() for t in ax.get_legend().get_texts()]
        assert "map: blocked" in labels
    finally:
        plt.close(fig)


def test_a_map_that_is_gone_is_left_out_with_a_warning(map_run: Path, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    """A record whose map file is missing (another machine) still plots, and says why."""
    lines = map_run.read_text().splitlines()
    head = json.loads(lines[0])
    head["header"]["map"]["file"] = str(tmp_path / "elsewhere" / "site.yaml")
    moved = tmp_path / "moved.jsonl"
    moved.write_text("\n".join([json.dumps(head), *lines[1:]]) + "\n")
    files = plot_records([str(moved)], tmp_path / "out")
    assert (tmp_path / "out" / "trajectories.png") in files
    assert "the map is left out" in capsys.readouterr().err
