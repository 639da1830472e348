"""Packet helpers for the firmware tests (docs/interfaces.md s.3-4) and the framing tests.

Independent Python implementation of COBS + CRC-16/CCITT-FALSE + records, so the C
framing in firmware/common/ is checked against a second implementation of the same spec.
hil/framing.py implements the same spec for the harness; test_matches_hil_framing
cross-checks the two.
"""
from __future__ import annotations

import random
import struct

import pytest

ID_STATE_X, ID_STATE_TH, ID_REF_X, ID_REF_A, ID_COMMIT, ID_REF_P = 0x120, 0x121, 0x122, 0x123, 0x124, 0x125
ID_TORQUE, ID_STATUS = 0x130, 0x131
FAULT = dict(NONE=0, BAD_FRAME=1, INCOMPLETE=2, TIMEOUT=3, FALL=4, ENVELOPE=5, OVERFLOW=6,
             WATCHDOG=7, HARDFAULT=8, SEQUENCE=9, E2E_CRC=10, E2E_DATA_ID=11, E2E_COUNTER=12)
ID_STATUS_E2E = 0x132


def crc16(data: bytes) -> int:
    crc = 0xFFFF
    for b in data:
        crc ^= b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) & 0xFFFF if crc & 0x8000 else (crc << 1) & 0xFFFF
    return crc


def cobs_encode(data: bytes) -> bytes:
    out, block = bytearray(), bytearray()
    for b in data:
        if b == 0:
            out += bytes([len(block) + 1]) + block
            block = bytearray()
        else:
            block.append(b)
            if len(block) == 254:
                out += b"\xff" + block
                block = bytearray()
    out += bytes([len(block) + 1]) + block
    return bytes(out)


def cobs_decode(data: bytes) -> bytes:
    out, i = bytearray(), 0
    while i < len(data):
        code = data[i]
        if code == 0:
            raise ValueError("zero in COBS data")
        blk = data[i + 1:i + code]
        if len(blk) != code - 1:
            raise ValueError("COBS block runs past the end")
        out += blk
        i += code
        if code != 0xFF and i < len(data):
            out.append(0)
    return bytes(out)


def packet(records, corrupt_crc: bool = False) -> bytes:
    payload = b"".join(struct.pack("<HB", rid, len(d)) + d for rid, d in records)
    crc = crc16(payload) ^ (0x0001 if corrupt_crc else 0)
    return cobs_encode(payload + struct.pack("<H", crc)) + b"\x00"


def parse_packet(wire: bytes):
    """wire without the delimiter -> list of (id, data)."""
    raw = cobs_decode(wire)
    if len(raw) < 2 or crc16(raw[:-2]) != struct.unpack("<H", raw[-2:])[0]:
        raise ValueError("bad packet from DUT")
    p, recs, off = raw[:-2], [], 0
    while off < len(p):
        rid, n = struct.unpack_from("<HB", p, off)
        recs.append((rid, bytes(p[off + 3:off + 3 + n])))
        off += 3 + n
    return recs


# E2E (docs/protocol.md): AUTOSAR profile 11 on the classic frames, through the autosar-e2e
# package (a second implementation besides the firmware's generated C).
E2E_ID = dict(COMMIT=0x524, STATE_FD=0x528, TORQUE=0x530, STATUS=0x531, STATUS_E2E=0x532)
PARTS_DATA_ID = 0x520
_next_ctr = [0]
CTR_SEQ: dict = {}   # E2E counter of a COMMIT -> its seq (TORQUE echoes the counter)


def p11(data: bytes, data_id: int, ctr: int) -> bytes:
    from e2e import p11 as e2e_p11

    buf = bytearray(data)
    buf[1] = ctr % 15
    e2e_p11.e2e_p11_protect(buf, data_id, data_id_mode=e2e_p11.E2E_P11_DATAID_NIBBLE, increment_counter=False)
    return bytes(buf)


def p11_ok(data: bytes, data_id: int) -> bool:
    from e2e import p11 as e2e_p11

    return (data[1] >> 4) == (data_id >> 8) & 0xF and e2e_p11.e2e_p11_check(
        bytearray(data), data_id, data_id_mode=e2e_p11.E2E_P11_DATAID_NIBBLE)


def full_state(state) -> tuple:
    """The nine raw law inputs; an 8-tuple (no phi_ahead) gets phi_ahead = phi, as the simulator
    sends for a law without preview."""
    state = tuple(state)
    return state + (state[7],) if len(state) == 8 else state


