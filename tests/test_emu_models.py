"""The emulator's register models against the reference manuals: reset values (the tables of
RM0090 / RM0008 / PM0056 / PM0214, transcribed here independently of the models) and the
flag semantics the drivers rely on. A model that drifts from the manual fails here."""
from __future__ import annotations

import pytest

from codegen.firmware import build_stm32
from codegen.generate import generate
from hil.emu import EmuError, Machine
from hil.emu.bxcan import CanFrame
from hil.emu.cycles import CycleModel
from host.config import load_config

pytestmark = pytest.mark.arm


@pytest.fixture(scope="module")
def elves(tmp_path_factory):
    law = generate(load_config(), tmp_path_factory.mktemp("law"))
    return {b: build_stm32(law, tmp_path_factory.mktemp(b), board=b).elf for b in ("f405", "f103", "f100")}


def machine(elves, board, strict=True):
    return Machine(elves[board], board, strict=strict)


# -- reset values ---------------------------------------------------------------------------
RESET = {
    # (block attribute, offset): value -- section of the manual
    "f405": {("usart", 0x00): 0x00C0, ("usart", 0x08): 0, ("usart", 0x0C): 0, ("usart", 0x10): 0,
             ("usart", 0x14): 0,                                       # RM0090 s.30.6
             ("can", 0x000): 0x00010002, ("can", 0x004): 0x00000C02, ("can", 0x008): 0x1C000000,
             ("can", 0x00C): 0, ("can", 0x010): 0, ("can", 0x014): 0, ("can", 0x018): 0,
             ("can", 0x01C): 0x01230000, ("can", 0x200): 0x2A1C0E01, ("can", 0x204): 0, ("can", 0x20C): 0,
             ("can", 0x214): 0, ("can", 0x21C): 0,                     # RM0090 s.32.9
             ("iwdg", 0x04): 0, ("iwdg", 0x08): 0xFFF, ("iwdg", 0x0C): 0,   # RM0090 s.21.4
             ("rcc", 0x00): 0x00000083, ("rcc", 0x04): 0x24003010, ("rcc", 0x08): 0, ("rcc", 0x30): 0x00100000,
             ("rcc", 0x40): 0, ("rcc", 0x44): 0, ("rcc", 0x74): 0x0E000000,  # RM0090 s.7.3 (HSICAL read as 0)
             ("flash", 0x00): 0,                                       # RM0090 s.3.9.1
             ("pwr", 0x00): 0x00004000, ("pwr", 0x04): 0,              # RM0090 s.5.4
             ("gpioA", 0x00): 0xA8000000, ("gpioA", 0x08): 0, ("gpioA", 0x0C): 0x64000000,
             ("gpioB", 0x00): 0x00000280, ("gpioB", 0x08): 0x000000C0, ("gpioB", 0x0C): 0x00000100,  # RM0090 s.8.4
             ("scs", 0xD00): 0x410FC241, ("scs", 0xD0C): 0xFA050000, ("scs", 0xD14): 0x00000200,
             ("scs", 0x010): 0, ("scs", 0xD20): 0, ("scs", 0xD24): 0, ("scs", 0xD88): 0,
             ("scs", 0xF34): 0xC0000000},                              # PM0214 s.4.3-4.6
    "f103": {("usart", 0x00): 0x00C0, ("usart", 0x0C): 0,              # RM0008 s.27.6
             ("can", 0x000): 0x00010002, ("can", 0x004): 0x00000C02, ("can", 0x008): 0x1C000000,
             ("can", 0x01C): 0x01230000, ("can", 0x200): 0x2A1C0E01,   # RM0008 s.24.9
             ("iwdg", 0x04): 0, ("iwdg", 0x08): 0xFFF, ("iwdg", 0x0C): 0,   # RM0008 s.19.4
             ("rcc", 0x00): 0x00000083, ("rcc", 0x04): 0, ("rcc", 0x14): 0x00000014, ("rcc", 0x18): 0,
             ("rcc", 0x1C): 0, ("rcc", 0x24): 0x0C000000,              # RM0008 s.7.3
             ("flash", 0x00): 0x00000030,                              # RM0008 s.3.3.3
             ("gpioA", 0x00): 0x44444444, ("gpioA", 0x04): 0x44444444, ("gpioA", 0x0C): 0,  # RM0008 s.9.2
             ("afio", 0x04): 0,                                        # RM0008 s.9.4
             ("scs", 0xD00): 0x411FC231, ("scs", 0xD14): 0x00000200},  # PM0056 s.4.4
    "f100": {("usart", 0x00): 0x00C0, ("rcc", 0x00): 0x00000083, ("rcc", 0x2C): 0,
             ("iwdg", 0x08): 0xFFF, ("gpioB", 0x04): 0x44444444},      # RM0041 s.23.6, s.6.3, s.17.4, s.7.2
}


