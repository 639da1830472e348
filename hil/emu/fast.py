"""The emulator's hot path in C: the per-basic-block hook, and the serial fast path.

A Python block hook costs ~1.4 us per block, and the firmware runs ~5,000 blocks per
serial control step. This module compiles a small C library (``cc -O2 -shared -Wall
-Wextra -Werror``, once per source hash, into ~/.cache/uprise) whose block hook adds each
block's cost from a table filled by hil/emu/cycles.py (a Python callback only on the first
sight of a block), adds the taken-branch penalty, and stops the emulation when the cycle
count reaches ``stop_at`` or when a masked interrupt becomes unmasked.

The serial fast path. A request over USART1 is ~60 bytes, each an RX interrupt, a wake-up
of the main loop and a WFI; in Python that was ~75 exception entries and returns per step
(~4 ms of CPU). The C side does the common case itself, by the same rules as the Python
models (which remain the reference, and do everything else):
- USART1 (hil/emu/usart.py): SR/DR/CR1 reads, DR/CR1 writes, the receive queue delivered
  at each byte's arrival cycle (RXNE, ORE), the transmit shift register (TXE, TC), the
  interrupt line; sent bytes go to a ring that Python hands to ``on_tx`` in order;
- IWDG: the refresh key of a running watchdog;
- NVIC/core (hil/emu/core.py): entry to the USART1 handler from thread mode at a block
  boundary (8-word frame, STKALIGN, EXC_RETURN 0xFFFFFFF9, entry cycles) when its group
  priority beats PRIMASK/BASEPRI and Python has no exception active or pending; the
  return from it when nothing is left to tail-chain (exit cycles, ISR cycles);
- WFI: when the next event before Python's ``stop_at`` is a USART1 byte (in or out), the
  core sleeps to it here (sleep cycles counted), and wakes as B1.5.19 says.
Anything else (FP or process-stack frames, a frame outside the stack, nesting, another
exception pending, a register the C side does not serve, a rule broken) is handed to
Python, which first takes over the C side's state (Machine._sync_in). Time still advances
only with executed cycles: a run is cycle-for-cycle the same as with the Python models
alone (``UPRISE_EMU_SLOW=1``; tests/test_emu_firmware.py checks it).
``Regs``/``RegBatch`` read/write core registers through the unicorn C API without the
binding's per-call dispatch.
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import subprocess
from pathlib import Path

from unicorn import UC_HOOK_BLOCK, UC_HOOK_CODE, UC_HOOK_INTR
from unicorn import arm_const as A
from unicorn.unicorn_py3 import unicorn as _ucmod

from host.errors import UserError

C_SOURCE = r"""
#include <stdint.h>
#include <stddef.h>
#include <string.h>

#define SR_ORE 0x08u
#define SR_RXNE 0x20u
#define SR_TC 0x40u
#define SR_TXE 0x80u
#define CR1_RE 0x04u
#define CR1_RXNEIE 0x20u
#define CR1_TCIE 0x40u
#define CR1_TXEIE 0x80u
#define CR1_UE 0x2000u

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
    /* ---- the serial fast path (see the module docstring) ---- */
    int (*reg_write)(void *uc, int regid, const void *value);
    int (*reg_read_batch)(void *uc, int *ids, void **vals, int n);
    int (*reg_write_batch)(void *uc, int *ids, void *const *vals, int n);
    int (*mem_read)(void *uc, uint64_t addr, void *buf, size_t n);
    int (*mem_write)(void *uc, uint64_t addr, const void *buf, size_t n);
    uint64_t (*py_read)(uint64_t addr, uint32_t size);
    void (*py_write)(uint64_t addr, uint32_t size, uint64_t value);
    void (*py_intr)(uint32_t intno);
    int entry_ids[10];          /* R0-R3 R12 LR PC XPSR SP CONTROL */
    int out_ids[3];             /* SP LR XPSR */
    int ret_ids[8];             /* R0-R3 R12 LR SP XPSR */
    int reg_pc, reg_sp, reg_xpsr, pad0;
    uint64_t isr_cycles, isr_start, sleep_cycles, n_exceptions;
    uint64_t fast_entries, fast_returns, fast_sleeps, fast_mmio;
    uint32_t fast_on, py_block, f_exc, f_enabled, f_prio, grp_mask, stkalign;
    uint32_t f_line, f_pending, f_active, vector, ram_hi, sstack;
    uint32_t exc_entry, exc_exit;
    uint32_t u_base, u_sr, u_dr, u_cr1, u_sr_read, u_clk, u_cfg, pad1;
    uint64_t rx_bytes, rx_overruns, rx_dropped;
    uint64_t rxq_head, rxq_tail, rxq_mask;
    uint64_t *rxq_at;
    uint8_t *rxq_b;
    uint32_t iw_base, iw_running, iw_unlocked, pad2;
    uint64_t iw_reload_at, iw_refreshes;
    uint32_t u_tdr_full, u_tdr, u_shifting, u_shift_byte, u_frame, u_tx_stop_any, u_tx_stop_byte, pad3;
    uint64_t u_shift_until, tx_bytes, txo_head, txo_tail, txo_mask;
    uint64_t *txo_at;
    uint8_t *txo_b;
    uint64_t *prof;                                 /* cycles per block start (NULL: off) */
} state_t;

