"""Reset and clock control, flash interface and power control: readiness bits and the clock tree.

F405: RM0090 (rev 19) s.7.3 (RCC registers), s.3.9 (FLASH_ACR), s.5.4 (PWR).
F103/F100: RM0008 (rev 21) s.7.3, s.3.3.3 (FLASH_ACR); RM0041 s.6.3 (value line, same offsets).
Start-up times are the datasheets' typical values (DS8626 / DS5319 / DS6517: HSE 2 ms,
PLL lock 100 us on F4, 200 us on F1). The model computes SYSCLK, HCLK, PCLK1 and PCLK2 from
the registers, so the emulated time follows the clock tree the firmware really set up, and
flags what silicon would not survive: a PLL outside its VCO range, a bus above its maximum,
too few flash wait states for the clock (RM0090 table 10, RM0008 s.3.3.3).
"""
from __future__ import annotations

from .periph import EmuError, Peripheral

HSE_STARTUP_S = 2e-3


class _RccBase(Peripheral):
    name = "RCC"
    pll_lock_s = 100e-6
    csr_off = 0x74
    sysclk_max = 168_000_000
    pclk1_max = 42_000_000
    pclk2_max = 84_000_000

    def __init__(self, machine, base: int, hse_present: bool = True):
        self.hse_present = hse_present
        # after power-on: PORRSTF | PINRSTF (| BORRSTF on F4): RM0090 s.7.3.21 0x0E000000, RM0008 s.7.3.10 0x0C000000
        self.csr_flags = 0x0E000000 if machine.spec.family == "f4" else 0x0C000000
        super().__init__(machine, base)

    def system_reset(self, cause_flag: int) -> None:
        """Reset flags survive a system reset and say why (RCC_CSR); everything else resets."""
        self.csr_flags |= cause_flag | (1 << 26)  # PINRSTF: the reset pin follows any internal reset
        self.reset()

    def _schedule(self) -> None:
        t = [x for x in (self.hse_at, self.pll_at) if x is not None]
        self.next_at = min(t) if t else None
        self.m.timer_changed(self)

    def on_time(self, now: int) -> None:
        if self.hse_at is not None and now >= self.hse_at:
            self.hse_at = None
            self.cr |= 1 << 17                  # HSERDY
        if self.pll_at is not None and now >= self.pll_at:
            if self.pll_src_ready():
                self.pll_at = None
                self.cr |= 1 << 25              # PLLRDY
            else:
                self.pll_at = now + self.m.cycles(self.pll_lock_s)
        self._schedule()

    def _write_cr(self, value: int, writable: int) -> None:
        now = self.m.cyc
        old = self.cr
        self.cr = (self.cr & ~writable) | (value & writable)
        if (value >> 16) & 1 and not (old >> 16) & 1 and self.hse_present:
            self.hse_at = now + self.m.cycles(HSE_STARTUP_S)
        if not (value >> 16) & 1:
            self.cr &= ~(1 << 17)
            self.hse_at = None
        if (value >> 24) & 1 and not (old >> 24) & 1:
            self.check_pll()
            self.pll_at = now + self.m.cycles(self.pll_lock_s)
        if not (value >> 24) & 1:
            if self.sws() == 2:
                raise EmuError("RCC_CR.PLLON cleared while the PLL clocks the system (RM0090 s.7.3.1 / RM0008 s.7.3.1: "
                               "cannot be reset while used as system clock)")
            self.cr &= ~(1 << 25)
            self.pll_at = None
        if not value & 1 and self.sws() == 0:
            self.cr |= 1                         # HSION is forced while HSI is the system clock
        self._schedule()

    def sws(self) -> int:
        return (self.cfgr >> 2) & 3

    def _switch(self, sw: int) -> None:
        ready = {0: bool(self.cr & 2), 1: bool(self.cr & (1 << 17)), 2: bool(self.cr & (1 << 25))}.get(sw, False)
        if ready:
            self.cfgr = (self.cfgr & ~0xC) | (sw << 2)
            self.check_tree()
            self.m.set_clock(self.sysclk_hz())

    # -- derived clocks -----------------------------------------------------------------
    def sysclk_hz(self) -> int:
        sws = self.sws()
        if sws == 0:
            return self.m.spec.hsi_hz
        if sws == 1:
            return self.m.spec.hse_hz
        return self.pll_hz()

    def hclk_hz(self) -> int:
        hpre = (self.cfgr >> 4) & 0xF
        div = 1 if hpre < 8 else (2, 4, 8, 16, 64, 128, 256, 512)[hpre - 8]
        return self.sysclk_hz() // div

    def _apb_div(self, field: int) -> int:
        return 1 if field < 4 else (2, 4, 8, 16)[field - 4]

    def pclk1_hz(self) -> int:
        return self.hclk_hz() // self._apb_div(self.ppre1())

    def pclk2_hz(self) -> int:
        return self.hclk_hz() // self._apb_div(self.ppre2())

    def check_tree(self) -> None:
        if self.sysclk_hz() > self.sysclk_max:
            raise EmuError(f"SYSCLK {self.sysclk_hz() / 1e6:g} MHz is above the {self.m.spec.name}'s "
                           f"{self.sysclk_max / 1e6:g} MHz")
        for name, f, mx in (("PCLK1 (APB1)", self.pclk1_hz(), self.pclk1_max),
                            ("PCLK2 (APB2)", self.pclk2_hz(), self.pclk2_max)):
            if f > mx:
                raise EmuError(f"{name} {f / 1e6:g} MHz is above its {mx / 1e6:g} MHz maximum")
        need = self.m.flash.wait_states_needed(self.hclk_hz())
        if self.m.flash.latency() < need:
            raise EmuError(f"switching to {self.hclk_hz() / 1e6:g} MHz with FLASH_ACR.LATENCY = "
                           f"{self.m.flash.latency()}: the flash needs {need} wait states at this clock")

    def clock_enabled(self, reg: int, bit: int) -> bool:
        return bool(self.values[reg] >> bit & 1)


