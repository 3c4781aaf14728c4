"""The CAN codec: the DBC layout, round trips, range checks, the sample assembler."""

import importlib.resources
import math

import can
import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from htv_ctrl.errors import ConfigError, TransportError
from htv_hw.hal import LinkStats, PwmCommand, Sample, Status
from htv_hw.transport import can_codec
from htv_hw.transport.can_codec import (ARM_ID, COMMAND_ID, DATABASE, HEARTBEAT_ID,
                                        SAMPLE_ADC_ID, SAMPLE_TIME_ID, SAMPLE_WHEELS_ID, CanFrameError,
                                        CanSampleAssembler, bus_load, decode_host_message,
                                        encode, frame_bits)
from htv_hw.transport.messages import ArmRequest, Heartbeat

T_US_MAX = (1 << 40) - 1


def sample(seq=0, t_ns=0, gyro=2048, tilt=2000, pot=1000, battery=3000, status=0):
    return Sample(t_ns=t_ns, seq=seq, gyro=gyro, tilt=tilt, pot=pot, battery=battery,
                  status=status)


def assemble(frames, stats=None):
    assembler = CanSampleAssembler(stats)
    out = [s for s in (assembler.feed(f) for f in frames) if s is not None]
    return out, assembler


# -- the DBC -------------------------------------------------------------------------
def test_dbc_ships_in_the_package_and_is_the_one_loaded():
    shipped = importlib.resources.files("htv_hw.transport").joinpath("htv.dbc")
    assert shipped.is_file()
    assert can_codec.DBC_PATH.read_text() == shipped.read_text()


def test_safety_frames_win_arbitration_over_samples():
    ids = [ARM_ID, COMMAND_ID, HEARTBEAT_ID, SAMPLE_WHEELS_ID, SAMPLE_ADC_ID, SAMPLE_TIME_ID]
    assert ids == sorted(ids) and len(set(ids)) == 6
    assert all(m.frame_id <= 0x7FF and not m.is_extended_frame for m in DATABASE.messages)


def test_dbc_status_signals_carry_exactly_the_defined_status_bits():
    message = DATABASE.get_message_by_name("SAMPLE_TIME")
    all_bits = 0
    for flag in Status:
        all_bits |= flag
    status = message.get_signal_by_name("Status")
    carried = status.maximum
    for name, flag in (("Fallback", Status.FALLBACK), ("FallbackDone", Status.FALLBACK_DONE)):
        signal = message.get_signal_by_name(name)
        assert (signal.length, signal.maximum) == (1, 1)
        carried |= flag
    assert carried == all_bits


def test_fallback_bits_round_trip_in_bits_62_and_63():
    for flag, bit in ((Status.FALLBACK, 62), (Status.FALLBACK_DONE, 63)):
        s = sample(seq=3, t_ns=5_000, status=Status.ARMED | flag)
        _, time_ = encode(s)
        assert int.from_bytes(time_.data, "little") >> 56 == 0x01 | 1 << (bit - 56)
        assert assemble(encode(s))[0] == [s]


def test_sample_adc_bit_layout_is_the_documented_one():
    s = sample(seq=0x1234, gyro=0xABC, tilt=0x123, pot=0x456, battery=0x789)
    adc, time_ = encode(s)
    expected = 0x1234 | 0xABC << 16 | 0x123 << 28 | 0x456 << 40 | 0x789 << 52
    assert adc.arbitration_id == SAMPLE_ADC_ID and not adc.is_extended_id
    assert bytes(adc.data) == expected.to_bytes(8, "little")
    s = sample(seq=0xBEEF, t_ns=0x12_3456_789A * 1000, status=0x15)
    _, time_ = encode(s)
    expected = 0xBEEF | 0x12_3456_789A << 16 | 0x15 << 56
    assert time_.arbitration_id == SAMPLE_TIME_ID
    assert bytes(time_.data) == expected.to_bytes(8, "little")
    adc, time_ = encode(sample(seq=1, gyro=0, tilt=0, pot=0, battery=-1))
    assert bytes(adc.data) == (1).to_bytes(8, "little")
    assert bytes(time_.data) == (1 | 1 << 61).to_bytes(8, "little")


def test_the_example_frames_of_docs_protocol_can():
    adc, time_ = encode(Sample(t_ns=5_000_000, seq=0x1234, gyro=0xABC, tilt=0x123,
                               pot=0x456, battery=0x789, status=0x01))
    assert bytes(adc.data).hex(" ").upper() == "34 12 BC 3A 12 56 94 78"
    assert bytes(time_.data).hex(" ").upper() == "34 12 88 13 00 00 00 01"


