"""Device under test: the STM32 firmware image in qemu-system-arm (processor in the loop).

USART1 is QEMU's serial 0, served on a free TCP port with nodelay (QEMU sends every byte
as its own segment: without TCP_NODELAY on both ends a round trip costs ~45 ms).
``QemuDut(elf, board).start()`` boots the image, ``connect()`` returns a pyserial
``socket://`` port with TCP_NODELAY set and waits for the firmware's periodic STATUS (the
start-up sync), ``stop()`` kills QEMU. ``launch()`` is the context manager for
hil/commands/run.py: builds the image from a law folder and yields ``serial:socket://...``.
"""
from __future__ import annotations

import contextlib
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from codegen.firmware import BOARDS
from host.errors import UserError

#: QEMU machine per board, from the one board table (codegen/firmware.py BOARDS).
MACHINES = {name: b.qemu_machine for name, b in BOARDS.items() if b.qemu_machine}
SYNC_TIMEOUT_S = 5.0


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def qemu_binary() -> str:
    exe = shutil.which("qemu-system-arm")
    if exe is None:
        raise UserError("qemu-system-arm not found: install the Debian package qemu-system-arm")
    return exe


class QemuDut:
    def __init__(self, elf, board: str = "f405", icount: bool = False):
        if board not in MACHINES:
            hint = " (the F103 has no QEMU machine: use f100 for Cortex-M3 PIL)" if board == "f103" else ""
            raise UserError(f"board {board!r} cannot run in QEMU{hint}; choose {', '.join(MACHINES)}")
        self.elf = Path(elf)
        if not self.elf.is_file():
            raise UserError(f"firmware image {self.elf} not found: build it with codegen.firmware.build_stm32")
        self.board, self.machine, self.icount = board, MACHINES[board], icount
        self.proc: subprocess.Popen | None = None
        self.port: int | None = None
        self._ser = None

    def start(self, tries: int = 3) -> int:
        """Boots QEMU; returns the TCP port of USART1."""
        exe = qemu_binary()
        for _ in range(tries):  # a free port can be taken between probing and QEMU's bind
            port = free_port()
            cmd = [exe, "-M", self.machine, "-display", "none", "-monitor", "none", "-nodefaults",
                   "-serial", f"tcp:127.0.0.1:{port},server=on,wait=off,nodelay=on",
                   "-kernel", str(self.elf)]
            if self.icount:
                cmd[1:1] = ["-icount", "shift=0,align=off,sleep=off"]
            proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
            if self._wait_listening(proc, port):
                self.proc, self.port = proc, port
                return port
            err = self._reap(proc)
            if "in use" not in err:
                raise UserError(f"qemu-system-arm -M {self.machine} failed: {err or 'exited'}")
        raise UserError("qemu-system-arm: no free TCP port after retries")

    @staticmethod
    def _wait_listening(proc, port, timeout=5.0) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if proc.poll() is not None:
                return False
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    return True  # QEMU keeps serving: this probe connection just closes
            time.sleep(0.02)
        return False

    @staticmethod
    def _reap(proc) -> str:
        if proc.poll() is None:
            proc.kill()
        _, err = proc.communicate(timeout=5)
        lines = (err or "").strip().splitlines()
        return lines[-1] if lines else ""

    @property
    def url(self) -> str:
        if self.port is None:
            raise UserError("QEMU DUT not started")
        return f"socket://127.0.0.1:{self.port}"

    def connect(self, sync: bool = True, timeout: float = 0.01):
        """pyserial port on USART1 with TCP_NODELAY; with sync, waits for a valid packet."""
        import serial

        ser = serial.serial_for_url(self.url, timeout=timeout)
        sock = getattr(ser, "_socket", None)
        if sock is not None:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        if sync:
            self._sync(ser)
        self._ser = ser
        return ser

    def _sync(self, ser) -> None:
        """Start-up sync: the first bytes after connecting may be a partial packet; wait
        for one whole valid packet (the STATUS sent every 100 ticks) and retry until then.
        Changes no firmware state."""
        from hil.framing import FramingError, decode_packet

        buf, end = bytearray(), time.monotonic() + SYNC_TIMEOUT_S
        while time.monotonic() < end:
            if self.proc is None or self.proc.poll() is not None:
                raise UserError(f"QEMU exited during start-up: {self._reap(self.proc) if self.proc else ''}")
            buf += ser.read(ser.in_waiting or 1)
            while b"\x00" in buf:
                i = buf.index(0)
                body, buf = bytes(buf[:i]), buf[i + 1:]
                if not body:
                    continue
                try:
                    decode_packet(body)
                except FramingError:
                    continue
                return
        raise UserError(f"QEMU {self.machine}: no valid packet from the firmware within {SYNC_TIMEOUT_S} s")

    def disconnect(self) -> None:
        if self._ser is not None:
            with contextlib.suppress(Exception):
                self._ser.close()
            self._ser = None

    def stop(self) -> None:
        self.disconnect()
        if self.proc is not None:
            p, self.proc = self.proc, None
            if p.poll() is None:
                p.kill()
            with contextlib.suppress(Exception):
                p.communicate(timeout=5)
        self.port = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()


# QEMU hands serial bytes to the guest one at a time (~50 us each, more under load), so a
# 60-byte request reaches the firmware 3-50 ms after it was sent, with a jitter of the same
# order. A firmware built with the robot's 20 ms TIMEOUT then really does time out now and
# then in the emulator. Images built here for QEMU get this longer timeout instead.
QEMU_TIMEOUT_MS = 250.0


def _warn_short_timeout(law: Path) -> None:
    from codegen.manifest import read_manifest

    timeout = read_manifest(law, what="law folder").timeout_ms
    if timeout < QEMU_TIMEOUT_MS:
        print(f"hil: warning: {law} was built with a {timeout:g} ms TIMEOUT; QEMU's serial link delays requests "
              f"by up to tens of ms, so expect TIMEOUT faults (generate with limits.timeout_ms >= {QEMU_TIMEOUT_MS:g})",
              file=sys.stderr)


@contextlib.contextmanager
def launch(link: str | None = None, law_dir=None, config=None, board: str = "f405"):
    """Build the STM32 image for ``law_dir`` and boot it in QEMU; yields a hil link spec."""
    from codegen.firmware import build_stm32
    from hil.dut_host import _law_dir_or_generate

    if link and link not in ("serial", "tcp"):
        raise UserError(f"--dut qemu speaks only serial over TCP (no CAN model in QEMU); drop --link {link}")
    tmp = Path(tempfile.mkdtemp(prefix="uprise-dut-qemu-"))
    try:
        if law_dir is None and config is not None and config.limits.timeout_ms < QEMU_TIMEOUT_MS:
            config = config.replace(limits={"timeout_ms": QEMU_TIMEOUT_MS})
        law = _law_dir_or_generate(law_dir, config, tmp)
        _warn_short_timeout(law)
        rep = build_stm32(law, tmp / "build", board=board)
        with QemuDut(rep.elf, board) as dut:
            dut.start()
            dut.connect(sync=True)  # proves the image boots and talks
            dut.disconnect()        # QEMU serves one client: the harness connects next
            yield f"serial:{dut.url}"
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
