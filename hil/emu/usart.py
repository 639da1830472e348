"""USART (asynchronous mode, 8N1, oversampling 16): RM0090 s.30.6 (F4), RM0008 s.27.6 (F1).

Registers and reset values (RM0090 s.30.6.1-30.6.7, RM0008 s.27.6.1-27.6.7): SR 0x00C0
(TXE, TC), DR, BRR, CR1, CR2, CR3, GTPR all 0. Flag semantics modelled:
- RXNE set when a received byte is moved into DR; cleared by reading DR.
- ORE set when a byte completes while RXNE is still set (that byte is lost, DR keeps the old
  one); cleared by a read of SR followed by a read of DR.
- TXE set when DR's content moves to the shift register; cleared by a write to DR. Writing
  DR while TXE = 0 overwrites the pending byte on silicon: a driver error here.
- TC set when a frame completes with TXE = 1; cleared by reading SR then writing DR.
- The interrupt line is (RXNEIE and (RXNE or ORE)) or (TXEIE and TXE) or (TCIE and TC)
  (RM0090 s.30.4 table 145).
A frame is 1 start + 8 data + 1 stop bits; its duration comes from BRR and the real PCLK of
the modelled clock tree, and the baud rate must match the link's (the host side is a UART
too): a mismatch of more than 2 % is an error, as on a wire.

SR, DR (received byte), CR1, the SR-read half of the clear sequences, the receive queue and
its counters live in the C hook's state (hil/emu/fast.py): with the fast path on, the hook
itself serves SR/DR/CR1 reads and delivers queued bytes at their arrival cycle with exactly
the rules above; this class is the reference and does everything else.
"""
from __future__ import annotations

import operator

from .periph import EmuError, Peripheral

SR_ORE, SR_RXNE, SR_TC, SR_TXE = 1 << 3, 1 << 5, 1 << 6, 1 << 7
CR1_RE, CR1_TE, CR1_RXNEIE, CR1_TCIE, CR1_TXEIE, CR1_UE = 1 << 2, 1 << 3, 1 << 5, 1 << 6, 1 << 7, 1 << 13
CR1_M, CR1_PCE, CR1_OVER8 = 1 << 12, 1 << 10, 1 << 15
BITS_PER_FRAME = 10