def test_command_bit_layout_is_the_documented_one():
    (frame,) = encode(PwmCommand(0x0102, 1.0, -0.5, True))
    raw_left, raw_right = 10000, -5000 & 0xFFFF
    expected = 0x0102 | raw_left << 16 | raw_right << 32 | 1 << 48
    assert frame.arbitration_id == COMMAND_ID
    assert bytes(frame.data) == expected.to_bytes(7, "little")


# -- round trips ---------------------------------------------------------------------
@pytest.mark.parametrize("s", [
    sample(),
    sample(battery=-1),
    sample(battery=0, gyro=0, tilt=0, pot=0),
    sample(battery=4095, gyro=4095, tilt=4095, pot=4095),
    sample(seq=65535, t_ns=T_US_MAX * 1000, status=0x1F),
    sample(seq=0, t_ns=1000, status=Status.ARMED | Status.WATCHDOG_TRIPPED),
])
def test_sample_round_trip(s):
    frames = encode(s)
    assert [f.arbitration_id for f in frames] == [SAMPLE_ADC_ID, SAMPLE_TIME_ID]
    out, assembler = assemble(frames)
    assert out == [s]
    assert (assembler.stats.frames_ok, assembler.stats.frames_bad) == (2, 0)


@pytest.mark.parametrize("message", [
    PwmCommand(0, 0.0, 0.0, False),
    PwmCommand(65535, 1.0, -1.0, True),
    PwmCommand(7, -1.0, 1.0, False),
    PwmCommand(8, 0.3333, -0.0001, True),
    Heartbeat(0), Heartbeat(65535),
    ArmRequest(0, True), ArmRequest(65535, False),
])
def test_host_message_round_trip(message):
    (frame,) = encode(message)
    decoded = decode_host_message(frame)
    assert type(decoded) is type(message)
    if isinstance(message, PwmCommand):
        assert (decoded.seq, decoded.brake) == (message.seq, message.brake)
        assert decoded.duty_left == pytest.approx(message.duty_left, abs=1e-12)
        assert decoded.duty_right == pytest.approx(message.duty_right, abs=1e-12)
    else:
        assert decoded == message


def test_duties_are_quantised_to_a_hundredth_of_a_percent():
    (frame,) = encode(PwmCommand(1, 0.123456, -0.987654, False))
    decoded = decode_host_message(frame)
    assert decoded.duty_left == pytest.approx(0.1235, abs=1e-12)
    assert decoded.duty_right == pytest.approx(-0.9877, abs=1e-12)


def test_every_frame_decodes_with_cantools_to_the_message_fields():
    s = sample(seq=9, t_ns=123_456_000, battery=-1, status=Status.BRAKE)
    adc, time_ = encode(s)
    assert DATABASE.decode_message(adc.arbitration_id, adc.data) == {
        "Seq": 9, "Gyro": 2048, "Tilt": 2000, "Pot": 1000, "Battery": 0}
    assert DATABASE.decode_message(time_.arbitration_id, time_.data, decode_choices=False) == {
        "Seq": 9, "TimestampUs": 123_456, "Status": 0x10, "BatteryAbsent": 1, "Fallback": 0,
        "FallbackDone": 0}
    (arm,) = encode(ArmRequest(3, True))
    assert DATABASE.decode_message(ARM_ID, arm.data, decode_choices=False) == {"Seq": 3, "Armed": 1}
    # what a CAN tool shows: the value tables' names
    named = DATABASE.decode_message(time_.arbitration_id, time_.data)
    assert (str(named["Status"]), str(named["BatteryAbsent"]), str(named["Fallback"])) == \
        ("BRAKE", "absent", "host")
    assert str(DATABASE.decode_message(ARM_ID, arm.data)["Armed"]) == "armed"


# -- what does not fit raises, nothing is clamped -------------------------------------
@pytest.mark.parametrize("message, named", [
    (sample(battery=4096), "Battery"),
    (sample(battery=-2), "Battery"),
    (sample(gyro=4096), "Gyro"),
    (sample(tilt=-1), "Tilt"),
    (sample(t_ns=-1000), "TimestampUs"),
    (sample(t_ns=(T_US_MAX + 1) * 1000), "TimestampUs"),
    (sample(t_ns=1500), "microseconds"),
    (sample(seq=65536), "Seq"),
    (sample(status=0x80), "Status"),
    (PwmCommand(0, 1.0001, 0.0), "DutyLeft"),
    (PwmCommand(0, 0.0, -1.5), "DutyRight"),
    (PwmCommand(0, math.nan, 0.0), "DutyLeft"),
    (Heartbeat(-1), "Seq"),
])
def test_unencodable_values_raise_one_line(message, named):
    with pytest.raises(CanFrameError) as info:
        encode(message)
    assert isinstance(info.value, TransportError)
    assert named in str(info.value) and "\n" not in str(info.value)


