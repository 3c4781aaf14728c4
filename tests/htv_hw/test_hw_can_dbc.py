"""htv.dbc loaded strictly with cantools, every attribute compared with the code's own
constants (the sequence rule's modulus, the serial framing's duty scale, the Status bits,
the default control rate and bit rate, the ADC model) and with the layout documented in
docs/protocol.md ("CAN")."""

import inspect

import cantools
import pytest

from htv_ctrl.config import ControllerConfig
from htv_hw.devices.adc import AdcParams
from htv_hw.hal import STATUS_MASK, Status
from htv_hw.sequence import SEQ_MODULUS
from htv_hw.transport import can_codec
from htv_hw.transport.can_hal import open_can
from htv_hw.transport.framing import DUTY_FULL_SCALE

DB = cantools.database.load_file(can_codec.DBC_PATH, strict=True)

SEQ_BITS = SEQ_MODULUS.bit_length() - 1
ADC_FIELD_BITS = 12
#: the Status bits SAMPLE_TIME.Status carries; FALLBACK and FALLBACK_DONE have a signal each
STATUS_SIGNAL_BITS = [Status.ARMED, Status.WATCHDOG_TRIPPED, Status.ADC_OVERRUN, Status.BROWNOUT, Status.BRAKE]
FLAG = {"length": 1, "is_signed": False, "scale": 1, "offset": 0, "minimum": 0, "maximum": 1, "unit": "flag"}
SEQ = {"start": 0, "length": SEQ_BITS, "is_signed": False, "scale": 1, "offset": 0, "minimum": 0,
       "maximum": SEQ_MODULUS - 1, "unit": "counts", "choices": None}
ADC = {"length": ADC_FIELD_BITS, "is_signed": False, "scale": 1, "offset": 0, "minimum": 0,
       "maximum": 2**ADC_FIELD_BITS - 1, "unit": "counts", "choices": None}
DUTY = {"length": 16, "is_signed": True, "scale": 1 / DUTY_FULL_SCALE, "offset": 0, "minimum": -1, "maximum": 1,
        "unit": "1", "choices": None}
#: one control period [ms] at the default rate, the cycle of the sample frames and COMMAND
CYCLE_MS = 1000 / ControllerConfig().rate_hz


def status_names(value: int) -> str:
    return "|".join(bit.name for bit in STATUS_SIGNAL_BITS if value & bit) or "NONE"


#: name → (frame id, bytes, sender, cycle time [ms] or None, send type, {signal: attributes})
FRAMES = {
    "ARM": (0x010, 3, "HOST", None, "Event", {
        "Seq": SEQ, "Armed": {**FLAG, "start": 16, "choices": {0: "disarmed", 1: "armed"}}}),
    "COMMAND": (0x011, 7, "HOST", CYCLE_MS, "Cyclic", {
        "Seq": SEQ, "DutyLeft": {**DUTY, "start": 16}, "DutyRight": {**DUTY, "start": 32},
        "Brake": {**FLAG, "start": 48, "choices": {0: "coast", 1: "brake"}}}),
    "HEARTBEAT": (0x012, 2, "HOST", None, "Event", {"Seq": SEQ}),
    "SAMPLE_WHEELS": (0x01F, 6, "MCU", CYCLE_MS, "Cyclic", {
        "Seq": SEQ,
        "WheelLeft": {**SEQ, "start": 16},
        "WheelRight": {**SEQ, "start": 32}}),
    "SAMPLE_ADC": (0x020, 8, "MCU", CYCLE_MS, "Cyclic", {
        "Seq": SEQ, "Gyro": {**ADC, "start": 16}, "Tilt": {**ADC, "start": 28}, "Pot": {**ADC, "start": 40},
        "Battery": {**ADC, "start": 52}}),
    "SAMPLE_TIME": (0x021, 8, "MCU", CYCLE_MS, "Cyclic", {
        "Seq": SEQ,
        "TimestampUs": {"start": 16, "length": 40, "is_signed": False, "scale": 1, "offset": 0, "minimum": 0,
                        "maximum": 2**40 - 1, "unit": "us", "choices": None},
        "Status": {"start": 56, "length": len(STATUS_SIGNAL_BITS), "is_signed": False, "scale": 1, "offset": 0,
                   "minimum": 0, "maximum": 2**len(STATUS_SIGNAL_BITS) - 1, "unit": "bitset",
                   "choices": {v: status_names(v) for v in range(2**len(STATUS_SIGNAL_BITS))}},
        "BatteryAbsent": {**FLAG, "start": 61, "choices": {0: "measured", 1: "absent"}},
        "Fallback": {**FLAG, "start": 62, "choices": {0: "host", 1: "fallback"}},
        "FallbackDone": {**FLAG, "start": 63, "choices": {0: "running", 1: "done"}}}),
}


