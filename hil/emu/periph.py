"""Base class of the register models, and the loud error for anything not modelled."""
from __future__ import annotations

from host.errors import UserError


class EmuError(UserError):
    """The firmware did something the models do not cover (or a driver broke a rule of the
    manual): a one-line error naming the address, the peripheral and the register."""


class Peripheral:
    """A block of registers at ``base`` (``size`` bytes). Subclasses fill ``regs``: offset ->
    name, implement ``read``/``write`` and ``reset``; ``next_at`` (absolute core cycle or
    None) asks the machine to call ``on_time(now)`` then."""

    name = "?"
    size = 0x400
    regs: dict[int, str] = {}
    widths = (4,)              # access widths the block accepts (bytes)

    def __init__(self, machine, base: int):
        self.m = machine
        self.base = base
        self.next_at: int | None = None
        self.reset()

    # -- helpers for subclasses -----------------------------------------------------
    def reg_name(self, off: int) -> str:
        return self.regs.get(off, f"+0x{off:03x}")

    def unmodelled(self, off: int, what: str = "access to") -> EmuError:
        return EmuError(f"{what} unmodelled register {self.name}.{self.reg_name(off)} at "
                        f"0x{self.base + off:08x} (pc 0x{self.m.pc_hint():08x})")

    def violation(self, off: int, rule: str) -> None:
        """A driver broke a rule of the manual (silicon would silently misbehave)."""
        self.m.violation(f"{self.name}.{self.reg_name(off)} at 0x{self.base + off:08x}: {rule}")

    def check_width(self, off: int, size: int) -> None:
        if size not in self.widths:
            raise EmuError(f"{size}-byte access to {self.name}.{self.reg_name(off)} at 0x{self.base + off:08x}: "
                           f"the model accepts {'/'.join(map(str, self.widths))}-byte accesses "
                           f"(pc 0x{self.m.pc_hint():08x})")

    # -- interface ------------------------------------------------------------------
    def reset(self) -> None:
        pass

    def read(self, off: int, size: int) -> int:
        raise self.unmodelled(off, "read of")

    def write(self, off: int, size: int, value: int) -> None:
        raise self.unmodelled(off, "write to")

    def on_time(self, now: int) -> None:
        self.next_at = None


class RecordingBlock(Peripheral):
    """Registers that the firmware configures and the models only record (GPIO, AFIO):
    reset values from the manual, read back what was written; ``log`` keeps the writes."""

    reset_values: dict[int, int] = {}
    writable: dict[int, int] = {}    # offset -> mask of writable bits

    def reset(self) -> None:
        self.values = dict(self.reset_values)
        self.log: list[tuple[str, int]] = []

    def read(self, off: int, size: int) -> int:
        self.check_width(off, size)
        if off not in self.values:
            raise self.unmodelled(off, "read of")
        return self.values[off]

    def write(self, off: int, size: int, value: int) -> None:
        self.check_width(off, size)
        if off not in self.writable:
            raise self.unmodelled(off, "write to")
        mask = self.writable[off]
        self.values[off] = (self.values[off] & ~mask) | (value & mask)
        self.log.append((self.reg_name(off), self.values[off]))
