"""Independent watchdog: RM0090 s.21.4 (F4), RM0008 s.19.4 (F1), RM0041 s.17.4 (F100).

KR (write only): 0xCCCC starts the watchdog (and the LSI), 0xAAAA reloads the counter from
RLR, 0x5555 unlocks PR and RLR (any other key locks them again). PR reset 0 (/4), RLR reset
0xFFF, SR reset 0; a PR/RLR write sets PVU/RVU for the 5 LSI periods the value takes to
reach the LSI domain (s.21.4.4). The 12-bit down-counter runs at LSI / (4 << PR); at 0 it
resets the core (RCC_CSR.IWDGRSTF). Once started it cannot be stopped except by a reset.
A PR/RLR write while locked is ignored by silicon: a driver error here.
"""
from __future__ import annotations

import operator

from .periph import Peripheral


class Iwdg(Peripheral):
    """KR/running/reload state lives in the C hook's state: with the fast path on, the hook
    itself serves the refresh key of a running watchdog (hil/emu/fast.py)."""
    name = "IWDG"
    regs = {0x00: "KR", 0x04: "PR", 0x08: "RLR", 0x0C: "SR"}

    def __init__(self, machine, base: int):
        self._st = machine._st
        super().__init__(machine, base)

    def _c(name, kind=int):  # noqa: N805 -- a property factory used in the class body
        return property(lambda self: kind(getattr(self._st, name)), lambda self, v: setattr(self._st, name, int(v)))

    unlocked = _c("iw_unlocked", bool)
    running = _c("iw_running", bool)
    reload_at = _c("iw_reload_at")
    refreshes = _c("iw_refreshes")
    del _c

    def reset(self) -> None:
        self.pr = 0
        self.rlr = 0xFFF
        self.unlocked = False
        self.running = False
        self.reload_at = 0
        self.busy_until = {0: 0, 1: 0}      # PVU, RVU
        self.refreshes = 0
        self._period_key = None             # (PR, RLR, core Hz) of the cached period

    @property
    def next_at(self) -> int | None:
        if not self._st.iw_running:
            return None
        key = (self.pr, self.rlr, self.m.hz)
        if key != self._period_key:
            self._period_key, self._period = key, (self.rlr + 1) * self.count_cycles()
        return self._st.iw_reload_at + self._period

    @next_at.setter
    def next_at(self, _v) -> None:
        pass                                # derived from the last reload

    def count_cycles(self) -> int:
        return self.m.cycles((4 << self.pr) / self.m.spec.lsi_hz)

    def _arm(self) -> None:
        self.m.timer_changed(self)

    def on_time(self, now: int) -> None:
        if self.running and self.next_at is not None and now >= self.next_at:
            self.m.request_reset("IWDG")

    def read(self, off: int, size: int) -> int:
        self.check_width(off, size)
        if off == 0x04:
            return self.pr
        if off == 0x08:
            return self.rlr
        if off == 0x0C:
            now = self.m.cyc
            return (now < self.busy_until[0]) | ((now < self.busy_until[1]) << 1)
        if off == 0x00:
            self.violation(off, "KR is write-only (reads 0)")
            return 0
        raise self.unmodelled(off, "read of")

    def write(self, off: int, size: int, value: int) -> None:
        self.check_width(off, size)
        now = self.m.cyc
        if off == 0x00:
            key = value & 0xFFFF
            if key == 0xCCCC:
                if not self.running:
                    self.running = True
                    self.m.rcc.lsi = True
                    self.reload_at = now
            elif key == 0xAAAA:
                self.reload_at = now
                self.refreshes += 1
            self.unlocked = key == 0x5555
            self._arm()
            return
        if off in (0x04, 0x08):
            if not self.unlocked:
                self.violation(off, "written without the 0x5555 unlock key: ignored by silicon")
                return
            lsi5 = self.m.cycles(5.0 / self.m.spec.lsi_hz)
            if off == 0x04:
                self.pr = value & 7
                self.busy_until[0] = now + lsi5
            else:
                self.rlr = value & 0xFFF
                self.busy_until[1] = now + lsi5
            self._arm()
            return
        raise self.unmodelled(off, "write to")
