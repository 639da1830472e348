"""A documented Cortex-M3 / Cortex-M4 cycle model for Thumb-2 code (instruction classes).

API (small on purpose, so that codegen can reuse it):

    model = CycleModel.for_board("f405")          # or CycleModel(core="m3", flash_ws=2, ...)
    cost = model.block_cost(code_bytes, base_addr)  # BlockCost(cycles, n_insns, ends_in_branch)
    model.taken_branch_penalty                      # added when control flow leaves a block non-sequentially
    model.exc_entry, model.exc_exit, model.tail_chain

Sources (cycle counts with zero-wait-state memory):
- Cortex-M3 TRM (ARM DDI 0337, r2p1) s.18.2 table 18-1 "Cortex-M3 instruction set summary".
- Cortex-M4 TRM (ARM DDI 0439, r0p1) s.3.3 table 3-1 "Cortex-M4 instruction set summary";
  FPU: Cortex-M4 TRM s.7.2 table 7-1.
- Exception timing: Cortex-M3 TRM s.5.5.1 / Cortex-M4 TRM s.5.5.1: entry 12 cycles, exit 10,
  tail-chaining 6 (zero wait states).

Model, instruction by instruction:
- data processing, MOV, compare, shifts, IT, hints, MSR/MRS, CPS, extend, bit-field: 1
- MUL/MULS (32-bit result): 1. MLA/MLS: 2 on M3, 1 on M4 (single-cycle MAC).
- SMULL/UMULL: M3 3..5, SMLAL/UMLAL: M3 4..7 (early termination, data dependent): the upper
  bound 5 / 7 is used. M4: 1. DSP multiplies (SMULxy, SMLAD, ...; M4 only): 1.
- SDIV/UDIV: 2..12 on both (data dependent): the upper bound 12 is used.
- LDR/STR (single, any width, register or immediate): 2; a load/store that directly follows
  another single load/store pipelines its address phase: 1 (TRM "neighbouring load and store
  single instructions can pipeline"). LDRD/STRD: 3.
- LDM/STM/PUSH/POP: 1 + N registers. VLDM/VSTM/VPUSH/VPOP: 1 + N.
- Branches (B, BL, BX, BLX, CBZ/CBNZ, TBB/TBH (+1), POP/LDM with PC, MOV PC): 1 when not
  taken; a taken branch adds ``taken_branch_penalty`` = P (pipeline refill, TRM: 1..3; 2 is
  used) + the flash wait states of a non-sequential fetch (below).
- FPU (M4F): VADD/VSUB/VMUL/VMOV/VCVT/VCMP: 1, VLDR/VSTR 2, VDIV/VSQRT 14, VMLA 3.
- Flash: the core fetches from flash through the vendor's accelerator. RM0090 s.3.5.2 (F405):
  ART accelerator, prefetch + 64 x 128-bit instruction cache, 5 wait states at 168 MHz
  (s.3.5.1 table 10): the model assumes cache hits (0 extra; a cold miss would cost 5).
  RM0008 s.3.3.3 (F103): 2 wait states at 72 MHz, 2 x 64-bit prefetch buffers: sequential
  fetch is hidden for 16-bit code; a non-sequential fetch (taken branch) pays the 2 wait
  states, and each PC-relative literal load (LDR Rt, [PC, #imm], data read from flash over
  the D-bus, no cache on F1) pays them too. F100 (RM0041 s.3.3.3): 0 wait states.
Instructions of an IT block whose condition fails still take their (1) cycle: blocks are
costed by decoding every instruction, as notes/counting-instructions.md recommends.
This is a model, not a measurement: it is exact for the classes above at zero wait states
and an upper bound where the TRMs give a range. Its API is used by hil/emu/core.py.
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class BlockCost:
    cycles: int            # every instruction at its not-taken cost
    n_insns: int
    ends_in_branch: bool


@dataclass(frozen=True)
class CycleModel:
    core: str = "m3"            # "m3" or "m4"
    flash_ws: int = 0           # wait states of a non-sequential flash access
    literal_ws: int = 0         # extra cycles of a PC-relative literal load from flash
    pipeline_refill: int = 2    # P of the TRMs (1..3)
    exc_entry: int = 12
    exc_exit: int = 10
    tail_chain: int = 6

    @classmethod
    def for_board(cls, board: str) -> "CycleModel":
        if board == "f405":
            return cls(core="m4", flash_ws=0, literal_ws=0)   # ART hits assumed (see module doc)
        if board == "f103":
            return cls(core="m3", flash_ws=2, literal_ws=2)
        if board == "f100":
            return cls(core="m3", flash_ws=0, literal_ws=0)
        raise ValueError(f"no cycle model for board {board!r}")

    @property
    def taken_branch_penalty(self) -> int:
        return self.pipeline_refill + self.flash_ws

    def block_cost(self, code: bytes, base: int = 0) -> BlockCost:
        cycles, n, prev_ls, branch = 0, 0, False, False
        i = 0
        while i + 1 < len(code):
            hw = code[i] | (code[i + 1] << 8)
            if (hw >> 11) in (0b11101, 0b11110, 0b11111) and i + 3 < len(code):
                hw2 = code[i + 2] | (code[i + 3] << 8)
                c, ls, br = self._cost32(hw, hw2, prev_ls)
                i += 4
            else:
                c, ls, br = self._cost16(hw, prev_ls)
                i += 2
            cycles += c
            n += 1
            prev_ls, branch = ls, br
        return BlockCost(cycles, n, branch)

    # -- 16-bit encodings (ARMv7-M ARM A5.2) -------------------------------------------
    def _ldst(self, prev_ls: bool) -> int:
        return 1 if prev_ls else 2

    def _cost16(self, hw: int, prev_ls: bool) -> tuple[int, bool, bool]:
        if (hw & 0xF800) == 0x4800:                       # LDR literal
            return self._ldst(prev_ls) + self.literal_ws, True, False
        if (hw & 0xFF00) == 0x4700:                       # BX / BLX register
            return 1, False, True
        if (hw & 0xFF00) == 0x4600 and (hw & 0x87) == 0x87:  # MOV PC, Rm
            return 1, False, True
        if (hw & 0xFFC0) == 0x4340:                       # MULS
            return 1, False, False
        if (hw >> 12) == 0b0101 or (hw >> 13) == 0b011 or (hw >> 12) in (0b1000, 0b1001):
            return self._ldst(prev_ls), True, False       # LDR/STR register, immediate, SP-relative
        if (hw & 0xFE00) == 0xB400:                       # PUSH
            return 1 + bin(hw & 0x1FF).count("1"), False, False
        if (hw & 0xFE00) == 0xBC00:                       # POP
            return 1 + bin(hw & 0x1FF).count("1"), False, bool(hw & 0x100)
        if (hw & 0xF000) == 0xC000:                       # STM/LDM
            return 1 + bin(hw & 0xFF).count("1"), False, False
        if (hw & 0xF500) == 0xB100:                       # CBZ/CBNZ
            return 1, False, True
        if (hw & 0xF000) == 0xD000 and ((hw >> 8) & 0xF) < 0xE:  # B<cond>
            return 1, False, True
        if (hw & 0xF800) == 0xE000:                       # B
            return 1, False, True
        return 1, False, False

    # -- 32-bit encodings (ARMv7-M ARM A5.3) -------------------------------------------
    def _cost32(self, hw1: int, hw2: int, prev_ls: bool) -> tuple[int, bool, bool]:
        m4 = self.core == "m4"
        if (hw1 & 0xF800) == 0xF000 and (hw2 & 0x8000):   # branches and misc control
            if (hw2 & 0x5000) == 0 and (hw1 & 0x0380) == 0x0380:
                return 1, False, False                    # MSR/MRS/hints/DSB/ISB (B<c> cond 111x)
            return 1, False, True                         # B.W, B<c>.W, BL
        if (hw1 & 0xFE00) == 0xF800:                      # load/store single
            lit = (hw1 & 0x000F) == 0xF and (hw1 & 0x0010)
            return self._ldst(prev_ls) + (self.literal_ws if lit else 0), True, False
        if (hw1 & 0xFFF0) == 0xE8D0 and (hw2 & 0xFFE0) in (0xF000, 0xF010):
            return 2, False, True                         # TBB/TBH (+P when taken)
        if (hw1 & 0xFE40) == 0xE840 or (hw1 & 0xFE50) == 0xE850:
            return 3, False, False                        # LDRD/STRD (and exclusives)
        if (hw1 & 0xFE00) == 0xE800 or (hw1 & 0xFE00) == 0xE900:  # LDM/STM .W
            n = bin(hw2).count("1")
            load = bool(hw1 & 0x0010)
            return 1 + n, False, load and bool(hw2 & 0x8000)
        if (hw1 & 0xFF80) == 0xFB00:                      # MUL/MLA/MLS, DSP multiplies
            op1 = (hw1 >> 4) & 7
            if op1 == 0 and (hw2 >> 12) != 0xF:
                return (1 if m4 else 2), False, False     # MLA/MLS
            return 1, False, False
        if (hw1 & 0xFF80) == 0xFB80:                      # long multiply, divide
            op1 = (hw1 >> 4) & 7
            if op1 in (1, 3):
                return 12, False, False                   # SDIV/UDIV upper bound
            if op1 in (0, 2):
                return (1 if m4 else 5), False, False     # SMULL/UMULL
            return (1 if m4 else 7), False, False         # SMLAL/UMLAL (and M4 DSP long)
        if (hw1 & 0xEC00) == 0xEC00:                      # coprocessor / FPU
            return self._cost_fp(hw1, hw2), False, False
        return 1, False, False

    @staticmethod
    def _cost_fp(hw1: int, hw2: int) -> int:
        """FPv4-SP (Cortex-M4 TRM table 7-1); ARMv7-M ARM A6.4 (extension register load/store)
        and A6.5 (floating-point data processing)."""
        if (hw1 & 0xFE00) == 0xEC00:                      # 1110 110x: extension register load/store
            if (hw1 & 0xFF20) == 0xED00:                  # VLDR/VSTR (P=1, W=0)
                return 2
            n = hw2 & 0xFF                                # VLDM/VSTM/VPUSH/VPOP: imm8 words
            return 1 + (n // 2 if hw2 & 0x100 else n)
        if (hw1 & 0xFF00) == 0xEE00 and (hw2 & 0x0E00) == 0x0A00:   # 1110 1110: VFP data processing
            opc1 = ((hw1 >> 4) & 0xB)
            if opc1 == 0x8 and not hw2 & 0x40:            # VDIV
                return 14
            if opc1 == 0xB and (hw1 & 0xF) == 0x1 and (hw2 & 0xC0) == 0xC0:   # VSQRT
                return 14
            if opc1 in (0x0, 0x1):                        # VMLA/VMLS/VNMLA/VNMLS
                return 3
        return 1