class RccF4(_RccBase):
    """RM0090 s.7.3."""
    regs = {0x00: "CR", 0x04: "PLLCFGR", 0x08: "CFGR", 0x0C: "CIR", 0x10: "AHB1RSTR", 0x14: "AHB2RSTR",
            0x20: "APB1RSTR", 0x24: "APB2RSTR", 0x30: "AHB1ENR", 0x34: "AHB2ENR", 0x38: "AHB3ENR",
            0x40: "APB1ENR", 0x44: "APB2ENR", 0x70: "BDCR", 0x74: "CSR"}
    RESET = {0x00: 0x00000083, 0x04: 0x24003010, 0x08: 0, 0x0C: 0, 0x10: 0, 0x14: 0, 0x20: 0, 0x24: 0,
             0x30: 0x00100000, 0x34: 0, 0x38: 0, 0x40: 0, 0x44: 0, 0x70: 0}

    def reset(self) -> None:
        self.values = dict(self.RESET)
        self.cr = self.RESET[0x00]
        self.cfgr = 0
        self.hse_at = self.pll_at = None
        self.lsi = False
        self.next_at = None

    def ppre1(self) -> int:
        return (self.cfgr >> 10) & 7

    def ppre2(self) -> int:
        return (self.cfgr >> 13) & 7

    def pll_src_ready(self) -> bool:
        src_hse = self.values[0x04] >> 22 & 1
        return bool(self.cr & (1 << 17)) if src_hse else bool(self.cr & 2)

    def pll_hz(self) -> int:
        v = self.values[0x04]
        m, n, p = v & 0x3F, (v >> 6) & 0x1FF, 2 * (((v >> 16) & 3) + 1)
        src = self.m.spec.hse_hz if v >> 22 & 1 else self.m.spec.hsi_hz
        return src // m * n // p if m else 0

    def check_pll(self) -> None:
        """RM0090 s.7.3.2: VCO input 1..2 MHz (M), VCO output 100..432 MHz (N 50..432)."""
        v = self.values[0x04]
        m, n = v & 0x3F, (v >> 6) & 0x1FF
        src = self.m.spec.hse_hz if v >> 22 & 1 else self.m.spec.hsi_hz
        if m < 2 or not 1_000_000 <= src / m <= 2_000_000 or not 50 <= n <= 432 or not 100e6 <= src / m * n <= 432e6:
            raise EmuError(f"RCC_PLLCFGR 0x{v:08x}: PLL out of range (M={m}, N={n}, VCO in "
                           f"{src / max(m, 1) / 1e6:g} MHz, VCO out {src / max(m, 1) * n / 1e6:g} MHz; RM0090 s.7.3.2)")

    def read(self, off: int, size: int) -> int:
        self.check_width(off, size)
        if off == 0x00:
            return self.cr
        if off == 0x08:
            return self.cfgr
        if off == 0x74:
            return self.csr_flags | (0b11 if self.lsi else 0)
        if off in self.values:
            return self.values[off]
        raise self.unmodelled(off, "read of")

    def write(self, off: int, size: int, value: int) -> None:
        self.check_width(off, size)
        if off == 0x00:
            self._write_cr(value, 0x050D00F9)
        elif off == 0x04:
            if self.cr & (1 << 24):
                self.violation(off, "PLLCFGR written while the PLL is on (RM0090 s.7.3.2: only when PLL is disabled)")
            self.values[off] = value & 0x0F437FFF
        elif off == 0x08:
            self.cfgr = (self.cfgr & 0xC) | (value & ~0xC & 0xFFFFFFFF)
            self._switch(value & 3)
        elif off == 0x74:
            if value & (1 << 24):               # RMVF clears the reset flags
                self.csr_flags = 0
            self.lsi = bool(value & 1) or self.lsi
        elif off in self.values:
            self.values[off] = value
        else:
            raise self.unmodelled(off, "write to")


