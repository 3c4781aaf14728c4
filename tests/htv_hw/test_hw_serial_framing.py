"""The serial framing's guarantees: exact encoding, bad input rejected, resync within one
frame, no false accepts under bit flips and byte slips."""

from __future__ import annotations

import math
from binascii import crc_hqx

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from htv_ctrl.errors import HtvError
from htv_hw.hal import PwmCommand, Sample, Status
from htv_hw.transport.framing import (ALL_TYPES, DOWNLINK, FRAME_SIZE, PAYLOAD_SIZE, SYNC,
                                      SYNC0, UPLINK, EncodeError, MessageType, StreamDecoder,
                                      encode_arm, encode_command, encode_heartbeat,
                                      encode_sample)
from htv_hw.transport.messages import ArmRequest, Heartbeat

ENCODERS = {Sample: encode_sample, PwmCommand: encode_command, Heartbeat: encode_heartbeat,
            ArmRequest: encode_arm}


def encode(msg) -> bytes:
    return ENCODERS[type(msg)](msg)


def raw_frame(length: int, msg_type: int, seq: int, payload: bytes) -> bytes:
    """A frame with a correct CRC but whatever header and payload the test wants."""
    body = bytes([length, msg_type]) + seq.to_bytes(2, "little") + payload
    return SYNC + body + crc_hqx(body, 0xFFFF).to_bytes(2, "little")


# -- the byte layout ------------------------------------------------------------------

def test_crc_is_ccitt_false_check_value():
    # CRC-16/CCITT-FALSE check value (the catalogue's "check" for input "123456789").
    assert crc_hqx(b"123456789", 0xFFFF) == 0x29B1


def test_example_frames_of_docs_protocol_md():
    assert encode_sample(Sample(1_234_567_000, 0x0102, 2048, 1900, 3000, -1, Status.ARMED)) == \
        bytes.fromhex("a55a1153 0201 87d6120000000000 0008 6c07 b80b ffff 01 6187")
    assert encode_command(PwmCommand(7, 0.5, -0.25, True)) == \
        bytes.fromhex("a55a0543 0700 8813 3cf6 01 5bf1")
    assert encode_heartbeat(Heartbeat(8)) == bytes.fromhex("a55a0048 0800 65b9")
    assert encode_arm(ArmRequest(9, True)) == bytes.fromhex("a55a0141 0900 01 c52d")


def test_frame_sizes():
    assert {t: FRAME_SIZE[t] for t in MessageType} == {
        MessageType.SAMPLE: 25, MessageType.SAMPLE_WHEELS: 29, MessageType.COMMAND: 13,
        MessageType.HEARTBEAT: 8, MessageType.ARM: 9}
    # No type code is a payload length, so a dropped length byte is always caught.
    assert not set(MessageType) & set(PAYLOAD_SIZE.values())


def test_duty_quantised_to_hundredth_of_a_percent():
    frame = encode_command(PwmCommand(1, 0.123456, -1.0))
    assert StreamDecoder().feed(frame) == [PwmCommand(1, 0.1235, -1.0, False)]


# -- encode errors --------------------------------------------------------------------

GOOD_SAMPLE = Sample(5_000_000, 1, 10, 20, 30, 40, 0)


@pytest.mark.parametrize("msg, words", [
    (Sample(1_500, 1, 10, 20, 30, 40, 0), ["t_ns=1500", "microseconds"]),
    (Sample(-1_000, 1, 10, 20, 30, 40, 0), ["t_ns=-1000"]),
    (Sample(1_000, 65536, 10, 20, 30, 40, 0), ["seq=65536"]),
    (Sample(1_000, 1, 70_000, 20, 30, 40, 0), ["gyro=70000"]),
    (Sample(1_000, 1, 10, -1, 30, 40, 0), ["tilt=-1"]),
    (Sample(1_000, 1, 10, 20, 30, -2, 0), ["battery=-2"]),
    (Sample(1_000, 1, 10, 20, 30, 40, 0x80), ["status=128"]),
    (Sample(1_000.0, 1, 10, 20, 30, 40, 0), ["Sample"]),
    (PwmCommand(1, 1.0001, 0.0), ["duty_left=1.0001"]),
    (PwmCommand(1, 0.0, math.nan), ["duty_right=nan"]),
    (PwmCommand(-1, 0.0, 0.0), ["seq=-1"]),
    (Heartbeat(65536), ["seq=65536"]),
    (ArmRequest(70000, True), ["seq=70000"]),
])
def test_encoder_rejects_values_the_frame_cannot_carry(msg, words):
    with pytest.raises(EncodeError) as info:
        encode(msg)
    assert isinstance(info.value, HtvError)
    text = str(info.value)
    assert "\n" not in text
    for word in words:
        assert word in text