def block(m, name):
    if name.startswith("gpio"):
        return m.gpio[name[-1]]
    return getattr(m, name)


@pytest.mark.parametrize("board", ["f405", "f103", "f100"])
def test_reset_values_match_the_manuals(elves, board):
    m = machine(elves, board)
    for (name, off), want in RESET[board].items():
        got = block(m, name).read(off, 4)
        assert got == want, f"{board} {name} +0x{off:03x}: 0x{got:08x}, manual 0x{want:08x}"


def test_f100_has_no_can_and_unmodelled_accesses_are_loud(elves):
    m = machine(elves, "f100")
    assert m.can is None
    with pytest.raises(EmuError, match=r"0x40006400.*no peripheral model"):
        m._mmio_read(None, 0x6400, 4, 0x40000000)
    with pytest.raises(EmuError, match=r"0xe0001004: DWT is not modelled"):
        m._mmio_read(None, 0x1004, 4, 0xE0000000)
    m4 = machine(elves, "f405")
    with pytest.raises(EmuError, match=r"USART1\.GTPR|unmodelled register USART1\.\+0x01c"):
        m4.usart.read(0x1C, 4)
    with pytest.raises(EmuError, match=r"unmodelled register RCC\.\+0x0[0-9a-f]{2} at 0x400238"):
        m4.rcc.read(0x80, 4)


def test_clock_gate_access_with_the_clock_off_is_a_driver_error(elves):
    m = machine(elves, "f405")
    with pytest.raises(EmuError, match=r"USART1 accessed at 0x40011000 while its clock is off"):
        m._mmio_read(None, 0x11000, 4, 0x40000000)


# -- RCC readiness ----------------------------------------------------------------------------
def test_rcc_hse_and_pll_become_ready_after_their_startup_times(elves):
    m = machine(elves, "f405")
    r = m.rcc
    r.write(0x00, 4, r.read(0, 4) | (1 << 16))
    assert not r.read(0, 4) & (1 << 17)
    m.cyc = r.next_at
    r.on_time(m.cyc)
    assert r.read(0, 4) & (1 << 17) and m.cyc == m.cycles(2e-3)        # HSE 2 ms at HSI 16 MHz
    r.write(0x04, 4, 8 | (336 << 6) | (1 << 22) | (7 << 24))
    r.write(0x00, 4, r.read(0, 4) | (1 << 24))
    m.cyc = r.next_at
    r.on_time(m.cyc)
    assert r.read(0, 4) & (1 << 25)
    with pytest.raises(EmuError, match="LATENCY = 0"):
        r.write(0x08, 4, 2 | (5 << 10) | (4 << 13))                      # 168 MHz with 0 wait states
    m.flash.write(0, 4, 5)
    r.write(0x08, 4, 2 | (5 << 10) | (4 << 13))
    assert (r.read(8, 4) >> 2) & 3 == 2 and m.hz == 168_000_000
    assert (r.pclk1_hz(), r.pclk2_hz()) == (42_000_000, 84_000_000)


