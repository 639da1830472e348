"""bxCAN (CAN1): RM0090 s.32 (F405), RM0008 s.24 (F103); the same register map on both.

Modelled from the manuals' register descriptions (RM0090 s.32.9, RM0008 s.24.9):
- modes (s.24.4 / s.32.4): Sleep after reset (MSR.SLAK=1); INRQ=1 -> Initialization
  (INAK=1); INRQ=0, SLEEP=0 -> Normal once 11 recessive bits were seen (11 bit times);
  INRQ together with SLEEP is refused (the manual asks software to clear SLEEP).
- BTR only writable in Initialization mode; the bit rate it gives at the real PCLK1 must match
  the bus (1 Mbit/s): another rate would never see a valid frame. Loop-back/silent modes are
  not modelled (loud).
- filters (s.24.7.4): banks in 32/16-bit scale, mask or identifier-list mode, assigned to
  FIFO 0/1, activated by FA1R; FM1R/FS1R/FFA1R writable only with FMR.FINIT=1, FiRx only
  with FINIT=1 or the bank inactive; no reception while FINIT=1. Match priority: 32-bit
  before 16-bit, list before mask, then the lower filter number; the filter match index is
  numbered per FIFO over all banks assigned to it (fig. 232 of RM0008).
- 3 TX mailboxes (s.24.7.1): TIxR/TDTxR/TDLxR/TDHxR are write-protected while the mailbox is
  not empty (a write is a driver error here); TXRQ makes it pending; the next frame on the
  wire is the oldest request with MCR.TXFP=1, else the lowest identifier; RQCP/TXOK/TME on
  completion; ABRQ aborts. No node acknowledging (no bus attached) gives an ACK error:
  LEC=3, TEC+8 up to error passive (ISO 11898-1 fault confinement), retransmission unless
  NART.
- 2 RX FIFOs of 3 mailboxes (s.24.7.5): FMP, FULL, FOVR (overrun: the newest message is
  overwritten, or the new one dropped with RFLM=1), RFOM releases the output mailbox.
- interrupts (s.24.8): TX (TMEIE & RQCPx), RX0/RX1 (FMPIE/FFIE/FOVIE), SCE (ERRIE & ERRI).
Frame durations: 47 + 8n bits for a standard data frame (67 + 8n extended, incl. the 3-bit
interframe space), stuff bits not counted.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass

from .boards import CAN_RX0_IRQ, CAN_RX1_IRQ, CAN_SCE_IRQ, CAN_TX_IRQ
from .periph import EmuError, Peripheral

MCR_INRQ, MCR_SLEEP, MCR_TXFP, MCR_RFLM, MCR_NART, MCR_TTCM, MCR_RESET = 1, 2, 4, 8, 16, 128, 1 << 15
MSR_INAK, MSR_SLAK, MSR_ERRI = 1, 2, 4


@dataclass
class CanFrame:
    id: int
    ext: bool = False
    rtr: bool = False
    data: bytes = b""
    fmi: int = 0

    def bits(self) -> int:
        return (67 if self.ext else 47) + 8 * (0 if self.rtr else len(self.data))


class BxCan(Peripheral):
    name = "CAN1"

    def __init__(self, machine, base: int, n_banks: int, pclk, nominal_bitrate: int = 1_000_000, pins_ok=None):
        self.n_banks = n_banks
        self.pclk = pclk
        self.nominal_bitrate = nominal_bitrate
        self.pins_ok = pins_ok
        self.on_tx = None              # callable(CanFrame, cycle): a frame acknowledged on the bus
        self.bus_attached = False      # True when a bridge acknowledges our frames
        self.rx_queue: deque[tuple[int, CanFrame]] = deque()
        self.stats = {"rx_frames": 0, "rx_filtered_out": 0, "rx_lost_not_normal": 0, "rx_overruns": 0,
                      "tx_frames": 0, "ack_errors": 0}
        r = {0x000: "MCR", 0x004: "MSR", 0x008: "TSR", 0x00C: "RF0R", 0x010: "RF1R", 0x014: "IER", 0x018: "ESR",
             0x01C: "BTR", 0x200: "FMR", 0x204: "FM1R", 0x20C: "FS1R", 0x214: "FFA1R", 0x21C: "FA1R"}
        for m in range(3):
            for k, n in enumerate(("TI", "TDT", "TDL", "TDH")):
                r[0x180 + 0x10 * m + 4 * k] = f"{n}{m}R"
        for f in range(2):
            for k, n in enumerate(("RI", "RDT", "RDL", "RDH")):
                r[0x1B0 + 0x10 * f + 4 * k] = f"{n}{f}R"
        for i in range(n_banks):
            r[0x240 + 8 * i] = f"F{i}R1"
            r[0x244 + 8 * i] = f"F{i}R2"
        self.regs = r
        super().__init__(machine, base)

    # -- state --------------------------------------------------------------------------
    def reset(self) -> None:
        self.mcr = 0x00010002
        self.mode = "sleep"
        self.normal_at: int | None = None
        self.msr_flags = 0           # ERRI, WKUI, SLAKI (rc_w1)
        self.tsr_flags = 0           # RQCP/TXOK/ALST/TERR per mailbox
        self.mb = [None, None, None]  # pending CanFrame per mailbox, or None (empty)
        self.mb_regs = [[0, 0, 0, 0] for _ in range(3)]
        self.mb_order = [0, 0, 0]
        self.order = 0
        self.tx_busy: tuple[int, int] | None = None   # (mailbox, end cycle)
        self.fifo = [deque(), deque()]
        self.fovr = [False, False]
        self.ier = 0
        self.tec = self.rec = 0
        self.lec = 0
        self.btr = 0x01230000
        self.fmr = 0x2A1C0E01
        self.fm1r = self.fs1r = self.ffa1r = self.fa1r = 0
        self.fr = [[0, 0] for _ in range(self.n_banks)]
        self.checked = False
        self.next_at = None

    def bit_cycles(self) -> int:
        return self.m.cycles(1.0 / self.bitrate())

    def bitrate(self) -> float:
        brp = (self.btr & 0x3FF) + 1
        ts1 = ((self.btr >> 16) & 0xF) + 1
        ts2 = ((self.btr >> 20) & 0x7) + 1
        return self.pclk() / (brp * (1 + ts1 + ts2))

    def _check_bus_config(self) -> None:
        if self.checked:
            return
        if self.btr & (3 << 30):
            raise EmuError("CAN1: loop-back/silent mode (BTR.LBKM/SILM) is not modelled")
        if self.mcr & MCR_TTCM:
            raise EmuError("CAN1: time-triggered mode (MCR.TTCM) is not modelled")
        rate = self.bitrate()
        if self.bus_attached and abs(rate - self.nominal_bitrate) > 0.005 * self.nominal_bitrate:
            raise EmuError(f"CAN1: BTR 0x{self.btr:08x} at PCLK1 {self.pclk() / 1e6:g} MHz gives {rate / 1e3:.1f} kbit/s, "
                           f"the bus runs {self.nominal_bitrate / 1e3:g} kbit/s")
        if self.pins_ok is not None and self.bus_attached:
            why = self.pins_ok()
            if why:
                raise EmuError(f"CAN1: {why}")
        self.checked = True

    def _schedule(self) -> None:
        t = [x for x in (self.normal_at, self.tx_busy[1] if self.tx_busy else None,
                         self.rx_queue[0][0] if self.rx_queue else None) if x is not None]
        self.next_at = min(t) if t else None
        self.m.timer_changed(self)

    def _update_irqs(self) -> None:
        ier, s = self.ier, self.m.scs
        rq = any(self.tsr_flags >> (8 * m) & 1 for m in range(3))
        s.set_line(CAN_TX_IRQ, bool(ier & 1 and rq))
        for f, irq in ((0, CAN_RX0_IRQ), (1, CAN_RX1_IRQ)):
            sh = 1 + 3 * f
            lvl = ((ier >> sh & 1) and self.fifo[f]) or ((ier >> (sh + 1) & 1) and len(self.fifo[f]) == 3) \
                or ((ier >> (sh + 2) & 1) and self.fovr[f])
            s.set_line(irq, bool(lvl))
        s.set_line(CAN_SCE_IRQ, bool(ier >> 15 & 1 and self.msr_flags & MSR_ERRI))

    # -- mode changes ------------------------------------------------------------------
    def _write_mcr(self, value: int) -> None:
        if value & MCR_RESET:
            self.reset()
            self._update_irqs()
            return
        self.mcr = value & 0x000100FF
        inrq, sleep = bool(value & MCR_INRQ), bool(value & MCR_SLEEP)
        if inrq and sleep:
            self.violation(0, "INRQ set with SLEEP still set: RM0008 s.24.4.1 asks software to clear SLEEP "
                              "when it requests initialization")
            return
        if inrq:
            self.mode, self.normal_at = "init", None
        elif sleep:
            self.mode, self.normal_at = "sleep", None
        elif self.mode != "normal" and self.normal_at is None:
            self._check_bus_config()
            self.normal_at = self.m.cyc + 11 * self.bit_cycles()   # 11 recessive bits (s.24.4.2)
        self._schedule()

    def _msr(self) -> int:
        v = self.msr_flags | (1 << 10) | (1 << 11)      # SAMP, RX: the bus idles recessive
        if self.mode == "init":
            v |= MSR_INAK
        elif self.mode == "sleep":
            v |= MSR_SLAK
        if self.tx_busy:
            v |= 1 << 8
        return v

    # -- transmit ----------------------------------------------------------------------
    def _tsr(self) -> int:
        v = self.tsr_flags
        empty = [m for m in range(3) if self.mb[m] is None]
        for m in empty:
            v |= 1 << (26 + m)
        if empty:
            v |= empty[0] << 24
        return v

    def _start_tx(self, now: int) -> None:
        if self.tx_busy or self.mode != "normal":
            return
        pend = [m for m in range(3) if self.mb[m] is not None]
        if not pend:
            return
        if self.mcr & MCR_TXFP:
            m = min(pend, key=lambda k: self.mb_order[k])
        else:
            m = min(pend, key=lambda k: (self.mb[k].id << (0 if self.mb[k].ext else 18), k))
        self.tx_busy = (m, now + self.mb[m].bits() * self.bit_cycles())

    def _finish_tx(self, now: int) -> None:
        m, end = self.tx_busy
        self.tx_busy = None
        fr = self.mb[m]
        if fr is None:          # aborted meanwhile: cannot happen (ABRQ waits for the frame)
            return
        if self.bus_attached:
            self.mb[m] = None
            self.tsr_flags |= 0x3 << (8 * m)            # RQCP, TXOK
            self.stats["tx_frames"] += 1
            if self.tec > 0:
                self.tec -= 1
            if self.on_tx is not None:
                self.on_tx(fr, end)
        else:
            self.stats["ack_errors"] += 1
            self.lec = 3
            if self.tec < 128:                          # error passive: ACK errors stop counting
                self.tec += 8
            if self.mcr & MCR_NART:
                self.mb[m] = None
                self.tsr_flags |= 0x9 << (8 * m)        # RQCP, TERR
        self._start_tx(now)

    def _write_mailbox(self, off: int, value: int) -> None:
        m, k = divmod(off - 0x180, 0x10)
        k //= 4
        if self.mb[m] is not None:
            self.violation(off, f"TX mailbox {m} written while not empty (TME{m}=0): the register is "
                                f"write-protected while a transmission is pending (RM0008 s.24.9.3)")
            return
        self.mb_regs[m][k] = value & (0xFFFFFFFF if k != 1 else 0xFFFF810F)
        if k == 0 and value & 1:
            tir, tdtr, tdlr, tdhr = self.mb_regs[m]
            dlc = tdtr & 0xF
            if dlc > 8:
                self.violation(off, f"DLC {dlc} > 8 in TDT{m}R (a classic frame carries at most 8 bytes)")
                dlc = 8
            ext = bool(tir & 4)
            can_id = (tir >> 3) if ext else (tir >> 21)
            data = (tdlr.to_bytes(4, "little") + tdhr.to_bytes(4, "little"))[:dlc]
            self.mb[m] = CanFrame(can_id & (0x1FFFFFFF if ext else 0x7FF), ext, bool(tir & 2), data)
            self.tsr_flags &= ~(0x8F << (8 * m))
            self.order += 1
            self.mb_order[m] = self.order
            self.mb_regs[m][0] &= ~1
            self._start_tx(self.m.cyc)
            self._schedule()

    # -- receive -----------------------------------------------------------------------
    def schedule_rx(self, at: int, frames) -> int:
        """Frames arriving back to back on the bus from cycle ``at``; returns the last end cycle."""
        t = at
        bc = self.bit_cycles() if self.btr else self.m.cycles(1.0 / self.nominal_bitrate)
        for fr in frames:
            t += fr.bits() * bc
            self.rx_queue.append((t, fr))
        self._schedule()
        return t

    def _filter_match(self, fr: CanFrame) -> tuple[int, int] | None:
        """(fifo, filter match index) of the winning filter, or None (RM0008 s.24.7.4)."""
        stid = fr.id >> 18 if fr.ext else fr.id
        exid = fr.id & 0x3FFFF if fr.ext else 0
        w32 = (stid << 21) | (exid << 3) | (int(fr.ext) << 2) | (int(fr.rtr) << 1)
        w16 = (stid << 5) | (int(fr.rtr) << 4) | (int(fr.ext) << 3) | ((exid >> 15) & 7)
        numbers = [0, 0]
        best = None
        for b in range(self.n_banks):
            s32, lst, fifo = self.fs1r >> b & 1, self.fm1r >> b & 1, self.ffa1r >> b & 1
            r1, r2 = self.fr[b]
            if s32:
                cands = [r1, r2] if lst else [(r1, r2)]
            else:
                cands = [r1 & 0xFFFF, r1 >> 16, r2 & 0xFFFF, r2 >> 16] if lst else \
                    [(r1 & 0xFFFF, r1 >> 16), (r2 & 0xFFFF, r2 >> 16)]
            for c in cands:
                num = numbers[fifo]
                numbers[fifo] += 1
                if not self.fa1r >> b & 1:
                    continue
                w = w32 if s32 else w16
                if lst:
                    hit = (w ^ c) & (~1 if s32 else 0xFFFF) == 0
                else:
                    ident, mask = c
                    hit = (w ^ ident) & mask & (~1 if s32 else 0xFFFF) == 0
                if hit:
                    key = (0 if s32 else 1, 0 if lst else 1, b)
                    if best is None or key < best[0]:
                        best = (key, fifo, num)
        return None if best is None else (best[1], best[2])

    def _deliver(self, fr: CanFrame) -> None:
        if self.mode != "normal" or self.fmr & 1:
            self.stats["rx_lost_not_normal"] += 1
            return
        hit = self._filter_match(fr)
        if hit is None:
            self.stats["rx_filtered_out"] += 1
            return
        f, fmi = hit
        fr = CanFrame(fr.id, fr.ext, fr.rtr, fr.data, fmi)
        q = self.fifo[f]
        self.stats["rx_frames"] += 1
        if len(q) == 3:
            self.fovr[f] = True
            self.stats["rx_overruns"] += 1
            if not self.mcr & MCR_RFLM:
                q[-1] = fr
        else:
            q.append(fr)

    def on_time(self, now: int) -> None:
        if self.normal_at is not None and now >= self.normal_at:
            self.normal_at = None
            self.mode = "normal"
            self._start_tx(now)
        if self.tx_busy and now >= self.tx_busy[1]:
            self._finish_tx(now)
        while self.rx_queue and self.rx_queue[0][0] <= now:
            self._deliver(self.rx_queue.popleft()[1])
        self._update_irqs()
        self._schedule()

    # -- registers ----------------------------------------------------------------------
    def _rx_reg(self, off: int) -> int:
        f, k = divmod(off - 0x1B0, 0x10)
        q = self.fifo[f]
        if not q:
            self.violation(off, f"read of FIFO {f}'s output mailbox while FMP{f}=0 (no message: undefined content)")
            return 0
        fr = q[0]
        if k == 0:
            if fr.ext:
                return ((fr.id >> 18) << 21) | ((fr.id & 0x3FFFF) << 3) | 4 | (int(fr.rtr) << 1)
            return (fr.id << 21) | (int(fr.rtr) << 1)
        if k == 4:
            return len(fr.data) | (fr.fmi << 8)
        d = fr.data.ljust(8, b"\x00")
        return int.from_bytes(d[0:4] if k == 8 else d[4:8], "little")

    def read(self, off: int, size: int) -> int:
        self.check_width(off, size)
        if off == 0x000:
            return self.mcr
        if off == 0x004:
            return self._msr()
        if off == 0x008:
            return self._tsr()
        if off in (0x00C, 0x010):
            f = (off - 0x00C) // 4
            n = len(self.fifo[f])
            return n | ((n == 3) << 3) | (self.fovr[f] << 4)
        if off == 0x014:
            return self.ier
        if off == 0x018:
            return (self.tec >= 96) | ((self.tec >= 128 or self.rec >= 128) << 1) | (self.tec > 255) << 2 \
                | (self.lec << 4) | (min(self.tec, 255) << 16) | (self.rec << 24)
        if off == 0x01C:
            return self.btr
        if 0x180 <= off < 0x1B0:
            m, k = divmod(off - 0x180, 0x10)
            return self.mb_regs[m][k // 4] | (1 if k == 0 and self.mb[m] is not None else 0)
        if 0x1B0 <= off < 0x1D0:
            return self._rx_reg(off)
        if off == 0x200:
            return self.fmr
        if off == 0x204:
            return self.fm1r
        if off == 0x20C:
            return self.fs1r
        if off == 0x214:
            return self.ffa1r
        if off == 0x21C:
            return self.fa1r
        if 0x240 <= off < 0x240 + 8 * self.n_banks:
            b, k = divmod(off - 0x240, 8)
            return self.fr[b][k // 4]
        raise self.unmodelled(off, "read of")

    def write(self, off: int, size: int, value: int) -> None:
        self.check_width(off, size)
        bank_mask = (1 << self.n_banks) - 1
        if off == 0x000:
            self._write_mcr(value)
        elif off == 0x004:
            self.msr_flags &= ~(value & 0x1C)
        elif off == 0x008:
            for m in range(3):
                if value >> (8 * m) & 1:
                    self.tsr_flags &= ~(0xF << (8 * m))     # RQCP clears TXOK/ALST/TERR too
                if value >> (8 * m + 7) & 1 and self.mb[m] is not None and not (self.tx_busy and self.tx_busy[0] == m):
                    self.mb[m] = None
                    self.tsr_flags = (self.tsr_flags & ~(0xF << (8 * m))) | (1 << (8 * m))
        elif off in (0x00C, 0x010):
            f = (off - 0x00C) // 4
            if value & (1 << 4):
                self.fovr[f] = False
            if value & (1 << 5) and self.fifo[f]:
                self.fifo[f].popleft()
        elif off == 0x014:
            self.ier = value & 0x38F7F
        elif off == 0x018:
            self.lec = (value >> 4) & 7
        elif off == 0x01C:
            if self.mode != "init":
                self.violation(off, "BTR written outside initialization mode (write-protected, RM0008 s.24.9.2)")
                return
            self.btr = value & 0xC37F03FF
            self.checked = False
        elif 0x180 <= off < 0x1B0:
            self._write_mailbox(off, value)
        elif off == 0x200:
            self.fmr = (self.fmr & ~1) | (value & 1)
            if self.m.spec.name == "f405":
                self.fmr = (self.fmr & ~0x3F00) | (value & 0x3F00)
        elif off in (0x204, 0x20C, 0x214):
            if not self.fmr & 1:
                self.violation(off, "written with FMR.FINIT=0 (only writable in filter initialization mode, "
                                    "RM0008 s.24.9.5)")
                return
            setattr(self, {0x204: "fm1r", 0x20C: "fs1r", 0x214: "ffa1r"}[off], value & bank_mask)
        elif off == 0x21C:
            self.fa1r = value & bank_mask
        elif 0x240 <= off < 0x240 + 8 * self.n_banks:
            b, k = divmod(off - 0x240, 8)
            if not self.fmr & 1 and self.fa1r >> b & 1:
                self.violation(off, f"filter bank {b} modified while active and FINIT=0 (RM0008 s.24.9.5)")
                return
            self.fr[b][k // 4] = value
        else:
            raise self.unmodelled(off, "write to")
        self._update_irqs()
        self._schedule()