# -- decoder: bad frames rejected, then the next frame found ----------------------------

@pytest.mark.parametrize("bad", [
    raw_frame(5, MessageType.COMMAND, 3, (10001).to_bytes(2, "little", signed=True) + bytes(3)),
    raw_frame(5, MessageType.COMMAND, 3, bytes(2) + (-10001).to_bytes(2, "little", signed=True)
              + b"\x00"),
    raw_frame(5, MessageType.COMMAND, 3, bytes(4) + b"\x02"),
    raw_frame(1, MessageType.ARM, 3, b"\x02"),
    raw_frame(17, MessageType.SAMPLE, 3, bytes(14) + (-2).to_bytes(2, "little", signed=True)
              + b"\x00"),
    raw_frame(17, MessageType.SAMPLE, 3, bytes(16) + b"\x80"),
    raw_frame(16, MessageType.SAMPLE, 3, bytes(16)),
    raw_frame(1, MessageType.HEARTBEAT, 3, b"\x00"),
    raw_frame(0, 0x00, 3, b""),
    encode_command(PwmCommand(3, 0.5, 0.5))[:-1] + b"\x00",  # CRC wrong
], ids=["duty>+100%", "duty<-100%", "brake flag 2", "arm flag 2", "battery -2",
        "reserved status bit", "sample length 16", "heartbeat length 1", "unknown type",
        "bad CRC"])
def test_bad_frame_rejected_and_next_frame_decoded(bad):
    good = encode_command(PwmCommand(4, 0.25, -0.25))
    decoder = StreamDecoder()
    assert decoder.feed(bad + good) == [PwmCommand(4, 0.25, -0.25)]
    assert decoder.stats.frames_ok == 1
    assert decoder.stats.frames_bad >= 1
    assert decoder.stats.resyncs == 1
    assert decoder.stats.bytes_discarded == len(bad)


def test_frame_of_the_other_direction_is_bad():
    sample = encode_sample(GOOD_SAMPLE)
    command = encode_command(PwmCommand(1, 0.1, 0.1))
    host_side, device_side = StreamDecoder(UPLINK), StreamDecoder(DOWNLINK)
    assert host_side.feed(command + sample) == [GOOD_SAMPLE]
    assert device_side.feed(sample + command) == [PwmCommand(1, 0.1, 0.1)]
    assert host_side.stats.frames_bad == device_side.stats.frames_bad == 1


def test_resync_resumes_after_the_false_sync_not_after_its_claimed_length():
    # A frame cut short: its header claims 17 payload bytes, which swallow the start of
    # the next frame.  The decoder must find that next frame anyway.
    first = encode_sample(GOOD_SAMPLE)
    second = encode_sample(Sample(10_000_000, 2, 11, 21, 31, 41, 0))
    decoder = StreamDecoder(UPLINK)
    assert decoder.feed(first[:10] + second) == [Sample(10_000_000, 2, 11, 21, 31, 41, 0)]
    assert (decoder.stats.frames_bad, decoder.stats.bytes_discarded) == (1, 10)


def test_sequence_numbers_are_counted_per_type_by_the_sequence_rule():
    decoder = StreamDecoder(DOWNLINK)
    seqs = [65533, 65535, 0, 3, 3, 2, 4, 60000]  # gap 1, wrap, gap 2, repeat, step back, next, restart
    out = decoder.feed(b"".join(encode_command(PwmCommand(s, 0.0, 0.0)) for s in seqs))
    decoder.feed(encode_heartbeat(Heartbeat(100)) + encode_heartbeat(Heartbeat(105)))
    decoder.feed(encode_arm(ArmRequest(7, True)))
    assert [m.seq for m in out] == seqs  # every intact frame is returned; dropping is the receiver's call
    stats = decoder.stats
    assert stats.frames_ok == len(seqs) + 3
    assert stats.frames_lost == (1 + 2) + 4
    assert (stats.duplicates, stats.late, stats.restarts) == (1, 1, 1)


def test_partial_frame_is_kept_across_feeds():
    frame = encode_sample(GOOD_SAMPLE)
    decoder = StreamDecoder(UPLINK)
    assert [decoder.feed(frame[i:i + 1]) for i in range(len(frame) - 1)] == [[]] * 24
    assert decoder.pending_bytes == 24
    assert decoder.feed(frame[-1:]) == [GOOD_SAMPLE]
    assert decoder.pending_bytes == 0


# -- hypothesis: fuzzing and round trips -------------------------------------------------