static void stop(void *uc, state_t *s)
{
    s->stopped = 1;
    s->emu_stop(uc);
}

/* Usart._update_irq + SCS.set_line for the USART1 line. */
static void usart_line(state_t *s)
{
    uint32_t c = s->u_cr1, r = s->u_sr;
    uint32_t level = ((c & CR1_RXNEIE) && (r & (SR_RXNE | SR_ORE))) || ((c & CR1_TXEIE) && (r & SR_TXE))
                     || ((c & CR1_TCIE) && (r & SR_TC));
    if (level) {
        if (!s->f_line) {
            s->f_line = 1;
            s->f_pending = 1;
        }
    } else {
        s->f_line = 0;
    }
}

/* Usart.on_time, receive half: bytes whose arrival cycle has come. 0: Python must do it. */
static int rx_deliver(state_t *s)
{
    int changed = 0;
    while (s->rxq_head != s->rxq_tail && s->rxq_at[s->rxq_head & s->rxq_mask] <= s->cyc) {
        if (!((s->u_cr1 & CR1_UE) && (s->u_cr1 & CR1_RE))) {
            s->rxq_head++;
            s->rx_dropped++;
            continue;
        }
        if (!s->u_cfg)
            return 0;
        uint8_t b = s->rxq_b[s->rxq_head & s->rxq_mask];
        s->rxq_head++;
        s->rx_bytes++;
        if (s->u_sr & SR_RXNE) {
            s->u_sr |= SR_ORE;
            s->rx_overruns++;
        } else {
            s->u_dr = b;
            s->u_sr |= SR_RXNE;
        }
        changed = 1;
    }
    if (changed)
        usart_line(s);
    return 1;
}

#define CR1_TE 0x08u
#define CR1_BAD 0x9400u                              /* M, PCE, OVER8: not modelled */

static void tx_start(state_t *s, uint64_t t, uint32_t b)
{
    s->u_shift_byte = b;
    s->u_shift_until = t + s->u_frame;
    s->u_shifting = 1;
}

/* Usart.on_time, transmit half: the frame in the shift register has left the pin. The byte
 * goes to the TX ring (Python hands it on, in order); 1: Python must see it now. */
static int tx_complete(state_t *s)
{
    if (s->txo_tail - s->txo_head > s->txo_mask)
        return 1;                                   /* ring full: Python drains it first */
    uint64_t i = s->txo_tail & s->txo_mask;
    s->txo_at[i] = s->u_shift_until;
    s->txo_b[i] = (uint8_t)s->u_shift_byte;
    s->txo_tail++;
    s->tx_bytes++;
    int must = s->u_tx_stop_any || s->u_shift_byte == s->u_tx_stop_byte;
    if (s->u_tdr_full) {
        tx_start(s, s->u_shift_until, s->u_tdr);
        s->u_tdr_full = 0;
        s->u_sr |= SR_TXE;
    } else {
        s->u_shifting = 0;
        s->u_sr |= SR_TC;
    }
    usart_line(s);
    return must;
}

