"""Device under test: the firmware's Linux host port (firmware/hostport) as a process.

``HostDut(exe).start(link)`` runs ``uprise-fw-host`` on a pty (``link="pty"``, the
default) or a SocketCAN interface (``link="socketcan:vcan0"`` or ``"can0"``; a ``,fd``
suffix, ``"socketcan:vcan0,fd"``, or ``fd=True`` starts it with ``--fd``: CAN FD frames,
one STATE_FD per step) and returns what the harness needs: ``{"pty": "/dev/pts/N"}`` or
``{"can": "vcan0", "fd": bool}``, plus the link spec for hil.links.parse_link under
``"spec"`` (with ``,fd`` when FD, so the harness opens an FD socket too). ``launch()`` is the context manager
hil/commands/run.py uses: it builds the host port from a law folder and yields the spec.
"""
from __future__ import annotations

import contextlib
import os
import select
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path

from host.errors import UserError

START_TIMEOUT_S = 5.0


class HostDut:
    def __init__(self, exe: str | os.PathLike):
        self.exe = Path(exe)
        if not self.exe.is_file() or not os.access(self.exe, os.X_OK):
            raise UserError(f"host-port firmware {self.exe} not found: build it with "
                            f"codegen.firmware.build_hostport(LAW_DIR, OUT_DIR)")
        self.proc: subprocess.Popen | None = None
        self.info: dict = {}

    def start(self, link: str | None = "pty", fd: bool = False, rt: tuple[int, int | None] | None = None) -> dict:
        """Start the host port on ``link``; ``rt=(priority, cpu)`` runs it under SCHED_FIFO
        (pinned to ``cpu`` unless None), as the firmware's control loop on an MCU runs first."""
        if self.proc is not None:
            raise UserError("host DUT already running")
        link = link or "pty"
        if link.endswith(",fd"):
            link, fd = link[:-3], True
        if link in ("pty", "serial:pty"):
            args, want = ["--pty"], "PTY"
        elif link.startswith("serial:pty@"):
            raise UserError(f"bad host DUT link {link!r}: a pty has no baud rate; use serial:pty")
        elif link.startswith("serial:"):
            if "@" in link:
                raise UserError(f"bad host DUT link {link!r}: the host port takes no baud rate (it opens "
                                f"the tty raw at 115200); use serial:PATH")
            if not link.partition(":")[2]:
                raise UserError(f"bad host DUT link {link!r}: use pty, serial:PATH or socketcan:IFACE")
            args, want = ["--serial", link.partition(":")[2]], "SERIAL"
        else:
            iface = link.partition(":")[2] if link.startswith("socketcan:") else link
            if not iface or "/" in iface or ":" in iface:
                raise UserError(f"bad host DUT link {link!r}: use pty, serial:PATH or socketcan:IFACE")
            args, want = ["--can", iface, *(["--fd"] if fd else [])], "CAN"
        if fd and want != "CAN":
            raise UserError(f"host DUT link {link!r}: CAN FD needs a CAN link (socketcan:IFACE,fd)")
        self.proc = subprocess.Popen([str(self.exe), *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, bufsize=1)
        if rt is not None:
            self._realtime(*rt)
        line = self._first_line()
        if not line.startswith(want + " "):
            err = self._stop_and_stderr()
            raise UserError(f"host DUT did not start: {err or line or 'no output'}")
        value = line.split(" ", 1)[1].strip()
        if want == "PTY":
            self.info = {"pty": value, "spec": f"serial:{value}"}
        elif want == "SERIAL":
            self.info = {"serial": value, "spec": f"serial:{value}"}
        else:
            iface, _, mode = value.partition(" ")
            is_fd = mode == "fd"
            self.info = {"can": iface, "fd": is_fd, "spec": f"socketcan:{iface}" + (",fd" if is_fd else "")}
        return self.info

    def _realtime(self, priority: int, cpu: int | None) -> None:
        import sys

        assert self.proc is not None
        refused = []
        try:
            os.sched_setscheduler(self.proc.pid, os.SCHED_FIFO, os.sched_param(priority))
        except OSError:
            refused.append(f"SCHED_FIFO {priority}")
        if cpu is not None:
            try:
                os.sched_setaffinity(self.proc.pid, {cpu})
            except OSError:
                refused.append(f"CPU {cpu}")
        if refused:
            print(f"hil run: warning: real-time set-up of the host DUT refused ({', '.join(refused)})",
                  file=sys.stderr)

    def _first_line(self) -> str:
        assert self.proc is not None and self.proc.stdout is not None
        ready, _, _ = select.select([self.proc.stdout], [], [], START_TIMEOUT_S)
        return self.proc.stdout.readline().strip() if ready else ""

    def _stop_and_stderr(self) -> str:
        assert self.proc is not None
        if self.proc.poll() is None:
            self.proc.kill()
        _, err = self.proc.communicate(timeout=5)
        self.proc = None
        return (err or "").strip().splitlines()[-1] if (err or "").strip() else ""

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self) -> int | None:
        """SIGTERM (the firmware exits cleanly), then SIGKILL after 2 s. Returns the exit code."""
        if self.proc is None:
            return None
        p, self.proc = self.proc, None
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout=2)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for f in (p.stdout, p.stderr):
            if f:
                f.close()
        return p.returncode

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()


def _law_dir_or_generate(law_dir, config, tmp: Path) -> Path:
    if law_dir:
        return Path(law_dir)
    try:
        from codegen import generate  # type: ignore[attr-defined]
    except ImportError:
        raise UserError("the firmware DUT needs a generated law: pass --law DIR "
                        "(from `codegen generate --out DIR`)") from None
    out = tmp / "law"
    if config is None:
        raise UserError("the firmware DUT needs a generated law: pass --law DIR or a configuration")
    generate.generate(config, out)
    return out


@contextlib.contextmanager
def launch(link: str | None = None, law_dir=None, config=None, fd: bool = False, rt=None):
    """Build the host port for ``law_dir`` and run it; yields a hil link spec.
    ``rt=(priority, cpu)``: run it under SCHED_FIFO (see HostDut.start).

    CAN FD: ``link="socketcan:vcan0,fd"`` or ``fd=True``; the yielded spec ends in ``,fd``."""
    with launch_controlled(link, law_dir, config, fd, rt) as (spec, _control):
        yield spec


@contextlib.contextmanager
def launch_controlled(link: str | None = None, law_dir=None, config=None, fd: bool = False, rt=None):
    """Like launch(), yielding (spec, control): ``control.kill()`` SIGKILLs the device,
    ``control.start()`` starts a fresh one and returns its link spec (hil/inject.py: kill)."""
    from codegen.firmware import build_hostport
    from hil.inject import DeviceControl

    tmp = Path(tempfile.mkdtemp(prefix="uprise-dut-host-"))
    try:
        law = _law_dir_or_generate(law_dir, config, tmp)
        exe = build_hostport(law, tmp / "build")
        with HostDut(exe) as dut:
            def start() -> str:
                info = dut.start(link or "pty", fd=fd, rt=rt)
                time.sleep(0.05)  # the boot STATUS is written before the harness opens the pty
                return info["spec"]

            def kill() -> None:
                p, dut.proc = dut.proc, None
                if p is not None:
                    p.kill()
                    p.wait()
                    for f in (p.stdout, p.stderr):
                        if f:
                            f.close()

            yield start(), DeviceControl(kill, start)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