def test_rcc_refuses_a_bus_above_its_maximum(elves):
    m = machine(elves, "f103")
    r = m.rcc
    r.write(0, 4, r.read(0, 4) | (1 << 16))
    m.cyc = r.next_at
    r.on_time(m.cyc)
    m.flash.write(0, 4, 2)
    r.write(4, 4, (1 << 16) | (7 << 18))                                  # HSE x9, APB1 /1 = 72 MHz
    r.write(0, 4, r.read(0, 4) | (1 << 24))
    m.cyc = r.next_at
    r.on_time(m.cyc)
    with pytest.raises(EmuError, match=r"PCLK1 \(APB1\) 72 MHz is above its 36 MHz"):
        r.write(4, 4, (1 << 16) | (7 << 18) | 2)


# -- USART -------------------------------------------------------------------------------------
def usart_ready(m):
    m.rcc.values[0x44] |= 1 << 4
    m.gpio["A"].values[0x00] = 0xA8280000
    m.gpio["A"].values[0x24] = 0x770
    return m.usart


def test_usart_flags_rxne_ore_txe_tc(elves):
    m = machine(elves, "f405")
    u = usart_ready(m)
    u.nominal_baud = 1_000_000                # the host side of this test runs 1 Mbaud
    u.write(0x08, 4, 16)                      # 16 MHz HSI / 16
    u.write(0x0C, 4, (1 << 13) | (1 << 3) | (1 << 2) | (1 << 5))
    t = u.schedule_rx(m.cyc, b"\x11\x22")
    m.cyc = u.next_at
    u.on_time(m.cyc)
    assert u.read(0, 4) & 0x20 and 37 in m.scs.lines                     # RXNE and the IRQ line
    m.cyc = t
    u.on_time(m.cyc)
    sr = u.read(0, 4)
    assert sr & 0x08 and sr & 0x20                                        # ORE: second byte lost
    assert u.read(4, 4) == 0x11                                           # DR keeps the first byte
    assert not u.read(0, 4) & 0x28 and 37 not in m.scs.lines             # SR-then-DR clears RXNE and ORE
    assert u.read(0, 4) & 0xC0 == 0xC0                                    # TXE, TC idle
    u.write(4, 4, 0x55)
    assert u.read(0, 4) & 0x80 and not u.read(0, 4) & 0x40               # into the shift register: TXE=1, TC=0
    u.write(4, 4, 0x66)
    assert not u.read(0, 4) & 0x80                                        # DR full: TXE=0
    with pytest.raises(EmuError, match="DR written while TXE = 0"):
        u.write(4, 4, 0x77)
    sent = []
    u.on_tx = lambda b, c: sent.append(b)
    while u.next_at is not None:
        m.cyc = u.next_at
        u.on_time(m.cyc)
    assert sent == [0x55, 0x77] or sent == [0x55, 0x66]
    assert u.read(0, 4) & 0xC0 == 0xC0


def test_usart_baud_mismatch_is_loud(elves):
    m = machine(elves, "f405")
    u = usart_ready(m)
    u.write(0x08, 4, 139)                     # 115200 at 16 MHz: not the link's rate
    u.write(0x0C, 4, (1 << 13) | (1 << 3))
    with pytest.raises(EmuError, match="115108 baud, the link runs 921600"):
        u.write(4, 4, 0)


# -- bxCAN -------------------------------------------------------------------------------------
def can_init(m, btr=0x001A0002):
    c = m.can
    c.bus_attached = False
    c.write(0, 4, 1)                         # INRQ, SLEEP cleared
    assert c.read(4, 4) & 3 == 1             # INAK, not SLAK
    c.write(0x1C, 4, btr)
    return c