class Usart(Peripheral):
    regs = {0x00: "SR", 0x04: "DR", 0x08: "BRR", 0x0C: "CR1", 0x10: "CR2", 0x14: "CR3", 0x18: "GTPR"}

    def __init__(self, machine, base: int, irq: int, name: str = "USART1", nominal_baud: int = 921600,
                 pclk=None, pins_ok=None):
        self.name = name
        self.irq = irq
        self.nominal_baud = nominal_baud
        self.pclk = pclk                 # callable -> Hz of this USART's APB clock
        self.pins_ok = pins_ok           # callable -> None or a reason the TX/RX pins are not muxed
        self.on_tx = None                # callable(byte, cycle) when a frame leaves the TX pin
        self._st = machine._st
        self._rq = machine._hook             # rxq_at / rxq_b: the receive queue, a ring in C
        super().__init__(machine, base)

    def _c(name):  # noqa: N805 -- a property factory used in the class body
        return property(operator.attrgetter(f"_st.{name}"), lambda self, v: setattr(self._st, name, v))

    sr = _c("u_sr")
    dr_rx = _c("u_dr")
    cr1 = _c("u_cr1")
    sr_read = _c("u_sr_read")
    shift_byte = _c("u_shift_byte")
    tx_bytes = _c("tx_bytes")
    del _c

    # the transmit data register (None: empty) and the shift register's end (None: idle)
    @property
    def tdr(self) -> int | None:
        return self._st.u_tdr if self._st.u_tdr_full else None

    @tdr.setter
    def tdr(self, v: int | None) -> None:
        self._st.u_tdr_full = v is not None
        self._st.u_tdr = v or 0

    @property
    def shift_until(self) -> int | None:
        return self._st.u_shift_until if self._st.u_shifting else None

    @shift_until.setter
    def shift_until(self, v: int | None) -> None:
        self._st.u_shifting = v is not None
        self._st.u_shift_until = v or 0

    def hand_over_on(self, byte: int | None) -> None:
        """With the fast path, sent bytes reach ``on_tx`` in order but batched: the emulation
        stops to hand them over only after ``byte`` (None: after every byte)."""
        self._st.u_tx_stop_any = byte is None
        self._st.u_tx_stop_byte = 0x100 if byte is None else byte

    def drain_tx(self) -> None:
        """Hand the bytes that the C hook sent to ``on_tx``, oldest first."""
        st = self._st
        while st.txo_head != st.txo_tail:
            i = st.txo_head & st.txo_mask
            st.txo_head += 1
            if self.on_tx is not None:
                self.on_tx(self._rq.txo_b[i], self._rq.txo_at[i])

    def tx_frame_cycles(self) -> int:
        """frame_cycles() for the C hook, 0 where it raises (Python then reports it)."""
        try:
            return self.frame_cycles() if self.brr else 0
        except EmuError:
            return 0

    @property
    def stats(self) -> dict:
        st = self._st
        return {"rx_bytes": st.rx_bytes, "rx_overruns": st.rx_overruns, "rx_dropped_disabled": st.rx_dropped,
                "tx_bytes": self.tx_bytes}

    # -- the receive queue (cycle, byte), in arrival order ------------------------------
    def rx_pending(self) -> int:
        return self._st.rxq_tail - self._st.rxq_head

    def _rx_head(self) -> int | None:
        st = self._st
        return self._rq.rxq_at[st.rxq_head & st.rxq_mask] if st.rxq_head != st.rxq_tail else None

    def _rx_push(self, t: int, b: int) -> None:
        st = self._st
        if st.rxq_tail - st.rxq_head > st.rxq_mask:
            raise EmuError(f"{self.name}: more than {st.rxq_mask + 1} bytes scheduled ahead on RX")
        i = st.rxq_tail & st.rxq_mask
        self._rq.rxq_at[i] = t
        self._rq.rxq_b[i] = b
        st.rxq_tail += 1

    def _rx_pop(self) -> int:
        st = self._st
        b = self._rq.rxq_b[st.rxq_head & st.rxq_mask]
        st.rxq_head += 1
        return b

    @property
    def next_at(self) -> int | None:
        st = self._st
        rx = self._rq.rxq_at[st.rxq_head & st.rxq_mask] if st.rxq_head != st.rxq_tail else None
        if st.u_shifting:
            su = st.u_shift_until
            return su if rx is None or su < rx else rx
        return rx

    @next_at.setter
    def next_at(self, _v) -> None:
        pass                             # derived from the TX shift register and the RX queue

    @property
    def exec_next_at(self) -> int | None:
        """The event that must stop the core when the C hook runs RX and TX itself: none."""
        return None

    def config_ok(self) -> bool:
        """What _check_config accepts (and the pins were checked once): the C hook may deliver."""
        return self.checked_pins and not (self.cr1 & (CR1_M | CR1_PCE | CR1_OVER8) or self.cr2 & 0x3000
                                          or self.cr3 & 0x3FF)

    def reset(self) -> None:
        self.sr = SR_TXE | SR_TC
        self.dr_rx = 0
        self.tdr: int | None = None
        self.shift_until: int | None = None   # TX shift register busy until this cycle
        self.shift_byte = 0
        self.brr = 0
        self.cr1 = self.cr2 = self.cr3 = self.gtpr = 0
        self.sr_read = False              # first half of the SR-then-DR/DR-write clear sequences
        self.checked_pins = False

    # -- timing -------------------------------------------------------------------------
    def frame_cycles(self) -> int:
        if self.brr == 0:
            raise EmuError(f"{self.name}: a frame is on the line but BRR = 0 (baud rate never set)")
        pclk = self.pclk()
        baud = pclk / self.brr
        if abs(baud - self.nominal_baud) > 0.02 * self.nominal_baud:
            raise EmuError(f"{self.name}: BRR {self.brr} at PCLK {pclk / 1e6:g} MHz gives {baud:.0f} baud, the "
                           f"link runs {self.nominal_baud}: every byte would be garbled")
        return self.m.cycles(BITS_PER_FRAME / baud)

    def _check_config(self) -> None:
        if self.cr1 & (CR1_M | CR1_PCE | CR1_OVER8) or self.cr2 & 0x3000 or self.cr3 & 0x3FF:
            raise EmuError(f"{self.name}: only 8N1, 1 stop bit, oversampling 16, no flow control/DMA is modelled "
                           f"(CR1 0x{self.cr1:04x} CR2 0x{self.cr2:04x} CR3 0x{self.cr3:04x})")
        if not self.checked_pins and self.pins_ok is not None:
            why = self.pins_ok()
            if why:
                raise EmuError(f"{self.name}: {why}")
            self.checked_pins = True

    def _schedule(self) -> None:
        self.m.timer_changed(self)

    def _update_irq(self) -> None:
        c, s = self.cr1, self.sr
        level = bool(((c & CR1_RXNEIE) and (s & (SR_RXNE | SR_ORE))) or ((c & CR1_TXEIE) and (s & SR_TXE))
                     or ((c & CR1_TCIE) and (s & SR_TC)))
        self.m.scs.set_line(self.irq, level)

    # -- host side ----------------------------------------------------------------------
    def schedule_rx(self, at: int, data: bytes) -> int:
        """Queue bytes arriving back to back from cycle ``at``; returns the last arrival cycle."""
        step = self.frame_cycles() if self.brr else self.m.cycles(BITS_PER_FRAME / self.nominal_baud)
        t = at
        for b in data:
            t += step
            self._rx_push(t, b)
        self._schedule()
        return t

    def on_time(self, now: int) -> None:
        st = self._st
        while (h := self._rx_head()) is not None and h <= now:
            if not (self.cr1 & CR1_UE and self.cr1 & CR1_RE):
                self._rx_pop()
                st.rx_dropped += 1
                continue
            self._check_config()
            b = self._rx_pop()
            st.rx_bytes += 1
            if self.sr & SR_RXNE:
                self.sr |= SR_ORE
                st.rx_overruns += 1
            else:
                self.dr_rx = b
                self.sr |= SR_RXNE
        if self.shift_until is not None and now >= self.shift_until:
            self.drain_tx()
            self.tx_bytes += 1
            if self.on_tx is not None:
                self.on_tx(self.shift_byte, self.shift_until)
            if self.tdr is not None:
                self._start_shift(self.shift_until, self.tdr)
                self.tdr = None
                self.sr |= SR_TXE
            else:
                self.shift_until = None
                self.sr |= SR_TC
        self._update_irq()
        self._schedule()

    def _start_shift(self, t: int, byte: int) -> None:
        self.shift_byte = byte
        self.shift_until = t + self.frame_cycles()

    # -- registers ----------------------------------------------------------------------
    def read(self, off: int, size: int) -> int:
        self.check_width(off, size)
        if off == 0x00:
            self.sr_read = True
            return self.sr
        if off == 0x04:
            v = self.dr_rx
            self.sr &= ~SR_RXNE
            if self.sr_read:
                self.sr &= ~SR_ORE
            self.sr_read = False
            self._update_irq()
            return v
        if off == 0x08:
            return self.brr
        if off == 0x0C:
            return self.cr1
        if off == 0x10:
            return self.cr2
        if off == 0x14:
            return self.cr3
        if off == 0x18:
            return self.gtpr
        raise self.unmodelled(off, "read of")

    def write(self, off: int, size: int, value: int) -> None:
        self.check_width(off, size)
        if off == 0x00:
            # rc_w0 bits (RM0090 s.30.6.1): writing 0 clears TC and RXNE; the others are read-only
            self.sr &= value | ~(SR_TC | SR_RXNE)
        elif off == 0x04:
            if not (self.cr1 & CR1_UE and self.cr1 & CR1_TE):
                self.violation(off, "DR written with UE or TE off: the byte is never sent")
                return
            self._check_config()
            if self.sr_read:
                self.sr &= ~SR_TC
            self.sr_read = False
            if self.shift_until is None:
                self._start_shift(self.m.cyc, value & 0xFF)
                self.sr = (self.sr | SR_TXE) & ~SR_TC
            elif self.tdr is None:
                self.tdr = value & 0xFF
                self.sr &= ~(SR_TXE | SR_TC)
            else:
                self.violation(off, "DR written while TXE = 0: the pending byte is overwritten (RM0090 s.30.6.1)")
                self.tdr = value & 0xFF
            self._schedule()
        elif off == 0x08:
            self.brr = value & 0xFFFF
        elif off == 0x0C:
            self.cr1 = value & 0xFFFF
        elif off == 0x10:
            self.cr2 = value & 0x7F7F
        elif off == 0x14:
            self.cr3 = value & 0xFFF
        elif off == 0x18:
            self.gtpr = value & 0xFFFF
        else:
            raise self.unmodelled(off, "write to")
        self._update_irq()
