"""support.files.jsonable: the one sanitiser of what the commands write as JSON (audit.json of an
environment task, the figures' figures.json)."""

import json
import math

import numpy as np

from hjbcheck.support.files import jsonable


def test_jsonable_writes_plain_json_and_keeps_what_is_already_plain():
    plain = {"a": [1, 2.5, "x", None, True], "b": {"c": -3}}
    assert jsonable(plain) == plain
    assert type(jsonable({"n": 3})["n"]) is int and jsonable(10**400) == 10**400


def test_jsonable_turns_what_json_cannot_write_into_what_it_can():
    out = jsonable({1: (np.float64(0.5), np.int64(3), np.bool_(True)),
                    "nan": [float("nan"), float("inf"), np.float32(-np.inf)],
                    "array": np.array([[1.0, np.nan]]), "other": math})
    assert out == {"1": [0.5, 3, True], "nan": [None, None, None], "array": [[1.0, None]],
                   "other": str(math)}
    assert type(out["1"][1]) is int and type(out["1"][2]) is bool
    json.dumps(out, allow_nan=False)  # no NaN, no numpy type left