def parts_crc(state) -> int:
    from e2e.crc import calculate_crc16

    return calculate_crc16(struct.pack("<9i", *full_state(state)) + struct.pack("<H", PARTS_DATA_ID))


def next_ctr() -> int:
    _next_ctr[0] = (_next_ctr[0] + 1) % 15
    return _next_ctr[0]


def commit(seq, cmd=0, state=(0,) * 9, ctr=None, data_id=E2E_ID["COMMIT"]):
    """An E2E-protected COMMIT; ``ctr`` None takes the next counter."""
    ctr = next_ctr() if ctr is None else ctr
    CTR_SEQ[ctr] = seq & 0xFFFF
    d = struct.pack("<2xHBHx", seq & 0xFFFF, cmd, parts_crc(state))
    return p11(d, data_id, ctr)


def step_records(seq, state, cmd=0, parts=(0, 1, 2, 3, 4), ctr=None):
    """state = (x, xdot, theta, thetadot, x_d, xdot_d, xddot_d, phi[, phi_ahead]) raw int32s;
    part 4 is REF_P (phi_ahead, reserved bytes 0)."""
    state = full_state(state)
    ids = (ID_STATE_X, ID_STATE_TH, ID_REF_X, ID_REF_A, ID_REF_P)
    recs = [(ids[k], struct.pack("<ii", state[2 * k], state[2 * k + 1] if k < 4 else 0)) for k in parts]
    recs.append((ID_COMMIT, commit(seq, cmd, state, ctr)))
    return recs


def unpack_torque(d):
    """(seq, flags, fault, tau); seq from the echoed E2E counter, None for a bad E2E."""
    if not p11_ok(d, E2E_ID["TORQUE"]):
        return (None,) + struct.unpack_from("<BBi", d, 2)
    return (CTR_SEQ.get(d[1] & 0x0F),) + struct.unpack_from("<BBi", d, 2)


def unpack_status(d):
    assert p11_ok(d, E2E_ID["STATUS"]), d.hex()
    return struct.unpack_from("<BBHH", d, 2)  # fault, mode, last_seq, bad_frames


def unpack_status_e2e(d):
    assert p11_ok(d, E2E_ID["STATUS_E2E"]), d.hex()
    return struct.unpack_from("<HHBB", d, 2)  # rx_frames, crc_errors, data_id_errors, counter_errors


class PacketReader:
    """Splits a byte stream (pyserial-like object with read()) into packets."""

    def __init__(self, port):
        self.port, self.buf = port, bytearray()
        self.bad = []  # undecodable packets (a partial first packet after connecting is normal)

    def packets(self, timeout_s: float):
        import time
        end = time.monotonic() + timeout_s
        while True:
            while b"\x00" in self.buf:
                i = self.buf.index(0)
                wire, self.buf = bytes(self.buf[:i]), self.buf[i + 1:]
                if wire:
                    try:
                        recs = parse_packet(wire)
                    except ValueError:
                        self.bad.append(wire)
                        continue
                    yield recs
            if time.monotonic() > end:
                return
            chunk = self.port.read(getattr(self.port, "in_waiting", 0) or 1)
            if chunk:
                self.buf += chunk

    def until(self, pred, timeout_s=2.0):
        """Records until pred(record) is true (inclusive); raises on timeout."""
        seen = []
        for recs in self.packets(timeout_s):
            for r in recs:
                seen.append(r)
                if pred(r):
                    return seen
        raise TimeoutError(f"no matching record within {timeout_s} s; got {seen[-5:]}")


def random_states(n, seed=1):
    """Mostly plausible states, with envelope-breaking and extreme values mixed in."""
    rng = random.Random(seed)
    out = []
    for _ in range(n):
        r = rng.random()
        if r < 0.9:
            s = [rng.randint(-(1 << 21), 1 << 21) for _ in range(8)]
        else:
            s = [rng.choice([0, 1, -1, 2**31 - 1, -2**31, rng.randint(-2**31, 2**31 - 1)]) for _ in range(8)]
        out.append(tuple(s))
    return out


# ---- tests of the helpers themselves (fast, no tools) ----

def test_crc_check_value():
    assert crc16(b"123456789") == 0x29B1  # CRC-16/CCITT-FALSE catalogue check value


@pytest.mark.parametrize("n", [0, 1, 253, 254, 255, 300])
def test_cobs_roundtrip(n):
    rng = random.Random(n)
    data = bytes(rng.choice([0, 1, 255, rng.randint(0, 255)]) for _ in range(n))
    enc = cobs_encode(data)
    assert 0 not in enc
    assert cobs_decode(enc) == data


