"""Console actions: who sent them (attachments), their /fleet/log line, what became of them."""

from __future__ import annotations

import json
from typing import Any

from fleetd.view.actions import (
    ANSWER_TIMEOUT_S,
    MAX_ATTACHMENT,
    ActionWatch,
    attachment,
    describe_action,
    read_attachment,
)

GOAL = {"x": 5.0, "y": -2.0, "theta_deg": 30.0}


class Clock:
    """A settable clock [s]."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def status(goals: int = 0, rejected: int = 0, goal: Any = None, last: Any = None,
           **counters: int) -> dict[str, Any]:
    """A daemon status with the fields the watch reads."""
    return {"goal": goal, "last_rejected": last,
            "counters": {"goals": goals, "rejected_goals": rejected, **counters}}


def test_an_attachment_round_trips_and_a_bad_one_is_ignored() -> None:
    """What the consoles attach reads back; absent, oversized or non-object ones are {}."""
    raw = attachment("fleetd view", "alice")
    assert read_attachment(raw) == {"via": "fleetd view", "operator": "alice"}
    assert read_attachment(None) == {} and read_attachment(b"[1]") == {}
    assert read_attachment(b"{" + b" " * MAX_ATTACHMENT + b"}") == {}
    assert read_attachment(b"not json") == {}


def test_the_log_line_says_what_was_put_and_by_whom() -> None:
    """Goals in words with the operator, Foxglove clients by id, the CLI as nobody named."""
    page = attachment("fleetd view", "alice")
    assert describe_action("goal", json.dumps(GOAL).encode(), page) == (
        "goal (5, -2, 30 deg) by operator alice (fleetd view)"
    )
    wps = {"waypoints": [{"x": 1, "y": 1}, GOAL]}
    fox = attachment("foxglove", client=3)
    assert describe_action("goal", json.dumps(wps).encode(), fox) == (
        "goal of 2 waypoints to (5, -2, 30 deg) by foxglove client 3"
    )
    assert describe_action("goal", b'{"cancel": true}', None) == "cancel by (no operator named)"
    assert describe_action("estop", b"stop", page) == "E-STOP by operator alice (fleetd view)"
    assert describe_action("resume", b"{}", fox) == "resume by foxglove client 3"
    assert describe_action("goal", b'{"x": 1}', None).startswith("an invalid goal (")


def test_a_goal_is_taken_when_the_status_shows_it_after_the_counter_moves() -> None:
    """Pending until the goal counter moves with that goal in the status; then taken."""
    w = ActionWatch(Clock())
    before = status(goals=2, goal={"x": 1.0, "y": 1.0, "theta_deg": 0.0})
    n = w.sent("goal", "alice", GOAL, before)
    assert w.view()["result"] == "pending" and w.view()["id"] == n
    w.on_status(before)
    w.on_status(status(goals=2, goal=GOAL))  # the old counter: not yet
    assert w.view()["result"] == "pending"
    w.on_status(status(goals=3, goal={"x": 9.0, "y": 9.0}))  # someone else's goal
    assert w.view()["result"] == "pending"
    w.on_status(status(goals=4, goal={**GOAL, "waypoints": [{"x": 0.0, "y": 0.0}, GOAL]}))
    v = w.view()
    assert v["result"] == "taken" and v["operator"] == "alice" and v["goal"] == GOAL
    w.on_status(status(goals=4, rejected=9, last={"t": 1.0, "reason": "late"}))
    assert w.view()["result"] == "taken"  # final: later statuses change nothing


def test_a_rejected_goal_reports_the_daemons_reason() -> None:
    """A new last_rejected (or rejected count) after the put: rejected, with its reason."""
    w = ActionWatch(Clock())
    old = {"t": 1.0, "reason": "an earlier one"}
    w.sent("goal", "bob", GOAL, status(rejected=1, last=old))
    w.on_status(status(rejected=1, last=old))
    assert w.view()["result"] == "pending"
    w.on_status(status(rejected=2, last={"t": 2.0, "reason": "goal (5, -2) is 0.3 m from"}))
    assert w.view()["result"] == "rejected"
    assert w.view()["reason"] == "goal (5, -2) is 0.3 m from"


def test_a_jobs_refusal_is_not_taken_for_the_pending_goals() -> None:
    """A last_rejected with key job (a refused transport job) leaves the page's goal pending."""
    w = ActionWatch(Clock())
    w.sent("goal", "bob", GOAL, status(rejected=1, last={"t": 1.0, "reason": "old"}))
    w.on_status(status(rejected=1, last={"t": 2.0, "reason": "a job is running", "key": "job"}))
    assert w.view()["result"] == "pending"
    w.on_status(status(rejected=1, last={"t": 3.0, "reason": "goal refused", "key": "goal"}))
    assert w.view()["result"] == "rejected" and w.view()["reason"] == "goal refused"


def test_other_actions_are_taken_when_their_counter_moves_and_silence_times_out() -> None:
    """Cancel, resume, confirm, estop follow their counters; no answer after the time-out."""
    clock = Clock()
    w = ActionWatch(clock)
    for kind, counter in (("cancel", "cancels"), ("resume", "resumes"),
                          ("confirm", "confirms"), ("estop", "estops")):
        w.sent(kind, "alice", None, status(**{counter: 5}))
        w.on_status(status(**{counter: 5}))
        assert w.view()["result"] == "pending", kind
        w.on_status(status(**{counter: 6}))
        assert w.view()["result"] == "taken", kind
    w.sent("resume", "alice", None, None)  # no status yet: a daemon that never answers
    clock.t += ANSWER_TIMEOUT_S + 0.1
    v = w.view()
    assert v["result"] == "no answer" and "fleetd run" in v["reason"]
    assert ActionWatch(Clock()).view() is None
