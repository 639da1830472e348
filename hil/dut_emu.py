"""Device under test: the STM32 firmware ELF in the instruction-level emulator (hil/emu).

``EmuDut(elf, board).start(link)`` loads the image that ``codegen build --target stm32
--board B`` writes into hil.emu.Machine, attaches USART1 to a pty (``link`` None, "serial"
or "serial:pty") or bxCAN to a python-can bus ("socketcan:vcan0", "virtual:NAME",
"can:INTERFACE:CHANNEL"), boots it and runs it in a thread; returns the hil link spec.
``profile()`` gives the per-step cycle figures, the stack high-water mark and what went
wrong (resets, faults, driver errors); ``stop()`` ends the thread and re-raises an
emulator error (an unmodelled register, a driver breaking a rule of the manual) as a
one-line UserError. ``launch()`` is the context manager hil/commands/run.py uses.
"""
from __future__ import annotations

import contextlib
import shutil
import tempfile
from pathlib import Path

from host.errors import UserError

BOARDS = ("f405", "f103", "f100")


class EmuSpec(str):
    """A link spec that also carries the device's profile (read by hil run for --json)."""

    profile = None


class EmuDut:
    def __init__(self, elf, board: str = "f405", control_hz: float = 1000.0, strict: bool = True,
                 fast: bool | None = None):
        from hil.emu import EmuSession, Machine

        if board not in BOARDS:
            raise UserError(f"--dut emu: unknown board {board!r}; choose {', '.join(BOARDS)}")
        self.elf = Path(elf)
        if not self.elf.is_file():
            raise UserError(f"firmware image {self.elf} not found: build it with codegen build --target stm32")
        self.board = board
        self.machine = Machine(self.elf, board, strict=strict, fast=fast)
        self.session = EmuSession(self.machine, control_hz)
        self.spec: str | None = None

    def start(self, link: str | None = None) -> str:
        link = link or "serial"
        if link.endswith(",fd"):
            raise UserError(f"--dut emu: bxCAN is a classic CAN controller (no CAN FD): drop ',fd' from {link!r}")
        if link in ("serial", "serial:pty", "pty"):
            path = self.session.attach_pty()
            self.spec = f"serial:{path}"
        else:
            kind, _, rest = link.partition(":")
            if kind in ("socketcan", "virtual") and rest:
                interface, channel = kind, rest
            elif kind == "can" and ":" in rest:
                interface, channel = rest.split(":", 1)
            else:
                raise UserError(f"--dut emu: bad link {link!r}: use serial (a pty), socketcan:IFACE or virtual:NAME")
            if not self.machine.spec.has_can:
                raise UserError(f"--dut emu: the {self.board} has no CAN controller (value line): use --link serial")
            self.session.attach_can(interface, channel)
            self.spec = link
        self.session.start()
        return self.spec

    def profile(self) -> dict:
        """The profile, taken in the emulator thread (unicorn is not thread-safe)."""
        if self.session.alive():
            return self.session.call(lambda _m: self.session.profile())
        return self.session.profile()

    def check(self) -> None:
        err = self.session.error
        if err is not None:
            self.session.error = None
            if isinstance(err, UserError):
                raise UserError(f"--dut emu ({self.board}): {err}") from None
            raise err

    def stop(self) -> None:
        self.session.stop()
        self.check()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()


def _control_hz(law: Path, config) -> float:
    """The control rate the image was built for (its manifest), else the configuration's."""
    from codegen.manifest import read_manifest

    if (Path(law) / "manifest.json").exists():
        return read_manifest(law, what="law folder").control_hz
    return float(config.rate.control_hz) if config is not None else 1000.0


@contextlib.contextmanager
def launch(link: str | None = None, law_dir=None, config=None, board: str = "f405"):
    """Build the STM32 image for ``law_dir`` and run it in the emulator; yields an EmuSpec."""
    from codegen.firmware import build_stm32
    from hil.dut_host import _law_dir_or_generate

    tmp = Path(tempfile.mkdtemp(prefix="uprise-dut-emu-"))
    try:
        law = _law_dir_or_generate(law_dir, config, tmp)
        rep = build_stm32(law, tmp / "build", board=board)
        hz = _control_hz(law, config)
        with EmuDut(rep.elf, board, control_hz=hz) as dut:
            spec = EmuSpec(dut.start(link))
            spec.profile = dut.profile
            spec.report = rep
            yield spec
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def profile_lines(p: dict) -> list[str]:
    """The emulator's figures for the run summary (stdout)."""
    def c(name):
        v = p.get(f"{name}_cycles")
        return "n/a" if not v else f"mean {v['mean']:.0f} max {v['max']}"

    lines = [f"  emulator ({p['board']}, {p['sysclk_hz'] / 1e6:g} MHz): cycles per step: ISR {c('isr')}, "
             f"law {c('law')}, busy {c('busy')}; stack high water {p['stack_high_water_bytes']} of "
             f"{p['stack_region_bytes']} B free for the stack (_sstack.._estack)"]
    if p.get("latency_us"):
        lines.append(f"  emulator: COMMIT -> TORQUE on the wire p50 {p['latency_us']['p50']} us, "
                     f"max {p['latency_us']['max']} us (emulated time)")
    for key in ("resets", "faults", "violations"):
        if p.get(key):
            lines.append(f"  emulator {key}: {', '.join(map(str, p[key][:5]))}")
    return lines