def command_frame(raw_left, length=7, remote=False):
    data = (1 | (raw_left & 0xFFFF) << 16).to_bytes(8, "little")[:length]
    return can.Message(arbitration_id=COMMAND_ID, is_extended_id=False, data=data,
                       is_remote_frame=remote, dlc=length)


def test_host_frames_out_of_range_or_malformed_are_rejected():
    assert decode_host_message(command_frame(10000)).duty_left == 1.0
    for bad in (command_frame(10001), command_frame(-10001), command_frame(0, length=6),
                command_frame(0, remote=True)):
        with pytest.raises(CanFrameError):
            decode_host_message(bad)


def test_foreign_frames_are_not_host_messages():
    assert decode_host_message(can.Message(arbitration_id=0x300, data=b"\x00",
                                           is_extended_id=False)) is None
    extended = can.Message(arbitration_id=COMMAND_ID, is_extended_id=True,
                           data=bytes(7))
    assert decode_host_message(extended) is None
    (adc, _) = encode(sample())
    assert decode_host_message(adc) is None


# -- the assembler -------------------------------------------------------------------
def stream(seqs, **fields):
    return [sample(seq=q, t_ns=i * 1000, **fields) for i, q in enumerate(seqs)]


def frames_of(samples):
    return [f for s in samples for f in encode(s)]


def test_halves_pair_in_either_order():
    a, b = stream([1, 2])
    fa, fb = encode(a), encode(b)
    out, _ = assemble([fa[1], fa[0], fb[0], fb[1]])
    assert out == [a, b]


def test_sequence_wrap_is_not_loss():
    sent = stream([65534, 65535, 0, 1])
    out, assembler = assemble(frames_of(sent))
    assert out == sent
    s = assembler.stats
    assert (s.frames_ok, s.frames_bad, s.frames_lost, s.resyncs) == (8, 0, 0, 0)


def test_gaps_across_the_wrap_count_as_lost():
    sent = stream([65533, 1])
    out, assembler = assemble(frames_of(sent))
    assert out == sent and assembler.stats.frames_lost == 3


def test_orphan_half_is_bad_and_its_sample_lost():
    s1, s2, s3 = stream([1, 2, 3])
    frames = encode(s1) + encode(s2)[:1] + encode(s3)
    stats = LinkStats()
    out, _ = assemble(frames, stats)
    assert out == [s1, s3]
    assert (stats.frames_ok, stats.frames_bad, stats.frames_lost) == (4, 1, 1)


def test_repeated_frame_is_dropped_and_conflicting_halves_discarded():
    s1, s2 = stream([1, 2])
    adc1, time1 = encode(s1)
    out, assembler = assemble([adc1, adc1, time1])
    assert out == [s1] and assembler.stats.frames_bad == 1
    (forged, _) = encode(sample(seq=2, gyro=1))
    adc2, time2 = encode(s2)
    out, assembler = assemble([adc2, forged, time2])
    assert out == [] and assembler.stats.frames_bad == 2 and assembler.pending == 1


@pytest.mark.parametrize("seqs, counts", [
    ([5, 5], (0, 1, 0, 0)),                  # a repeated sample: a duplicate, not loss
    ([10, 12, 11, 13], (1, 0, 1, 0)),        # a swapped pair: one gap, then one late sample
    ([5000, 5001, 0, 1], (0, 0, 0, 1)),      # a backward jump: a restart, not loss
])
def test_every_assembled_sample_is_delivered_and_counted_by_the_sequence_rule(seqs, counts):
    sent = stream(seqs)
    out, assembler = assemble(frames_of(sent))
    assert out == sent
    s = assembler.stats
    assert (s.frames_lost, s.duplicates, s.late, s.restarts) == counts and s.frames_bad == 0


def test_bad_frames_are_counted_and_foreign_ones_ignored():
    (s,) = stream([1])
    adc, time_ = encode(s)
    short = can.Message(arbitration_id=SAMPLE_ADC_ID, data=bytes(adc.data)[:7],
                        is_extended_id=False)
    remote = can.Message(arbitration_id=SAMPLE_TIME_ID, is_extended_id=False,
                         is_remote_frame=True, dlc=8)
    foreign = can.Message(arbitration_id=0x555, data=bytes(8), is_extended_id=False)
    out, assembler = assemble([short, foreign, remote, adc, foreign, time_])
    assert out == [s]
    assert (assembler.stats.frames_ok, assembler.stats.frames_bad) == (2, 2)


sample_frame = st.builds(
    lambda frame_id, data: can.Message(arbitration_id=frame_id, data=data,
                                       is_extended_id=False),
    st.sampled_from([SAMPLE_ADC_ID, SAMPLE_TIME_ID]),
    st.one_of(st.binary(max_size=8),
              st.builds(lambda seq, rest: seq.to_bytes(2, "little") + rest,
                        st.integers(0, 2), st.binary(min_size=6, max_size=6))))


