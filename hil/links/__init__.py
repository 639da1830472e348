"""Links to a device under test: one Bus-like abstraction, one module per backend.

``parse_link("socketcan:vcan0" | "virtual:NAME" | "can:INTERFACE:CHANNEL" |
"serial:/dev/pts/3" | "serial:socket://127.0.0.1:PORT" | "serial:/dev/ttyUSB0@115200")``
returns an open :class:`Link`. Every link can log all its traffic through python-can's
writers (``.log`` = candump -L, ``.asc``, ``.blf``, ``.csv``, ``.trc`` by extension); serial
traffic is logged as the CAN frames it tunnels, so the same tools read both.
"""
from __future__ import annotations

import time
from typing import Iterable

from host.errors import UserError

Frame = tuple[int, bytes]

SPEC_HELP = ("socketcan:IFACE, virtual:NAME, can:INTERFACE:CHANNEL, serial:PATH[@BAUD] "
             "or serial:socket://HOST:PORT")


class LinkError(UserError):
    """The link cannot be opened or used (no such interface/device, bad spec, closed)."""


class Link:
    """Frames in, frames out. Subclasses implement _send/_recv/_close; this adds logging and counts."""

    #: channel name written into traffic logs
    log_channel: str = "link0"

    def __init__(self, spec: str, log: str | None = None):
        self.spec = spec
        self.tx_frames = 0
        self.rx_frames = 0
        self._closed = False
        self._logger = None
        if log:
            import can

            try:
                self._logger = can.Logger(log)
            except (ValueError, OSError) as exc:
                raise LinkError(f"cannot log to {log}: {exc}") from None

    # -- public API ---------------------------------------------------------------
    def send_frames(self, frames: Iterable[Frame]) -> None:
        """Send frames in order (a serial link packs them into as few packets as fit)."""
        if self._closed:
            raise LinkError(f"{self.spec}: link is closed")
        frames = [(int(i), bytes(d)) for i, d in frames]
        self._send(frames)
        self.tx_frames += len(frames)
        if self._logger is not None:
            now = time.time()
            for i, d in frames:
                self._log(i, d, now, rx=False)

    def recv(self, timeout: float | None = None) -> Frame | None:
        """The next received frame, or None after ``timeout`` seconds (None = block)."""
        if self._closed:
            raise LinkError(f"{self.spec}: link is closed")
        got = self._recv(timeout)
        if got is not None:
            self.rx_frames += 1
            if self._logger is not None:
                self._log(got[0], got[1], time.time(), rx=True)
        return got

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._close()
        finally:
            if self._logger is not None:
                self._logger.stop()
                self._logger = None

    def stats(self) -> dict:
        """Counters for reports; backends add their own (e.g. bad serial packets)."""
        return {"tx_frames": self.tx_frames, "rx_frames": self.rx_frames}

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.spec}>"

    # -- backend hooks ------------------------------------------------------------
    def _send(self, frames: list[Frame]) -> None:
        raise NotImplementedError

    def _recv(self, timeout: float | None) -> Frame | None:
        raise NotImplementedError

    def _close(self) -> None:
        pass

    def _log(self, can_id: int, data: bytes, ts: float, rx: bool) -> None:
        import can

        channel = self.log_channel
        if isinstance(self._logger, can.BLFWriter):
            # BLF stores the channel as a u16 from the name's trailing digits (can.util.channel2int):
            # a name like "bus123456" would make every write raise; log it on the default channel
            n = can.util.channel2int(channel)
            if n is not None and not 0 <= n < 0xFFFF:
                channel = None
        self._logger(can.Message(timestamp=ts, arbitration_id=can_id, is_extended_id=can_id > 0x7FF,
                                 data=data, is_rx=rx, channel=channel,
                                 is_fd=len(data) > 8))


def parse_link(spec: str, *, log: str | None = None, fd: bool = False,
               timeout: float | None = None) -> Link:
    """Open the link named by ``spec``; a bad spec or absent device is a one-line LinkError."""
    if not isinstance(spec, str) or ":" not in spec:
        raise LinkError(f"bad link spec {spec!r}: expected {SPEC_HELP}")
    kind, _, rest = spec.partition(":")
    if rest.endswith(",fd"):
        rest, fd = rest[:-3], True
    if not rest:
        raise LinkError(f"bad link spec {spec!r}: nothing after '{kind}:'")
    if kind in ("socketcan", "virtual"):
        from .can_link import CanLink

        return CanLink(spec, kind, rest, fd=fd, log=log)
    if kind == "can":
        interface, sep, channel = rest.partition(":")
        if not sep or not channel:
            raise LinkError(f"bad link spec {spec!r}: expected can:INTERFACE:CHANNEL")
        from .can_link import CanLink

        return CanLink(spec, interface, channel, fd=fd, log=log)
    if kind == "serial":
        from .serial_link import SerialLink

        url, baud = rest, 115200
        head, sep, tail = rest.rpartition("@")
        if sep:
            if not tail.isdigit() or int(tail) <= 0:
                raise LinkError(f"bad link spec {spec!r}: baud rate {tail!r} is not a positive integer")
            url, baud = head, int(tail)
        return SerialLink(spec, url, baudrate=baud, log=log)
    raise LinkError(f"bad link spec {spec!r}: unknown kind {kind!r}; expected {SPEC_HELP}")


__all__ = ["Frame", "Link", "LinkError", "parse_link"]