def test_the_dbc_holds_the_documented_frames():
    assert sorted(m.name for m in DB.messages) == sorted(FRAMES)
    assert [n.name for n in DB.nodes] == ["HOST", "MCU"]
    assert DB.version == "htv-can 1"


@pytest.mark.parametrize("name", sorted(FRAMES))
def test_every_frame_attribute_is_the_documented_one(name):
    frame_id, length, sender, cycle_ms, send_type, signals = FRAMES[name]
    m = DB.get_message_by_name(name)
    assert (m.frame_id, m.length, m.senders, m.is_extended_frame, m.is_fd) == \
        (frame_id, length, [sender], False, False)
    assert m.cycle_time == cycle_ms and m.send_type == send_type
    assert m.comment
    receiver = {"HOST": "MCU", "MCU": "HOST"}[sender]
    assert [s.name for s in m.signals] == list(signals)
    for s in m.signals:
        want = signals[s.name]
        got = {"start": s.start, "length": s.length, "is_signed": s.is_signed, "scale": s.scale,
               "offset": s.offset, "minimum": s.minimum, "maximum": s.maximum, "unit": s.unit,
               "choices": None if s.choices is None else {k: str(v) for k, v in s.choices.items()}}
        assert got == want, s.name
        assert s.byte_order == "little_endian" and s.receivers == [receiver] and s.comment, s.name


def test_the_code_constants_agree_with_the_dbc():
    sample_time = DB.get_message_by_name("SAMPLE_TIME")
    carried = 0
    for bit in STATUS_SIGNAL_BITS:
        carried |= bit
    assert carried | Status.FALLBACK | Status.FALLBACK_DONE == STATUS_MASK == sum(Status)
    assert sample_time.get_signal_by_name("Status").maximum == carried
    # the default ADC fits the 12-bit count fields; a wider one is refused by the encoder
    assert AdcParams().full_scale <= 2**ADC_FIELD_BITS - 1
    # the defaults of the CAN backend: the control rate the cycle times assume, the bit rate
    defaults = inspect.signature(open_can).parameters
    assert defaults["rate_hz"].default == ControllerConfig().rate_hz == 1000 / CYCLE_MS
    assert defaults["bitrate"].default == DB.dbc.attributes["Baudrate"].value


def test_every_declared_attribute_is_set():
    definitions = DB.dbc.attribute_definitions
    assert sorted(definitions) == ["Baudrate", "BusType", "GenMsgCycleTime", "GenMsgSendType"]
    assert {k: a.value for k, a in DB.dbc.attributes.items()} == {"BusType": "CAN", "Baudrate": 500_000}
    assert definitions["GenMsgSendType"].choices == ["Cyclic", "Event"]
    for m in DB.messages:   # the message attributes are set on every message, not left to their defaults
        assert sorted(m.dbc.attributes) == ["GenMsgCycleTime", "GenMsgSendType"], m.name
    text = can_codec.DBC_PATH.read_text()
    assert ' ""' not in text, "a signal without a unit"
