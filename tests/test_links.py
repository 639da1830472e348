"""Links: real traffic over python-can virtual buses, ptys and TCP sockets; logs readable by python-can."""
from __future__ import annotations

import os
import socket
import threading
import time
import uuid

import pytest

from hil import framing
from hil.links import LinkError, parse_link


def _name():
    return "t" + uuid.uuid4().hex[:8]


FRAMES = [(0x120, bytes(range(8))), (0x121, b"\xff" * 8), (0x124, b"\x01\x00\x00\x00\x00\x00\x00\x00")]


def test_virtual_round_trip_and_logs(tmp_path):
    can = pytest.importorskip("can")
    ch = _name()
    logs = [tmp_path / "a.log", tmp_path / "a.asc", tmp_path / "a.blf"]
    with parse_link(f"virtual:{ch}") as dut, \
            parse_link(f"virtual:{ch}", log=str(logs[0])) as h1:
        h1.send_frames(FRAMES)
        got = [dut.recv(1.0) for _ in FRAMES]
        assert got == FRAMES
        dut.send_frames([(0x130, b"\x01\x00\x00\x00\x10\x00\x00\x00")])
        assert h1.recv(1.0) == (0x130, b"\x01\x00\x00\x00\x10\x00\x00\x00")
        assert h1.recv(0.02) is None  # own frames are not echoed back
        assert h1.stats() == {"tx_frames": 3, "rx_frames": 1}
    text = logs[0].read_text().splitlines()
    assert len(text) == 4 and text[0].endswith(f"{ch} 120#0001020304050607 T") and text[3].endswith(" R")
    for fmt in logs[1:]:
        with parse_link(f"virtual:{ch}", log=str(fmt)) as link:
            link.send_frames(FRAMES)
    for fmt in logs:
        msgs = list(can.LogReader(str(fmt)))
        assert [(m.arbitration_id, bytes(m.data)) for m in msgs][:3] == FRAMES, fmt.suffix


def test_virtual_fd_frames():
    ch = _name()
    with parse_link(f"virtual:{ch}", fd=True) as a, parse_link(f"virtual:{ch},fd") as b:
        a.send_frames([(0x200, bytes(range(64)))])
        assert b.recv(1.0) == (0x200, bytes(range(64)))


@pytest.mark.parametrize("spec, msg", [
    ("bogus", "bad link spec 'bogus'"),
    ("tcp:1.2.3.4", "unknown kind 'tcp'"),
    ("serial:", "nothing after"),
    ("serial:/dev/ttyUSB0@fast", "baud rate 'fast'"),
    ("serial:/dev/definitely-not-here", "no such device"),
    ("can:nosuch:x", "no interface 'nosuch'"),
    ("can:virtual", "expected can:INTERFACE:CHANNEL"),
])
def test_bad_specs_are_one_line_errors(spec, msg):
    with pytest.raises(LinkError, match=msg) as exc:
        parse_link(spec)
    assert "\n" not in str(exc.value)


def test_refused_socket_is_a_clear_error():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nobody listens on this port now
    with pytest.raises(LinkError, match="connection refused"):
        parse_link(f"serial:socket://127.0.0.1:{port}")


def test_missing_socketcan_interface_is_a_clear_error():
    try:
        link = parse_link("socketcan:uprise_nosuch9")
    except LinkError as exc:
        assert "uprise_nosuch9" in str(exc) and ("no such interface" in str(exc) or "no SocketCAN" in str(exc))
    else:
        link.close()
        pytest.fail("opened a CAN interface that does not exist")


def test_blf_log_of_a_channel_name_ending_in_a_large_number(tmp_path):
    """BLF keeps the channel as a u16 parsed from the name's digits: 'x123456' must still log
    (test_virtual_round_trip_and_logs hit this at random through its uuid channel names)."""
    import can

    out = tmp_path / "big.blf"
    with parse_link(f"virtual:{_name()}x123456", log=str(out)) as link:
        link.send_frames(FRAMES)
    assert [(m.arbitration_id, bytes(m.data)) for m in can.LogReader(str(out))] == FRAMES


def test_bad_log_extension_is_a_clear_error(tmp_path):
    with pytest.raises(LinkError, match="cannot log to"):
        parse_link(f"virtual:{_name()}", log=str(tmp_path / "x.unknownext"))


