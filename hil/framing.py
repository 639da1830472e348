"""Serial framing of the uprise messages (docs/interfaces.md section 4).

A packet is ``COBS(payload || crc16_le) || 0x00``; the payload is records
``id (u16 LE) | len (u8) | data[len]``, at most MAX_PAYLOAD bytes (the schema's
[serial] max_payload, 66). COBS makes 0x00 a reliable
packet boundary, so a receiver that lost bytes (or started mid-stream) resynchronises at
the next 0x00; the CRC catches the rest. Same format in the firmware's C.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from codegen.proto import load_schema
from host.errors import UserError

MAX_PAYLOAD = load_schema().serial_max_payload
RECORD_HEADER = 3
CRC_LEN = 2
#: Longest encoded packet without its delimiter: COBS adds 1 byte per 254 (here 1).
MAX_ENCODED = MAX_PAYLOAD + CRC_LEN + 1 + (MAX_PAYLOAD + CRC_LEN) // 254


class FramingError(UserError):
    """A malformed packet (bad COBS, CRC, record or size); the stream decoder counts these."""


def _crc_table() -> list[int]:
    table = []
    for byte in range(256):
        c = byte << 8
        for _ in range(8):
            c = ((c << 1) ^ 0x1021) if c & 0x8000 else (c << 1)
        table.append(c & 0xFFFF)
    return table


_CRC_TABLE = _crc_table()


def crc16_ccitt_false(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no xorout (check 0x29B1)."""
    for b in data:
        crc = ((crc << 8) & 0xFFFF) ^ _CRC_TABLE[((crc >> 8) ^ b) & 0xFF]
    return crc


def cobs_encode(data: bytes) -> bytes:
    """Consistent-overhead byte stuffing (canonical form): the output has no 0x00."""
    out = bytearray([0])
    code_at, code = 0, 1
    for i, b in enumerate(data):
        if b == 0:
            out[code_at] = code
            code_at, code = len(out), 1
            out.append(0)
            continue
        out.append(b)
        code += 1
        if code == 0xFF and i + 1 < len(data):
            out[code_at] = code
            code_at, code = len(out), 1
            out.append(0)
    out[code_at] = code
    return bytes(out)


def cobs_decode(data: bytes) -> bytes:
    """Inverse of cobs_encode; a zero byte or a block running past the end is a FramingError."""
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        code = data[i]
        if code == 0:
            raise FramingError("COBS: zero byte inside a packet")
        end = i + code
        if end > n:
            raise FramingError("COBS: block runs past the end of the packet (truncated)")
        block = data[i + 1:end]
        if 0 in block:
            raise FramingError("COBS: zero byte inside a packet")
        out += block
        i = end
        if code != 0xFF and i < n:
            out.append(0)
    return bytes(out)


def encode_records(frames: list[tuple[int, bytes]]) -> bytes:
    """Frames -> payload of records; too long a payload or a bad id/length is a UserError."""
    out = bytearray()
    for can_id, data in frames:
        if not 0 <= can_id <= 0xFFFF:
            raise FramingError(f"record id 0x{can_id:x} does not fit u16")
        if len(data) > 0xFF:
            raise FramingError(f"record 0x{can_id:03x}: {len(data)} data bytes do not fit u8")
        out += can_id.to_bytes(2, "little") + bytes([len(data)]) + bytes(data)
    if len(out) > MAX_PAYLOAD:
        raise FramingError(f"payload of {len(out)} bytes exceeds the maximum of {MAX_PAYLOAD}")
    return bytes(out)


def decode_records(payload: bytes) -> list[tuple[int, bytes]]:
    """Payload -> frames; a truncated record is a FramingError."""
    frames, i = [], 0
    while i < len(payload):
        if len(payload) - i < RECORD_HEADER:
            raise FramingError(f"record header truncated at byte {i}")
        can_id = int.from_bytes(payload[i:i + 2], "little")
        n = payload[i + 2]
        if i + RECORD_HEADER + n > len(payload):
            raise FramingError(f"record 0x{can_id:03x} claims {n} bytes, {len(payload) - i - 3} left")
        frames.append((can_id, bytes(payload[i + 3:i + 3 + n])))
        i += RECORD_HEADER + n
    return frames


def encode_packet(frames: list[tuple[int, bytes]]) -> bytes:
    """Frames -> one wire packet including the trailing 0x00 delimiter."""
    payload = encode_records(frames)
    return cobs_encode(payload + crc16_ccitt_false(payload).to_bytes(2, "little")) + b"\x00"


def decode_packet(body: bytes) -> list[tuple[int, bytes]]:
    """One packet without its delimiter -> frames; raises FramingError naming what is wrong."""
    if len(body) > MAX_ENCODED:
        raise FramingError(f"packet of {len(body)} bytes exceeds {MAX_ENCODED}")
    raw = cobs_decode(body)
    if len(raw) < CRC_LEN:
        raise FramingError("packet shorter than its CRC")
    payload, crc = raw[:-CRC_LEN], int.from_bytes(raw[-CRC_LEN:], "little")
    if len(payload) > MAX_PAYLOAD:
        raise FramingError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD}")
    if crc16_ccitt_false(payload) != crc:
        raise FramingError(f"CRC mismatch: got 0x{crc:04x}, computed 0x{crc16_ccitt_false(payload):04x}")
    return decode_records(payload)


@dataclass
class DecoderStats:
    packets: int = 0        # good packets delivered
    bad_packets: int = 0    # dropped: COBS, CRC, record or size error
    bad_crc: int = 0
    oversize: int = 0
    bytes_dropped: int = 0  # bytes of dropped packets
    last_error: str = ""


@dataclass
class StreamDecoder:
    """Feed arbitrary chunks of a byte stream, get whole packets back; counts and skips bad ones."""

    stats: DecoderStats = field(default_factory=DecoderStats)
    _buf: bytearray = field(default_factory=bytearray)
    _skipping: bool = False  # an oversize packet: drop everything up to the next 0x00

    def feed(self, chunk: bytes) -> list[list[tuple[int, bytes]]]:
        packets = []
        for b in chunk:
            if b != 0:
                if self._skipping:
                    self.stats.bytes_dropped += 1
                    continue
                self._buf.append(b)
                if len(self._buf) > MAX_ENCODED:
                    self._drop("oversize packet (no delimiter within %d bytes)" % MAX_ENCODED,
                               len(self._buf))
                    self.stats.oversize += 1
                    self._skipping = True
                continue
            if self._skipping:
                self._skipping = False
                continue
            if not self._buf:
                continue  # idle delimiters are allowed (sync, flush)
            body, self._buf = bytes(self._buf), bytearray()
            try:
                packets.append(decode_packet(body))
                self.stats.packets += 1
            except FramingError as exc:
                if "CRC" in str(exc):
                    self.stats.bad_crc += 1
                self._drop(str(exc), len(body))
        return packets

    def _drop(self, why: str, n: int) -> None:
        self.stats.bad_packets += 1
        self.stats.bytes_dropped += n
        self.stats.last_error = why
        self._buf = bytearray()

    @property
    def pending(self) -> int:
        """Bytes of an unfinished packet (a truncated packet at close shows here)."""
        return len(self._buf)
