"""``--dut emu``: the STM32 firmware ELF instruction by instruction in unicorn, with register
models of its peripherals written from the reference manuals (docs/firmware.md "Emulator").

core.Machine (CPU, memory map, exceptions, time) · cycles.CycleModel · scs (SysTick, NVIC,
SCB) · rcc (RCC, FLASH, PWR) · gpio (GPIO, AFIO) · usart · bxcan · iwdg · session.EmuSession
(pty / python-can bridges, lockstep clock, per-step profile).
"""
from .core import Machine
from .periph import EmuError
from .session import EmuSession

__all__ = ["EmuError", "EmuSession", "Machine"]
