"""COBS + CRC-16 serial framing: round trips, known vectors, and recovery from damage."""
from __future__ import annotations

import pytest
from hypothesis import given, settings, strategies as st

from hil import framing as fr
from host.errors import UserError

SETTINGS = settings(max_examples=200, deadline=None, derandomize=True)

frame = st.tuples(st.integers(0, 0x7FF), st.binary(min_size=0, max_size=8))
frames_list = st.lists(frame, min_size=0, max_size=6)  # 6 * 11 = 66 <= 66


def test_crc_check_value():
    assert fr.crc16_ccitt_false(b"123456789") == 0x29B1
    assert fr.crc16_ccitt_false(b"") == 0xFFFF


@pytest.mark.parametrize("raw, enc", [
    (b"\x00", b"\x01\x01"),
    (b"\x00\x00", b"\x01\x01\x01"),
    (b"\x11\x22\x00\x33", b"\x03\x11\x22\x02\x33"),
    (b"\x11\x22\x33\x44", b"\x05\x11\x22\x33\x44"),
    (b"\x11\x00\x00\x00", b"\x02\x11\x01\x01\x01"),
    (bytes(range(1, 255)), b"\xff" + bytes(range(1, 255))),
    (bytes(range(0, 255)), b"\x01\xff" + bytes(range(1, 255))),
    (bytes(range(1, 256)), b"\xff" + bytes(range(1, 255)) + b"\x02\xff"),
])
def test_cobs_known_vectors(raw, enc):
    assert fr.cobs_encode(raw) == enc
    assert fr.cobs_decode(enc) == raw


@SETTINGS
@given(st.binary(max_size=700))
def test_cobs_round_trip(data):
    enc = fr.cobs_encode(data)
    assert 0 not in enc
    assert len(enc) <= len(data) + 1 + len(data) // 254
    assert fr.cobs_decode(enc) == data


@SETTINGS
@given(frames_list)
def test_packet_round_trip(frames):
    pkt = fr.encode_packet(frames)
    assert pkt.endswith(b"\x00") and 0 not in pkt[:-1]
    assert len(pkt) - 1 <= fr.MAX_ENCODED
    assert fr.decode_packet(pkt[:-1]) == frames


@SETTINGS
@given(st.lists(frames_list, max_size=6), st.data())
def test_stream_any_chunking(packets, data):
    stream = b"".join(fr.encode_packet(p) for p in packets)
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=8)))
    dec = fr.StreamDecoder()
    got = []
    prev = 0
    for c in cuts + [len(stream)]:
        got += dec.feed(stream[prev:c])
        prev = c
    assert got == packets
    assert dec.stats.bad_packets == 0 and dec.stats.packets == len(packets)


@SETTINGS
@given(st.lists(st.tuples(st.binary(max_size=100), frames_list), min_size=1, max_size=6))
def test_stream_resynchronises_after_garbage(items):
    """Garbage before a packet costs at most that packet; nothing false is delivered."""
    stream = b""
    sent = []
    for garbage, frames in items:
        stream += garbage + fr.encode_packet(frames)
        sent.append(frames)
    dec = fr.StreamDecoder()
    got = dec.feed(stream)
    for p in got:
        assert p in sent
    clean = sum(1 for g, _ in items if not g or g.endswith(b"\x00"))
    assert len(got) >= clean
    # a delimiter after each burst of garbage recovers every packet
    dec2 = fr.StreamDecoder()
    got2 = dec2.feed(b"".join(g + b"\x00" + fr.encode_packet(f) for g, f in items))
    assert got2 == sent


def test_truncated_packet_is_counted_and_next_one_decodes():
    a = fr.encode_packet([(0x120, bytes(range(1, 9)))])
    b = fr.encode_packet([(0x130, b"\x01\x00\x00\x00\x10\x00\x00\x00")])
    dec = fr.StreamDecoder()
    got = dec.feed(a[:5] + b"\x00" + b)
    assert got == [[(0x130, b"\x01\x00\x00\x00\x10\x00\x00\x00")]]
    assert dec.stats.bad_packets == 1 and dec.stats.packets == 1
    # truncated at the end of the stream: nothing delivered, still pending
    dec.feed(a[:-3])
    assert dec.pending == len(a) - 3


def test_bad_crc_is_dropped_and_counted():
    pkt = bytearray(fr.encode_packet([(0x124, b"\x05\x00\x00\x00\x00\x00\x00\x00")]))
    pkt[4] ^= 0x40 if pkt[4] != 0x40 else 0x01  # keep it non-zero
    dec = fr.StreamDecoder()
    assert dec.feed(bytes(pkt)) == []
    assert dec.stats.bad_crc == 1 and dec.stats.bad_packets == 1
    assert "CRC" in dec.stats.last_error


def test_oversize_run_is_skipped_to_the_next_delimiter():
    good = fr.encode_packet([(0x131, bytes(8))])
    dec = fr.StreamDecoder()
    got = dec.feed(b"\x55" * 300 + b"\x00" + good)
    assert got == [[(0x131, bytes(8))]]
    assert dec.stats.oversize == 1 and dec.stats.bad_packets == 1


def test_malformed_records_are_errors():
    payload = b"\x20\x01\x08\x01\x02"  # claims 8 data bytes, has 2
    body = fr.cobs_encode(payload + fr.crc16_ccitt_false(payload).to_bytes(2, "little"))
    with pytest.raises(fr.FramingError, match="claims 8 bytes"):
        fr.decode_packet(body)
    payload = b"\x20\x01"
    body = fr.cobs_encode(payload + fr.crc16_ccitt_false(payload).to_bytes(2, "little"))
    with pytest.raises(fr.FramingError, match="header truncated"):
        fr.decode_packet(body)
    with pytest.raises(UserError, match="exceeds the maximum of 66"):
        fr.encode_packet([(0x120, bytes(8))] * 6 + [(0x120, b"")])
    with pytest.raises(fr.FramingError, match="runs past the end"):
        fr.cobs_decode(b"\x05\x01\x02")


def test_one_step_request_fits_one_packet():
    """Six 8-byte frames (five parts + COMMIT) = 66 bytes of payload: one packet per step, as the
    contract says ([serial] max_payload = 66)."""
    from hil.codec import REQUEST_MESSAGES

    frames = [(0x120 + i, bytes([i + 1] * 8)) for i in range(len(REQUEST_MESSAGES))]
    assert len(fr.encode_records(frames)) == 66 == fr.MAX_PAYLOAD
    assert fr.decode_packet(fr.encode_packet(frames)[:-1]) == frames
