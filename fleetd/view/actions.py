"""Operator actions from the consoles: who sent them, what became of them, how they are logged.

The consoles (``fleetd view``'s page and the Foxglove server's ``--foxglove-operator``) act only
by putting on the fleet's keys (``goal``, ``resume``, ``confirm``, ``estop``), so the daemon's one
path for each applies. Each such put carries a Zenoh **attachment** naming who sent it, a JSON
object of at most :data:`MAX_ATTACHMENT` bytes::

    {"operator": "alice", "via": "fleetd view"}        # or "via": "foxglove", "client": 3

The daemon ignores it; the daemon's Foxglove sink writes every put on those keys to
``/fleet/log`` with it (:func:`describe_action`), so the record says who did what. A put without
one (the zenoh CLI) is logged as ``(no operator named)``.

:class:`ActionWatch` follows the daemon's status after a console's put and tells the page what
became of it: ``taken`` (the daemon's counter for it moved on, and for a goal the status shows
that goal), ``rejected`` (with the daemon's ``last_rejected`` reason) or ``no answer`` after
:data:`ANSWER_TIMEOUT_S`. Pure: the clock is injected.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from typing import Any

from fleetd.errors import MessageError
from fleetd.runtime import keys as K

MAX_ATTACHMENT = 512
"""Largest attachment read [bytes]; a larger one is ignored."""
ANSWER_TIMEOUT_S = 10.0
"""An action the daemon has not answered in this long is ``no answer`` [s]."""
MATCH_M = 1e-6
"""A goal in the status matches the one sent within this [m] (and [deg])."""

COUNTERS = {
    "goal": "goals",
    "cancel": "cancels",
    "resume": "resumes",
    "confirm": "confirms",
    "estop": "estops",
}
"""Each action -> the daemon's status counter that counts it."""
LEAVES = ("goal", "resume", "confirm", "estop")
"""The fleet keys (leaves of ``fleet/<fleet>/``) the consoles put on."""


def attachment(via: str, operator: str | None = None, **extra: Any) -> bytes:
    """The attachment of a console's put: ``{"operator": ..., "via": ..., **extra}`` (JSON)."""
    data: dict[str, Any] = {"via": via}
    if operator is not None:
        data["operator"] = operator
    data.update(extra)
    return json.dumps(data, separators=(",", ":")).encode()


def read_attachment(raw: bytes | None) -> dict[str, Any]:
    """The attachment of a put as a dict (empty when absent, too large or not a JSON object)."""
    if not raw or len(raw) > MAX_ATTACHMENT:
        return {}
    try:
        data = K.decode_json(raw)
    except MessageError:
        return {}
    return data if isinstance(data, dict) else {}


def _short(v: Any, n: int = 64) -> str:
    s = str(v)
    return s if len(s) <= n else s[: n - 3] + "..."


def who(att: dict[str, Any]) -> str:
    """``operator alice (fleetd view)``, ``foxglove client 3``, or ``(no operator named)``."""
    via = att.get("via")
    op = att.get("operator")
    if op is not None:
        return f"operator {_short(op)}" + (f" ({_short(via)})" if via else "")
    if via == "foxglove" and "client" in att:
        return f"foxglove client {_short(att['client'])}"
    if via:
        return _short(via)
    return "(no operator named)"


def describe_goal(payload: bytes) -> str:
    """A goal payload in words: ``goal (5, -2, 0 deg)``, ``3 waypoints to (...)``, ``cancel``."""
    try:
        msg = K.parse(K.GoalMsg, payload)
    except MessageError as exc:
        return f"an invalid goal ({_short(exc, 120)})"
    if msg.cancel:
        return "cancel"
    poses = msg.poses()
    x, y, th = poses[-1]
    end = f"({x:g}, {y:g}, {math.degrees(th):g} deg)"
    return f"goal {end}" if len(poses) == 1 else f"goal of {len(poses)} waypoints to {end}"


