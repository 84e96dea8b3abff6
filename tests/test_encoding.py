"""The record line's encoders: numpy values and NaN as JSON, one encoder for records and view."""

from __future__ import annotations

import json
import math

import numpy as np

from fleetd.encoding import encode_json, encode_line, jsonable, read_json


def test_encode_json_writes_what_jsonable_makes() -> None:
    """Arrays, numpy scalars, tuples, NaN and infinity: the same JSON values as jsonable."""
    obj = {"a": np.array([[1.5, np.nan], [np.inf, -2.0]]), "b": np.float64(0.1),
           "c": (np.int64(3), True, np.bool_(False)), "d": None, "e": math.nan,
           "f": {"g": [np.array([1, 2])]}}
    want = jsonable(obj)
    assert read_json(encode_json(obj)) == want == json.loads(encode_line(obj))
    assert want["a"] == [[1.5, None], [None, -2.0]] and want["e"] is None


def test_what_orjson_refuses_goes_the_standard_way() -> None:
    """A non-string key or an integer over 64 bits is still encoded (the standard library)."""
    obj = {1: "x", "big": 2**70}
    assert read_json(encode_json(obj)) == {"1": "x", "big": 2**70}
