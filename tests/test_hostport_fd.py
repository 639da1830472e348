"""The host-port firmware with `--can vcan0 --fd`: STATE_FD (0x128, 48 bytes) is one whole
step; a bad STATE_FD (length, reserved byte, cmd) is a BAD_FRAME and gets no TORQUE; a
STATE_FD between classic parts discards them (counted as one bad frame); classic steps still
work on the same FD socket; without --fd the host port does not take STATE_FD at all.

Needs a real SocketCAN vcan0: run inside `python3 -m hil.uml -- python3 -m pytest -m vcan`.
"""
from __future__ import annotations

import struct
import time

import pytest

from test_firmware_proto import (CTR_SEQ, E2E_ID, FAULT, ID_COMMIT, ID_STATE_TH, ID_STATE_X, ID_STATUS, ID_TORQUE,
                                 commit, law_dir_or_skip, p11_ok, unpack_status)

from codegen import firmware
from hil import dut_host

pytestmark = pytest.mark.vcan

ID_STATE_FD = 0x128
# raw, well inside the envelope; phi_ahead (the 9th) below 2^16: its bytes 2-3 (STATE_FD 40-41) are 0
STATE = (1000, -2000, 1 << 24, -(1 << 20), 5000, 300, -700, 1 << 22, 1 << 14)


_fd_ctr = [255]
FD_CTR_SEQ: dict = {}   # STATE_FD E2E counter modulo 15 (what TORQUE echoes) -> seq


def state_fd(seq, state=STATE, cmd=0, reserved=b"", length=48):
    """An E2E P05-protected STATE_FD (autosar-e2e), then cut or padded to ``length``."""
    from e2e import p05

    _fd_ctr[0] = (_fd_ctr[0] + 1) & 0xFF
    FD_CTR_SEQ[_fd_ctr[0] % 15] = seq & 0xFFFF
    d = bytearray(struct.pack("<3x8iHBi", *state[:8], seq & 0xFFFF, cmd, state[8]) + (reserved or bytes(6)))
    d[2] = _fd_ctr[0]
    p05.e2e_p05_protect(d, E2E_ID["STATE_FD"], increment_counter=False)
    return (bytes(d) + bytes(64))[:length]


@pytest.fixture(scope="module")
def law_dir(tmp_path_factory):
    return law_dir_or_skip(tmp_path_factory)


@pytest.fixture(scope="module")
def exe(law_dir, tmp_path_factory):
    return firmware.build_hostport(law_dir, tmp_path_factory.mktemp("hostport-fd"))


@pytest.fixture(scope="module")
def claw(law_dir):
    from codegen import claw as claw_mod

    return claw_mod.load(str(law_dir))


def _bus():
    can = pytest.importorskip("can")
    try:
        return can.Bus(interface="socketcan", channel="vcan0", fd=True, receive_own_messages=False,
                       can_filters=[{"can_id": ID_TORQUE, "can_mask": 0x7FF}, {"can_id": ID_STATUS, "can_mask": 0x7FF}])
    except Exception as exc:  # noqa: BLE001 -- any failure means: no vcan0 here
        pytest.skip(f"no vcan0 here ({exc}); run: python3 -m hil.uml -- python3 -m pytest -m vcan")