class _PtyDevice(threading.Thread):
    """The far end of a pty: decodes packets, answers each with a TORQUE echoing byte 0."""

    def __init__(self, master: int, garbage: bytes = b""):
        super().__init__(daemon=True)
        self.master, self.garbage, self.stop = master, garbage, threading.Event()
        self.decoder = framing.StreamDecoder()

    def run(self):
        import select

        while not self.stop.is_set():
            r, _, _ = select.select([self.master], [], [], 0.05)
            if not r:
                continue
            try:
                chunk = os.read(self.master, 4096)
            except OSError:
                return
            for pkt in self.decoder.feed(chunk):
                seq = pkt[-1][1][0]
                os.write(self.master, self.garbage + framing.encode_packet(
                    [(0x130, bytes([seq, 0, 0, 0, 1, 2, 3, 4]))]))


def _raw_pty():
    import tty

    master, slave = os.openpty()
    tty.setraw(slave)
    return master, slave, os.ttyname(slave)


@pytest.mark.parametrize("prefix, delivered", [(b"", True), (b"\x13\x37junk\x00", True), (b"\x13\x37junk", False)])
def test_serial_pty_round_trip(tmp_path, prefix, delivered):
    """Garbage ending in 0x00 is dropped and counted; garbage glued to a packet costs that packet."""
    pytest.importorskip("serial")
    master, slave, path = _raw_pty()
    dev = _PtyDevice(master, garbage=prefix)
    dev.start()
    try:
        with parse_link(f"serial:{path}@115200", log=str(tmp_path / "s.log")) as link:
            for seq in range(1, 6):
                frames = FRAMES[:2] + [(0x124, bytes([seq]) + bytes(7))]
                link.send_frames(frames)
                want = (0x130, bytes([seq, 0, 0, 0, 1, 2, 3, 4]))
                assert link.recv(1.0 if delivered else 0.2) == (want if delivered else None)
            st = link.stats()
            assert st["rx_frames"] == (5 if delivered else 0)
            assert st["bad_packets"] == (5 if prefix else 0)
    finally:
        dev.stop.set()
        dev.join()
        os.close(master)
        os.close(slave)
    assert dev.decoder.stats.packets == 5 and dev.decoder.stats.bad_packets == 0
    lines = (tmp_path / "s.log").read_text().splitlines()
    assert len(lines) == 5 * 3 + (5 if delivered else 0) and " serial0 124#01" in lines[2]


def test_serial_socket_sets_nodelay_and_splits_big_sends():
    """socket:// (QEMU's TCP serial): TCP_NODELAY on our side; >66 bytes become two packets."""
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    port = srv.getsockname()[1]
    got = {}

    def serve():
        conn, _ = srv.accept()
        dec = framing.StreamDecoder()
        packets = []
        conn.settimeout(2.0)
        while len(packets) < 2:
            packets += dec.feed(conn.recv(4096))
        got["packets"] = packets
        conn.sendall(framing.encode_packet([(0x131, bytes(8))]))
        time.sleep(0.1)
        conn.close()

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    try:
        link = parse_link(f"serial:socket://127.0.0.1:{port}")
        sock = link.ser._socket
        assert sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) != 0
        frames = [(0x120 + i, bytes([i] * 8)) for i in range(8)]  # 88 bytes of records
        link.send_frames(frames)
        assert link.recv(2.0) == (0x131, bytes(8))
        t.join(2.0)
        assert [len(p) for p in got["packets"]] == [6, 2]   # max_payload 66 = 6 records
        assert [f for p in got["packets"] for f in p] == frames
        with pytest.raises(LinkError, match="serial:socket://"):
            link.recv(1.0)  # the server hung up: one-line error, not a hang
        link.close()
    finally:
        srv.close()


@pytest.mark.vcan
def test_socketcan_vcan0_round_trip():
    try:
        a = parse_link("socketcan:vcan0")
    except LinkError as exc:
        pytest.skip(f"no vcan0 here ({exc}); run via python3 -m hil.uml -- pytest -m vcan")
    with a, parse_link("socketcan:vcan0") as b:
        a.send_frames(FRAMES)
        assert [b.recv(1.0) for _ in FRAMES] == FRAMES
        n = 200          # in order, none lost (speed is hil.bench_hil's business, not a test's)
        for i in range(n):
            a.send_frames([(0x124, bytes([i & 0xFF]) + bytes(7))])
            got = b.recv(1.0)
            assert got is not None and got[1][0] == i & 0xFF
