"""The per-basic-block hook in C, and direct register access: the emulator's hot path.

A Python block hook costs ~1.4 us per block, and the firmware runs ~5,000 blocks per
serial control step. This module compiles a 40-line C hook (``cc -O2 -shared``, once per
source hash, into ~/.cache/uprise) that adds each block's cost from a table filled by
hil/emu/cycles.py (a Python callback only on the first sight of a block), adds the taken-
branch penalty, and stops the emulation when the cycle count reaches ``stop_at`` or when a
masked interrupt becomes unmasked. ``Regs`` reads/writes core registers through the
unicorn C API without the binding's per-call dispatch.
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import subprocess
from pathlib import Path

from unicorn import UC_HOOK_BLOCK
from unicorn import arm_const as A
from unicorn.unicorn_py3 import unicorn as _ucmod

from host.errors import UserError

C_SOURCE = r"""
#include <stdint.h>
typedef struct {
    uint64_t cyc, stop_at, prev_end, blocks;
    uint32_t last_block, stopped, irq_wait, penalty;
    uint32_t base, n_slots;
    uint16_t *cost;
    uint16_t *size;
    uint32_t (*miss)(uint64_t addr, uint32_t size);
    int (*emu_stop)(void *uc);
    int (*reg_read)(void *uc, int regid, void *value);
    int reg_primask, reg_basepri;
} state_t;