u16 = st.integers(0, 0xFFFF)
samples = st.builds(lambda t_us, *rest: Sample(t_us * 1000, *rest),
                    st.integers(0, 2**64 - 1), u16, u16, u16, u16, st.integers(-1, 0x7FFF),
                    st.integers(0, 0x1F))
duties = st.integers(-10000, 10000).map(lambda n: n / 10000)
commands = st.builds(PwmCommand, u16, duties, duties, st.booleans())
messages = st.one_of(samples, commands, st.builds(Heartbeat, u16),
                     st.builds(ArmRequest, u16, st.booleans()))
# Garbage that looks like the start of frames, and pieces of real frames.
sync_like = st.sampled_from([SYNC, SYNC + b"\x11\x53", SYNC + b"\x05\x43", SYNC + b"\x00\x48",
                             SYNC + b"\x01\x41", bytes([SYNC0])])
pieces = st.one_of(st.binary(max_size=40), sync_like, messages.map(encode),
                   messages.map(lambda m: encode(m)[:-3]))


def chunked(data: bytes, cuts: list[int]) -> list[bytes]:
    edges = sorted({0, len(data), *(c % (len(data) + 1) for c in cuts)})
    return [data[a:b] for a, b in zip(edges, edges[1:])]


@settings(max_examples=300, deadline=None)
@given(st.lists(pieces, max_size=30), st.lists(st.integers(0, 10_000), max_size=20))
def test_arbitrary_bytes_never_raise_nor_yield_a_frame_not_in_the_input(parts, cuts):
    data = b"".join(parts)
    decoder = StreamDecoder(ALL_TYPES)
    decoded = [m for chunk in chunked(data, cuts) for m in decoder.feed(chunk)]
    for msg in decoded:
        assert encode(msg) in data
    stats = decoder.stats
    assert stats.frames_ok == len(decoded)
    consumed = sum(len(encode(m)) for m in decoded)
    assert consumed + stats.bytes_discarded + decoder.pending_bytes == len(data)


@settings(max_examples=300, deadline=None)
@given(st.lists(messages, max_size=40))
def test_encode_decode_round_trip(msgs):
    decoder = StreamDecoder(ALL_TYPES)
    assert decoder.feed(b"".join(encode(m) for m in msgs)) == msgs
    assert (decoder.stats.frames_ok, decoder.stats.frames_bad, decoder.stats.resyncs) == \
        (len(msgs), 0, 0)


@settings(max_examples=100, deadline=None)
@given(st.lists(st.tuples(st.binary(max_size=12).map(lambda b: b.replace(bytes([SYNC0]), b"")),
                          messages), max_size=25),
       st.lists(st.integers(0, 10_000), max_size=30))
def test_any_chunking_gives_the_same_messages_and_counters(items, cuts):
    # Garbage without a first sync byte between frames: every frame must come out.
    data = b"".join(garbage + encode(msg) for garbage, msg in items)
    whole = StreamDecoder(ALL_TYPES)
    in_one = whole.feed(data)
    pieces_decoder = StreamDecoder(ALL_TYPES)
    in_pieces = [m for chunk in chunked(data, cuts) for m in pieces_decoder.feed(chunk)]
    assert in_one == in_pieces == [msg for _, msg in items]
    assert whole.stats == pieces_decoder.stats


@settings(max_examples=200, deadline=None)
@given(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0))
def test_any_duty_in_range_survives_within_half_a_count(left, right):
    (cmd,) = StreamDecoder(DOWNLINK).feed(encode_command(PwmCommand(9, left, right)))
    assert abs(cmd.duty_left - left) <= 0.5e-4 and abs(cmd.duty_right - right) <= 0.5e-4


# -- one million frames, one percent damaged ------------------------------------------------

N_FRAMES = 1_000_000
BLOCK = 50_000


def make_frames(rng: np.random.Generator) -> list[bytes]:
    """N_FRAMES SAMPLE frames, seq = index mod 2**16, random counts and status bits."""
    frames: list[bytes] = []
    t_us = 1_000_000 + np.cumsum(rng.integers(4_900, 5_100, N_FRAMES))
    for start in range(0, N_FRAMES, BLOCK):
        size = min(BLOCK, N_FRAMES - start)
        columns = [t_us[start:start + size].tolist(),
                   [(start + i) & 0xFFFF for i in range(size)],
                   *(rng.integers(0, 0x10000, size).tolist() for _ in range(3)),
                   rng.integers(-1, 0x8000, size).tolist(),
                   rng.integers(0, 0x20, size).tolist()]
        frames += [encode_sample(Sample(t * 1000, *rest)) for t, *rest in zip(*columns)]
    return frames


FLIP, INSERT, DROP = 0, 1, 2