class RccF1(_RccBase):
    """RM0008 s.7.3 (and RM0041 s.6.3 for the F100: same layout, 24 MHz maximum)."""
    regs = {0x00: "CR", 0x04: "CFGR", 0x08: "CIR", 0x0C: "APB2RSTR", 0x10: "APB1RSTR", 0x14: "AHBENR",
            0x18: "APB2ENR", 0x1C: "APB1ENR", 0x20: "BDCR", 0x24: "CSR", 0x2C: "CFGR2"}
    RESET = {0x00: 0x00000083, 0x04: 0, 0x08: 0, 0x0C: 0, 0x10: 0, 0x14: 0x00000014, 0x18: 0, 0x1C: 0, 0x20: 0}
    pll_lock_s = 200e-6
    csr_off = 0x24

    def __init__(self, machine, base: int, hse_present: bool = True):
        if machine.spec.name == "f100":
            self.sysclk_max = self.pclk1_max = self.pclk2_max = 24_000_000
            self.RESET = {**self.RESET, 0x2C: 0}
        else:
            self.sysclk_max, self.pclk1_max, self.pclk2_max = 72_000_000, 36_000_000, 72_000_000
        super().__init__(machine, base, hse_present)

    def reset(self) -> None:
        self.values = dict(self.RESET)
        self.cr = self.RESET[0x00]
        self.cfgr = 0
        self.hse_at = self.pll_at = None
        self.lsi = False
        self.next_at = None

    def ppre1(self) -> int:
        return (self.cfgr >> 8) & 7

    def ppre2(self) -> int:
        return (self.cfgr >> 11) & 7

    def pll_src_ready(self) -> bool:
        return bool(self.cr & (1 << 17)) if self.cfgr >> 16 & 1 else bool(self.cr & 2)

    def pll_hz(self) -> int:
        mul = min(((self.cfgr >> 18) & 0xF) + 2, 16)
        if self.cfgr >> 16 & 1:
            src = self.m.spec.hse_hz // (2 if self.cfgr >> 17 & 1 else 1)
        else:
            src = self.m.spec.hsi_hz // 2
        return src * mul

    def check_pll(self) -> None:
        if self.pll_hz() > self.sysclk_max:
            raise EmuError(f"RCC_CFGR 0x{self.cfgr:08x}: PLL output {self.pll_hz() / 1e6:g} MHz is above the "
                           f"{self.m.spec.name}'s {self.sysclk_max / 1e6:g} MHz (RM0008 s.7.3.2)")

    def read(self, off: int, size: int) -> int:
        self.check_width(off, size)
        if off == 0x00:
            return self.cr
        if off == 0x04:
            return self.cfgr
        if off == 0x24:
            return self.csr_flags | (0b11 if self.lsi else 0)
        if off in self.values:
            return self.values[off]
        raise self.unmodelled(off, "read of")

    def write(self, off: int, size: int, value: int) -> None:
        self.check_width(off, size)
        if off == 0x00:
            self._write_cr(value, 0x010D00F9)
        elif off == 0x04:
            if self.cr & (1 << 24) and (value ^ self.cfgr) & 0x3F0000:
                self.violation(off, "PLLSRC/PLLXTPRE/PLLMUL written while the PLL is on (RM0008 s.7.3.2)")
            self.cfgr = (self.cfgr & 0xC) | (value & ~0xC & 0xFFFFFFFF)
            self._switch(value & 3)
        elif off == 0x24:
            if value & (1 << 24):
                self.csr_flags = 0
            self.lsi = bool(value & 1) or self.lsi
        elif off in self.values:
            self.values[off] = value
        else:
            raise self.unmodelled(off, "write to")