static uint32_t exec_prio(state_t *s, uint32_t primask, uint32_t basepri)
{
    uint32_t p = 256;
    if (basepri & 0xF0u) {
        uint32_t g = (basepri & 0xF0u) & s->grp_mask;
        if (g < p)
            p = g;
    }
    if (primask & 1u)
        p = 0;
    return p;
}

/* Exception entry from thread mode (B1.5.6), the same frame as Machine._take. 0: not here. */
static int fast_take(void *uc, state_t *s, uint64_t ret_pc)
{
    uint32_t v[10];
    void *p[10];
    for (int i = 0; i < 10; i++)
        p[i] = &v[i];
    s->reg_read_batch(uc, s->entry_ids, p, 10);
    uint32_t sp = v[8], ctrl = v[9];
    if (ctrl & 6u)
        return 0;                                   /* PSP or FP context active */
    uint32_t align = s->stkalign ? (sp >> 2) & 1u : 0u;
    uint32_t frame = (sp - 0x20u) & ~(align << 2);
    if (frame < s->sstack || frame + 0x20u > s->ram_hi)
        return 0;                                   /* Python reports the stack fault */
    v[6] = (uint32_t)ret_pc;
    v[7] = (v[7] & ~0x3FFu) | (align << 9);        /* IPSR 0: thread mode */
    if (s->mem_write(uc, frame, v, 32) != 0)
        return 0;
    uint32_t o[3] = {frame, 0xFFFFFFF9u, (v[7] & 0xF8000000u) | 0x01000000u};
    void *po[3] = {&o[0], &o[1], &o[2]};
    s->reg_write_batch(uc, s->out_ids, po, 3);
    s->isr_start = s->cyc;
    s->cyc += s->exc_entry;
    s->f_pending = 0;
    s->f_active = 1;
    s->n_exceptions++;
    s->fast_entries++;
    uint32_t pc = (s->vector & ~1u);
    s->prev_end = pc;
    pc |= 1u;
    s->reg_write(uc, s->reg_pc, &pc);               /* unicorn resumes at the handler */
    return 1;
}

static int can_take(void *uc, state_t *s)
{
    if (!(s->f_pending && s->fast_on && !s->f_active && !s->py_block && s->f_enabled))
        return 0;
    uint32_t pm = 0, bp = 0;
    s->reg_read(uc, s->reg_primask, &pm);
    s->reg_read(uc, s->reg_basepri, &bp);
    return s->f_prio < exec_prio(s, pm, bp);
}

