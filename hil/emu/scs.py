"""The Cortex-M System Control Space at 0xE000E000: SysTick, NVIC, SCB (and the FPU's CPACR/FPCCR).

Architecture: ARMv7-M ARM (DDI 0403E) B3.2 (SCB), B3.3 (SysTick), B3.4 (NVIC); the STM32
views with reset values: PM0056 (Cortex-M3, F1) and PM0214 (Cortex-M4, F4) chapter 4.
STM32 implements 4 priority bits (PM0056 s.4.3.7): the low nibble of every priority reads 0.

Exception state (pending set, active stack, priorities) lives here; hil/emu/core.py does the
stacking and unstacking.
"""
from __future__ import annotations

from .periph import EmuError, Peripheral

SYSTICK = 15
PENDSV = 14
SVCALL = 11
HARDFAULT, MEMMANAGE, BUSFAULT, USAGEFAULT, NMI = 3, 4, 5, 6, 2
AIRCR_VECTKEY = 0x05FA
PRIO_MASK = 0xF0


class SCS(Peripheral):
    name = "SCS"
    size = 0x1000
    widths = (1, 2, 4)
    regs = {0x004: "ICTR", 0x010: "SYST_CSR", 0x014: "SYST_RVR", 0x018: "SYST_CVR", 0x01C: "SYST_CALIB",
            0xD00: "CPUID", 0xD04: "ICSR", 0xD08: "VTOR", 0xD0C: "AIRCR", 0xD10: "SCR", 0xD14: "CCR",
            0xD18: "SHPR1", 0xD1C: "SHPR2", 0xD20: "SHPR3", 0xD24: "SHCSR", 0xD28: "CFSR", 0xD2C: "HFSR",
            0xD34: "MMFAR", 0xD38: "BFAR", 0xD88: "CPACR", 0xF00: "STIR", 0xF34: "FPCCR", 0xF38: "FPCAR",
            0xF3C: "FPDSCR"}
    for _i in range(16):
        regs[0x100 + 4 * _i] = f"NVIC_ISER{_i}"
        regs[0x180 + 4 * _i] = f"NVIC_ICER{_i}"
        regs[0x200 + 4 * _i] = f"NVIC_ISPR{_i}"
        regs[0x280 + 4 * _i] = f"NVIC_ICPR{_i}"
        regs[0x300 + 4 * _i] = f"NVIC_IABR{_i}"
    del _i

    def __init__(self, machine, base: int = 0xE000E000):
        self.spec = machine.spec
        super().__init__(machine, base)

    def reset(self) -> None:
        n = self.spec.num_irqs
        self.n_irqs = n
        self.enabled: set[int] = set()        # IRQ numbers (0-based)
        self.pending: set[int] = set()        # exception numbers
        self.active: list[int] = []           # exception numbers, innermost last
        self.lines: set[int] = set()          # asserted IRQ lines (level-sensitive)
        self.ipr = bytearray(n)
        self.shpr = bytearray(12)             # system handler priorities 4..15 (SHPR1..3 bytes)
        self.prigroup = 0
        self.scr = 0
        self.ccr = 0x00000200                 # STKALIGN=1 (PM0056/PM0214 s.4.4.8)
        self.shcsr_en = 0
        self.cfsr = 0
        self.hfsr = 0
        self.cpacr = 0
        self.fpccr = 0xC0000000               # ASPEN | LSPEN (PM0214 s.4.6.2)
        self.vtor = 0
        # SysTick (B3.3): disabled, CLKSOURCE reads 1 on STM32? PM0056/PM0214 s.4.5.1 give 0x00000000
        self.st_csr = 0
        self.st_rvr = 0
        self.st_cvr = 0
        self.st_countflag = 0
        self.st_zero_at: int | None = None    # core cycle at which the counter reaches 0 next
        self.st_div = 1
        self.next_at = None

    # -- priorities -------------------------------------------------------------------
    def priority(self, exc: int) -> int:
        if exc == NMI:
            return -2
        if exc == HARDFAULT:
            return -1
        if exc >= 16:
            return self.ipr[exc - 16]
        if 4 <= exc <= 15:
            return self.shpr[exc - 4]
        return 0

    def group(self, prio: int) -> int:
        if prio < 0:
            return prio
        return prio & ~((1 << (self.prigroup + 1)) - 1) & 0xFF

    def exec_priority(self, primask: int, basepri: int) -> int:
        p = 256
        for a in self.active:
            p = min(p, self.group(self.priority(a)))
        if basepri & PRIO_MASK:
            p = min(p, self.group(basepri & PRIO_MASK))
        if primask & 1:
            p = min(p, 0)
        return p

    def _ready(self, exc: int) -> bool:
        if exc >= 16:
            return (exc - 16) in self.enabled
        return True

    def highest_pending(self) -> int | None:
        best, key = None, None
        for e in self.pending:
            if not self._ready(e):
                continue
            k = (self.group(self.priority(e)), self.priority(e), e)
            if key is None or k < key:
                best, key = e, k
        return best

    # -- lines and pending --------------------------------------------------------------
    def set_line(self, irq: int, level: bool) -> None:
        """A peripheral's interrupt request (level-sensitive, B3.4.1)."""
        if level:
            if irq not in self.lines:
                self.lines.add(irq)
                self.pend(16 + irq)
        else:
            self.lines.discard(irq)

    def pend(self, exc: int) -> None:
        if exc not in self.pending:
            self.pending.add(exc)
            self.m.irq_changed()

    def on_entry(self, exc: int) -> None:
        self.pending.discard(exc)
        self.active.append(exc)

    def on_return(self) -> int:
        if not self.active:
            raise EmuError("exception return with no active exception")
        exc = self.active.pop()
        if exc >= 16 and (exc - 16) in self.lines:
            self.pending.add(exc)   # line still asserted: pending again (B3.4.1)
        return exc

    # -- SysTick ------------------------------------------------------------------------
    def _st_period(self) -> int:
        return (self.st_rvr + 1) * self.st_div

    def _st_schedule_from(self, now: int, value: int) -> None:
        if not (self.st_csr & 1) or self.st_rvr == 0:
            self.st_zero_at = None
        elif value == 0:
            self.st_zero_at = now + self.st_div * (1 + self.st_rvr)   # reload first, then count down
        else:
            self.st_zero_at = now + self.st_div * value
        self.next_at = self.st_zero_at
        self.m.timer_changed(self)

    def _st_value(self, now: int) -> int:
        if self.st_zero_at is None:
            return self.st_cvr
        left = (self.st_zero_at - now) // self.st_div
        return max(0, min(left, self.st_rvr))

    def on_time(self, now: int) -> None:
        if self.st_zero_at is None or now < self.st_zero_at:
            return
        self.st_countflag = 1
        if self.st_csr & 2:
            self.pend(SYSTICK)
        self.st_zero_at += self._st_period()
        if self.st_zero_at <= now:                 # a long skip: count whole periods
            k = (now - self.st_zero_at) // self._st_period() + 1
            self.st_zero_at += k * self._st_period()
        self.next_at = self.st_zero_at

    # -- registers ----------------------------------------------------------------------
    def read(self, off: int, size: int) -> int:
        if size != 4 and not (0x400 <= off < 0x400 + self.n_irqs or 0xD18 <= off < 0xD24):
            self.check_width(off, 0)
        if 0x400 <= off < 0x4F0:
            i = off - 0x400
            v = 0
            for k in range(size):
                if i + k < self.n_irqs:
                    v |= self.ipr[i + k] << (8 * k)
            return v
        if 0xD18 <= off < 0xD24:
            i = off - 0xD18
            return int.from_bytes(self.shpr[i:i + size], "little")
        now = self.m.cyc
        if off == 0x010:
            v = self.st_csr | (self.st_countflag << 16)
            self.st_countflag = 0
            return v
        if off == 0x014:
            return self.st_rvr
        if off == 0x018:
            return self._st_value(now)
        if 0x100 <= off < 0x140 or 0x180 <= off < 0x1C0:
            w = (off & 0x3F) // 4
            return sum(1 << (i - 32 * w) for i in self.enabled if 32 * w <= i < 32 * w + 32)
        if 0x200 <= off < 0x240 or 0x280 <= off < 0x2C0:
            w = (off & 0x3F) // 4
            return sum(1 << (e - 16 - 32 * w) for e in self.pending if 16 + 32 * w <= e < 16 + 32 * w + 32)
        if 0x300 <= off < 0x340:
            w = (off - 0x300) // 4
            return sum(1 << (e - 16 - 32 * w) for e in self.active if 16 + 32 * w <= e < 16 + 32 * w + 32)
        if off == 0x004:
            return (self.n_irqs + 31) // 32 - 1
        if off == 0xD00:
            return self.spec.cpuid
        if off == 0xD04:
            act = self.active[-1] if self.active else 0
            hp = self.highest_pending() or 0
            return (act | (hp << 12) | (bool(any(e >= 16 for e in self.pending)) << 22)
                    | ((SYSTICK in self.pending) << 26) | ((PENDSV in self.pending) << 28))
        if off == 0xD08:
            return self.vtor
        if off == 0xD0C:
            return 0xFA050000 | (self.prigroup << 8)
        if off == 0xD10:
            return self.scr
        if off == 0xD14:
            return self.ccr
        if off == 0xD24:
            act = sum(1 << b for e, b in ((MEMMANAGE, 0), (BUSFAULT, 1), (USAGEFAULT, 3), (SVCALL, 7),
                                          (PENDSV, 10), (SYSTICK, 11)) if e in self.active)
            return self.shcsr_en | act
        if off == 0xD28:
            return self.cfsr
        if off == 0xD2C:
            return self.hfsr
        if off == 0xD88 and self.spec.fp:
            return self.cpacr
        if off == 0xF34 and self.spec.fp:
            return self.fpccr
        raise self.unmodelled(off, "read of")

    def write(self, off: int, size: int, value: int) -> None:
        if 0x400 <= off < 0x4F0:
            i = off - 0x400
            for k in range(size):
                if i + k >= self.n_irqs:
                    raise EmuError(f"NVIC_IPR write for IRQ {i + k}: the {self.spec.name} has {self.n_irqs} "
                                   f"interrupts (pc 0x{self.m.pc_hint():08x})")
                self.ipr[i + k] = (value >> (8 * k)) & PRIO_MASK
            self.m.irq_changed()
            return
        if 0xD18 <= off < 0xD24:
            i = off - 0xD18
            for k in range(size):
                self.shpr[i + k] = (value >> (8 * k)) & PRIO_MASK
            self.m.irq_changed()
            return
        if size != 4:
            self.check_width(off, 0)
        now = self.m.cyc
        if off == 0x010:
            if value & ~0x7:
                raise self.unmodelled(off, f"write of reserved bits 0x{value & ~7:x} to")
            was = self.st_csr & 1
            cur = self._st_value(now)
            self.st_csr = value & 0x7
            self.st_div = 1 if value & 4 else 8    # STM32: external reference = HCLK/8 (RM0090 fig. 21)
            if (value & 1) and not was:
                self._st_schedule_from(now, self.st_cvr)
            elif not (value & 1):
                self.st_cvr = cur
                self.st_zero_at = self.next_at = None
            return
        if off == 0x014:
            self.st_rvr = value & 0x00FFFFFF
            if self.st_csr & 1 and self.st_zero_at is None:
                self._st_schedule_from(now, self._st_value(now))
            return
        if off == 0x018:
            self.st_cvr = 0
            self.st_countflag = 0
            if self.st_csr & 1:
                self._st_schedule_from(now, 0)
            return
        if 0x100 <= off < 0x140:
            w = (off - 0x100) // 4
            for b in range(32):
                if value >> b & 1:
                    irq = 32 * w + b
                    if irq >= self.n_irqs:
                        raise EmuError(f"NVIC_ISER enables IRQ {irq}: the {self.spec.name} has {self.n_irqs}")
                    self.enabled.add(irq)
            self.m.irq_changed()
            return
        if 0x180 <= off < 0x1C0:
            w = (off - 0x180) // 4
            self.enabled -= {32 * w + b for b in range(32) if value >> b & 1}
            return
        if 0x200 <= off < 0x240:
            w = (off - 0x200) // 4
            for b in range(32):
                if value >> b & 1:
                    self.pend(16 + 32 * w + b)
            return
        if 0x280 <= off < 0x2C0:
            w = (off - 0x280) // 4
            for b in range(32):
                if value >> b & 1:
                    irq = 32 * w + b
                    if irq not in self.lines:        # an asserted level stays pending
                        self.pending.discard(16 + irq)
            return
        if off == 0xD04:
            if value & (1 << 26):
                self.pend(SYSTICK)
            if value & (1 << 25):
                self.pending.discard(SYSTICK)
            if value & (1 << 28):
                self.pend(PENDSV)
            if value & (1 << 27):
                self.pending.discard(PENDSV)
            if value & (1 << 31):
                self.pend(NMI)
            return
        if off == 0xD08:
            if value != 0:
                raise self.unmodelled(off, f"VTOR = 0x{value:08x} (relocated vector tables are not modelled):")
            return
        if off == 0xD0C:
            if (value >> 16) != AIRCR_VECTKEY:
                self.violation(off, f"write 0x{value:08x} without VECTKEY 0x05FA is ignored by the core (B3.2.6)")
                return
            self.prigroup = (value >> 8) & 7
            if value & 0x3:
                raise self.unmodelled(off, "VECTRESET/VECTCLRACTIVE (debug-only bits) in")
            if value & 0x4:
                self.m.request_reset("SYSRESETREQ")
            return
        if off == 0xD10:
            self.scr = value & 0x16
            return
        if off == 0xD14:
            self.ccr = (value & 0x31B) | 0x200
            return
        if off == 0xD24:
            self.shcsr_en = value & 0x70000
            return
        if off == 0xD28:
            self.cfsr &= ~value
            return
        if off == 0xD2C:
            self.hfsr &= ~value
            return
        if off == 0xD88 and self.spec.fp:
            self.cpacr = value & 0x00F00000
            return
        if off == 0xF34 and self.spec.fp:
            self.fpccr = value & 0xC00001FB
            return
        if off == 0xF00:
            self.pend(16 + (value & 0x1FF))
            return
        raise self.unmodelled(off, "write to")