def test_bxcan_modes_and_btr_protection(elves):
    m = machine(elves, "f405")
    c = m.can
    assert c.read(4, 4) & 3 == 2                                          # sleep after reset
    with pytest.raises(EmuError, match="INRQ set with SLEEP"):
        c.write(0, 4, 3)
    can_init(m)
    c.write(0, 4, 0)
    assert c.read(4, 4) & 1                                               # leaving init takes 11 bits
    m.cyc = c.next_at
    c.on_time(m.cyc)
    assert c.read(4, 4) & 3 == 0 and c.mode == "normal"
    with pytest.raises(EmuError, match="BTR written outside initialization mode"):
        c.write(0x1C, 4, 0)


def test_bxcan_filter_modes_scales_and_match_index(elves):
    m = machine(elves, "f405")
    c = m.can
    f16 = lambda i: i << 5                                                # noqa: E731
    with pytest.raises(EmuError, match="FINIT=0"):
        c.fmr = 0
        c.write(0x204, 4, 1)
    c.fmr = 1
    c.write(0x204, 4, 0b0101)                 # bank 0 list, bank 1 mask, bank 2 list, bank 3 mask
    c.write(0x20C, 4, 0b1100)                 # banks 2, 3 in 32-bit scale
    c.write(0x214, 4, 0b0010)                 # bank 1 to FIFO 1
    c.fr[0] = [f16(0x120) | f16(0x121) << 16, f16(0x122) | f16(0x123) << 16]
    c.fr[1] = [f16(0x200) | f16(0x700) << 16, f16(0x7FF) | 0xFFFF << 16]   # 16-bit mask: ids 0x200-0x2FF; 0x7FF
    c.fr[2] = [0x124 << 21, (0x1ABCDE << 3) | 4]                          # 32-bit list: std 0x124, ext 0x1ABCDE
    c.fr[3] = [0x124 << 21, 0xFFE00006]                                   # 32-bit mask: std 0x124 exactly
    c.write(0x21C, 4, 0b1111)
    fm = c._filter_match
    assert fm(CanFrame(0x121)) == (0, 1)                                  # bank 0, second id
    assert fm(CanFrame(0x123)) == (0, 3)
    assert fm(CanFrame(0x2AB)) == (1, 0)                                  # FIFO 1, its first filter
    assert fm(CanFrame(0x124)) == (0, 4)                                  # 32-bit list beats 32-bit mask
    assert fm(CanFrame(0x1ABCDE, ext=True)) == (0, 5)
    assert fm(CanFrame(0x125)) is None and fm(CanFrame(0x121, rtr=True)) is None
    assert fm(CanFrame(0x121, ext=True)) is None
    with pytest.raises(EmuError, match="filter bank 0 modified while active"):
        c.fmr = 0
        c.write(0x240, 4, 0)


