"""What the emulator knows of each part: memories, core, clocks, interrupt numbers, bases.

Numbers are from the reference manuals (memory maps, vector tables) and the datasheets
(memory sizes, LSI/HSI frequencies); the section is given beside each value.
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class BoardSpec:
    name: str
    core: str                 # "m3" | "m4"
    cpuid: int                # SCB CPUID (PM0056 / PM0214 s.4.4.1)
    flash_size: int
    ram_size: int
    num_irqs: int
    family: str               # "f1" | "f4": RCC/GPIO layout
    usart1_base: int
    usart1_irq: int
    has_can: bool
    can_filter_banks: int     # RM0090 s.32.7.4: 28 (shared CAN1/CAN2); RM0008 s.24.7.4: 14
    hsi_hz: int
    hse_hz: int               # the crystal of the modelled board
    lsi_hz: int               # IWDG clock, typical (datasheet)
    fp: bool                  # has the single-precision FPU


BOARDS = {
    # RM0090 s.2.3 (memory map), s.12.2 table 61 (vectors); DS8626 (LSI 32 kHz typ.)
    "f405": BoardSpec("f405", "m4", 0x410FC241, 1024 * 1024, 128 * 1024, 82, "f4",
                      0x40011000, 37, True, 28, 16_000_000, 8_000_000, 32_000, True),
    # RM0008 s.3.3, s.10.1.2 table 63; DS5319 (LSI 40 kHz typ.)
    "f103": BoardSpec("f103", "m3", 0x411FC231, 64 * 1024, 20 * 1024, 43, "f1",
                      0x40013800, 37, True, 14, 8_000_000, 8_000_000, 40_000, False),
    # RM0041 s.2.3, s.8.1.2 table 53; DS6517 (LSI 40 kHz typ.)
    "f100": BoardSpec("f100", "m3", 0x411FC231, 128 * 1024, 8 * 1024, 56, "f1",
                      0x40013800, 37, False, 0, 8_000_000, 8_000_000, 40_000, False),
}

# CAN interrupt numbers (RM0090 table 61 and RM0008 table 63: the same positions)
CAN_TX_IRQ, CAN_RX0_IRQ, CAN_RX1_IRQ, CAN_SCE_IRQ = 19, 20, 21, 22
CAN1_BASE = 0x40006400
IWDG_BASE = 0x40003000