class Dut:
    """The host port on vcan0 and a python-can FD socket talking to it."""

    def __init__(self, exe, fd=True):
        self.bus = _bus()
        self.last_fd = False
        self.dut = dut_host.HostDut(exe)
        self.info = self.dut.start("socketcan:vcan0", fd=fd)
        self.drain(0.05)

    def close(self):
        self.dut.stop()
        self.bus.shutdown()

    def send(self, can_id, data, fd=None):
        import can

        is_fd = len(data) > 8 if fd is None else fd
        self.last_fd = can_id == ID_STATE_FD
        self.bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False,
                                  is_fd=is_fd, bitrate_switch=is_fd))

    def send_raw_fd(self, can_id, data):
        """A struct canfd_frame with len = len(data) exactly (python-can would round a
        length that is no FD DLC, e.g. 40, up to the next one, 48, and pad with zeros)."""
        import socket

        with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as s:
            s.setsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_FD_FRAMES, 1)
            s.bind(("vcan0",))
            s.send(struct.pack("<IBBBB64s", can_id, len(data), 0x05, 0, 0, data))  # FDF | BRS

    def drain(self, t):
        out, end = [], time.monotonic() + t
        while True:
            m = self.bus.recv(max(0.0, end - time.monotonic()))
            if m is None:
                return out
            out.append(m)

    def torque(self, seq, timeout=1.0):
        """The TORQUE(seq) reply (seq, flags, fault, tau) and the STATUS frames seen before it."""
        statuses, end = [], time.monotonic() + timeout
        while time.monotonic() < end:
            m = self.bus.recv(end - time.monotonic())
            if m is None:
                break
            assert not m.is_fd and len(m.data) == 8, m  # replies are classic 8-byte frames
            if m.arbitration_id == ID_STATUS:
                statuses.append(unpack_status(bytes(m.data)))
                continue
            assert p11_ok(bytes(m.data), E2E_ID["TORQUE"]), m
            ctr = m.data[1] & 0x0F                  # the request's counter, echoed
            if (FD_CTR_SEQ if self.last_fd else CTR_SEQ).get(ctr) == seq:
                return (seq,) + struct.unpack_from("<BBi", m.data, 2), statuses
        raise AssertionError(f"no TORQUE seq {seq}; statuses {statuses}")

    def status_after_bad(self, timeout=0.5, fault="BAD_FRAME"):
        """After a frame that must be rejected: no TORQUE, and a STATUS with that fault."""
        got = self.drain(timeout)
        assert [m for m in got if m.arbitration_id == ID_TORQUE] == [], got
        st = [s for s in (unpack_status(bytes(m.data)) for m in got if m.arbitration_id == ID_STATUS)
              if s[0] != FAULT["NONE"]]        # (a NONE may still announce the step before)
        assert st and st[0][0] == FAULT[fault], st
        return st[0]


@pytest.fixture
def dut(exe):
    d = Dut(exe)
    yield d
    d.close()


def test_state_fd_step_is_bit_exact_and_echoes_seq(dut, claw):
    assert dut.info == {"can": "vcan0", "fd": True, "spec": "socketcan:vcan0,fd"}
    names = ("x", "xdot", "theta", "thetadot", "x_d", "xdot_d", "xddot_d", "phi", "phi_ahead")
    # 65535 is a jump: RESET resynchronises there; then 0 is the next seq (wraps, in window)
    for seq, scale in [(1, 1), (2, -1), (65535, 3), (0, 2)]:
        st = tuple(v * scale for v in STATE)
        dut.send(ID_STATE_FD, state_fd(seq, st, cmd=1 if seq in (1, 65535) else 0))
        (rseq, flags, fault, tau), _ = dut.torque(seq)
        exp_tau, exp_flags = claw.step(dict(zip(names, st)))
        assert (rseq, fault) == (seq, FAULT["NONE"])
        assert (tau, flags) == (int(exp_tau), int(exp_flags) & 0xFF)


@pytest.mark.parametrize("what, data", [
    ("length 40 (no FD length: a raw canfd_frame)", state_fd(5, length=40)),
    ("length 32", state_fd(5, length=32)),
    ("length 64", state_fd(5, length=64)),
    ("reserved byte 42 != 0", state_fd(5, reserved=b"\x01" + bytes(5))),
    ("reserved byte 47 != 0", state_fd(5, reserved=bytes(5) + b"\x80")),
    ("cmd 7", state_fd(5, cmd=7)),
], ids=lambda v: v if isinstance(v, str) else "")
def test_bad_state_fd_is_bad_frame_without_torque(dut, what, data):
    dut.send(ID_STATE_FD, state_fd(4, cmd=1))
    (_, _, fault, _), _ = dut.torque(4)
    assert fault == FAULT["NONE"]
    # right after a good step (well within the 20 ms timeout): the bad frame is the only news
    if "raw" in what:
        dut.send_raw_fd(ID_STATE_FD, data)
    else:
        dut.send(ID_STATE_FD, data, fd=True)
    fault, mode, last_seq, bad = dut.status_after_bad()
    assert bad >= 1 and last_seq == 4, what
    # the next good step runs and clears the transient fault
    dut.send(ID_STATE_FD, state_fd(6))
    (seq, _, fault, _), _ = dut.torque(6)
    assert (seq, fault) == (6, FAULT["NONE"])