def test_bxcan_mailboxes_fifo_and_errors(elves):
    m = machine(elves, "f405")
    m.rcc.values[0x40] |= 1 << 25
    c = can_init(m)
    c.write(0, 4, 4)                          # normal, TXFP
    m.cyc = c.next_at
    c.on_time(m.cyc)
    assert c.read(8, 4) == 0x1C000000
    c.write(0x184, 4, 2)
    c.write(0x188, 4, 0x0201)
    c.write(0x180, 4, (0x130 << 21) | 1)
    assert c.read(8, 4) & (7 << 26) == 6 << 26 and (c.read(8, 4) >> 24) & 3 == 1   # TME0=0, CODE=1
    with pytest.raises(EmuError, match="TX mailbox 0 written while not empty"):
        c.write(0x188, 4, 0)
    # no node acknowledges (no bus attached): ACK error, TEC += 8, retransmission
    m.cyc = c.next_at
    c.on_time(m.cyc)
    esr = c.read(0x18, 4)
    assert (esr >> 4) & 7 == 3 and esr >> 16 & 0xFF == 8 and c.read(8, 4) & (1 << 26) == 0
    c.bus_attached = True
    sent = []
    c.on_tx = lambda fr, cyc: sent.append(fr)
    m.cyc = c.next_at
    c.on_time(m.cyc)
    assert sent[0].id == 0x130 and sent[0].data == b"\x01\x02" and c.read(8, 4) & 3 == 3   # RQCP0, TXOK0
    c.write(8, 4, 1)
    assert c.read(8, 4) & 3 == 0
    # receive: accept-all filter, 4 frames into a 3-deep FIFO -> FOVR, RFOM releases
    c.fmr = 1
    c.fs1r, c.fm1r, c.fa1r = 1, 0, 1
    c.fr[0] = [0, 0]
    c.fmr = 0
    c.write(0x14, 4, 0b1010)                  # FMPIE0 | FOVIE0
    t = c.schedule_rx(m.cyc, [CanFrame(0x120 + i, data=bytes([i] * 8)) for i in range(4)])
    m.cyc = t
    c.on_time(m.cyc)
    rf = c.read(0x0C, 4)
    assert rf & 3 == 3 and rf & 8 and rf & 0x10 and 20 in m.scs.lines
    assert c.read(0x1B0, 4) >> 21 == 0x120 and c.read(0x1B4, 4) & 0xF == 8 and c.read(0x1B8, 4) == 0
    c.write(0x0C, 4, 0x30)                    # release + clear FOVR
    assert c.read(0x0C, 4) & 0x1F == 2 and c.read(0x1B0, 4) >> 21 == 0x121
    c.write(0x0C, 4, 0x20)
    assert c.read(0x1B0, 4) >> 21 == 0x123                                # the 4th overwrote the 3rd (RFLM=0)
    c.write(0x0C, 4, 0x20)
    assert c.read(0x0C, 4) == 0 and 20 not in m.scs.lines
    with pytest.raises(EmuError, match="FMP0=0"):
        c.read(0x1B0, 4)


# -- IWDG, SysTick, NVIC ------------------------------------------------------------------------
def test_iwdg_keys_and_expiry(elves):
    m = machine(elves, "f103")
    w = m.iwdg
    with pytest.raises(EmuError, match="without the 0x5555 unlock key"):
        w.write(4, 4, 1)
    w.write(0, 4, 0xCCCC)
    w.write(0, 4, 0x5555)
    w.write(8, 4, 500)
    assert w.read(0x0C, 4) == 2                                           # RVU while the value crosses
    w.write(0, 4, 0xAAAA)
    assert w.next_at == m.cyc + 501 * m.cycles(4 / 40_000)                # LSI 40 kHz / 4
    w.on_time(w.next_at)
    assert m._reset_pending == "IWDG"


def test_systick_counts_processor_cycles(elves):
    m = machine(elves, "f405")
    s = m.scs
    s.write(0x14, 4, 999)
    s.write(0x18, 4, 0)
    s.write(0x10, 4, 7)
    assert s.next_at == m.cyc + 1000                                      # reload, then 1000 cycles to 0
    m.cyc = s.next_at
    s.on_time(m.cyc)
    assert 15 in s.pending and s.read(0x10, 4) & (1 << 16) and not s.read(0x10, 4) & (1 << 16)
    m.cyc += 250
    assert s.read(0x18, 4) == 750


def test_nvic_priorities_and_masking(elves):
    m = machine(elves, "f405")
    s = m.scs
    s.write(0x400 + 20, 1, 0x80)
    s.write(0x400 + 37, 1, 0x4F)
    assert s.read(0x400 + 36, 4) >> 8 == 0x40                             # 4 priority bits: low nibble 0
    s.write(0x100, 4, 1 << 20)
    s.write(0x104, 4, 1 << 5)
    s.write(0x200, 4, 1 << 20)
    s.write(0x204, 4, 1 << 5)
    assert s.highest_pending() == 16 + 37                                 # 0x40 beats 0x80
    assert s.exec_priority(1, 0) == 0 and s.exec_priority(0, 0x80) == 0x80
    s.on_entry(16 + 37)
    assert s.exec_priority(0, 0) == 0x40 and s.read(0x304, 4) == 1 << 5
    s.write(0xD0C, 4, 0x05FA0000 | (6 << 8))                               # PRIGROUP 6: 1 group bit
    assert s.group(0x40) == 0 and s.group(0x80) == 0x80
    with pytest.raises(EmuError, match="without VECTKEY"):
        s.write(0xD0C, 4, 4)


