"""The emulated MCU: an ELF in unicorn (Cortex-M3/M4), the memory map, the peripheral models,
exception entry/return and the emulator's own time.

``Machine(elf, board)`` loads the very ELF that ``codegen build --target stm32`` writes,
maps flash/RAM of the part, routes every access to 0x40000000-0x4007FFFF and to the System
Control Space to the register models (anything without a model is an EmuError naming the
address and the peripheral), paints the stack, and resets the core from the vector table.
``run(until_cycle)`` executes: the core clock drives time (cycles from hil/emu/cycles.py,
counted per basic block); WFI skips to the next peripheral event; interrupts are taken at
basic-block boundaries with the ARMv7-M exception model (ARMv7-M ARM B1.5.6 entry: the
8-word frame, 26 with FP context, 8-byte alignment via xPSR bit 9, EXC_RETURN in LR;
B1.5.8 return; tail-chaining; priorities and PRIMASK/BASEPRI masking).

unicorn's QEMU core runs the instructions in thread mode; this module keeps the handler
state (active exceptions, IPSR) itself. A branch to EXC_RETURN (0xFFFFFFxx) stops unicorn
with UC_ERR_EXCEPTION, which is where the return is performed.
"""
from __future__ import annotations

import bisect
import ctypes
import operator
import os
import struct

from elftools.elf.elffile import ELFFile
from unicorn import (UC_ARCH_ARM, UC_ERR_EXCEPTION, UC_ERR_FETCH_UNMAPPED, UC_ERR_INSN_INVALID,
                     UC_ERR_READ_UNMAPPED, UC_ERR_WRITE_UNMAPPED, UC_HOOK_CODE, UC_HOOK_INTR, UC_MODE_THUMB, Uc,
                     UcError)
from unicorn import arm_const as A

from . import gpio, rcc
from .boards import BOARDS, CAN1_BASE, IWDG_BASE, BoardSpec
from .bxcan import BxCan
from .cycles import CycleModel
from .fast import PYLIB as _uclib
from .fast import BlockHook, RegBatch, Regs
from .iwdg import Iwdg
from .periph import EmuError
from .scs import BUSFAULT, HARDFAULT, SCS, USAGEFAULT
from .usart import Usart

FLASH_BASE, RAM_BASE = 0x08000000, 0x20000000
PERIPH_BASE, PERIPH_SIZE = 0x40000000, 0x00080000
PPB_BASE, PPB_SIZE = 0xE0000000, 0x00100000
STACK_PAINT = 0xC5AC5AC5
R = A
FRAME_REGS = (R.UC_ARM_REG_R0, R.UC_ARM_REG_R1, R.UC_ARM_REG_R2, R.UC_ARM_REG_R3, R.UC_ARM_REG_R12,
              R.UC_ARM_REG_LR, R.UC_ARM_REG_PC, R.UC_ARM_REG_XPSR)
S_REGS = tuple(getattr(R, f"UC_ARM_REG_S{i}") for i in range(16))
CORE_REGS = [getattr(R, f"UC_ARM_REG_R{i}") for i in range(13)] + [R.UC_ARM_REG_SP, R.UC_ARM_REG_LR, R.UC_ARM_REG_PC]
RESET_CAUSE_FLAG = {"IWDG": 1 << 29, "SYSRESETREQ": 1 << 28}


