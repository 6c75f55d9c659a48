"""common/io/logschema.py: every field ROS 2-valid, typed, with a unit where it has one, and the schema text
parseable by mcap_ros2 (the library Foxglove's ROS 2 decoding follows)."""

from __future__ import annotations

import re

import pytest
from mcap_ros2._dynamic import generate_dynamic

from common.io import logschema
from common.io.mcaplog import TYPES, cdr_layout, parse_ros2msg

NAME = re.compile(r"^[a-z][a-z0-9_]*$")


@pytest.mark.parametrize("topic", list(logschema.TOPICS))
def test_fields_are_ros2_valid(topic):
    tp = logschema.TOPICS[topic]
    assert re.fullmatch(r"[a-z][a-z0-9_]*/msg/[A-Z][A-Za-z0-9]*", tp.schema)
    names = [f.name for f in tp.fields]
    assert len(set(names)) == len(names)
    for f in tp.fields:
        assert NAME.match(f.name) and "__" not in f.name and not f.name.endswith("_"), f.name
        assert f.type in TYPES and f.doc, f
        if f.type.startswith("float") or f.name.endswith("_ns"):
            # every physical quantity says its unit (dimensionless floats are the exception)
            assert f.unit or f.name in ("sigma_target",), f
    assert names[0] == "t_ns" and tp.fields[0].unit == "ns"


@pytest.mark.parametrize("topic", list(logschema.TOPICS))
def test_schema_text_parses_with_mcap_ros2_and_ours(topic):
    text = logschema.ros2msg(topic)
    assert parse_ros2msg(text) == logschema.fields(topic)
    cls = generate_dynamic(logschema.TOPICS[topic].schema, text)
    assert logschema.TOPICS[topic].schema in cls
    cdr_layout(logschema.fields(topic))  # every type has a CDR layout


def test_units_and_legacy_lookup():
    assert logschema.unit("/master/state", "f") == "N" and logschema.unit("/master/state", "F") == "N"
    assert logschema.unit("/slave/state", "xdot") == "m/s" and logschema.unit("/nope", "x") == ""
    assert logschema.row("/master/state", F=1.5) == logschema.row("/master/state", f=1.5)


def test_adding_a_field_is_one_line():
    """The registry is derived: SCHEMAS, UNITS and ros2msg() follow TOPICS without further edits."""
    for topic, tp in logschema.TOPICS.items():
        assert [n for n, _ in logschema.SCHEMAS[topic][1]] == [f.name for f in tp.fields]
        assert set(logschema.UNITS[topic]) == {f.name for f in tp.fields}
        assert len(logschema.ros2msg(topic).splitlines()) == len(tp.fields)
