"""The ride-log format: schemas Foxglove and jsonschema accept, units, exact encoding."""

import json
import math
import struct
from pathlib import Path

import jsonschema
import pytest
from hypothesis import given
from hypothesis import strategies as st

from htv_ctrl.config import ControllerConfig
from htv_ctrl.errors import ConfigError, LogFormatError
from htv_hw.devices import DeviceSet
from replay import format as lf


def _bits(x: float) -> bytes:
    return struct.pack("<d", x)


def _numeric_properties(schema, path=""):
    for name, prop in schema.get("properties", {}).items():
        if prop.get("type") in ("number", "integer"):
            yield path + name, prop
        if prop.get("type") == "object":
            yield from _numeric_properties(prop, f"{path}{name}.")


@pytest.mark.parametrize("spec", lf.CHANNELS, ids=lambda s: s.topic)
def test_every_schema_is_valid_in_its_dialect_and_names_itself(spec):
    jsonschema.validators.validator_for(spec.schema).check_schema(spec.schema)
    if spec.topic != lf.TOPIC_EVENTS:  # foxglove.Log is Foxglove's, as published: without "$schema"
        assert spec.schema["$schema"] == "http://json-schema.org/draft-07/schema#"
    assert json.loads(spec.schema_bytes()) == spec.schema
    assert spec.topic.startswith("/htv/")


@pytest.mark.parametrize("spec", [s for s in lf.CHANNELS if s.topic != lf.TOPIC_EVENTS], ids=lambda s: s.topic)
def test_every_numeric_field_states_its_unit_in_brackets(spec):
    fields = list(_numeric_properties(spec.schema))
    assert fields
    for path, prop in fields:
        assert "[" in prop["description"] and "]" in prop["description"], path


def test_events_have_the_foxglove_log_shape():
    schema = lf.CHANNEL_BY_TOPIC[lf.TOPIC_EVENTS].schema
    assert schema["title"] == "foxglove.Log"
    assert set(schema["required"]) == {"timestamp", "level", "message", "name", "file", "line"}
    assert [alt["const"] for alt in schema["properties"]["level"]["oneOf"]] == [0, 1, 2, 3, 4, 5]
    validator = jsonschema.Draft202012Validator(schema)
    good = {"timestamp": {"sec": 3, "nsec": 5}, "level": 3, "message": "m", "name": "n", "file": "", "line": 0}
    validator.validate(good)
    with pytest.raises(jsonschema.ValidationError):
        validator.validate({**good, "level": 6})
    # as Foxglove publishes it: its newer optional fields, and whatever comes after them, are accepted
    validator.validate({**good, "message_id": "01J", "lineage": {"inputs": [], "processing_node": "p"}, "later": 1})

    def closed(node):
        if isinstance(node, dict):
            return "additionalProperties" in node or any(map(closed, node.values()))
        return isinstance(node, list) and any(map(closed, node))

    assert not closed(schema)


def test_supervisor_state_schema_has_mode_reason_flags():
    props = lf.CHANNEL_BY_TOPIC[lf.TOPIC_SUPERVISOR].schema["properties"]
    assert props["mode"]["type"] == "string" and props["reason"]["type"] == "string"
    assert props["flags"]["type"] == "integer"


def test_float_fields_use_plain_number_types_that_foxglove_reads():
    for spec in lf.CHANNELS:
        for path, prop in _numeric_properties(spec.schema):
            assert isinstance(prop["type"], str), (spec.topic, path)


floats = st.floats(allow_nan=True, allow_infinity=True) | st.sampled_from(
    [math.nan, -math.nan, math.inf, -math.inf, -0.0, 5e-324, 1.7976931348623157e308])


@given(a=floats, b=floats, c=floats)
def test_encode_decode_is_bit_exact_for_every_float(a, b, c):
    message = {"x": a, "inner": {"y": b, "flags": 3}, "z": c, "name": "NaN Infinity text"}
    back = lf.decode_message(lf.encode_message(message))
    assert _bits(back["x"]) == _bits(a if a == a else math.copysign(math.nan, a))
    assert _bits(back["inner"]["y"]) == _bits(b if b == b else math.copysign(math.nan, b))
    assert _bits(back["z"]) == _bits(c if c == c else math.copysign(math.nan, c))
    assert back["inner"]["flags"] == 3 and back["name"] == "NaN Infinity text"


def test_non_finite_values_are_null_and_listed_so_the_json_is_standard():
    data = lf.encode_message({"theta": math.nan, "m": {"value": -math.inf, "flags": 8}, "ok": 1.5})
    text = data.decode()
    json.loads(text, parse_constant=lambda c: pytest.fail(f"non-standard JSON constant {c}"))
    raw = json.loads(text)
    assert raw["theta"] is None and raw["m"] == {"value": None, "flags": 8} and raw["ok"] == 1.5
    assert raw["nonfinite"] == [{"field": "theta", "value": "NaN"}, {"field": "m.value", "value": "-Infinity"}]