def test_cycle_model_classes():
    m3, m4 = CycleModel(core="m3"), CycleModel(core="m4")
    enc = lambda *hw: b"".join(h.to_bytes(2, "little") for h in hw)      # noqa: E731
    assert m3.block_cost(enc(0x2001)).cycles == 1                         # movs
    assert m3.block_cost(enc(0x6808, 0x6849)).cycles == 3                 # ldr; ldr (pipelined)
    assert m3.block_cost(enc(0xFBB0, 0xF1F1)).cycles == 12                # udiv upper bound
    assert m3.block_cost(enc(0xFB80, 0x0100)).cycles == 5                 # smull M3
    assert m4.block_cost(enc(0xFB80, 0x0100)).cycles == 1                 # smull M4
    assert m3.block_cost(enc(0xB5F0)).cycles == 6                         # push {r4-r7, lr}
    assert m3.block_cost(enc(0xBDF0)).ends_in_branch                      # pop {.., pc}
    assert CycleModel.for_board("f103").taken_branch_penalty == 4         # P=2 + 2 wait states
    assert CycleModel.for_board("f103").block_cost(enc(0x4801)).cycles == 4   # literal load pays the WS


def test_cycle_model_fpu_classes():
    m4 = CycleModel(core="m4")
    enc = lambda *hw: b"".join(h.to_bytes(2, "little") for h in hw)      # noqa: E731
    # encodings from arm-none-eabi-as -mcpu=cortex-m4 (Cortex-M4 TRM table 7-1 timings)
    assert m4.block_cost(enc(0xEE80, 0x0A81)).cycles == 14                # vdiv.f32
    assert m4.block_cost(enc(0xEEB1, 0x0AE0)).cycles == 14                # vsqrt.f32
    assert m4.block_cost(enc(0xEE30, 0x0A20)).cycles == 1                 # vadd.f32
    assert m4.block_cost(enc(0xEE00, 0x0A81)).cycles == 3                 # vmla.f32
    assert m4.block_cost(enc(0xED90, 0x0A00)).cycles == 2                 # vldr
    assert m4.block_cost(enc(0xED2D, 0x8A02)).cycles == 3                 # vpush {s16-s17}


# -- the serial fast path (hil/emu/fast.py): the C side of USART1 against the same rules -------
class CBus:
    """USART1 registers through the C hook's callbacks, as the firmware's accesses reach them."""

    def __init__(self, m):
        import ctypes

        from hil.emu import fast

        self.m, self.lib, self.ct = m, fast._LIB, ctypes
        self.ref = m._hook._ref
        self.lib.uprise_usart_read.restype = ctypes.c_uint64
        self.lib.uprise_usart_read.argtypes = (ctypes.c_void_p, ctypes.c_uint64, ctypes.c_uint, ctypes.c_void_p)
        self.lib.uprise_usart_write.argtypes = (ctypes.c_void_p, ctypes.c_uint64, ctypes.c_uint, ctypes.c_uint64,
                                                ctypes.c_void_p)
        self.lib.uprise_usart_time.argtypes = (ctypes.c_void_p,)
        m._cfg_dirty = True
        m._sync_out()

    def read(self, off):
        return self.lib.uprise_usart_read(None, off, 4, self.ref)

    def write(self, off, v):
        self.lib.uprise_usart_write(None, off, 4, v, self.ref)

    def at(self, cyc):
        self.m.cyc = cyc
        return self.lib.uprise_usart_time(self.ref)


