"""Serial backend: pyserial ``serial_for_url`` (tty, pty, socket://, loop://) + COBS/CRC framing."""
from __future__ import annotations

import collections
import select
import socket
import time

from hil import framing

from . import Frame, Link, LinkError


class SerialLink(Link):
    """Frames tunnelled in framing packets; one packet per send_frames call when they fit."""

    log_channel = "serial0"

    def __init__(self, spec: str, url: str, *, baudrate: int = 115200, log: str | None = None):
        import serial

        self.url = url
        try:
            self.ser = serial.serial_for_url(url, baudrate=baudrate, timeout=0, write_timeout=2.0)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise LinkError(f"{spec}: cannot open {url}: {_why(exc)}") from None
        sock = getattr(self.ser, "_socket", None)
        if isinstance(sock, socket.socket):
            # QEMU and pyserial leave Nagle on: ~45 ms per round trip without this
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        try:
            self._fd = self.ser.fileno()
        except Exception:  # loop:// and friends have no descriptor: poll instead
            self._fd = None
        self.decoder = framing.StreamDecoder()
        self._queue: collections.deque[Frame] = collections.deque()
        try:
            super().__init__(spec, log=log)
        except Exception:
            self.ser.close()
            raise

    def _send(self, frames: list[Frame]) -> None:
        import serial

        packet: list[Frame] = []
        size = 0
        out = bytearray()
        for can_id, data in frames:
            rec = framing.RECORD_HEADER + len(data)
            if packet and size + rec > framing.MAX_PAYLOAD:
                out += framing.encode_packet(packet)
                packet, size = [], 0
            packet.append((can_id, data))
            size += rec
        if packet:
            out += framing.encode_packet(packet)
        try:
            self.ser.write(bytes(out))
        except (serial.SerialException, OSError) as exc:
            raise LinkError(f"{self.spec}: write failed: {_why(exc)}") from None

    def _recv(self, timeout: float | None) -> Frame | None:
        import serial

        deadline = None if timeout is None else time.monotonic() + timeout
        while not self._queue:
            left = None if deadline is None else deadline - time.monotonic()
            if left is not None and left <= 0:
                return None
            try:
                if self._fd is not None:
                    ready, _, _ = select.select([self._fd], [], [], left)
                    if not ready:
                        return None
                    chunk = self.ser.read(max(1, self.ser.in_waiting))
                    if not chunk and self._eof():
                        raise LinkError(f"{self.spec}: the other end closed the connection")
                else:
                    chunk = self.ser.read(max(1, self.ser.in_waiting))
                    if not chunk:
                        time.sleep(min(0.0005, left) if left is not None else 0.0005)
            except (serial.SerialException, OSError) as exc:
                raise LinkError(f"{self.spec}: read failed: {_why(exc)}") from None
            for packet in self.decoder.feed(chunk):
                self._queue.extend(packet)
        return self._queue.popleft()

    def _eof(self) -> bool:
        # select said readable but read gave nothing: a socket at EOF (a tty would block)
        return isinstance(getattr(self.ser, "_socket", None), socket.socket)

    def _close(self) -> None:
        self.ser.close()

    def stats(self) -> dict:
        s = super().stats()
        d = self.decoder.stats
        s.update(rx_packets=d.packets, bad_packets=d.bad_packets, bad_crc=d.bad_crc,
                 bytes_dropped=d.bytes_dropped)
        return s


def _why(exc: BaseException) -> str:
    text = str(exc)
    if text.startswith("read failed: "):          # pyserial's own prefix: ours says it already
        text = text[len("read failed: "):]
    if text == "socket disconnected":
        return "the other end closed the connection (is a device listening there?)"
    if "No such file" in text or "could not open port" in text and "Errno 2" in text:
        return "no such device"
    if "Connection refused" in text:
        return "connection refused (is the device/QEMU listening?)"
    if "Permission denied" in text:
        return "permission denied (add yourself to the dialout group?)"
    return text.splitlines()[0] if text else type(exc).__name__
