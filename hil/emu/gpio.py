"""GPIO ports and the F1 AFIO: configuration accepted and recorded, reset values from the manuals.

F4: RM0090 s.8.4 (MODER reset 0xA8000000 port A, 0x00000280 port B; OSPEEDR 0x000000C0 port B;
PUPDR 0x64000000 port A, 0x00000100 port B; others 0).
F1: RM0008 s.9.2 (CRL/CRH reset 0x44444444: floating inputs), s.9.4 (AFIO, reset 0).
``pin_mode(port, pin)`` answers what the USART/CAN models ask before they drive a pin: a
peripheral whose pins are not in alternate-function mode never reaches the wire.
"""
from __future__ import annotations

from .periph import RecordingBlock

F4_PORT_RESET = {
    "A": {0x00: 0xA8000000, 0x08: 0x00000000, 0x0C: 0x64000000},
    "B": {0x00: 0x00000280, 0x08: 0x000000C0, 0x0C: 0x00000100},
}


class GpioF4(RecordingBlock):
    regs = {0x00: "MODER", 0x04: "OTYPER", 0x08: "OSPEEDR", 0x0C: "PUPDR", 0x10: "IDR", 0x14: "ODR",
            0x18: "BSRR", 0x1C: "LCKR", 0x20: "AFRL", 0x24: "AFRH"}
    writable = {0x00: 0xFFFFFFFF, 0x04: 0xFFFF, 0x08: 0xFFFFFFFF, 0x0C: 0xFFFFFFFF, 0x14: 0xFFFF,
                0x20: 0xFFFFFFFF, 0x24: 0xFFFFFFFF}

    def __init__(self, machine, base: int, port: str):
        self.port = port
        self.name = f"GPIO{port}"
        r = {0x00: 0, 0x04: 0, 0x08: 0, 0x0C: 0, 0x10: 0, 0x14: 0, 0x1C: 0, 0x20: 0, 0x24: 0}
        r.update(F4_PORT_RESET.get(port, {}))
        self.reset_values = r
        super().__init__(machine, base)

    def write(self, off: int, size: int, value: int) -> None:
        if off == 0x18:                      # BSRR: set/reset ODR bits atomically
            self.check_width(off, size)
            self.values[0x14] = (self.values[0x14] | (value & 0xFFFF)) & ~(value >> 16)
            return
        if off == 0x1C:
            raise self.unmodelled(off, "write to (pin locking) ")
        super().write(off, size, value)

    def pin_af(self, pin: int) -> int | None:
        """Alternate function number of ``pin``, or None if it is not in AF mode."""
        if (self.values[0x00] >> (2 * pin)) & 3 != 2:
            return None
        reg = 0x20 if pin < 8 else 0x24
        return (self.values[reg] >> (4 * (pin % 8))) & 0xF


class GpioF1(RecordingBlock):
    regs = {0x00: "CRL", 0x04: "CRH", 0x08: "IDR", 0x0C: "ODR", 0x10: "BSRR", 0x14: "BRR", 0x18: "LCKR"}
    writable = {0x00: 0xFFFFFFFF, 0x04: 0xFFFFFFFF, 0x0C: 0xFFFF}
    reset_values = {0x00: 0x44444444, 0x04: 0x44444444, 0x08: 0, 0x0C: 0, 0x18: 0}

    def __init__(self, machine, base: int, port: str):
        self.port = port
        self.name = f"GPIO{port}"
        super().__init__(machine, base)

    def write(self, off: int, size: int, value: int) -> None:
        if off == 0x10:
            self.check_width(off, size)
            self.values[0x0C] = (self.values[0x0C] | (value & 0xFFFF)) & ~(value >> 16)
            return
        if off == 0x14:
            self.check_width(off, size)
            self.values[0x0C] &= ~(value & 0xFFFF)
            return
        super().write(off, size, value)

    def nibble(self, pin: int) -> int:
        reg = 0x00 if pin < 8 else 0x04
        return (self.values[reg] >> (4 * (pin % 8))) & 0xF

    def pin_af_output(self, pin: int) -> bool:
        """CNF = 10/11 (alternate function push-pull/open-drain) with MODE != 00 (RM0008 s.9.2.2)."""
        n = self.nibble(pin)
        return (n & 3) != 0 and (n >> 2) in (2, 3)

    def pin_input(self, pin: int) -> bool:
        return (self.nibble(pin) & 3) == 0


class Afio(RecordingBlock):
    name = "AFIO"
    regs = {0x00: "EVCR", 0x04: "MAPR", 0x08: "EXTICR1", 0x0C: "EXTICR2", 0x10: "EXTICR3", 0x14: "EXTICR4",
            0x1C: "MAPR2"}
    reset_values = {0x00: 0, 0x04: 0, 0x08: 0, 0x0C: 0, 0x10: 0, 0x14: 0, 0x1C: 0}
    writable = {0x00: 0xFF, 0x04: 0x071FFFFF, 0x08: 0xFFFF, 0x0C: 0xFFFF, 0x10: 0xFFFF, 0x14: 0xFFFF,
                0x1C: 0x7E0}

    def can_remap(self) -> int:
        return (self.values[0x04] >> 13) & 3