def describe_action(leaf: str, payload: bytes, raw_attachment: bytes | None) -> str:
    """One ``/fleet/log`` line for a put on ``fleet/<fleet>/<leaf>``, naming who sent it."""
    att = read_attachment(raw_attachment)
    what = {"resume": "resume", "confirm": "confirm", "estop": "E-STOP"}.get(leaf)
    if what is None:
        what = describe_goal(payload)
    return f"{what} by {who(att)}"


def _final(goal: dict[str, Any] | None) -> tuple[float, float, float] | None:
    """The final pose ``(x [m], y [m], theta_deg [deg])`` of a goal dict (payload or status)."""
    if not isinstance(goal, dict):
        return None
    wps = goal.get("waypoints")
    last = wps[-1] if isinstance(wps, list) and wps else goal
    try:
        return float(last["x"]), float(last["y"]), float(last.get("theta_deg") or 0.0)
    except (KeyError, TypeError, ValueError, AttributeError):
        return None


def _counter(status: dict[str, Any] | None, name: str) -> int:
    counters = (status or {}).get("counters")
    v = counters.get(name) if isinstance(counters, dict) else None
    return v if isinstance(v, int) else 0


class ActionWatch:
    """What became of the last console action, from the daemon's statuses (not thread-safe).

    Args:
        clock: monotonic clock [s].
        timeout_s: an unanswered action is ``no answer`` after this [s].
    """

    def __init__(
        self, clock: Callable[[], float] = time.monotonic, timeout_s: float = ANSWER_TIMEOUT_S
    ) -> None:
        self.clock = clock
        self.timeout_s = float(timeout_s)
        self._n = 0
        self._last: dict[str, Any] | None = None
        self._base: dict[str, Any] = {}

    def sent(
        self,
        kind: str,
        operator: str | None,
        goal: dict[str, Any] | None,
        status: dict[str, Any] | None,
    ) -> int:
        """Note an action just put (``kind`` of :data:`COUNTERS`); returns its id.

        ``status``: the latest status before the put (its counters are the baseline).
        """
        self._n += 1
        self._base = {
            "count": _counter(status, COUNTERS[kind]),
            "rejected": _counter(status, "rejected_goals"),
            "last_rejected": (status or {}).get("last_rejected"),
            "t0": self.clock(),
            "final": _final(goal),
        }
        self._last = {
            "id": self._n,
            "kind": kind,
            "operator": operator,
            "goal": goal,
            "result": "pending",
            "reason": None,
        }
        return self._n

    def on_status(self, status: dict[str, Any]) -> None:
        """Update the pending action from a new status."""
        a = self._last
        if a is None or a["result"] != "pending":
            return
        b = self._base
        kind = a["kind"]
        moved = _counter(status, COUNTERS[kind]) > b["count"]
        if kind == "goal":
            final = _final(status.get("goal"))
            same = (
                final is not None
                and b["final"] is not None
                and all(abs(u - v) <= MATCH_M for u, v in zip(final, b["final"], strict=True))
            )
            if moved and same:
                a["result"] = "taken"
                return
            rej = status.get("last_rejected")
            if _counter(status, "rejected_goals") > b["rejected"] or (
                isinstance(rej, dict) and rej != b["last_rejected"]
                and rej.get("key", "goal") == "goal"  # a job's refusal is not this goal's
            ):
                a["result"] = "rejected"
                a["reason"] = rej.get("reason") if isinstance(rej, dict) else None
                return
        elif moved:
            a["result"] = "taken"

    def view(self) -> dict[str, Any] | None:
        """The last action and its result (``pending``, ``taken``, ``rejected``, ``no answer``)."""
        a = self._last
        if a is None:
            return None
        if a["result"] == "pending" and self.clock() - self._base["t0"] > self.timeout_s:
            a["result"] = "no answer"
            a["reason"] = (
                f"the daemon did not take it within {self.timeout_s:g} s (is fleetd run up? may "
                "this console's Zenoh identity put on the fleet's keys?)"
            )
        out = dict(a)
        out["age_s"] = self.clock() - self._base["t0"]
        return out


__all__ = [
    "ANSWER_TIMEOUT_S",
    "COUNTERS",
    "LEAVES",
    "ActionWatch",
    "attachment",
    "describe_action",
    "read_attachment",
    "who",
]