void uprise_block_hook(void *uc, uint64_t addr, uint32_t size, void *user)
{
    state_t *s = (state_t *)user;
    if (s->fast_on && s->rxq_head != s->rxq_tail && s->rxq_at[s->rxq_head & s->rxq_mask] <= s->cyc) {
        if (!rx_deliver(s)) {
            stop(uc, s);
            return;
        }
    }
    if (s->fast_on && s->u_shifting && s->u_shift_until <= s->cyc) {
        if (tx_complete(s)) {
            stop(uc, s);
            return;
        }
    }
    if (s->cyc >= s->stop_at) {
        stop(uc, s);
        return;
    }
    if (s->irq_wait) {
        uint32_t pm = 0, bp = 0;
        s->reg_read(uc, s->reg_primask, &pm);
        s->reg_read(uc, s->reg_basepri, &bp);
        if (pm == 0 && bp == 0) {
            stop(uc, s);
            return;
        }
    }
    if (s->f_pending && can_take(uc, s)) {
        if (!fast_take(uc, s, addr))
            stop(uc, s);                            /* Machine._take does it (and reports) */
        return;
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
    if (s->prof && addr >= s->base && slot < s->n_slots)
        s->prof[slot] += c;
    s->cyc += c;
    s->last_block = c;
    s->prev_end = addr + size;
    s->blocks++;
}

/* A branch to EXC_RETURN (QEMU raises an exception for it): the fast handler's return to
 * thread mode (B1.5.8) when nothing is left to tail-chain; anything else goes to Python. */
void uprise_intr_hook(void *uc, uint32_t intno, void *user)
{
    state_t *s = (state_t *)user;
    if (s->fast_on && s->f_active && !s->py_block && !s->f_pending && !s->f_line) {
        uint32_t pc = 0, sp = 0;
        s->reg_read(uc, s->reg_pc, &pc);
        s->reg_read(uc, s->reg_sp, &sp);
        uint32_t f[8];
        if ((pc | 1u) == 0xFFFFFFF9u && s->mem_read(uc, sp, f, 32) == 0 && (f[7] & 0x1FFu) == 0) {
            uint32_t v[8] = {f[0], f[1], f[2], f[3], f[4], f[5],
                             sp + 0x20u + ((f[7] & 0x200u) ? 4u : 0u), f[7] & ~0x3FFu};
            void *p[8];
            for (int i = 0; i < 8; i++)
                p[i] = &v[i];
            s->reg_write_batch(uc, s->ret_ids, p, 8);
            s->f_active = 0;
            s->cyc += s->exc_exit;
            s->isr_cycles += s->cyc - s->isr_start;
            s->fast_returns++;
            uint32_t ret = f[6] & ~1u;
            s->prev_end = ret;
            ret |= 1u;
            s->reg_write(uc, s->reg_pc, &ret);
            return;
        }
    }
    s->py_intr(intno);
}

/* WFI (B1.5.19): sleep until an exception would wake the core. Done here when the only
 * thing that can happen before Python's next event (stop_at) is a byte on USART1 RX;
 * otherwise WFI executes and Machine.run sleeps. */
void uprise_wfi_hook(void *uc, uint64_t addr, uint32_t size, void *user)
{
    state_t *s = (state_t *)user;
    (void)size;
    if (!s->fast_on || s->f_active || s->py_block || s->irq_wait || s->cyc >= s->stop_at)
        return;
    uint16_t hw = 0;
    uint32_t xpsr = 0;
    s->reg_read(uc, s->reg_xpsr, &xpsr);
    if (s->mem_read(uc, addr, &hw, 2) != 0 || hw != 0xBF30u || (xpsr & 0x0600FC00u))
        return;                                     /* not a WFI, or inside an IT block */
    for (int guard = 0; guard < 65536; guard++) {
        if (s->f_pending && s->f_enabled) {
            uint32_t bp = 0;
            s->reg_read(uc, s->reg_basepri, &bp);
            if (s->f_prio < exec_prio(s, 0, bp)) {
                uint32_t pc = (uint32_t)(addr + 2u) | 1u;
                s->fast_sleeps++;
                s->reg_write(uc, s->reg_pc, &pc);
                return;
            }
        }
        /* the next event: a byte arriving, or the frame in the TX shift register done */
        uint64_t t = s->rxq_head != s->rxq_tail ? s->rxq_at[s->rxq_head & s->rxq_mask] : UINT64_MAX;
        if (t != UINT64_MAX && !s->u_cfg && !(s->u_shifting && s->u_shift_until < t))
            return;                                 /* a byte that Python must deliver comes first */
        if (s->u_shifting && s->u_shift_until < t) {
            if (s->u_tx_stop_any || s->u_shift_byte == s->u_tx_stop_byte)
                return;                             /* Python hands that byte over: it sleeps */
            t = s->u_shift_until;
        }
        if (t == UINT64_MAX || t >= s->stop_at)
            return;
        if (t > s->cyc) {
            s->sleep_cycles += t - s->cyc;
            s->cyc = t;
        }
        if (s->u_shifting && s->u_shift_until <= s->cyc && tx_complete(s))
            return;                                 /* not reached: checked above */
        if (!rx_deliver(s))
            return;
    }
}

/* USART1 registers: SR, DR reads and CR1 reads; everything else in hil/emu/usart.py. */
uint64_t uprise_usart_read(void *uc, uint64_t off, unsigned size, void *user)
{
    state_t *s = (state_t *)user;
    (void)uc;
    if (s->fast_on && s->u_clk && size == 4) {
        if (off == 0x00) {
            s->fast_mmio++;
            s->u_sr_read = 1;
            return s->u_sr;
        }
        if (off == 0x04) {
            uint32_t v = s->u_dr;
            s->fast_mmio++;
            s->u_sr &= ~SR_RXNE;
            if (s->u_sr_read)
                s->u_sr &= ~SR_ORE;
            s->u_sr_read = 0;
            usart_line(s);
            return v;
        }
        if (off == 0x0C) {
            s->fast_mmio++;
            return s->u_cr1;
        }
    }
    return s->py_read(s->u_base + off, size);
}

/* DR (transmit, while the holding register is free) and CR1 writes. */
void uprise_usart_write(void *uc, uint64_t off, unsigned size, uint64_t value, void *user)
{
    state_t *s = (state_t *)user;
    (void)uc;
    if (s->fast_on && s->u_clk && size == 4) {
        if (off == 0x04 && s->u_cfg && !(s->u_cr1 & CR1_BAD) && (s->u_cr1 & CR1_UE) && (s->u_cr1 & CR1_TE)
            && s->u_frame && !(s->u_shifting && s->u_tdr_full)) {
            s->fast_mmio++;
            if (s->u_sr_read)
                s->u_sr &= ~SR_TC;
            s->u_sr_read = 0;
            if (!s->u_shifting) {
                tx_start(s, s->cyc, (uint32_t)value & 0xFFu);
                s->u_sr = (s->u_sr | SR_TXE) & ~SR_TC;
            } else {
                s->u_tdr = (uint32_t)value & 0xFFu;
                s->u_tdr_full = 1;
                s->u_sr &= ~(SR_TXE | SR_TC);
            }
            usart_line(s);
            return;
        }
        if (off == 0x0C) {
            s->fast_mmio++;
            s->u_cr1 = (uint32_t)value & 0xFFFFu;
            usart_line(s);
            return;
        }
    }
    s->py_write(s->u_base + off, size, value);
}

/* IWDG: the refresh key (KR = 0xAAAA) of a running watchdog; everything else in iwdg.py. */
uint64_t uprise_iwdg_read(void *uc, uint64_t off, unsigned size, void *user)
{
    state_t *s = (state_t *)user;
    (void)uc;
    return s->py_read(s->iw_base + off, size);
}

void uprise_iwdg_write(void *uc, uint64_t off, unsigned size, uint64_t value, void *user)
{
    state_t *s = (state_t *)user;
    (void)uc;
    if (s->fast_on && off == 0 && size == 4 && (value & 0xFFFFu) == 0xAAAAu && s->iw_running) {
        s->fast_mmio++;
        s->iw_reload_at = s->cyc;
        s->iw_refreshes++;
        s->iw_unlocked = 0;
        return;                                     /* the expiry only moves later */
    }
    s->py_write(s->iw_base + off, size, value);
}

/* What the block hook does for USART1 at a block boundary (for the model tests):
 * bit 0 a sent byte must be handed over now, bit 1 Python must deliver a received byte. */
int uprise_usart_time(state_t *s)
{
    int r = 0;
    if (s->rxq_head != s->rxq_tail && s->rxq_at[s->rxq_head & s->rxq_mask] <= s->cyc && !rx_deliver(s))
        r |= 2;
    if (s->u_shifting && s->u_shift_until <= s->cyc && tx_complete(s))
        r |= 1;
    return r;
}

size_t uprise_state_size(void) { return sizeof(state_t); }
"""

CFLAGS = ("-O2", "-shared", "-fPIC", "-Wall", "-Wextra", "-Werror")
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


READ_T = ctypes.CFUNCTYPE(ctypes.c_uint64, ctypes.c_uint64, ctypes.c_uint32)
WRITE_T = ctypes.CFUNCTYPE(None, ctypes.c_uint64, ctypes.c_uint32, ctypes.c_uint64)
INTR_T = ctypes.CFUNCTYPE(None, ctypes.c_uint32)
TXO_SIZE = 1 << 12              # bytes sent on USART1 TX and not yet handed to Python
RXQ_SIZE = 1 << 16              # bytes scheduled ahead on USART1 RX (0.7 s of line at 921600 baud)


def _f(names: str, t) -> list:
    return [(n, t) for n in names.split()]


class State(ctypes.Structure):
    """Mirror of ``state_t`` in C_SOURCE (same order)."""
    _fields_ = [*_f("cyc stop_at prev_end blocks", ctypes.c_uint64),
                *_f("last_block stopped irq_wait penalty base n_slots", ctypes.c_uint32),
                ("cost", ctypes.POINTER(ctypes.c_uint16)), ("size", ctypes.POINTER(ctypes.c_uint16)),
                ("miss", MISS_T), ("emu_stop", ctypes.c_void_p), ("reg_read", ctypes.c_void_p),
                *_f("reg_primask reg_basepri", ctypes.c_int),
                *_f("reg_write reg_read_batch reg_write_batch mem_read mem_write", ctypes.c_void_p),
                ("py_read", READ_T), ("py_write", WRITE_T), ("py_intr", INTR_T),
                ("entry_ids", ctypes.c_int * 10), ("out_ids", ctypes.c_int * 3), ("ret_ids", ctypes.c_int * 8),
                *_f("reg_pc reg_sp reg_xpsr pad0", ctypes.c_int),
                *_f("isr_cycles isr_start sleep_cycles n_exceptions fast_entries fast_returns fast_sleeps fast_mmio",
                    ctypes.c_uint64),
                *_f("fast_on py_block f_exc f_enabled f_prio grp_mask stkalign f_line f_pending f_active vector "
                    "ram_hi sstack exc_entry exc_exit u_base u_sr u_dr u_cr1 u_sr_read u_clk u_cfg pad1",
                    ctypes.c_uint32),
                *_f("rx_bytes rx_overruns rx_dropped rxq_head rxq_tail rxq_mask", ctypes.c_uint64),
                ("rxq_at", ctypes.POINTER(ctypes.c_uint64)), ("rxq_b", ctypes.POINTER(ctypes.c_uint8)),
                *_f("iw_base iw_running iw_unlocked pad2", ctypes.c_uint32),
                *_f("iw_reload_at iw_refreshes", ctypes.c_uint64),
                *_f("u_tdr_full u_tdr u_shifting u_shift_byte u_frame u_tx_stop_any u_tx_stop_byte pad3",
                    ctypes.c_uint32),
                *_f("u_shift_until tx_bytes txo_head txo_tail txo_mask", ctypes.c_uint64),
                ("txo_at", ctypes.POINTER(ctypes.c_uint64)), ("txo_b", ctypes.POINTER(ctypes.c_uint8)),
                ("prof", ctypes.POINTER(ctypes.c_uint64))]


def _library() -> ctypes.CDLL:
    digest = hashlib.sha256((C_SOURCE + " ".join(CFLAGS)).encode()).hexdigest()[:16]
    cache = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "uprise"
    so = cache / f"emu-hook-{digest}.so"
    if not so.exists():
        cache.mkdir(parents=True, exist_ok=True)
        src = cache / f"emu-hook-{digest}.c"
        src.write_text(C_SOURCE)
        tmp = so.with_suffix(f".{os.getpid()}.tmp")
        cc = os.environ.get("CC", "cc")
        try:
            r = subprocess.run([cc, *CFLAGS, "-o", str(tmp), str(src)], capture_output=True, text=True)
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
            _LIB.uprise_state_size.restype = ctypes.c_size_t
            if _LIB.uprise_state_size() != ctypes.sizeof(State):
                raise UserError("--dut emu: the C hook's state_t and fast.State disagree (a stale build?)")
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
        for name in ("reg_write", "reg_read_batch", "reg_write_batch", "mem_read", "mem_write"):
            setattr(st, name, ctypes.cast(getattr(_ucmod.uclib, f"uc_{name}"), ctypes.c_void_p).value)
        st.entry_ids[:] = [getattr(A, f"UC_ARM_REG_{r}") for r in "R0 R1 R2 R3 R12 LR PC XPSR SP CONTROL".split()]
        st.out_ids[:] = [A.UC_ARM_REG_SP, A.UC_ARM_REG_LR, A.UC_ARM_REG_XPSR]
        st.ret_ids[:] = [getattr(A, f"UC_ARM_REG_{r}") for r in "R0 R1 R2 R3 R12 LR SP XPSR".split()]
        st.reg_pc, st.reg_sp, st.reg_xpsr = A.UC_ARM_REG_PC, A.UC_ARM_REG_SP, A.UC_ARM_REG_XPSR
        self.rxq_at = (ctypes.c_uint64 * RXQ_SIZE)()
        self.rxq_b = (ctypes.c_uint8 * RXQ_SIZE)()
        st.rxq_at = ctypes.cast(self.rxq_at, ctypes.POINTER(ctypes.c_uint64))
        st.rxq_b = ctypes.cast(self.rxq_b, ctypes.POINTER(ctypes.c_uint8))
        st.rxq_mask = RXQ_SIZE - 1
        self.txo_at = (ctypes.c_uint64 * TXO_SIZE)()
        self.txo_b = (ctypes.c_uint8 * TXO_SIZE)()
        st.txo_at = ctypes.cast(self.txo_at, ctypes.POINTER(ctypes.c_uint64))
        st.txo_b = ctypes.cast(self.txo_b, ctypes.POINTER(ctypes.c_uint8))
        st.txo_mask = TXO_SIZE - 1
        st.u_tx_stop_any = 1
        self.state = st
        self._ref = ctypes.cast(ctypes.pointer(st), ctypes.c_void_p)
        self._keep: list = []
        fn = ctypes.cast(_LIB.uprise_block_hook, ctypes.c_void_p)
        h = _ucmod.uc_hook_h()
        status = _ucmod.uclib.uc_hook_add(uc._uch, ctypes.byref(h), UC_HOOK_BLOCK, fn,
                                          ctypes.cast(ctypes.pointer(st), ctypes.c_void_p), 1, 0)
        if status != 0:
            raise UserError(f"unicorn uc_hook_add failed ({status})")
        self.handle = h

    def fallbacks(self, py_read, py_write, py_intr) -> None:
        """Python functions that the C callbacks hand every case they do not handle to."""
        st = self.state
        st.py_read, st.py_write, st.py_intr = READ_T(py_read), WRITE_T(py_write), INTR_T(py_intr)
        self._keep += [st.py_read, st.py_write, st.py_intr]

    def add_intr(self) -> None:
        self._add(UC_HOOK_INTR, "uprise_intr_hook", 1, 0)

    def add_wfi(self, addr: int) -> None:
        self._add(UC_HOOK_CODE, "uprise_wfi_hook", addr, addr)

    def _add(self, kind: int, fn: str, begin: int, end: int) -> None:
        h = _ucmod.uc_hook_h()
        status = _ucmod.uclib.uc_hook_add(self.uc._uch, ctypes.byref(h), kind,
                                          ctypes.cast(getattr(_LIB, fn), ctypes.c_void_p), self._ref, begin, end)
        if status != 0:
            raise UserError(f"unicorn uc_hook_add failed ({status})")
        self._keep.append(h)

    def mmio_c(self, base: int, size: int, prefix: str) -> None:
        """Map ``base`` to the C register callbacks ``uprise_<prefix>_read/_write``."""
        status = _ucmod.uclib.uc_mmio_map(self.uc._uch, base, size,
                                          ctypes.cast(getattr(_LIB, f"uprise_{prefix}_read"), ctypes.c_void_p),
                                          self._ref,
                                          ctypes.cast(getattr(_LIB, f"uprise_{prefix}_write"), ctypes.c_void_p),
                                          self._ref)
        if status != 0:
            raise UserError(f"unicorn uc_mmio_map at 0x{base:08x} failed ({status})")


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