def test_usart_fast_path_keeps_the_flag_semantics(elves):
    m = machine(elves, "f405")
    assert m.fast and m.fast_stats()["on"]
    u = usart_ready(m)
    u.nominal_baud = 1_000_000
    u.write(0x08, 4, 16)
    u.write(0x0C, 4, (1 << 13) | (1 << 3) | (1 << 2) | (1 << 5))
    u.checked_pins = True                     # usart_ready muxed the pins; Python checked them once
    bus = CBus(m)
    before = m.fast_stats()["register_accesses"]
    t = u.schedule_rx(m.cyc, b"\x11\x22")
    assert bus.at(t - 1) == 0 and bus.read(0) & 0x20 and m._st.f_line and m._st.f_pending   # RXNE, line, pending
    assert bus.at(t) == 0
    sr = bus.read(0)
    assert sr & 0x08 and sr & 0x20 and m.usart.stats["rx_overruns"] == 1                    # ORE: second byte lost
    assert bus.read(4) == 0x11                                                             # DR keeps the first
    assert not bus.read(0) & 0x28 and not m._st.f_line                                     # SR-then-DR clears both
    assert bus.read(0) & 0xC0 == 0xC0
    bus.write(4, 0x55)
    assert bus.read(0) & 0xC0 == 0x80                                                      # TXE=1, TC=0
    bus.write(4, 0x66)
    assert not bus.read(0) & 0x80                                                          # holding register full
    assert m.fast_stats()["register_accesses"] - before == 9                               # all served in C
    sent = []
    u.on_tx = lambda b, c: sent.append((b, c))
    end = u.shift_until
    assert bus.at(end) == 1                    # every byte handed over at once unless told otherwise
    u.drain_tx()
    assert sent == [(0x55, end)] and not bus.read(0) & 0x40 and bus.read(0) & 0x80       # 0x66 shifting: TXE
    u.hand_over_on(0)
    assert bus.at(u.shift_until) == 0         # 0x66 is not a packet end: batched
    assert bus.read(0) & 0xC0 == 0xC0 and u.stats["tx_bytes"] == 2
    u.drain_tx()
    assert [b for b, _ in sent] == [0x55, 0x66]
    # what the C side does not cover goes to the Python model, errors included
    bus.write(0x0C, (1 << 13) | (1 << 3) | (1 << 2) | (1 << 5) | (1 << 7))               # TXEIE: line from TXE
    assert m._st.f_line
    u.write(4, 4, 1)
    u.write(4, 4, 2)
    m.emulating = True                         # as inside emu_start: the callback keeps the error
    bus.write(4, 3)                            # DR written while TXE = 0: the Python model's violation
    m.emulating = False
    assert isinstance(m._error, EmuError) and "DR written while TXE = 0" in str(m._error)


def test_usart_fast_path_leaves_undeliverable_bytes_to_python(elves):
    m = machine(elves, "f405")
    u = usart_ready(m)
    u.nominal_baud = 1_000_000
    u.write(0x08, 4, 16)
    u.write(0x0C, 4, (1 << 13) | (1 << 3) | (1 << 2) | (1 << 5))
    bus = CBus(m)                              # pins not checked yet: the first byte is Python's
    t = u.schedule_rx(m.cyc, b"\x11")
    assert bus.at(t) == 2 and u.rx_pending() == 1
    u.on_time(t)
    assert u.checked_pins and u.read(4, 4) == 0x11 and u.rx_pending() == 0


def test_usart_receive_queue_overflow_is_loud(elves):
    from hil.emu.fast import RXQ_SIZE

    m = machine(elves, "f405")
    u = usart_ready(m)
    u.schedule_rx(m.cyc, bytes(RXQ_SIZE))
    with pytest.raises(EmuError, match=f"more than {RXQ_SIZE} bytes scheduled ahead on RX"):
        u.schedule_rx(m.cyc, b"\x00")
    assert u.rx_pending() == RXQ_SIZE                  # nothing lost or overwritten
