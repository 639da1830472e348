"""CAN backend over python-can (socketcan, virtual, or any python-can interface)."""
from __future__ import annotations

import errno
import time

from . import Frame, Link, LinkError


class CanLink(Link):
    """One python-can Bus; classic frames by default, CAN FD frames with ``fd=True``."""

    def __init__(self, spec: str, interface: str, channel: str, *, fd: bool = False,
                 log: str | None = None, **bus_kwargs):
        import can

        self.interface, self.channel, self.fd = interface, channel, fd
        self.log_channel = channel
        try:
            self.bus = can.Bus(interface=interface, channel=channel, fd=fd,
                               receive_own_messages=False, **bus_kwargs)
        except can.CanInterfaceNotImplementedError as exc:
            raise LinkError(f"{spec}: python-can has no interface {interface!r} ({exc})") from None
        except (OSError, can.CanError) as exc:
            raise LinkError(f"{spec}: cannot open CAN {interface} {channel!r}: {_why(exc, channel)}") from None
        try:
            super().__init__(spec, log=log)
        except Exception:
            self.bus.shutdown()
            raise

    def _send(self, frames: list[Frame]) -> None:
        import can

        for can_id, data in frames:
            msg = can.Message(arbitration_id=can_id, data=data, is_extended_id=can_id > 0x7FF,
                              is_fd=self.fd or len(data) > 8, bitrate_switch=self.fd)
            for attempt in range(50):
                try:
                    self.bus.send(msg, timeout=0.1)
                    break
                except can.CanOperationError as exc:
                    # ENOBUFS: the TX queue is full (vcan has no flow control); back off briefly
                    if getattr(exc, "error_code", None) != errno.ENOBUFS or attempt == 49:
                        raise LinkError(f"{self.spec}: send failed: {exc}") from None
                    time.sleep(0.0005)

    def _recv(self, timeout: float | None) -> Frame | None:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            msg = self.bus.recv(timeout=left)
            if msg is None:
                return None
            if not (msg.is_error_frame or msg.is_remote_frame):
                return msg.arbitration_id, bytes(msg.data)
            if deadline is not None and time.monotonic() >= deadline:
                return None

    def _close(self) -> None:
        self.bus.shutdown()


def _why(exc: BaseException, channel: str) -> str:
    code = getattr(exc, "errno", None) or getattr(exc, "error_code", None)
    if code == errno.ENODEV:
        return (f"no such interface {channel!r} (create it: ip link add dev {channel} type vcan; "
                f"ip link set up {channel}; or run inside `python3 -m hil.uml -- CMD`)")
    if code == errno.EAFNOSUPPORT:
        return "this kernel has no SocketCAN (run inside `python3 -m hil.uml -- CMD`)"
    return str(exc).splitlines()[0] if str(exc) else type(exc).__name__