def test_python_can_rounds_40_bytes_up_to_48(dut):
    """What a sender of 40 bytes gets through python-can: a 48-byte frame, zero padded --
    valid (bytes 40-41, the top of STATE's small phi_ahead, and 42-47, reserved, are 0), so it
    runs. Documents why the test above writes
    the 40-byte frame through a raw socket."""
    dut.send(ID_STATE_FD, state_fd(4, cmd=1)[:40])
    (seq, _, fault, _), _ = dut.torque(4)
    assert (seq, fault) == (4, FAULT["NONE"])


def test_classic_8_byte_frame_with_the_fd_id_is_bad(dut):
    dut.send(ID_STATE_FD, state_fd(4, cmd=1))
    dut.torque(4)
    dut.send(ID_STATE_FD, state_fd(9)[:8], fd=False)
    dut.status_after_bad()


def test_state_fd_discards_half_assembled_classic_step(dut):
    dut.send(ID_STATE_FD, state_fd(1, cmd=1))
    dut.torque(1)
    dut.send(ID_STATE_X, struct.pack("<ii", 1, 2))
    dut.send(ID_STATE_TH, struct.pack("<ii", 3, 4))
    dut.send(ID_STATE_FD, state_fd(2))
    (seq, _, fault, _), statuses = dut.torque(2)
    assert (seq, fault) == (2, FAULT["NONE"])  # the FD step itself is complete and runs
    assert statuses and statuses[0][0] == FAULT["BAD_FRAME"] and statuses[0][3] == 1  # the discard, counted
    # the two classic parts are gone: a COMMIT now has nothing to commit
    dut.send(ID_COMMIT, commit(3))
    (seq, _, fault, tau), _ = dut.torque(3)
    assert (seq, fault, tau) == (3, FAULT["INCOMPLETE"], 0)


def test_classic_step_still_works_on_the_fd_socket(dut, claw):
    from test_firmware_proto import step_records

    names = ("x", "xdot", "theta", "thetadot", "x_d", "xdot_d", "xddot_d", "phi", "phi_ahead")
    for can_id, data in step_records(7, STATE, cmd=1):
        dut.send(can_id, data, fd=False)
    (seq, flags, fault, tau), _ = dut.torque(7)
    exp_tau, exp_flags = claw.step(dict(zip(names, STATE)))
    assert (seq, fault, tau, flags) == (7, FAULT["NONE"], int(exp_tau), int(exp_flags) & 0xFF)


def test_without_fd_the_host_port_ignores_state_fd(exe):
    d = Dut(exe, fd=False)
    try:
        assert d.info == {"can": "vcan0", "fd": False, "spec": "socketcan:vcan0"}
        d.send(ID_STATE_FD, state_fd(1, cmd=1))
        got = d.drain(0.3)
        assert [m for m in got if m.arbitration_id == ID_TORQUE] == []
        # and the classic path is untouched
        from test_firmware_proto import step_records

        for can_id, data in step_records(2, STATE, cmd=1):
            d.send(can_id, data, fd=False)
        (seq, _, fault, _), _ = d.torque(2)
        assert (seq, fault) == (2, FAULT["NONE"])
    finally:
        d.close()


def test_state_fd_e2e_rejections(dut):
    """P05 on STATE_FD: one flipped bit (CRC), the frame sent twice (counter repeated) and a
    counter 17 ahead (> max_delta 16) get no TORQUE, each with its STATUS fault."""
    dut.send(ID_STATE_FD, state_fd(1, cmd=1))
    dut.torque(1)
    good = bytearray(state_fd(2))
    bad = bytearray(good)
    bad[20] ^= 0x04
    dut.send(ID_STATE_FD, bytes(bad))
    dut.status_after_bad(fault="E2E_CRC")
    dut.send(ID_STATE_FD, bytes(good))
    (seq, _, fault, _), _ = dut.torque(2)
    assert (seq, fault) == (2, FAULT["NONE"])
    dut.send(ID_STATE_FD, bytes(good))                          # a replay of that very frame
    dut.status_after_bad(fault="E2E_COUNTER")
    for _ in range(16):
        skipped = state_fd(3)                                   # counters never sent
    assert skipped
    dut.send(ID_STATE_FD, state_fd(3))                          # 17 ahead of the last accepted
    got = dut.drain(0.1)
    assert [m for m in got if m.arbitration_id == ID_TORQUE] == [], got
    for _ in range(10):
        state_fd(0)
    dut.send(ID_STATE_FD, state_fd(4, cmd=1))                   # RESET resynchronises
    (seq, _, fault, _), _ = dut.torque(4)
    assert (seq, fault) == (4, FAULT["NONE"])