def test_matches_hil_framing():
    from hil import framing

    recs = step_records(7, (1, -2, 3, -4, 5, -6, 7, -8))
    assert bytes(framing.encode_packet(recs)) == packet(recs)


# ---- shared by test_firmware_build.py and test_firmware_pil.py ----

def law_dir_or_skip(tmp_factory):
    """A generated law folder: $UPRISE_LAW_DIR, else `codegen generate` into a temp folder."""
    import os
    from pathlib import Path

    env = os.environ.get("UPRISE_LAW_DIR")
    if env:
        return Path(env)
    from codegen.generate import generate
    from host.config import load_config

    out = tmp_factory.mktemp("law")
    generate(load_config(), out)  # fixed-point law of the shipped configuration
    return out


def law_define(law_dir, name):
    import re
    from pathlib import Path

    text = (Path(law_dir) / "uprise_law.h").read_text() + (Path(law_dir) / "uprise_proto.h").read_text()
    m = re.search(rf"#define\s+{name}\s+\(?\s*(-?(?:0x[0-9a-fA-F]+|\d+))[uUlL]*", text)
    assert m, f"{name} not found in the law headers"
    return int(m.group(1), 0)


def run_script(port, script, window=3, timeout_s=5.0):
    """Send script items [(wire, expects_torque)] keeping <= window packets in flight.
    Returns (torques [(seq, flags, fault, tau)] in reply order, statuses [...]).

    A packet that gets no reply (bad CRC) stays in flight until a later reply shows the
    device has consumed it, so the bytes in flight stay under the firmware's 256-byte RX
    ring on any link (QEMU's USART holds the sender back one byte at a time, so there even
    650 bytes in one write lose nothing; a real UART at full speed would overrun). On a
    stall the error names what was in flight and the device's last STATUS."""
    import time

    rd = PacketReader(port)
    torques, statuses = [], []
    i = 0
    flight = []          # expects_torque of each packet written and not yet known consumed
    expected = sum(1 for _, e in script if e)
    last = time.monotonic()
    while len(torques) < expected:
        while i < len(script) and len(flight) < window:
            wire, expects = script[i]
            port.write(wire)
            flight.append(expects)
            i += 1
            if not expects:
                break  # let a bad packet be consumed on its own
        got = False
        for recs in rd.packets(0.002):
            for rid, d in recs:
                if rid == ID_TORQUE:
                    torques.append(unpack_torque(d))
                    while flight and not flight[0]:   # the unanswered packets before this reply
                        flight.pop(0)
                    if flight:
                        flight.pop(0)
                    got = True
                elif rid == ID_STATUS:
                    statuses.append(unpack_status(d))
                elif rid == ID_STATUS_E2E:
                    unpack_status_e2e(d)
        if flight and not any(flight) and (i == len(script) or time.monotonic() - last > 0.05):
            # only unanswered (bad-CRC) packets in flight: at the end, or a window full of them
            # that no reply will ever free (3 in a row); quiet for 50 ms, they have been consumed
            flight.clear()
            last = time.monotonic()
        if got:
            last = time.monotonic()
        elif time.monotonic() - last > timeout_s:
            raise TimeoutError(f"no TORQUE for {timeout_s} s after {len(torques)}/{expected} replies; "
                               f"sent up to script item {i}, {len(flight)} packets in flight, last replies "
                               f"{torques[-3:]}, last STATUS (fault, mode, last_seq, bad) {statuses[-3:]}, "
                               f"undecodable packets {len(rd.bad)}: {rd.bad[-2:]}")
    return torques, statuses


def make_script(n, theta_fall, seed=7):
    """n requests mixing plausible states, extremes, falls, resets, incomplete steps and
    bad-CRC packets. Returns [(wire, expects_torque)]."""
    rng = random.Random(seed)
    states = random_states(n, seed)
    script = []
    for k, st in enumerate(states):
        r = rng.random()
        st = list(st)
        cmd = 1 if rng.random() < 0.2 else 0
        if r < 0.03:  # a fall: latches until a cmd=1 step
            st[2] = rng.choice([theta_fall + 1, -theta_fall - 1, 2**31 - 1, -2**31])
            cmd = 0
        if r > 0.97:
            script.append((packet(step_records(k, st, cmd), corrupt_crc=True), False))
        elif 0.94 < r <= 0.97:
            parts = tuple(sorted(rng.sample(range(5), rng.randint(0, 4))))
            script.append((packet(step_records(k, st, cmd, parts=parts)), True))
        else:
            script.append((packet(step_records(k, st, cmd)), True))
    return script
