"""The payload parsers of every tick: the model's verdict and values, parsed once."""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from fleetd.errors import MessageError
from fleetd.runtime import keys as K
from tests.conftest import examples

NUMBER = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(-(2**70), 2**70),
    st.booleans(),
    st.none(),
    st.text(max_size=3),
    st.lists(st.floats(), max_size=2),
)
"""What a field of a hostile or sloppy sender may hold."""


def _payload(fields: dict[str, Any], extra: dict[str, Any], drop: list[str]) -> str | None:
    data = {k: v for k, v in fields.items() if k not in drop}
    data.update(extra)
    try:
        return json.dumps(data, allow_nan=True)
    except (ValueError, TypeError):
        return None


def _verdict(parse: Any, payload: str) -> Any:
    try:
        return parse(payload)
    except MessageError:
        return None


@settings(max_examples=examples(2000, 400), deadline=None)
@given(
    st.fixed_dictionaries({"t": NUMBER, "seq": NUMBER, "x": NUMBER, "y": NUMBER,
                           "theta": NUMBER}),
    st.dictionaries(st.sampled_from(["z", "t", "extra"]), NUMBER, max_size=1),
    st.lists(st.sampled_from(["t", "seq", "x", "y", "theta"]), max_size=2),
)
def test_parse_pose_gives_the_models_verdict_and_values(
    fields: dict[str, Any], extra: dict[str, Any], drop: list[str]
) -> None:
    """parse_pose accepts exactly what parse(PoseMsg) accepts, with the same values."""
    payload = _payload(fields, extra, drop)
    if payload is None:
        return
    ref = _verdict(lambda p: K.parse(K.PoseMsg, p), payload)
    got = _verdict(K.parse_pose, payload)
    assert (ref is None) == (got is None), payload
    if ref is not None:
        assert got == (ref.t, ref.seq, ref.x, ref.y, ref.theta)
        assert all(type(v) is float for v in (got.t, got.x, got.y, got.theta))


@settings(max_examples=examples(2000, 400), deadline=None)
@given(
    st.fixed_dictionaries({"t": NUMBER, "seq": NUMBER, "left": NUMBER, "right": NUMBER}),
    st.dictionaries(st.sampled_from(["x", "seq", "extra"]), NUMBER, max_size=1),
    st.lists(st.sampled_from(["t", "seq", "left", "right"]), max_size=2),
)
def test_parse_wheels_gives_the_models_verdict_and_values(
    fields: dict[str, Any], extra: dict[str, Any], drop: list[str]
) -> None:
    """parse_wheels accepts exactly what parse(WheelsMsg) accepts, with the same values."""
    payload = _payload(fields, extra, drop)
    if payload is None:
        return
    ref = _verdict(lambda p: K.parse(K.WheelsMsg, p), payload)
    got = _verdict(K.parse_wheels, payload)
    assert (ref is None) == (got is None), payload
    if ref is not None:
        assert got == (ref.t, ref.seq, ref.left, ref.right)


def test_the_plain_payloads_of_every_tick_take_the_fast_path() -> None:
    """A driver's pose and wheels (floats, an integer seq) parse to their values exactly."""
    pose = K.encode_finite({"t": 1.7e9, "seq": 12, "x": 1.5, "y": -2.25, "theta": 3.0})
    assert K.parse_pose(pose) == (1.7e9, 12, 1.5, -2.25, 3.0)
    wheels = K.encode_finite({"t": 1.7e9, "seq": 3, "left": 0.5, "right": -6.0})
    assert K.parse_wheels(wheels) == (1.7e9, 3, 0.5, -6.0)
    whole = K.parse_pose(b'{"t": 2, "seq": 1, "x": 0, "y": 0, "theta": 1}')  # ints: the model
    assert whole == (2.0, 1, 0.0, 0.0, 1.0) and type(whole.t) is float
    for bad in (b'{"t": 1.0, "seq": 1, "x": NaN, "y": 0.0, "theta": 0.0}', b"[]", b"\xff",
                b'{"t": 1.0, "seq": -1, "x": 0.0, "y": 0.0, "theta": 0.0}',
                b'{"t": 1.0, "seq": 1, "x": 0.0, "y": 0.0, "theta": 0.0, "z": 1.0}',
                b'{"t": 1.0, "seq": 1, "x": 0.0, "y": 0.0, "theta": true}',
                b'{"t": 1.0, "seq": 1, "x": 1e999, "y": 0.0, "theta": 0.0}'):
        assert _verdict(K.parse_pose, bad.decode(errors="replace")) is None, bad


@settings(max_examples=examples(600, 150), deadline=None)
@given(
    st.one_of(
        st.lists(st.tuples(st.floats(allow_nan=True), st.floats(allow_nan=True)), max_size=6),
        st.lists(st.lists(st.floats(), max_size=3), max_size=4),
        st.just([]),
    ),
    st.one_of(st.integers(-2, 10**20), st.floats(), st.booleans()),
    st.one_of(st.floats(allow_nan=True), st.integers(-(2**70), 2**70)),
)
def test_parse_scan_gives_the_models_verdict_and_points(points: Any, seq: Any, t: Any) -> None:
    """parse_scan accepts exactly what parse(ObstaclesMsg) accepts: the same stamp and points."""
    try:
        payload = json.dumps({"t": t, "seq": seq, "points": points}, allow_nan=True)
    except ValueError:
        return
    ref = _verdict(lambda p: K.parse(K.ObstaclesMsg, p), payload)
    got = _verdict(K.parse_scan, payload)
    assert (ref is None) == (got is None), payload
    if ref is not None:
        stamp, pts = got
        assert stamp == (ref.t, ref.seq) and math.isfinite(stamp.t)
        np.testing.assert_array_equal(pts, np.asarray(ref.points, dtype=float).reshape(-1, 2))
        assert pts.shape == (len(ref.points), 2)
