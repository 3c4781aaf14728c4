"""Checkpoints (/htv/checkpoint): the pipeline's whole state through the recorder's ring,
the writer and the log's JSON, back into this code's NamedTuples, bit for bit — NaN and
±inf included — and a state whose fields are not the code's refused by name."""

import enum
import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from htv_ctrl.config import ControllerConfig
from htv_hw.devices import DeviceSet
from replay.vehicle import checkpoint as cp
from replay import format as lf
from replay.log.reader import RideLog
from replay.vehicle.pipeline import Pipeline
from replay.vehicle.recorder import Recorder

TEMPLATE = Pipeline(ControllerConfig()).initial_state()
_FLOATS = st.floats(allow_nan=True, allow_infinity=True).map(lambda x: math.copysign(math.nan, x) if x != x else x)


def _like(template):
    """A strategy of states of ``template``'s classes, every leaf drawn (generically, over ``_fields``)."""
    if isinstance(template, tuple):
        return st.tuples(*map(_like, template)).map(type(template)._make)
    if isinstance(template, enum.Enum):
        return st.sampled_from(type(template))
    if isinstance(template, bool):
        return st.booleans()
    if isinstance(template, int):
        return st.integers(-2 ** 63, 2 ** 63 - 1)
    return _FLOATS


def _same(a, b) -> bool:
    """Two states equal leaf for leaf, floats by their bits (NaN by its sign, the payload is not kept)."""
    if isinstance(a, tuple):
        return type(a) is type(b) and len(a) == len(b) and all(map(_same, a, b))
    if isinstance(a, float):
        if a != a:
            return b != b and math.copysign(1.0, a) == math.copysign(1.0, b)
        return type(b) is float and struct.pack("<d", a) == struct.pack("<d", b)
    return type(a) is type(b) and a == b


@given(_like(TEMPLATE))
def test_a_state_survives_the_logs_json_and_is_rebuilt_in_the_codes_classes(state):
    paths, _ = cp.layout(state)
    values: list = []
    cp.flat_values(state, values, [])
    message = cp.nested(paths, values)  # what the writer makes of the ring's record
    assert _same(cp.rebuild(TEMPLATE, lf.decode_message(lf.encode_message({"state": message}))["state"]), state)


@settings(max_examples=5, deadline=None)
@given(st.lists(_like(TEMPLATE), min_size=1, max_size=4))
def test_checkpoints_through_the_recorder_read_back_bit_for_bit(tmp_path_factory, states):
    path = tmp_path_factory.mktemp("checkpoint") / "ride.mcap"
    loops = [cp.LoopState(None, None, 0)] + [cp.LoopState(k, -k * 1000, k * 5_000_000) for k in range(1, len(states))]
    with Recorder(path, {"config": ControllerConfig(), "devices": DeviceSet(), "scenario": {}}) as recorder:
        for k, (state, loop) in enumerate(zip(states, loops)):
            recorder.record_checkpoint(k * 5_000_000, state, loop)
    assert recorder.errors == 0, recorder.last_error
    messages = [message for _, message in RideLog.open(path).messages(lf.TOPIC_CHECKPOINT)]
    assert [m["cycle"] for m in messages] == [0] * len(states)  # no cycle recorded: all before cycle 0
    assert [m["t_ns"] for m in messages] == [k * 5_000_000 for k in range(len(states))]
    for message, state, loop in zip(messages, states, loops):
        assert _same(cp.rebuild(TEMPLATE, message["state"]), state)
        assert cp.LoopState(**message["loop"]) == loop


def test_a_checkpoint_with_other_fields_is_refused_naming_them():
    data = cp.as_dict(TEMPLATE)
    data["supervisor"]["integral_old"] = data["supervisor"].pop("integral")
    with pytest.raises(cp.CheckpointMismatch, match=r"^the checkpoint's fields of supervisor \(SupervisorState\) "
                                                    r"are not this code's: missing integral; unknown integral_old$"):
        cp.rebuild(TEMPLATE, data)
    data = cp.as_dict(TEMPLATE)
    data["supervisor"]["mode"] = 99
    with pytest.raises(cp.CheckpointMismatch, match=r"supervisor.mode = 99 is no Mode"):
        cp.rebuild(TEMPLATE, data)
    data["supervisor"]["mode"] = "RUNNING"
    with pytest.raises(cp.CheckpointMismatch, match=r"supervisor.mode is 'RUNNING', not a number"):
        cp.rebuild(TEMPLATE, data)
