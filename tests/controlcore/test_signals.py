"""The sample schema: one definition of every column's name, unit and kind."""

from __future__ import annotations

import json

import numpy as np
import pytest

from controlcore import safety
from controlcore.signals import Mode, SampleLayout, SampleSchema, Signal


def test_schema_names_units_and_slices() -> None:
    s = SampleSchema(n_gauges=3, n_modal=2)
    # 6 head columns + 3 strains + 2 modes + 7 tail columns, counted by hand.
    assert s.width == 18 == len(s.columns) == len(s.names)
    assert s.names[s.strain_slice] == ("strain_0", "strain_1", "strain_2")
    assert s.names[s.modal_slice] == ("q_0", "q_1")
    assert s.index["torque"] == 11 and s.names[11] == "torque"
    assert s.unit("root_moment") == "N m" and s.unit("strain_1") == "1"
    assert s.signal("hub_angle").kind == "measured" and s.signal("q_0").kind == "estimate"
    assert {c.kind for c in s.columns} == {
        "time",
        "measured",
        "estimate",
        "command",
        "status",
        "timing",
    }
    assert all(c.description for c in s.columns)
    assert SampleLayout is SampleSchema


def test_schema_json_is_plain_and_complete() -> None:
    s = SampleSchema(n_gauges=2, n_modal=3)
    j = json.loads(json.dumps(s.to_json()))
    assert j["width"] == s.width and j["n_gauges"] == 2 and j["n_modal"] == 3
    assert j["modes"] == ["q_0", "q_1", "q_2"] and j["strains"] == ["strain_0", "strain_1"]
    assert [c["name"] for c in j["columns"]] == list(s.names)
    assert set(j["columns"][0]) == {"name", "unit", "kind", "description"}
    assert j["mode_names"] == ["IDLE", "RUNNING", "FAULT", "ESTOP"]
    assert [Mode[n] for n in j["mode_names"]] == [0, 1, 2, 3]  # safety's codes, by index
    assert safety.Mode is Mode


def test_row_to_dict_and_equality() -> None:
    s = SampleSchema()
    row = np.arange(s.width, dtype=float)
    d = s.row_to_dict(row)
    assert d["t"] == 0.0 and d["period_error"] == s.width - 1
    assert SampleSchema() == s and SampleSchema(n_modal=4) != s


def test_signal_kind_is_checked() -> None:
    with pytest.raises(ValueError, match="kind"):
        Signal("x", "m", "guess", "no such kind")  # type: ignore[arg-type]