def damage(frame: bytes, next_first_byte: int, kind: int, rng: np.random.Generator) -> bytes:
    """``frame`` with one bit flipped, one byte inserted inside it, or one byte dropped.

    A draw that yields the very byte stream of an intact frame plus damage outside it is
    drawn again, since no decoder could tell the two apart: inserting a copy of the
    byte(s) at an edge (== a stray byte between frames), or dropping the last byte(s)
    when they equal the next frame's first byte (== damage to the next frame).
    """
    n = len(frame)
    while True:
        if kind == FLIP:
            out = bytearray(frame)
            out[int(rng.integers(n))] ^= 1 << int(rng.integers(8))
            return bytes(out)
        if kind == INSERT:
            pos, extra = int(rng.integers(1, n)), bytes([int(rng.integers(256))])
            out = frame[:pos] + extra + frame[pos:]
            if out not in (extra + frame, frame + extra):
                return out
        else:
            pos = int(rng.integers(n))
            out = frame[:pos] + frame[pos + 1:]
            if out + bytes([next_first_byte]) != frame:
                return out


def test_million_frames_one_percent_damaged_zero_false_accepts_resync_within_one_frame():
    rng = np.random.default_rng(20240611)
    frames = make_frames(rng)
    # Not the first frame nor the last: a loss shows only as a gap between two frames.
    damaged_idx = np.sort(rng.choice(np.arange(1, N_FRAMES - 1), N_FRAMES // 100, replace=False))
    kinds = rng.integers(0, 3, damaged_idx.size)
    stream_frames = list(frames)
    for i, kind in sorted(zip(damaged_idx.tolist(), kinds.tolist()), reverse=True):
        stream_frames[i] = damage(frames[i], stream_frames[i + 1][0], kind, rng)
    stream = b"".join(stream_frames)
    damaged = set(damaged_idx.tolist())
    del stream_frames

    decoder = StreamDecoder(UPLINK)
    last_index = -1
    decoded = 0
    pos = 0
    while pos < len(stream):
        size = int(rng.integers(1, 3000))
        for msg in decoder.feed(stream[pos:pos + size]):
            step = (msg.seq - last_index) & 0xFFFF
            assert step > 0
            last_index += step
            assert last_index not in damaged
            assert encode_sample(msg) == frames[last_index]  # byte for byte
            decoded += 1
        pos += size

    # Every intact frame decoded, nothing else: none was skipped by a resync.
    assert decoded == N_FRAMES - len(damaged)
    stats = decoder.stats
    assert stats.frames_ok == decoded
    assert stats.frames_lost == len(damaged)
    runs = 1 + int(np.count_nonzero(np.diff(damaged_idx) > 1))  # runs of adjacent damage
    assert stats.resyncs == runs
    assert stats.bytes_discarded == len(stream) - FRAME_SIZE[MessageType.SAMPLE] * decoded
    assert decoder.pending_bytes == 0


# -- the wheel encoders' counters -------------------------------------------------------

def test_a_sample_with_encoder_counters_goes_as_sample_wheels_and_round_trips():
    with_wheels = Sample(1_234_567_000, 0x0102, 2048, 1900, 3000, -1, Status.ARMED, 0x1234, 0xFFF0)
    frame = encode_sample(with_wheels)
    assert frame == bytes.fromhex("a55a1557 0201 87d6120000000000 0008 6c07 b80b ffff 01 3412 f0ff 993c")
    without = with_wheels._replace(wheel_left=-1, wheel_right=-1)
    assert len(encode_sample(without)) == FRAME_SIZE[MessageType.SAMPLE]      # no counters: the old frame
    decoder = StreamDecoder(UPLINK)
    assert decoder.feed(encode_sample(without) + frame) == [without._replace(seq=0x0102), with_wheels]
    assert decoder.stats.frames_ok == 2 and decoder.stats.duplicates == 1     # one sample counter for both types


def test_a_host_that_knows_only_sample_frames_counts_sample_wheels_bad_and_reads_on():
    old_host = StreamDecoder({MessageType.SAMPLE})
    wheels = Sample(5_000, 1, 1, 2, 3, 4, 0, 10, 20)
    plain = Sample(10_000, 2, 1, 2, 3, 4, 0)
    assert old_host.feed(encode_sample(wheels) + encode_sample(plain)) == [plain]
    assert old_host.stats.frames_bad >= 1


@pytest.mark.parametrize("left,right", [(-1, 5), (5, -1), (65536, 0), (-2, -2)])
def test_encoder_counters_must_be_both_uint16_or_both_absent(left, right):
    with pytest.raises(EncodeError):
        encode_sample(Sample(5_000, 1, 1, 2, 3, 4, 0, left, right))
