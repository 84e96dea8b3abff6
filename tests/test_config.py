"""The fleet config: shipped files load, bad fields fail with their path and reason."""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fleetd.config import FleetConfig, load_config, parse_config
from fleetd.errors import ConfigError
from tests.fleets import SQUARE4, config_dict

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = sorted((ROOT / "config").glob("*.yaml"))


@pytest.mark.parametrize("path", SHIPPED, ids=[p.name for p in SHIPPED])
def test_shipped_configs_load(path: Path) -> None:
    """Every config/*.yaml validates and builds a consistent fleet."""
    cfg = load_config(path)
    n = len(cfg.robots)
    assert len(cfg.formation.shape) == n
    assert cfg.heading_weights().sum() == pytest.approx(1.0)
    assert cfg.edges().shape[1] == 2


def test_square4_is_the_papers_experiment() -> None:
    """square4: four robots, a 2 m square, all pairs, Husky-class wheels, 50 Hz."""
    cfg = load_config(ROOT / "config" / "square4.yaml")
    assert cfg.robot_ids() == ["r1", "r2", "r3", "r4"]
    assert np.asarray(cfg.formation.shape).tolist() == SQUARE4
    assert len(cfg.edges()) == 6
    assert cfg.rate_hz == 50
    assert cfg.robot.wheel_radius == 0.165 and cfg.robot.track == 0.555
    assert cfg.stages.enter_s2 == 0.02 and cfg.stages.back_to_s1 == 0.10


def test_defaults_and_helpers() -> None:
    """Defaults (heading weights = front robots, all pairs) and per-robot overrides apply."""
    d = config_dict(SQUARE4)
    d["robots"][1]["wheel_speed_max"] = 3.0
    cfg = parse_config(d)
    np.testing.assert_allclose(cfg.heading_weights(), [0.5, 0.5, 0.0, 0.0])
    assert cfg.robot_params(1).wheel_speed_max == 3.0
    assert cfg.robot_params(0).wheel_speed_max == 6.0
    assert cfg.index_of("r3") == 2
    with pytest.raises(ConfigError, match="unknown robot id"):
        cfg.index_of("nope")
    with pytest.raises(ConfigError, match="no start pose"):
        cfg.start_poses()


def _set(path: str, value: Any) -> Callable[[dict[str, Any]], None]:
    def apply(d: dict[str, Any]) -> None:
        node: Any = d
        keys = path.split(".")
        for k in keys[:-1]:
            node = node[int(k)] if isinstance(node, list) else node.setdefault(k, {})
        last = keys[-1]
        if isinstance(node, list):
            node[int(last)] = value
        else:
            node[last] = value

    return apply


def _drop(path: str) -> Callable[[dict[str, Any]], None]:
    def apply(d: dict[str, Any]) -> None:
        node: Any = d
        keys = path.split(".")
        for k in keys[:-1]:
            node = node[int(k)] if isinstance(node, list) else node[k]
        del node[keys[-1]]

    return apply


BAD = [
    (_drop("robots.0.id"), "robots.0.id", "Field required"),
    (_set("gainz", {}), "gainz", "Extra inputs are not permitted"),
    (_set("robot.wheel_speed_min", 1.0), "robot", "wheel_speed_min <= 0"),
    (_set("robots.2.wheel_speed_max", -1.0), "robots.2", "wheel_speed_min <= 0"),
    (_set("formation.heading_weights", [0.5, 0.4, 0, 0]), "formation.heading_weights", "sum to 1"),
    (
        _set("formation.heading_weights", [0.25] * 4),
        "formation.heading_weights",
        "heading point on the centroid",
    ),
    (_set("formation.shape", [[0, 0], [1, 0], [0, 1]]), "formation.shape", "3 points for 4"),
    (
        _set("formation.edges", [[0, 1], [1, 2], [2, 3], [0, 3]]),
        "formation.edges",
        "do not make the formation rigid",
    ),
    (_set("formation.edges", "some"), "formation.edges", "'all' or 'rigid'"),
    (_set("robots.1.id", "r1"), "robots", "unique"),
    (_set("stages", {"enter_s2": 0.2, "back_to_s1": 0.1}), "stages", "must exceed enter_s2"),
    (_set("safety.individual", -1.0), "safety.individual", "greater than or equal to 0"),
    (_set("rate_hz", 0), "rate_hz", "greater than 0"),
    (_set("robot.offset", math.nan), "robot.offset", "finite"),
    (
        _set("obstacles", [{"circle": {"center": [0, 0], "radius": -1}}]),
        "obstacles.0.circle.radius",
        "greater than 0",
    ),
    (_set("obstacles", [{"square": 1}]), "obstacles.0", "an obstacle is"),
    (_set("obstacles", [{"polygon": [[0, 0], [1, 1], [2, 2]]}]), "obstacles.0.polygon", "area"),
    (_set("robots.0.id", "bad id/with slash"), "robots.0.id", "pattern"),
    (_set("robots.3.id", "fleetd"), "robots", "reserved"),
    (
        _set("formation", {"shape": [[0, 0], [1, 0], [2, 0], [3.5, 0]], "task": "distances"}),
        "formation.edges",
        "collinear",
    ),
    (_set("planner", "astar"), "planner", "'none' or 'visibility'"),
    (_set("planning.circle_sides", 3), "planning.circle_sides", "greater than or equal to 6"),
    (_set("stages.payload", "later"), "stages.payload", "'auto' or 'confirm'"),
]


@pytest.mark.parametrize(("mutate", "path", "reason"), BAD, ids=[b[1] + "-" + b[2] for b in BAD])
def test_bad_fields_name_their_path_and_reason(
    mutate: Callable[[dict[str, Any]], None], path: str, reason: str
) -> None:
    """Each invalid field raises ConfigError whose errors list has (field path, reason)."""
    d = copy.deepcopy(config_dict(SQUARE4))
    mutate(d)
    with pytest.raises(ConfigError) as info:
        parse_config(d, "fleet.yaml")
    paths = [p for p, _ in info.value.errors]
    assert path in paths, info.value.errors
    msgs = [m for p, m in info.value.errors if p == path]
    assert any(reason.lower() in m.lower() for m in msgs), msgs
    assert str(info.value).startswith("fleet.yaml: invalid config")
    assert path in str(info.value)


def test_several_errors_are_all_reported() -> None:
    """Two independent bad fields are both listed."""
    d = config_dict(SQUARE4, gains={"formation": -1.0}, safety={"team": -2.0})
    with pytest.raises(ConfigError) as info:
        parse_config(d)
    paths = {p for p, _ in info.value.errors}
    assert {"gains.formation", "safety.team"} <= paths


def test_load_config_reports_unreadable_and_invalid_files(tmp_path: Path) -> None:
    """A missing file, bad YAML and a non-mapping top level are ConfigErrors."""
    with pytest.raises(ConfigError, match="cannot read config"):
        load_config(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("fleet: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(bad)
    seq = tmp_path / "seq.yaml"
    seq.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="must be a mapping"):
        load_config(seq)


def test_config_is_frozen() -> None:
    """A validated config cannot be changed in place."""
    cfg = parse_config(config_dict(SQUARE4))
    assert isinstance(cfg, FleetConfig)
    with pytest.raises(Exception, match="frozen"):
        cfg.rate_hz = 10  # frozen on purpose
