"""A silent sensor is not free space: a sensing robot without fresh points holds the fleet.

A robot that is configured to sense says so in its driver's ``state`` (``sensing``). Its driver
stamps each set of obstacle points with the stamp of the scan they came from, and publishes none
while its sensor is older than ``sensing.max_age_ms`` (``sensor_stale`` in its state). An empty
set of points from a live sensor means *nothing there*; no points, or old ones, mean *nothing
known*, and the fleet must not drive into what it cannot see. So the daemon holds the fleet,
naming the robot and its sensor, when:

* the robot's state says ``sensor_stale``; or
* it says ``sensing`` and the robot's latest obstacle points are older than
  ``sensing.max_age_ms`` (by their stamp), or none has arrived yet.

A robot whose state says neither (a CAN or serial robot: the daemon adds the map's obstacles
for it, ``sensing.known_obstacles``) is not checked. Pure: values in, a reason out.
"""

from __future__ import annotations


def sensor_problem(
    rid: str,
    *,
    sensing: bool,
    stale: bool,
    sensor: str | None,
    sensor_age_ms: float | None,
    points_age_s: float | None,
    max_age_s: float,
) -> str | None:
    """Why robot ``rid`` holds the fleet for its sensor, or None.

    Args:
        rid: the robot.
        sensing: its state's ``sensing``.
        stale: its state's ``sensor_stale``.
        sensor: its state's ``sensor`` (what the sensor is), or None.
        sensor_age_ms: its state's ``sensor_age_ms`` [ms], or None.
        points_age_s: age of its latest obstacle points [s] (None: none received).
        max_age_s: ``sensing.max_age_ms`` [s].
    """
    what = f"its sensor ({sensor})" if sensor else "its sensor"
    limit = f"sensing.max_age_ms {max_age_s * 1e3:.0f} ms"
    if stale:
        age = "" if sensor_age_ms is None else f", {sensor_age_ms:.0f} ms old"
        return (
            f"robot {rid}: {what} is stale{age} ({limit}): a silent sensor is not free space"
        )
    if not sensing:
        return None
    if points_age_s is None:
        return f"robot {rid}: no obstacle points from {what} yet: a silent sensor is not free space"
    if points_age_s > max_age_s:
        return (
            f"robot {rid}: no obstacle points from {what} for {points_age_s * 1e3:.0f} ms "
            f"({limit}): a silent sensor is not free space"
        )
    return None


__all__ = ["sensor_problem"]