@settings(max_examples=300, deadline=None)
@given(st.lists(sample_frame, max_size=40))
def test_arbitrary_bytes_never_crash_nor_invent_a_sample(frames):
    out, assembler = assemble(frames)
    adcs, times = [], []
    for f in frames:
        try:
            values = DATABASE.decode_message(f.arbitration_id, f.data,
                                             decode_choices=False)
        except cantools.database.DecodeError:
            continue
        (adcs if f.arbitration_id == SAMPLE_ADC_ID else times).append(values)
    possible = [Sample(t_ns=t["TimestampUs"] * 1000, seq=a["Seq"], gyro=a["Gyro"],
                       tilt=a["Tilt"], pot=a["Pot"],
                       battery=-1 if t["BatteryAbsent"] else a["Battery"],
                       status=t["Status"] | 0x20 * t["Fallback"] | 0x40 * t["FallbackDone"])
                for a in adcs for t in times if a["Seq"] == t["Seq"]]
    for s in out:
        assert s in possible
        assert 0 <= s.status <= 0x7F and -1 <= s.battery <= 4095
    stats = assembler.stats
    assert stats.frames_ok + stats.frames_bad + assembler.pending == len(frames)
    assert stats.frames_ok == 2 * len(out)


fault = st.sampled_from(["keep", "keep", "keep", "drop", "repeat", "truncate"])


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 65535), st.lists(st.tuples(fault, fault), min_size=1, max_size=30))
def test_faulty_channel_delivers_exactly_the_intact_samples(first_seq, faults):
    sent = stream([(first_seq + k) & 0xFFFF for k in range(len(faults))], battery=-1)
    frames, intact = [], []
    for s, pair in zip(sent, faults):
        for frame, op in zip(encode(s), pair):
            if op == "keep":
                frames.append(frame)
            elif op == "repeat":
                frames += [frame, frame]
            elif op == "truncate":
                frames.append(can.Message(arbitration_id=frame.arbitration_id,
                                          data=bytes(frame.data)[:5],
                                          is_extended_id=False))
        if all(op in ("keep", "repeat") for op in pair):
            intact.append(s)
    out, assembler = assemble(frames)
    assert out == intact
    if out:
        span = (out[-1].seq - out[0].seq) % 65536 + 1
        assert assembler.stats.frames_lost == span - len(out)
    assert assembler.stats.resyncs == 0


# -- bus load ------------------------------------------------------------------------
def test_frame_bits_and_bus_load():
    assert frame_bits(8, worst_case=False) == 111 and frame_bits(8) == 135
    assert frame_bits(7) == 125 and frame_bits(0) == 55
    assert frame_bits(6) == 115 and frame_bits(6, worst_case=False) == 95
    # SAMPLE_WHEELS (6) + SAMPLE_ADC (8) + SAMPLE_TIME (8) up, COMMAND (7) down: 510 bits worst case
    assert bus_load(1000, 500_000) == pytest.approx(1.02)
    assert bus_load(1000, 1_000_000, worst_case=False) == pytest.approx(0.42)
    assert bus_load(200, 500_000) == pytest.approx(0.204)
    with pytest.raises(ConfigError):
        bus_load(0, 500_000)


def test_a_sample_with_encoder_counters_travels_in_three_frames_and_comes_back_whole():
    sample = Sample(15_000_000, 3, 512, 511, 510, 873, 0, wheel_left=65535, wheel_right=7)
    frames = encode(sample)
    assert [f.arbitration_id for f in frames] == [SAMPLE_WHEELS_ID, SAMPLE_ADC_ID, SAMPLE_TIME_ID]
    stats = LinkStats()
    assembler = CanSampleAssembler(stats)
    got = [assembler.feed(f) for f in frames]
    assert got[:2] == [None, None] and got[2] == sample
    assert stats.frames_ok == 3 and stats.frames_bad == 0 and assembler.pending == 0


def test_a_sample_without_encoders_has_none_and_a_stray_counter_frame_is_bad():
    plain = Sample(5_000_000, 1, 512, 511, 510, 873, 0)
    assert [f.arbitration_id for f in encode(plain)] == [SAMPLE_ADC_ID, SAMPLE_TIME_ID]
    stats = LinkStats()
    assembler = CanSampleAssembler(stats)
    stray = encode(plain._replace(seq=9, wheel_left=1, wheel_right=2))[0]   # counters of sample 9
    assert assembler.feed(stray) is None and assembler.pending == 1
    got = [assembler.feed(f) for f in encode(plain)]
    assert got[1] == plain and got[1].wheel_left == -1 and got[1].wheel_right == -1
    assert stats.frames_ok == 2 and stats.frames_bad == 1 and assembler.pending == 0
    with pytest.raises(CanFrameError):                                       # one counter alone does not fit
        encode(plain._replace(wheel_left=5))
