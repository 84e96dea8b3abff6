"""When the fleet may move: the daemon's hold, recovery and loop-health rules, pure.

The daemon asks :class:`HoldPolicy` once a tick, with the latch's trips and the robots' health
from :class:`~fleetd.runtime.inputs.FleetInputs`, whether the controller may step. The answer is
a :class:`Hold` (the stage and the reason the status shows; every command zero) or None. Rules,
in order:

1. an e-stop is latched -> ``STOPPED`` until a resume;
2. a restart hold is latched (the daemon came back with a saved goal) -> ``HOLD`` until a resume;
3. a robot is unhealthy (no token, stale pose, bad data, a drive fault or e-stop, its own e-stop)
   -> ``HOLD`` naming every such robot;
4. a robot is back but has been healthy for less than ``watchdog.recover_s`` -> ``HOLD``
   (``recovering``);
5. else the fleet may move. After any hold while a goal was set, the first tick that may move
   re-forms the fleet first (``S1``), since the robots may have drifted apart: :meth:`take_reform`.

:class:`TickHealth` tells the truth about the loop itself: while ticks raise, the stage is ``FAULT``
with the error as reason, not the last stage the fleet was moving in.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from fleetd.safety.latch import ESTOP, RESTART, Trip

STOPPED = "STOPPED"
HOLD = "HOLD"
FAULT = "FAULT"


@dataclass(frozen=True)
class Hold:
    """The fleet must not move this tick.

    Attributes:
        stage: ``STOPPED`` (e-stop) or ``HOLD``.
        reason: what the status says, for people.
    """

    stage: str
    reason: str


class HoldPolicy:
    """The hold and recovery rules of the daemon (see the module docstring).

    Args:
        robot_ids: the fleet's robot ids, in formation order (the order reasons are listed in).
        recover_s: ``watchdog.recover_s`` [s], quoted in the recovery reason.
        resume_key: the resume key, quoted in the reasons.
    """

    def __init__(self, robot_ids: Sequence[str], recover_s: float, resume_key: str) -> None:
        self.ids = list(robot_ids)
        self.recover_s = float(recover_s)
        self.resume_key = resume_key
        self._need_reform = False

    def decide(
        self,
        trips: Sequence[Trip],
        problems: Mapping[str, str],
        recovering: Mapping[str, float],
        *,
        has_goal: bool,
        restart_note: str = "",
    ) -> Hold | None:
        """The hold of this tick, or None when the controller may step.

        Args:
            trips: the latch's trips (:meth:`SafetyLatch.trips`).
            problems: robot id -> why it is unhealthy.
            recovering: robot id -> how long it has been healthy again [s] (less than
                ``recover_s``).
            has_goal: a goal is set (a hold then ends with a re-form).
            restart_note: appended to the restart hold's reason (e.g. why a state file was
                not used).
        """
        hold = self._hold(trips, problems, recovering, restart_note)
        if hold is not None and has_goal:
            self._need_reform = True
        return hold

    def _hold(
        self,
        trips: Sequence[Trip],
        problems: Mapping[str, str],
        recovering: Mapping[str, float],
        restart_note: str,
    ) -> Hold | None:
        kinds = {t.kind for t in trips}
        if ESTOP in kinds:
            return Hold(STOPPED, f"e-stop latched: put on {self.resume_key} to release")
        if RESTART in kinds:
            return Hold(
                HOLD, f"restarted: waiting for resume (put on {self.resume_key}){restart_note}"
            )
        if problems:
            return Hold(HOLD, "; ".join(problems[r] for r in self.ids if r in problems))
        if recovering:
            parts = [
                f"robot {r} back, fresh for {recovering[r]:.1f} of {self.recover_s:g} s"
                for r in self.ids
                if r in recovering
            ]
            return Hold(HOLD, "recovering: " + "; ".join(parts))
        return None

    def take_reform(self) -> bool:
        """Whether the fleet must re-form before it moves again (True once per hold)."""
        need, self._need_reform = self._need_reform, False
        return need

    def note_error(self, has_goal: bool) -> None:
        """A tick that could not step the controller: re-form when it can again."""
        self._need_reform = self._need_reform or has_goal


class TickHealth:
    """Counts failed ticks, so that the status says ``FAULT`` while the loop is failing."""

    def __init__(self) -> None:
        self.errors = 0
        """Ticks that raised, in all."""
        self.in_row = 0
        """Ticks that raised since the last good one."""
        self.last_error: str | None = None

    def failed(self, error: BaseException) -> Hold:
        """Note a tick that raised; return what the status says meanwhile."""
        self.errors += 1
        self.in_row += 1
        self.last_error = f"{type(error).__name__}: {error}"
        return Hold(
            FAULT,
            f"tick failed {self.in_row} time(s) in a row, commanding zero: {self.last_error}",
        )

    def ok(self) -> None:
        """Note a tick that completed."""
        self.in_row = 0


__all__ = ["FAULT", "HOLD", "STOPPED", "Hold", "HoldPolicy", "TickHealth"]