@given(kind=st.sampled_from([math.nan, -math.nan, math.inf, -math.inf]), finite=st.floats(allow_nan=False,
                                                                                          allow_infinity=False))
def test_a_non_finite_field_stays_as_null_and_decodes_to_its_exact_kind(kind, finite):
    message = {"nis": kind, "theta": finite, "gyro": {"value": kind, "flags": 8}}
    raw = json.loads(lf.encode_message(message))
    assert list(raw) == ["nis", "theta", "gyro", "nonfinite"] and raw["nis"] is None
    assert raw["gyro"]["value"] is None
    for back in (lf.decode_message(lf.encode_message(message)), lf.decode_messages([lf.encode_message(message)])[0]):
        assert _bits(back["nis"]) == _bits(kind) == _bits(back["gyro"]["value"])
        assert _bits(back["theta"]) == _bits(finite)


def test_a_left_out_non_finite_field_of_an_older_log_is_restored():
    older = b'{"theta":0.25,"m":{"flags":8},"nonfinite":[{"field":"nis","value":"-NaN"},' \
            b'{"field":"m.value","value":"Infinity"}]}'
    for back in (lf.decode_message(older), lf.decode_messages([older])[0]):
        assert back["theta"] == 0.25 and back["m"]["value"] == math.inf
        assert _bits(back["nis"]) == _bits(-math.nan)


@pytest.mark.parametrize("value", [1.5, None])
def test_a_float_field_takes_a_number_or_null_where_foxglove_reads_number(value):
    schema = lf.CHANNEL_BY_TOPIC[lf.TOPIC_MEASUREMENTS].schema
    validator = jsonschema.validators.validator_for(schema)(schema)
    reading = {"value": value, "flags": 0}
    validator.validate({"gyro": reading, "tilt": reading, "pot": reading, "battery": reading})
    with pytest.raises(jsonschema.ValidationError):
        validator.validate({"gyro": {"value": "NaN", "flags": 0}, "tilt": reading, "pot": reading,
                            "battery": reading})
    assert schema["properties"]["gyro"]["properties"]["value"]["type"] == "number"


def test_finite_messages_carry_no_nonfinite_list():
    assert "nonfinite" not in json.loads(lf.encode_message({"a": 0.1, "b": -2.5e-300}))


@pytest.mark.parametrize("data", [b"{not json", b"[1, 2]", b'{"nonfinite": [{"field": "a"}]}'])
def test_a_bad_message_raises_one_line(data):
    with pytest.raises(LogFormatError) as err:
        lf.decode_message(data)
    assert "\n" not in str(err.value)


@given(values=st.lists(floats, max_size=20))
def test_decoding_many_at_once_is_decoding_each(values):
    datas = [lf.encode_message({"x": v, "inner": {"y": -v}}) for v in values]
    assert [_bits(m["x"]) for m in lf.decode_messages(datas)] == [_bits(m["x"]) for m in map(lf.decode_message, datas)]


@pytest.mark.parametrize("data", [b"{not json", b"[1, 2]", b'{"nonfinite": [{"field": "a"}]}'])
def test_decoding_many_at_once_raises_for_the_bad_one_as_decoding_each(data):
    good = lf.encode_message({"a": 1.0})
    with pytest.raises(LogFormatError) as many:
        lf.decode_messages([good, data, good])
    with pytest.raises(LogFormatError) as one:
        lf.decode_message(data)
    assert str(many.value) == str(one.value)


def test_metadata_records_carry_config_devices_version_and_scenario():
    config = ControllerConfig().with_settings(["pitch.omega_n=6"])
    records = lf.metadata_records(config, DeviceSet(), {"backend": "sim", "rider_kg": 85})
    assert records[lf.META_FORMAT]["format_version"] == str(lf.FORMAT_VERSION)
    assert records[lf.META_FORMAT]["htv"] == "0.1.0"
    assert ControllerConfig.from_dict(json.loads(records[lf.META_CONFIG]["json"])) == config
    assert ControllerConfig.from_toml(records[lf.META_CONFIG]["toml"]) == config
    assert DeviceSet.from_dict(json.loads(records[lf.META_DEVICES]["json"])) == DeviceSet()
    assert json.loads(records[lf.META_SCENARIO]["json"]) == {"backend": "sim", "rider_kg": 85}
    assert all(isinstance(v, str) for record in records.values() for v in record.values())


def test_a_scenario_that_is_not_json_data_is_a_config_error():
    with pytest.raises(ConfigError, match="scenario"):
        lf.metadata_records(ControllerConfig(), DeviceSet(), {"port": object()})


def test_the_format_document_lists_every_topic_and_field():
    text = (Path(__file__).resolve().parents[2] / "docs" / "log-format.md").read_text()
    for spec in lf.CHANNELS:
        assert f"`{spec.topic}`" in text and f"`{spec.schema_name}`" in text
        for path, _ in _numeric_properties(spec.schema):
            assert f"`{path}`" in text, path
    assert f"Format version: **{lf.FORMAT_VERSION}**" in text