void uprise_block_hook(void *uc, uint64_t addr, uint32_t size, void *user)
{
    state_t *s = (state_t *)user;
    if (s->cyc >= s->stop_at) {
        s->stopped = 1;
        s->emu_stop(uc);
        return;
    }
    if (s->irq_wait) {
        uint32_t pm = 0, bp = 0;
        s->reg_read(uc, s->reg_primask, &pm);
        s->reg_read(uc, s->reg_basepri, &bp);
        if (pm == 0 && bp == 0) {
            s->stopped = 1;
            s->emu_stop(uc);
            return;
        }
    }
    uint32_t c;
    uint64_t slot = (addr - s->base) >> 1;
    if (addr >= s->base && slot < s->n_slots && s->cost[slot] != 0 && s->size[slot] == size) {
        c = s->cost[slot] - 1u;
    } else {
        c = s->miss(addr, size);
        if (addr >= s->base && slot < s->n_slots && c < 65535u) {
            s->cost[slot] = (uint16_t)(c + 1u);
            s->size[slot] = (uint16_t)size;
        }
    }
    if (addr != s->prev_end) {
        c += s->penalty;
    }
    s->cyc += c;
    s->last_block = c;
    s->prev_end = addr + size;
    s->blocks++;
}
"""

MISS_T = ctypes.CFUNCTYPE(ctypes.c_uint32, ctypes.c_uint64, ctypes.c_uint32)


def _gil_holding_lib():
    """libunicorn through ctypes.PyDLL: its calls keep the GIL. Through CDLL (what the binding
    uses) every register access releases and re-takes it, and on a loaded machine each
    hand-over to the harness thread costs a scheduler slice (measured: 137 instead of ~550
    steps/s). The emulator and the harness alternate in lockstep, so nothing waits for it."""
    lib = ctypes.PyDLL(_ucmod.uclib._name)
    h, p = ctypes.c_void_p, ctypes.c_void_p
    for name, args in (("uc_reg_read", (h, ctypes.c_int, p)), ("uc_reg_write", (h, ctypes.c_int, p)),
                       ("uc_reg_read_batch", (h, p, p, ctypes.c_int)), ("uc_reg_write_batch", (h, p, p, ctypes.c_int)),
                       ("uc_emu_start", (h, ctypes.c_uint64, ctypes.c_uint64, ctypes.c_uint64, ctypes.c_size_t)),
                       ("uc_mem_write", (h, ctypes.c_uint64, p, ctypes.c_size_t)),
                       ("uc_mem_read", (h, ctypes.c_uint64, p, ctypes.c_size_t))):
        fn = getattr(lib, name)
        fn.argtypes = args
        fn.restype = ctypes.c_int
    return lib


PYLIB = _gil_holding_lib()


class State(ctypes.Structure):
    _fields_ = [("cyc", ctypes.c_uint64), ("stop_at", ctypes.c_uint64), ("prev_end", ctypes.c_uint64),
                ("blocks", ctypes.c_uint64), ("last_block", ctypes.c_uint32), ("stopped", ctypes.c_uint32),
                ("irq_wait", ctypes.c_uint32), ("penalty", ctypes.c_uint32), ("base", ctypes.c_uint32),
                ("n_slots", ctypes.c_uint32), ("cost", ctypes.POINTER(ctypes.c_uint16)),
                ("size", ctypes.POINTER(ctypes.c_uint16)), ("miss", MISS_T), ("emu_stop", ctypes.c_void_p),
                ("reg_read", ctypes.c_void_p), ("reg_primask", ctypes.c_int), ("reg_basepri", ctypes.c_int)]


def _library() -> ctypes.CDLL:
    digest = hashlib.sha256(C_SOURCE.encode()).hexdigest()[:16]
    cache = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "uprise"
    so = cache / f"emu-hook-{digest}.so"
    if not so.exists():
        cache.mkdir(parents=True, exist_ok=True)
        src = cache / f"emu-hook-{digest}.c"
        src.write_text(C_SOURCE)
        tmp = so.with_suffix(f".{os.getpid()}.tmp")
        cc = os.environ.get("CC", "cc")
        try:
            r = subprocess.run([cc, "-O2", "-shared", "-fPIC", "-o", str(tmp), str(src)], capture_output=True, text=True)
        except OSError as exc:
            raise UserError(f"--dut emu needs a C compiler for its block hook ({cc}: {exc.strerror}); "
                            f"install gcc") from None
        if r.returncode != 0:
            raise UserError(f"--dut emu: compiling the block hook failed: {r.stderr.strip().splitlines()[0]}")
        os.replace(tmp, so)
    return ctypes.CDLL(str(so))


_LIB = None


class BlockHook:
    """Installs the C hook on ``uc``; ``state`` is shared with it (cycles, stop_at, ...)."""

    def __init__(self, uc, base: int, span: int, penalty: int, miss):
        global _LIB
        if _LIB is None:
            _LIB = _library()
        self.uc = uc
        n = span // 2
        self.cost = (ctypes.c_uint16 * n)()
        self.size = (ctypes.c_uint16 * n)()
        self._miss = MISS_T(miss)                 # keep a reference: C calls it
        st = State()
        st.base, st.n_slots, st.penalty = base, n, penalty
        st.cost = ctypes.cast(self.cost, ctypes.POINTER(ctypes.c_uint16))
        st.size = ctypes.cast(self.size, ctypes.POINTER(ctypes.c_uint16))
        st.miss = self._miss
        st.emu_stop = ctypes.cast(_ucmod.uclib.uc_emu_stop, ctypes.c_void_p).value
        st.reg_read = ctypes.cast(_ucmod.uclib.uc_reg_read, ctypes.c_void_p).value
        st.reg_primask, st.reg_basepri = A.UC_ARM_REG_PRIMASK, A.UC_ARM_REG_BASEPRI
        self.state = st
        fn = ctypes.cast(_LIB.uprise_block_hook, ctypes.c_void_p)
        h = _ucmod.uc_hook_h()
        status = _ucmod.uclib.uc_hook_add(uc._uch, ctypes.byref(h), UC_HOOK_BLOCK, fn,
                                          ctypes.cast(ctypes.pointer(st), ctypes.c_void_p), 1, 0)
        if status != 0:
            raise UserError(f"unicorn uc_hook_add failed ({status})")
        self.handle = h


class Regs:
    """uc_reg_read / uc_reg_write for 32-bit registers, straight through the C API."""

    def __init__(self, uc):
        self.h = uc._uch
        self._read = PYLIB.uc_reg_read
        self._write = PYLIB.uc_reg_write
        self._v = ctypes.c_uint32()
        self._ref = ctypes.byref(self._v)

    def read(self, reg: int) -> int:
        self._read(self.h, reg, self._ref)
        return self._v.value

    def write(self, reg: int, value: int) -> None:
        self._v.value = value & 0xFFFFFFFF
        self._write(self.h, reg, self._ref)


class RegBatch:
    """A fixed list of 32-bit registers read or written with one uc_reg_*_batch call."""

    def __init__(self, uc, regs):
        n = len(regs)
        self.h = uc._uch
        self.n = n
        self.ids = (ctypes.c_int * n)(*regs)
        self.vals = (ctypes.c_uint32 * n)()
        self.ptrs = (ctypes.c_void_p * n)(*[ctypes.addressof(self.vals) + 4 * i for i in range(n)])
        self._read = PYLIB.uc_reg_read_batch
        self._write = PYLIB.uc_reg_write_batch

    def read(self) -> list[int]:
        self._read(self.h, self.ids, self.ptrs, self.n)
        return list(self.vals)

    def write(self, values) -> None:
        for i, v in enumerate(values):
            self.vals[i] = v & 0xFFFFFFFF
        self._write(self.h, self.ids, self.ptrs, self.n)
