"""The daemon's state file: atomic save, load, remaining waypoints, bad files."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from fleetd.errors import FleetError
from fleetd.runtime.state import GoalStore, Restored, SavedState, StateFile


def test_save_load_round_trip(tmp_path: Path) -> None:
    """A saved goal and waypoint index load back; no temporary file is left behind."""
    sf = StateFile(tmp_path / "state" / "fleetd.json")
    assert sf.load() is None
    goal = [(1.0, 2.0, 0.5), (3.0, 4.0, -1.0), (5.0, 6.0, 0.0)]
    sf.save(SavedState(goal=goal, waypoint_index=1))
    back = sf.load()
    assert back == SavedState(goal=goal, waypoint_index=1)
    assert back is not None and back.remaining() == goal[1:]
    assert [p.name for p in (tmp_path / "state").iterdir()] == ["fleetd.json"]
    sf.save(SavedState(goal=None))
    cleared = sf.load()
    assert cleared is not None and cleared.goal is None and cleared.remaining() is None
    assert sf.saves == 2


@pytest.mark.parametrize(
    "text",
    ["{not json", '{"goal": [[1, 2]]}', '{"goal": [[1, 2, NaN]]}', '{"nogoal": 1}', "[]"],
)
def test_bad_file_is_a_fleet_error(tmp_path: Path, text: str) -> None:
    """A state file that is not a valid state raises FleetError naming the file."""
    path = tmp_path / "s.json"
    path.write_text(text)
    with pytest.raises(FleetError, match=r"s\.json"):
        StateFile(path).load()


def test_out_of_range_index_is_clamped(tmp_path: Path) -> None:
    """A waypoint index past the end restores the last waypoint."""
    path = tmp_path / "s.json"
    path.write_text(json.dumps({"goal": [[1, 2, 0], [3, 4, 0]], "waypoint_index": 7}))
    st = StateFile(path).load()
    assert st is not None and st.remaining() == [(3.0, 4.0, 0.0)]


def _refuse_far(goal: list[tuple[float, float, float]]) -> None:
    """A goal gate that refuses any waypoint beyond x = 50 m."""
    if any(p[0] > 50.0 for p in goal):
        raise FleetError("waypoint beyond x = 50 m")


def test_goal_store_restores_a_saved_goal_from_its_waypoint(tmp_path: Path) -> None:
    """GoalStore.restore gives the saved goal and its index (clamped); nothing without a file."""
    assert GoalStore(None).restore(_refuse_far) is None
    path = tmp_path / "state.json"
    assert GoalStore(path).restore(_refuse_far) is None  # no file yet
    goal = [(1.0, 2.0, 0.0), (3.0, 4.0, 1.0)]
    StateFile(path).save(SavedState(goal=goal, waypoint_index=9))
    got = GoalStore(path).restore(_refuse_far)
    assert got == Restored(goal, 1, None)


def test_goal_store_names_why_a_file_is_not_used(tmp_path: Path) -> None:
    """A broken file, or a goal the gate refuses now, is not restored and says why."""
    path = tmp_path / "state.json"
    path.write_text("{not json")
    got = GoalStore(path).restore(_refuse_far)
    assert got is not None and got.goal is None and "not a valid state" in (got.error or "")
    StateFile(path).save(SavedState(goal=[(60.0, 0.0, 0.0)]))
    got = GoalStore(path).restore(_refuse_far)
    assert got is not None and got.goal is None and got.error == "waypoint beyond x = 50 m"


def test_goal_store_saves_only_changes_and_never_raises(tmp_path: Path) -> None:
    """A save writes when the goal or index changed; an unwritable file is logged, not raised."""
    path = tmp_path / "state.json"
    store = GoalStore(path)
    goal = [(1.0, 2.0, 0.0)]
    store.save(goal, 0)
    store.save(goal, 0)
    assert store.file is not None and store.file.saves == 1
    store.save(goal, 1)
    store.save(None, 0)
    assert store.file.saves == 3 and json.loads(path.read_text())["goal"] is None
    blocked = tmp_path / "file"
    blocked.write_text("")
    bad = GoalStore(blocked / "state.json")  # its folder is a file
    bad.save(goal, 0)
    assert bad.file is not None and bad.file.saves == 0