class Machine:
    """One emulated STM32 (``board``: f405 | f103 | f100) running ``elf``."""

    def __init__(self, elf, board: str, *, hse_present: bool = True, strict: bool = True, fast: bool | None = None):
        if board not in BOARDS:
            raise EmuError(f"no emulator model of board {board!r}; choose {', '.join(BOARDS)}")
        self.spec: BoardSpec = BOARDS[board]
        self.strict = strict
        self.violations: list[str] = []
        self.faults: list[str] = []
        self.resets: list[tuple[int, str]] = []
        self.model = CycleModel.for_board(board)
        self.hz = self.spec.hsi_hz
        self.emulating = False
        self._reset_pending: str | None = None
        self._yield = False
        self._error: BaseException | None = None
        self._fault_pending: int | None = None
        self.sleeping = False
        self.ipsr = 0
        # the serial fast path in the C hook (hil/emu/fast.py); off: the Python models alone
        self.fast = (not os.environ.get("UPRISE_EMU_SLOW")) if fast is None else fast
        self._cfg_dirty = True
        self._load(elf)
        self.uc = uc = Uc(UC_ARCH_ARM, UC_MODE_THUMB)
        uc.ctl_set_cpu_model(A.UC_CPU_ARM_CORTEX_M4 if self.spec.core == "m4" else A.UC_CPU_ARM_CORTEX_M3)
        uc.mem_map(FLASH_BASE, _round(self.spec.flash_size))
        uc.mem_map(RAM_BASE, _round(self.spec.ram_size))
        for addr, data in self.segments:
            uc.mem_write(addr, data)
        self._flash_image = bytes(uc.mem_read(FLASH_BASE, self.flash_used))
        self._hook = BlockHook(uc, FLASH_BASE, _round(self.spec.flash_size), self.model.taken_branch_penalty,
                               self._block_miss)
        self._st = self._hook.state
        self.regs = Regs(uc)
        self._entry_regs = RegBatch(uc, (*FRAME_REGS, A.UC_ARM_REG_SP, A.UC_ARM_REG_CONTROL))
        self._entry_out = RegBatch(uc, (A.UC_ARM_REG_SP, A.UC_ARM_REG_LR, A.UC_ARM_REG_XPSR))
        self._ret_regs = RegBatch(uc, (*FRAME_REGS[:6], A.UC_ARM_REG_SP, A.UC_ARM_REG_XPSR))
        self._masks = RegBatch(uc, (A.UC_ARM_REG_PRIMASK, A.UC_ARM_REG_BASEPRI))
        self._frame_buf = ctypes.create_string_buffer(0x68)
        self._build_peripherals(hse_present)
        self._fast_setup()
        self._probes: dict[int, list] = {}
        if not os.environ.get("UPRISE_EMU_NO_INTR"):
            self._hook.add_intr()
        self._div_hooks()
        self.paint_stack()
        self._core_reset()

    # -- loading ------------------------------------------------------------------------
    def _load(self, elf) -> None:
        try:
            fh = open(elf, "rb")
        except OSError as exc:
            raise EmuError(f"firmware image {elf}: {exc.strerror}") from None
        with fh:
            ef = ELFFile(fh)
            if ef["e_machine"] != "EM_ARM":
                raise EmuError(f"{elf}: not an ARM ELF ({ef['e_machine']})")
            self.segments = []
            end = FLASH_BASE
            for seg in ef.iter_segments():
                if seg["p_type"] != "PT_LOAD" or not seg["p_filesz"]:
                    continue
                data = seg.data()
                lma, vma = seg["p_paddr"], seg["p_vaddr"]
                if not (FLASH_BASE <= lma and lma + len(data) <= FLASH_BASE + self.spec.flash_size):
                    raise EmuError(f"{elf}: segment at 0x{lma:08x} is outside the {self.spec.name}'s flash")
                self.segments.append((lma, data))
                end = max(end, lma + len(data))
                # .data is copied by Reset_Handler from its load address: only the LMA is written
                del vma
            self.flash_used = (end - FLASH_BASE + 3) & ~3
            self.symbols = {}
            symtab = ef.get_section_by_name(".symtab")
            if symtab is None:
                raise EmuError(f"{elf}: no symbol table (the emulator needs _sstack/_estack and the handlers)")
            self._func_syms = {}
            for s in symtab.iter_symbols():
                if s.name:
                    self.symbols[s.name] = s["st_value"]
                    if s["st_info"]["type"] == "STT_FUNC":
                        self._func_syms[s.name] = (s["st_value"], s["st_size"])
        for need in ("_estack", "_sstack", "Reset_Handler"):
            if need not in self.symbols:
                raise EmuError(f"{elf}: symbol {need} missing: not a uprise firmware image")

    def _build_peripherals(self, hse_present: bool) -> None:
        s = self.spec
        self.scs = SCS(self)
        self.blocks: dict[int, tuple] = {}      # 1 KiB page -> (peripheral, base, clock gate)
        if s.family == "f4":
            self.rcc = rcc.RccF4(self, 0x40023800, hse_present)
            self.flash = rcc.Flash(self, 0x40023C00)
            self.gpio = {"A": gpio.GpioF4(self, 0x40020000, "A"), "B": gpio.GpioF4(self, 0x40020400, "B")}
            self.afio = None
            en_gpio = {"A": (0x30, 0), "B": (0x30, 1)}
            en_usart, en_can, en_pwr = (0x44, 4), (0x40, 25), (0x40, 28)
        else:
            self.rcc = rcc.RccF1(self, 0x40021000, hse_present)
            self.flash = rcc.Flash(self, 0x40022000)
            self.gpio = {"A": gpio.GpioF1(self, 0x40010800, "A"), "B": gpio.GpioF1(self, 0x40010C00, "B")}
            self.afio = gpio.Afio(self, 0x40010000)
            en_gpio = {"A": (0x18, 2), "B": (0x18, 3)}
            en_usart, en_can, en_pwr = (0x18, 14), (0x1C, 25), (0x1C, 28)
            self._add(self.afio, (0x18, 0))
        self.pwr = rcc.Pwr(self, 0x40007000)
        self.usart = Usart(self, s.usart1_base, s.usart1_irq, pclk=self.rcc.pclk2_hz, pins_ok=self._usart_pins)
        self.iwdg = Iwdg(self, IWDG_BASE)
        self.can = BxCan(self, CAN1_BASE, s.can_filter_banks, self.rcc.pclk1_hz, pins_ok=self._can_pins) \
            if s.has_can else None
        self._add(self.rcc, None)
        self._add(self.flash, None)
        self._add(self.pwr, en_pwr)
        for port, p in self.gpio.items():
            self._add(p, en_gpio[port])
        self._add(self.usart, en_usart)
        self._usart_gate = en_usart
        self._add(self.iwdg, None)
        if self.can is not None:
            self._add(self.can, en_can)
        self.timed = [p for p in (self.scs, self.rcc, self.usart, self.iwdg, self.can) if p is not None]

    def _add(self, p, gate) -> None:
        for page in range(p.base, p.base + p.size, 0x400):
            self.blocks[page] = (p, p.base, gate)

    # -- the serial fast path (hil/emu/fast.py) -------------------------------------------
    def _fast_setup(self) -> None:
        """USART1 and IWDG pages go to the C register callbacks (the rest of the peripheral
        space and the SCS to Python); the C hook state gets the constants it needs."""
        st, s = self._st, self.spec
        st.fast_on = int(self.fast)
        st.f_exc = 16 + s.usart1_irq
        st.vector = self._vector(16 + s.usart1_irq)
        st.ram_hi = RAM_BASE + s.ram_size
        st.sstack = self.symbols["_sstack"]
        st.exc_entry, st.exc_exit = self.model.exc_entry, self.model.exc_exit
        st.u_base, st.iw_base = s.usart1_base, IWDG_BASE
        self._hook.fallbacks(self._py_read, self._py_write, self._py_intr)
        c_pages = sorted((s.usart1_base, IWDG_BASE))
        lo = PERIPH_BASE
        for page in c_pages:
            if page > lo:
                self.uc.mmio_map(lo, page - lo, self._mmio_read, lo, self._mmio_write, lo)
            self._hook.mmio_c(page, 0x400, "usart" if page == s.usart1_base else "iwdg")
            lo = page + 0x400
        self.uc.mmio_map(lo, PERIPH_BASE + PERIPH_SIZE - lo, self._mmio_read, lo, self._mmio_write, lo)
        self.uc.mmio_map(PPB_BASE, PPB_SIZE, self._mmio_read, PPB_BASE, self._mmio_write, PPB_BASE)
        if self.fast:
            for addr in self._thumb_insns(0xBF30):
                self._hook.add_wfi(addr)

    def _thumb_insns(self, hw: int):
        """Addresses of the 16-bit instruction ``hw`` in the image (walked as Thumb-2; the C
        WFI hook checks the halfword again, so a literal that decodes as one is harmless)."""
        code = self._flash_image
        i = 0
        while i + 1 < len(code):
            h = code[i] | code[i + 1] << 8
            if (h >> 11) in (0b11101, 0b11110, 0b11111):
                i += 4
                continue
            if h == hw:
                yield FLASH_BASE + i
            i += 2

    def _sync_in(self) -> None:
        """C -> Python before any Python model code runs: a handler that the C hook entered
        becomes an active exception of the SCS, the USART line and pending bit are copied."""
        st, scs = self._st, self.scs
        e = st.f_exc
        if st.f_active:
            st.f_active = 0
            scs.active.append(e)
            self.ipsr = e
        pend, lines = scs.pending, scs.lines
        if st.f_pending:
            pend.add(e)
        elif pend:
            pend.discard(e)
        if st.f_line:
            lines.add(e - 16)
        elif lines:
            lines.discard(e - 16)

    def _sync_out(self) -> None:
        """Python -> C after Python model code ran: the exception state the C hook decides on.
        A stale py_block = 1 only sends the decision to Python; Python adds a pending
        exception only through SCS.pend, whose irq_changed() stops the core at the next block
        boundary, before the hook looks at py_block (and active ones only in _take)."""
        st, scs = self._st, self.scs
        e = st.f_exc
        st.f_pending = e in scs.pending
        st.f_line = (e - 16) in scs.lines
        pend = scs.pending
        st.py_block = bool(scs.active) or (bool(pend) and any(x != e and scs._ready(x) for x in pend))
        if self._cfg_dirty:
            self._sync_cfg()

    def _sync_cfg(self) -> None:
        """Python -> C: configuration (priorities, enables, clocks, USART set-up). Done after
        Python register writes other than bxCAN's and IWDG's, and before an emulation pass
        after anything else that may change it (a reset, a clock switch, RCC or USART events)."""
        self._cfg_dirty = False
        st, scs = self._st, self.scs
        e = st.f_exc
        st.f_enabled = (e - 16) in scs.enabled
        st.f_prio = scs.group(scs.priority(e))
        st.grp_mask = ~((1 << (scs.prigroup + 1)) - 1) & 0xFF
        st.stkalign = bool(scs.ccr & 0x200)
        u = self.usart
        st.u_clk = self.rcc.clock_enabled(*self._usart_gate)
        st.u_cfg = u.config_ok()
        st.u_frame = u.tx_frame_cycles()

    def _py_read(self, addr: int, size: int) -> int:
        return self._mmio_read(self.uc, addr, size, 0)

    def _py_write(self, addr: int, size: int, value: int) -> None:
        self._mmio_write(self.uc, addr, size, value, 0)

    def _py_intr(self, intno: int) -> None:
        self._sync_in()
        self._on_intr(self.uc, intno, None)
        self._sync_out()

    # -- pins ---------------------------------------------------------------------------
    def _usart_pins(self) -> str | None:
        if self.spec.family == "f4":
            g = self.gpio["A"]
            bad = [f"PA{p}" for p in (9, 10) if g.pin_af(p) != 7]
            return f"{', '.join(bad)} not in alternate function 7 (USART1): the line never reaches the pins " \
                   f"(RM0090 s.8.3.2)" if bad else None
        if self.afio.values[0x04] & 4:
            return "AFIO_MAPR.USART1_REMAP=1 moves USART1 to PB6/PB7, not modelled"
        g = self.gpio["A"]
        if not g.pin_af_output(9):
            return f"PA9 (USART1_TX) is not an alternate-function output (CRH nibble 0x{g.nibble(9):x}, RM0008 s.9.1.4)"
        if not g.pin_input(10):
            return f"PA10 (USART1_RX) is not an input (CRH nibble 0x{g.nibble(10):x})"
        return None

    def _can_pins(self) -> str | None:
        if self.spec.family == "f4":
            g = self.gpio["B"]
            bad = [f"PB{p}" for p in (8, 9) if g.pin_af(p) != 9]
            return f"{', '.join(bad)} not in alternate function 9 (CAN1): the controller is not on the bus" \
                if bad else None
        remap = self.afio.can_remap()
        if remap != 2:
            return f"AFIO_MAPR.CAN_REMAP={remap:02b}: the model wires the board's transceiver to PB8/PB9 (remap 10)"
        g = self.gpio["B"]
        if not g.pin_af_output(9):
            return f"PB9 (CAN_TX) is not an alternate-function output (CRH nibble 0x{g.nibble(9):x})"
        if not g.pin_input(8):
            return f"PB8 (CAN_RX) is not an input (CRH nibble 0x{g.nibble(8):x})"
        return None

    # -- memory-mapped I/O --------------------------------------------------------------
    def _route(self, addr: int):
        if PPB_BASE <= addr < PPB_BASE + PPB_SIZE:
            if 0xE000E000 <= addr < 0xE000F000:
                return self.scs, 0xE000E000, None
            raise EmuError(f"access to 0x{addr:08x}: {_ppb_name(addr)} is not modelled (pc 0x{self.pc_hint():08x})")
        hit = self.blocks.get(addr & ~0x3FF)
        if hit is None:
            raise EmuError(f"access to 0x{addr:08x}: no peripheral model at this address on the {self.spec.name} "
                           f"(pc 0x{self.pc_hint():08x})")
        return hit

    def _gate(self, p, gate, addr) -> None:
        if gate is not None and not self.rcc.clock_enabled(*gate):
            self.violation(f"{p.name} accessed at 0x{addr:08x} while its clock is off "
                           f"(RCC +0x{gate[0]:02x} bit {gate[1]}): silicon ignores the access")

    def _mmio_read(self, uc, offset, size, base):
        addr = base + offset
        try:
            p, pbase, gate = self._route(addr)
            if p is self.scs or p is self.usart:      # the models that see the C hook's state
                self._sync_in()
                self._gate(p, gate, addr)
                v = p.read(addr - pbase, size)
                self._sync_out()
                return v
            self._gate(p, gate, addr)
            return p.read(addr - pbase, size)
        except BaseException as exc:  # noqa: BLE001 -- re-raised after emu_start (a callback cannot raise)
            self._abort(exc)
            return 0

    def _mmio_write(self, uc, offset, size, value, base):
        addr = base + offset
        try:
            p, pbase, gate = self._route(addr)
            if p is self.scs or p is self.usart:
                self._sync_in()
                self._gate(p, gate, addr)
                p.write(addr - pbase, size, value)
                self._cfg_dirty = True
                self._sync_out()
                return
            self._gate(p, gate, addr)
            p.write(addr - pbase, size, value)
            # a new pending exception stops the core before the C hook could take one (irq_changed);
            # clocks, pins and wait states are configuration the hook needs
            if p is not self.can and p is not self.iwdg:
                self._sync_cfg()
        except BaseException as exc:  # noqa: BLE001
            self._abort(exc)

    def _abort(self, exc: BaseException) -> None:
        if not self.emulating:
            raise exc
        if self._error is None:
            self._error = exc
        self.uc.emu_stop()

    # -- services for the models ---------------------------------------------------------
    def cycles(self, seconds: float) -> int:
        return max(1, int(round(seconds * self.hz)))

    def set_clock(self, hz: int) -> None:
        self.hz = hz
        self._cfg_dirty = True

    def pc_hint(self) -> int:
        try:
            return self.uc.reg_read(A.UC_ARM_REG_PC)
        except Exception:  # noqa: BLE001 -- only for messages
            return 0

    def violation(self, msg: str) -> None:
        self.violations.append(msg)
        if self.strict:
            raise EmuError(f"driver error: {msg} (pc 0x{self.pc_hint():08x})")

    def irq_changed(self) -> None:
        self.stop_at = 0          # re-evaluate at the next block boundary

    def timer_changed(self, p) -> None:
        n = p.exec_next_at if p is self.usart and self.fast else p.next_at
        if n is not None and n < self.stop_at:
            self.stop_at = n

    def request_yield(self) -> None:
        """Make run() return at the next opportunity (the host side has something to do)."""
        self._yield = True
        self.stop_at = 0

    def request_reset(self, cause: str) -> None:
        self._reset_pending = cause
        self.stop_at = 0

    def next_event(self, executing: bool = False) -> int | None:
        """The earliest peripheral event. ``executing``: the one that must stop the core
        (with the fast path on, the C hook itself delivers the bytes on USART1 RX)."""
        t = None
        for p in self.timed:
            n = p.exec_next_at if executing and p is self.usart and self.fast else p.next_at
            if n is not None and (t is None or n < t):
                t = n
        return t

    # -- stack ---------------------------------------------------------------------------
    def paint_stack(self) -> None:
        lo, hi = self.symbols["_sstack"], self.symbols["_estack"]
        self.uc.mem_write(lo, STACK_PAINT.to_bytes(4, "little") * ((hi - lo) // 4))

    def stack_high_water(self) -> int:
        """Bytes of the reserved stack ever written (painted-stack scan from the bottom)."""
        lo, hi = self.symbols["_sstack"], self.symbols["_estack"]
        data = bytes(self.uc.mem_read(lo, hi - lo))
        pat = STACK_PAINT.to_bytes(4, "little")
        i = 0
        while i < len(data) and data[i:i + 4] == pat:
            i += 4
        return len(data) - i

    @property
    def stack_reserved(self) -> int:
        return self.symbols["_estack"] - self.symbols["_sstack"]

    # -- reset ---------------------------------------------------------------------------
    def _vector(self, n: int) -> int:
        off = 4 * n
        return int.from_bytes(self._flash_image[off:off + 4], "little")

    def _core_reset(self) -> None:
        uc = self.uc
        for r in CORE_REGS:
            uc.reg_write(r, 0)
        uc.reg_write(A.UC_ARM_REG_PRIMASK, 0)
        uc.reg_write(A.UC_ARM_REG_BASEPRI, 0)
        uc.reg_write(A.UC_ARM_REG_CONTROL, 0)
        uc.reg_write(A.UC_ARM_REG_XPSR, 0x01000000)
        uc.reg_write(A.UC_ARM_REG_SP, self._vector(0))
        uc.reg_write(A.UC_ARM_REG_LR, 0xFFFFFFFF)
        self.pc = self._vector(1) & ~1
        self.ipsr = 0
        self.sleeping = False
        self.irq_wait = False
        self._st.prev_end = 0

    def system_reset(self, cause: str) -> None:
        """RM0090 s.7.1.2 / RM0008 s.7.1.2: a system reset resets every register but the RCC
        reset flags (which say why) and leaves SRAM as it was (.noinit survives)."""
        self.resets.append((self.cyc, cause))
        if self.emulating:
            raise EmuError("reset requested during emulation")
        self._cfg_dirty = True
        self.rcc.system_reset(RESET_CAUSE_FLAG.get(cause, 0))
        for p in (self.scs, self.flash, self.pwr, self.usart, self.iwdg, self.can, self.afio, *self.gpio.values()):
            if p is not None:
                p.reset()
        self.hz = self.spec.hsi_hz
        self._core_reset()

    def patch_code(self, addr: int, data: bytes) -> bytes:
        """Replace code in flash (a test's fault injection); returns the old bytes. The
        translation cache and the cycle table are flushed for the range."""
        addr &= ~1
        old = bytes(self.uc.mem_read(addr, len(data)))
        self.uc.mem_write(addr, data)
        off = addr - FLASH_BASE
        if 0 <= off < len(self._flash_image):
            img = bytearray(self._flash_image)
            img[off:off + len(data)] = data[:len(img) - off]
            self._flash_image = bytes(img)
        self.uc.ctl_remove_cache(addr, addr + len(data))
        for a in range(max(FLASH_BASE, addr - 0x100), addr + len(data), 2):   # blocks that may cover it
            slot = (a - FLASH_BASE) >> 1
            if 0 <= slot < len(self._hook.cost):
                self._hook.cost[slot] = 0
        return old

    # -- profiling probes ----------------------------------------------------------------
    def probe(self, addr: int, fn) -> None:
        """Call ``fn(machine)`` whenever the instruction at ``addr`` is about to execute."""
        addr &= ~1
        if addr not in self._probes:
            self._probes[addr] = []
            self.uc.hook_add(UC_HOOK_CODE, self._on_probe, None, addr, addr)
        self._probes[addr].append(fn)

    def _on_probe(self, uc, addr, size, _ud):
        self._sync_in()
        for fn in self._probes.get(addr, ()):
            fn(self)
        self._sync_out()

    def block_start_cycle(self) -> int:
        """Cycle count at the start of the basic block now executing (for probes)."""
        return self._st.cyc - self._st.last_block

    # -- the core loop -------------------------------------------------------------------
    def _block_miss(self, addr: int, size: int) -> int:
        return self.model.block_cost(bytes(self.uc.mem_read(addr, size)), addr).cycles

    # the C hook's state, seen as attributes
    @property
    def cyc(self) -> int:
        return self._st.cyc

    @cyc.setter
    def cyc(self, v: int) -> None:
        self._st.cyc = v

    @property
    def stop_at(self) -> int:
        return self._st.stop_at

    @stop_at.setter
    def stop_at(self, v: int) -> None:
        self._st.stop_at = max(0, v)

    @property
    def irq_wait(self) -> bool:
        return bool(self._st.irq_wait)

    @irq_wait.setter
    def irq_wait(self, v: bool) -> None:
        self._st.irq_wait = int(bool(v))

    @property
    def blocks_executed(self) -> int:
        return self._st.blocks

    def _counter(name):  # noqa: N805 -- a property factory used in the class body
        return property(operator.attrgetter(f"_st.{name}"), lambda self, v: setattr(self._st, name, v))

    isr_cycles = _counter("isr_cycles")          # cycles in exception handlers (entry to final exit)
    _isr_start = _counter("isr_start")
    sleep_cycles = _counter("sleep_cycles")
    n_exceptions = _counter("n_exceptions")
    del _counter

    def profile_functions(self, on: bool = True) -> None:
        """Count the cycles of every basic block by its start address (for function_cycles)."""
        if on:
            self._prof = (ctypes.c_uint64 * len(self._hook.cost))()
            self._st.prof = ctypes.cast(self._prof, ctypes.POINTER(ctypes.c_uint64))
        else:
            self._st.prof = None

    def function_cycles(self) -> dict[str, int]:
        """Cycles per function of the ELF since profile_functions() (blocks attributed by
        their start address; exception entry/exit and sleep are reported apart)."""
        out: dict[str, int] = {}
        prof = getattr(self, "_prof", None)
        if prof is None:
            return out
        ranges = self._func_ranges()
        starts = [r[0] for r in ranges]
        for slot, c in enumerate(prof):
            if not c:
                continue
            addr = FLASH_BASE + 2 * slot
            i = bisect.bisect_right(starts, addr) - 1
            name = ranges[i][2] if i >= 0 and addr < ranges[i][1] else f"0x{addr:08x}"
            out[name] = out.get(name, 0) + c
        return out

    def _func_ranges(self) -> list[tuple[int, int, str]]:
        if not hasattr(self, "_funcs"):
            self._funcs = sorted((v & ~1, (v & ~1) + max(2, size), n) for n, (v, size) in self._func_syms.items())
        return self._funcs

    def fast_stats(self) -> dict:
        st = self._st
        return {"on": bool(st.fast_on), "entries": st.fast_entries, "returns": st.fast_returns,
                "wfi_wakes": st.fast_sleeps, "register_accesses": st.fast_mmio}

    def run(self, until: int) -> None:
        """Execute until the core clock reaches cycle ``until`` (or a little after: blocks
        are atomic)."""
        self._yield = False
        while self.cyc < until and not self._yield:
            if self._reset_pending:
                cause, self._reset_pending = self._reset_pending, None
                self.system_reset(cause)
            now = self.cyc
            for p in self.timed:
                n = p.next_at
                if n is not None and n <= now:
                    if p is self.rcc or p is self.usart:
                        self._cfg_dirty = True        # clocks became ready, USART pins checked
                    p.on_time(now)
            if self._reset_pending or self._yield:
                continue
            self._dispatch()
            nxt = self.next_event(executing=not self.sleeping)
            stop = until if nxt is None or nxt > until else nxt
            if self.sleeping:
                if self.cyc < stop:
                    self.sleep_cycles += stop - self.cyc
                    self.cyc = stop
                continue
            self._exec(stop)

    def _exec(self, stop: int) -> None:
        uc = self.uc
        self.stop_at = stop
        self._st.stopped = 0
        self.emulating = True
        self._sync_out()
        try:
            uc._hook_exception = None
            status = _uclib.uc_emu_start(uc._uch, self.pc | 1, 0x1FFFFFFE, 0, 0)
            self._sync_in()
            if self._st.txo_head != self._st.txo_tail:
                self.usart.drain_tx()
            if status != 0:
                raise UcError(status)
            if self._error is not None:
                err, self._error = self._error, None
                raise err
            if uc._hook_exception is not None:
                raise uc._hook_exception
            self.pc = self.regs.read(A.UC_ARM_REG_PC)
            if not self._st.stopped and self._fault_pending is None:
                off = self.pc - 2 - FLASH_BASE
                hw = int.from_bytes(self._flash_image[off:off + 2], "little") if 0 <= off < len(self._flash_image) \
                    else int.from_bytes(uc.mem_read(self.pc - 2, 2), "little")
                if hw in (0xBF30, 0xBF20):          # WFI / WFE: sleep until an event
                    self.sleeping = True
                    if self.scs.scr & 4:
                        raise EmuError(f"WFI with SCR.SLEEPDEEP set at 0x{self.pc - 2:08x}: Stop mode is not modelled")
                else:
                    raise EmuError(f"emulation stopped at 0x{self.pc:08x} for no modelled reason")
        except UcError as exc:
            self._sync_in()
            self.pc = self.regs.read(A.UC_ARM_REG_PC)
            self.emulating = False
            if exc.errno in (UC_ERR_EXCEPTION, UC_ERR_FETCH_UNMAPPED) and self.pc >= 0xFFFFFF00:
                self._exc_return(self.pc | 1)
                return
            self._cpu_fault(exc)
        finally:
            self.emulating = False
        if self._fault_pending is not None:
            exc_no, self._fault_pending = self._fault_pending, None
            self._take(exc_no)

    def _on_intr(self, uc, intno, _ud):
        """QEMU's CPU exception, caught without leaving emu_start: a branch to EXC_RETURN
        (performed here, execution goes on in the interrupted code) or a fault."""
        try:
            pc = self.regs.read(A.UC_ARM_REG_PC)
            if pc >= 0xFFFFFF00:
                self._exc_return(pc | 1)
            else:
                self.pc = pc
                self.faults.append(f"usage fault (undefined instruction or invalid state, QEMU exception "
                                   f"{intno}) at 0x{pc:08x}, cycle {self.cyc}")
                self._take(self._fault_exception(USAGEFAULT))
            self.regs.write(A.UC_ARM_REG_PC, self.pc | 1)
            if self._reset_pending or self.stop_at == 0:
                uc.emu_stop()
        except BaseException as exc:  # noqa: BLE001
            self._abort(exc)

    def _cpu_fault(self, exc: UcError) -> None:
        kind = {UC_ERR_READ_UNMAPPED: "bus fault (read of unmapped memory)",
                UC_ERR_WRITE_UNMAPPED: "bus fault (write to unmapped memory)",
                UC_ERR_FETCH_UNMAPPED: "bus fault (instruction fetch from unmapped memory)",
                UC_ERR_INSN_INVALID: "usage fault (undefined instruction)",
                UC_ERR_EXCEPTION: "usage fault (undefined instruction or invalid state)"}.get(exc.errno)
        if kind is None:
            raise EmuError(f"CPU error at 0x{self.pc:08x}: {exc}") from None
        self.faults.append(f"{kind} at 0x{self.pc:08x}, cycle {self.cyc}")
        bus = exc.errno in (UC_ERR_READ_UNMAPPED, UC_ERR_WRITE_UNMAPPED, UC_ERR_FETCH_UNMAPPED)
        self._take(self._fault_exception(BUSFAULT if bus else USAGEFAULT))

    def _fault_exception(self, exc: int) -> int:
        """Configurable faults escalate to HardFault when disabled in SHCSR or masked (B1.5.4)."""
        en = {BUSFAULT: 1 << 17, USAGEFAULT: 1 << 18}.get(exc, 0)
        if not (self.scs.shcsr_en & en):
            return HARDFAULT
        if self.scs.group(self.scs.priority(exc)) >= self._exec_priority():
            return HARDFAULT
        return exc

    def _exec_priority(self) -> int:
        return self.scs.exec_priority(*self._masks.read())

    def _dispatch(self) -> None:
        """Take the highest pending exception if its priority beats the current one; wake
        from WFI on any pending exception that PRIMASK alone holds back (B1.5.19)."""
        exc = self.scs.highest_pending()
        self.irq_wait = False
        if exc is None:
            return
        primask, basepri = self._masks.read()
        prio = self.scs.group(self.scs.priority(exc))
        if prio < self.scs.exec_priority(primask, basepri):
            self.sleeping = False
            self._take(exc)
        else:
            if prio < self.scs.exec_priority(0, basepri):
                self.sleeping = False                 # WFI wakes, the handler waits for CPSIE
            # held back by PRIMASK/BASEPRI: the block hook watches them; held back by an active
            # handler of higher priority: its exception return re-checks
            self.irq_wait = prio < self.scs.exec_priority(0, 0)

    def _take(self, exc: int, tail_from: int | None = None) -> None:
        uc = self.uc
        vec = self._vector(exc)
        if vec == 0 or exc >= 16 + self.spec.num_irqs:
            raise EmuError(f"exception {exc} taken but the vector table has no handler for it")
        if tail_from is not None:             # tail-chaining: the frame stays on the stack
            self.regs.write(A.UC_ARM_REG_LR, tail_from)
            self.cyc += self.model.tail_chain
        else:
            if not self.scs.active:
                self._isr_start = self.cyc
            vals = self._entry_regs.read()
            sp, ctrl = vals[8], vals[9]
            del vals[8:]
            if ctrl & 2:
                raise EmuError("exception entry with CONTROL.SPSEL=1 (process stack): not modelled")
            fp = self.spec.fp and bool(ctrl & 4)
            vals[6] = self.pc
            size = 0x68 if fp else 0x20
            align = (sp >> 2) & 1 if self.scs.ccr & 0x200 else 0
            frame = (sp - size) & ~(align << 2)
            vals[7] = (vals[7] & ~(0x1FF | 0x200)) | (align << 9) | self.ipsr
            words = struct.pack("<8I", *vals)
            if fp:
                words += b"".join(self.regs.read(r).to_bytes(4, "little") for r in S_REGS)
                words += self.regs.read(A.UC_ARM_REG_FPSCR).to_bytes(4, "little") + bytes(4)
                self.regs.write(A.UC_ARM_REG_CONTROL, ctrl & ~4)
            if not RAM_BASE <= frame and frame + size <= RAM_BASE + self.spec.ram_size:
                raise EmuError(f"stack overflow: exception frame at 0x{frame:08x} is outside RAM")
            if _uclib.uc_mem_write(uc._uch, frame, words, len(words)) != 0:
                raise EmuError(f"exception frame at 0x{frame:08x}: not writable")
            if frame < self.symbols["_sstack"]:
                self.faults.append(f"stack below its reserved region (0x{frame:08x}) at cycle {self.cyc}")
            thread = not self.scs.active
            self._entry_out.write((frame, 0xFFFFFFE0 | (0 if fp else 0x10) | (0x9 if thread else 0x1),
                                   (vals[7] & 0xF8000000) | 0x01000000))
            self.cyc += self.model.exc_entry
        self.scs.on_entry(exc)
        self.ipsr = exc
        self._st.n_exceptions += 1
        self.pc = vec & ~1
        self._st.prev_end = self.pc

    def _exc_return(self, exc_return: int) -> None:
        uc = self.uc
        if exc_return & 0x0FFFFFE0 != 0x0FFFFFE0 or (exc_return & 0xF) not in (0x1, 0x9):
            raise EmuError(f"branch to 0x{exc_return:08x}: not a supported EXC_RETURN (MSP only)")
        if not self.scs.active:
            raise EmuError(f"EXC_RETURN 0x{exc_return:08x} in thread mode (no active exception)")
        self.scs.on_return()
        to_thread = bool(exc_return & 0x8)
        if to_thread == bool(self.scs.active):
            raise EmuError(f"EXC_RETURN 0x{exc_return:08x} does not match the active exceptions {self.scs.active}")
        nxt = self.scs.highest_pending()
        if nxt is not None and self.scs.group(self.scs.priority(nxt)) < self._exec_priority():
            self._take(nxt, tail_from=exc_return)
            return
        fp = not exc_return & 0x10
        sp = self.regs.read(A.UC_ARM_REG_SP)
        size = 0x68 if fp else 0x20
        buf = self._frame_buf
        if _uclib.uc_mem_read(uc._uch, sp, buf, size) != 0:
            raise EmuError(f"exception return with SP 0x{sp:08x} outside RAM")
        raw = buf.raw[:size]
        vals = list(struct.unpack_from(f"<{size // 4}I", raw))
        xpsr = vals[7]
        if fp:
            for r, v in zip(S_REGS, vals[8:24]):
                self.regs.write(r, v)
            self.regs.write(A.UC_ARM_REG_FPSCR, vals[24])
            self.regs.write(A.UC_ARM_REG_CONTROL, self.regs.read(A.UC_ARM_REG_CONTROL) | 4)
        self._ret_regs.write((*vals[:6], sp + size + (4 if xpsr & 0x200 else 0), xpsr & ~0x3FF))
        self.ipsr = xpsr & 0x1FF
        self.pc = vals[6] & ~1
        self._st.prev_end = self.pc
        self.cyc += self.model.exc_exit
        if not self.scs.active:
            self.isr_cycles += self.cyc - self._isr_start

    # -- integer division by zero (CCR.DIV_0_TRP, B3.2.8) -------------------------------
    def _div_hooks(self) -> None:
        """unicorn returns 0 for x/0; with CCR.DIV_0_TRP the core raises UsageFault (DIVBYZERO)."""
        code = self._flash_image
        i = 0
        regs = [getattr(A, f"UC_ARM_REG_R{k}") for k in range(13)] + [A.UC_ARM_REG_SP, A.UC_ARM_REG_LR, A.UC_ARM_REG_PC]
        while i + 3 < len(code):
            hw = code[i] | code[i + 1] << 8
            if (hw >> 11) in (0b11101, 0b11110, 0b11111):
                hw2 = code[i + 2] | code[i + 3] << 8
                if (hw & 0xFFD0) == 0xFB90 and (hw2 & 0xF0F0) == 0xF0F0:
                    rm = regs[hw2 & 0xF]
                    self._div_probe(FLASH_BASE + i, rm)
                i += 4
            else:
                i += 2

    def _div_probe(self, addr: int, rm: int) -> None:
        def check(m):
            if m.scs.ccr & 0x10 and m.regs.read(rm) == 0:
                m.scs.cfsr |= 1 << 25
                m.faults.append(f"integer division by zero at 0x{addr:08x}, cycle {m.cyc}")
                m.pc = addr
                m._fault_pending = m._fault_exception(USAGEFAULT)
                m.uc.emu_stop()
        self.probe(addr, check)


def _round(n: int) -> int:
    return (n + 0xFFF) & ~0xFFF


def _ppb_name(addr: int) -> str:
    for lo, hi, name in ((0xE0000000, 0xE0001000, "ITM"), (0xE0001000, 0xE0002000, "DWT"),
                         (0xE0002000, 0xE0003000, "FPB"), (0xE0040000, 0xE0041000, "TPIU"),
                         (0xE0042000, 0xE0043000, "DBGMCU")):
        if lo <= addr < hi:
            return name
    return "this system region"