class Flash(Peripheral):
    """FLASH_ACR only (the firmware never programs flash): any other FLASH register is loud."""
    name = "FLASH"

    def __init__(self, machine, base: int):
        self.family = machine.spec.family
        self.value_line = machine.spec.name == "f100"
        super().__init__(machine, base)

    regs = {0x00: "ACR", 0x04: "KEYR", 0x08: "OPTKEYR", 0x0C: "SR", 0x10: "CR"}

    def reset(self) -> None:
        # RM0090 s.3.9.1: ACR reset 0x00000000; RM0008 s.3.3.3: 0x00000030 (prefetch on and enabled)
        self.acr = 0 if self.family == "f4" else 0x30

    def latency(self) -> int:
        return self.acr & 7

    def wait_states_needed(self, hclk: int) -> int:
        if self.family == "f4":      # RM0090 table 10, 2.7..3.6 V: one wait state per 30 MHz
            return max(0, -(-hclk // 30_000_000) - 1)
        if self.value_line:          # RM0041 s.3.3.3: no wait states at 24 MHz
            return 0
        return 0 if hclk <= 24_000_000 else 1 if hclk <= 48_000_000 else 2   # RM0008 s.3.3.3

    def read(self, off: int, size: int) -> int:
        self.check_width(off, size)
        if off == 0:
            return self.acr
        raise self.unmodelled(off, "read of")

    def write(self, off: int, size: int, value: int) -> None:
        self.check_width(off, size)
        if off != 0:
            raise self.unmodelled(off, "write to")
        if self.family == "f4":
            self.acr = value & 0x1F07 & ~0x1800      # ICRST/DCRST self-clear
        else:
            self.acr = (value & 0x1F) | (0x20 if value & 0x10 else 0)   # PRFTBS follows PRFTBE
        if self.latency() < self.wait_states_needed(self.m.rcc.hclk_hz()):
            raise EmuError(f"FLASH_ACR.LATENCY = {self.latency()} at HCLK {self.m.rcc.hclk_hz() / 1e6:g} MHz: "
                           f"needs {self.wait_states_needed(self.m.rcc.hclk_hz())} wait states")


class Pwr(Peripheral):
    """PWR_CR / PWR_CSR with their reset values (RM0090 s.5.4: CR 0x00004000 VOS, CSR 0;
    RM0008 s.5.4: CR 0, CSR 0). Recorded only: the firmware runs at the reset voltage scale."""
    name = "PWR"
    regs = {0x00: "CR", 0x04: "CSR"}

    def reset(self) -> None:
        self.cr = 0x00004000 if self.m.spec.family == "f4" else 0
        self.csr = 0

    def read(self, off: int, size: int) -> int:
        self.check_width(off, size)
        if off == 0:
            return self.cr
        if off == 4:
            return self.csr
        raise self.unmodelled(off, "read of")

    def write(self, off: int, size: int, value: int) -> None:
        self.check_width(off, size)
        if off == 0:
            self.cr = value & 0xFFFF
            return
        raise self.unmodelled(off, "write to")
