"""A robot in deadman while the daemon commands it: its commands do not arrive, so it holds.

Every driver reports in its ``state`` whether its deadman holds the wheels at zero for lack of a
fresh command (``deadman``). The daemon publishes a command to every robot every tick, zeros
included, so a driver that stays in deadman for longer than the grace period (one deadman
period, ``driver.cmd_timeout_ms``) while the daemon has been commanding it all that time is not
getting those commands (a one-way link, refused stamps, an access rule): it stands still while
the others move, which crushes a payload. That robot is unhealthy and the fleet holds, naming
it. A driver that is e-stopped or faulted (or whose robot's own e-stop is engaged) is expected
to be in deadman: that is reported as what it is, not as a deadman.

Pure and clock-injected: the caller passes the times; the caller's lock guards it.
"""

from __future__ import annotations

from collections.abc import Sequence


class DeadmanWatch:
    """Since when each robot has been in deadman, and since when the daemon commands it.

    Args:
        robot_ids: the robots' ids.
        grace_s: how long a commanded robot may stay in deadman [s].
    """

    def __init__(self, robot_ids: Sequence[str], grace_s: float) -> None:
        self.grace_s = float(grace_s)
        self._since: dict[str, float | None] = dict.fromkeys(robot_ids)
        self._cmd_since: float | None = None
        self._cmd_last: float | None = None

    def commanded(self, now: float) -> None:
        """The daemon published a command to every robot at clock time ``now`` [s]."""
        if self._cmd_last is None or now - self._cmd_last > self.grace_s:
            self._cmd_since = now  # a gap in the commanding: the grace starts again
        self._cmd_last = now

    def state(self, rid: str, deadman: bool, excused: bool, now: float) -> None:
        """Robot ``rid``'s driver state received at ``now`` [s].

        Args:
            rid: the robot.
            deadman: the state's ``deadman`` flag.
            excused: the driver is e-stopped or faulted (its deadman is expected).
            now: receipt time [s].
        """
        if not deadman or excused:
            self._since[rid] = None
        elif self._since.get(rid) is None:
            self._since[rid] = now

    def forget(self, rid: str) -> None:
        """Robot ``rid``'s driver is gone (a new driver starts a new account)."""
        self._since[rid] = None

    def problem(self, rid: str, now: float) -> str | None:
        """Why robot ``rid`` is unhealthy at ``now`` [s] for its deadman, or None."""
        since = self._since.get(rid)
        if since is None or self._cmd_since is None or self._cmd_last is None:
            return None
        if now - self._cmd_last > self.grace_s:
            return None  # the daemon is not commanding (it was stopped)
        if now - max(since, self._cmd_since) <= self.grace_s:
            return None
        return (
            f"robot {rid}: in deadman for {(now - since) * 1e3:.0f} ms although the daemon "
            f"commands it every tick (grace {self.grace_s * 1e3:.0f} ms): its commands do not "
            "arrive or are refused (see its state counters cmd_stale, cmd_future, cmd_reordered, "
            "cmd_invalid)"
        )


__all__ = ["DeadmanWatch"]
