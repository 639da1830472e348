"""Instructions per control step of the generated law on Cortex-M3 / Cortex-M4F (unicorn).

    python3 -m codegen.bench [--config FILE] [--states random|paper-stabilize|paper-terrain] [-n N]
                             [--tau-error E]

Compiles uprise_law.c with arm-none-eabi-gcc -O2 (fixed-point and float32; float32 is
soft-float on M3 and uses the FPU on M4F), links it bare-metal at 0x08000000, and runs
``uprise_law_step`` in unicorn (UC_MODE_THUMB + ctl_set_cpu_model, so the M3 really rejects
FPU/DSP instructions) once per state, counting instructions with a block hook that decodes
Thumb-2 widths (a 32-bit Thumb-2 instruction starts with 0b11101/0b11110/0b11111). These are
*instructions*, not cycles. Also prints code sizes (arm-none-eabi-size) and the accuracy of
both variants against the float64 reference on the same states.
"""
from __future__ import annotations

import argparse
import shutil
import struct
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from host.errors import UserError

FLASH, FLASH_SIZE = 0x08000000, 0x00100000
RAM, RAM_SIZE = 0x20000000, 0x00020000
SENTINEL = FLASH + FLASH_SIZE - 0x100
IN_ADDR, OUT_ADDR = RAM + 0x1F000, RAM + 0x1F100

CPUS = {
    "m3": ["-mcpu=cortex-m3", "-mthumb", "-mfloat-abi=soft"],
    "m4f": ["-mcpu=cortex-m4", "-mthumb", "-mfpu=fpv4-sp-d16", "-mfloat-abi=hard"],
}
ARM_CFLAGS = ["-std=c99", "-O2", "-Wall", "-Wextra", "-Wconversion", "-Werror", "-ffunction-sections", "-fdata-sections"]


def arm_tool(name: str) -> str:
    path = shutil.which(f"arm-none-eabi-{name}")
    if path is None:
        raise UserError(f"arm-none-eabi-{name} not found: install Debian package gcc-arm-none-eabi "
                        f"(and libnewlib-arm-none-eabi)")
    return path


def compile_object(law_dir: Path, cpu: str, out: Path) -> Path:
    cmd = [arm_tool("gcc"), *CPUS[cpu], *ARM_CFLAGS, "-I", str(law_dir), "-c", str(law_dir / "uprise_law.c"), "-o", str(out)]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise UserError(f"arm-none-eabi-gcc failed on {law_dir / 'uprise_law.c'}: {r.stderr.strip().splitlines()[0]}")
    return out


def link_elf(obj: Path, cpu: str, out: Path) -> Path:
    ld = out.with_suffix(".ld")
    ld.write_text(f"""ENTRY(uprise_law_step)
MEMORY {{ FLASH (rx) : ORIGIN = 0x{FLASH:08x}, LENGTH = 1M  RAM (rwx) : ORIGIN = 0x{RAM:08x}, LENGTH = 128K }}
SECTIONS {{
  .text : {{ *(.text*) *(.rodata*) }} > FLASH
  .data : {{ *(.data*) }} > RAM AT > FLASH
  .bss : {{ *(.bss*) *(COMMON) }} > RAM
}}
""")
    cmd = [arm_tool("gcc"), *CPUS[cpu], "-nostdlib", "-nostartfiles", "-Wl,--gc-sections", "-T", str(ld),
           str(obj), "-lgcc", "-o", str(out)]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise UserError(f"linking {obj.name} for {cpu} failed: {r.stderr.strip().splitlines()[0]}")
    return out


def size_of(path: Path) -> dict[str, int]:
    r = subprocess.run([arm_tool("size"), str(path)], capture_output=True, text=True, check=True)
    text, data, bss = (int(v) for v in r.stdout.splitlines()[1].split()[:3])
    return {"text": text, "data": data, "bss": bss}


def undefined_symbols(obj: Path) -> list[str]:
    r = subprocess.run([arm_tool("nm"), "-u", str(obj)], capture_output=True, text=True, check=True)
    return sorted(line.split()[-1] for line in r.stdout.splitlines() if line.strip())


def float_helper_refs(obj: Path) -> list[str]:
    """Soft-float helper references (__aeabi_f*, __aeabi_d*) of an object: none for fixed point."""
    return [s for s in undefined_symbols(obj) if s.startswith(("__aeabi_f", "__aeabi_d", "__aeabi_i2f",
                                                               "__aeabi_ui2f", "__aeabi_l2f", "__aeabi_i2d"))]


class Counter:
    """Runs uprise_law_step of an ELF in unicorn and counts the instructions of each call."""

    def __init__(self, elf: Path, cpu: str) -> None:
        from elftools.elf.elffile import ELFFile
        from unicorn import UC_ARCH_ARM, UC_HOOK_BLOCK, UC_MODE_THUMB, Uc
        from unicorn import arm_const as A

        self.uc = uc = Uc(UC_ARCH_ARM, UC_MODE_THUMB)
        uc.ctl_set_cpu_model(A.UC_CPU_ARM_CORTEX_M3 if cpu == "m3" else A.UC_CPU_ARM_CORTEX_M4)
        uc.mem_map(FLASH, FLASH_SIZE)
        uc.mem_map(RAM, RAM_SIZE)
        with open(elf, "rb") as fh:
            ef = ELFFile(fh)
            for seg in ef.iter_segments():
                if seg["p_type"] == "PT_LOAD" and seg["p_filesz"]:
                    data = seg.data()
                    uc.mem_write(seg["p_paddr"], data)
                    if seg["p_vaddr"] != seg["p_paddr"]:
                        uc.mem_write(seg["p_vaddr"], data)
            sym = ef.get_section_by_name(".symtab")
            self.entry = next(s["st_value"] for s in sym.iter_symbols() if s.name == "uprise_law_step") & ~1
        uc.mem_write(SENTINEL, b"\x00\xbf" * 8)  # nop
        self.count = 0
        self._code = {}

        def on_block(uc_, address, size, _user):
            n = self._code.get((address, size))
            if n is None:
                raw = bytes(uc_.mem_read(address, size))
                n, i = 0, 0
                while i < size:
                    hw = raw[i] | (raw[i + 1] << 8)
                    i += 4 if (hw >> 11) in (0b11101, 0b11110, 0b11111) else 2
                    n += 1
                self._code[(address, size)] = n
            self.count += n

        uc.hook_add(UC_HOOK_BLOCK, on_block)
        self.A = A

    def run(self, raw8) -> tuple[int, int, int]:
        uc, A = self.uc, self.A
        uc.mem_write(IN_ADDR, struct.pack(f"<{len(raw8)}i", *[int(v) for v in raw8]))
        uc.reg_write(A.UC_ARM_REG_SP, RAM + 0x1E000)
        uc.reg_write(A.UC_ARM_REG_R0, IN_ADDR)
        uc.reg_write(A.UC_ARM_REG_R1, OUT_ADDR)
        uc.reg_write(A.UC_ARM_REG_LR, SENTINEL | 1)
        self.count = 0
        uc.emu_start(self.entry | 1, SENTINEL, count=100000)
        tau, flags = struct.unpack("<iI", bytes(uc.mem_read(OUT_ADDR, 8)))
        return self.count, tau, flags


def count(law_dir: Path, cpu: str, raw: np.ndarray, work: Path, tau_check=None) -> dict:
    """Compile law_dir's uprise_law.c for cpu, run it on raw states: instructions and sizes."""
    obj = compile_object(law_dir, cpu, work / f"{law_dir.name}-{cpu}.o")
    elf = link_elf(obj, cpu, work / f"{law_dir.name}-{cpu}.elf")
    c = Counter(elf, cpu)
    counts = []
    for i, r in enumerate(raw):
        k, tau, _fl = c.run(r)
        if tau_check is not None and tau != int(tau_check[i]):
            raise RuntimeError(f"{law_dir.name}/{cpu}: unicorn tau {tau} != host tau {int(tau_check[i])} at state {i}")
        counts.append(k)
    return {"mean": float(np.mean(counts)), "min": int(np.min(counts)), "max": int(np.max(counts)),
            "size": size_of(obj), "float_refs": float_helper_refs(obj)}


def states(cfg, kind: str, n: int, seed: int = 1) -> np.ndarray:
    """(n, 9) physical states (host/signals.py order): uniform random in the envelope, or rows of a
    scenario trace; phi_ahead = phi (what the simulator sends a law without preview)."""
    if kind == "random":
        e = cfg.envelope
        rng = np.random.default_rng(seed)
        x = rng.uniform(-e.x, e.x, n)
        xd = np.clip(x + rng.uniform(-e.x_err, e.x_err, n), -e.x, e.x)
        return np.stack([x, rng.uniform(-e.xdot, e.xdot, n), rng.uniform(-e.theta, e.theta, n),
                         rng.uniform(-e.thetadot, e.thetadot, n), xd, rng.uniform(-e.xdot, e.xdot, n),
                         rng.uniform(-e.xddot_d, e.xddot_d, n), *[rng.uniform(-e.phi, e.phi, n)] * 2], axis=1)
    from host.scenario import load_scenario
    from host.sim import simulate

    tr = simulate(load_scenario(kind))
    cols = ("x", "xdot", "theta_meas", "thetadot", "x_d", "xdot_d", "xddot_d", "phi", "phi")
    arr = np.stack([tr[c] for c in cols], axis=1)
    idx = np.linspace(0, len(arr) - 1, min(n, len(arr))).astype(int)
    return arr[idx]


def run(cfg, kind: str = "random", n: int = 300, out=sys.stdout, tau_error: float | None = None,
        search: bool = True) -> dict:
    """Instruction counts and accuracy; search: also the targeted worst case of the fixed law."""
    from codegen.generate import generate
    from codegen.claw import load
    from host.controller import make_controller

    phys = states(cfg, kind, n)
    worst = None
    results: dict = {"states": kind, "n": len(phys), "rows": {}}
    with tempfile.TemporaryDirectory(prefix="uprise-bench-") as tmp:
        tmp = Path(tmp)
        ref = make_controller(cfg, "tss")
        for arith in ("fixed", "float32"):
            law_dir = generate(cfg, tmp / arith, arith, proto=False,
                               tau_error=tau_error if arith == "fixed" else None)
            law = load(law_dir)
            raw = law.quantize(phys)
            tau_c, _ = law.step_batch(raw)
            tau_ref = ref.torque(*law.dequantize(raw).T)
            acc = float(np.max(np.abs(law.dequantize_tau(tau_c) - tau_ref)))
            if arith == "fixed" and search:
                from codegen.search import worst_case

                worst = worst_case(law, cfg)
                results["bound"] = law.error_bound
            for cpu in ("m3", "m4f"):
                obj = compile_object(law_dir, cpu, tmp / f"{arith}-{cpu}.o")
                elf = link_elf(obj, cpu, tmp / f"{arith}-{cpu}.elf")
                c = Counter(elf, cpu)
                counts = []
                for i, r in enumerate(raw):
                    k, tau, _fl = c.run(r)
                    if tau != int(tau_c[i]):
                        raise RuntimeError(f"{arith}/{cpu}: unicorn tau {tau} != host tau {int(tau_c[i])} at state {i}")
                    counts.append(k)
                results["rows"][(arith, cpu)] = {
                    "mean": float(np.mean(counts)), "min": int(np.min(counts)), "max": int(np.max(counts)),
                    "size": size_of(obj), "float_refs": float_helper_refs(obj), "acc": acc,
                }
    rows = results["rows"]
    base = rows[("fixed", "m3")]["mean"]
    print(f"uprise law, {cfg.source}: instructions per uprise_law_step (unicorn, arm-none-eabi-gcc -O2), "
          f"{results['n']} {kind} states", file=out)
    print(f"{'variant':<10}{'core':<6}{'mean':>8}{'min':>7}{'max':>7}{'vs fixed/M3':>13}{'text B':>9}"
          f"{'max |dtau| N m':>16}", file=out)
    for (arith, cpu), r in rows.items():
        print(f"{arith:<10}{cpu:<6}{r['mean']:8.1f}{r['min']:7d}{r['max']:7d}{r['mean'] / base:12.2f}x"
              f"{r['size']['text']:9d}{r['acc']:16.2e}", file=out)
    if worst is not None:
        print(f"fixed: worst |dtau| found by the targeted search (codegen.search, {worst.evaluated} evaluations) "
              f"{worst.err:.3e} N m, proven bound {results['bound']:.3e}, ratio {results['bound'] / worst.err:.2f}",
              file=out)
    soft = rows[("float32", "m3")]["mean"]
    print(f"float32 soft-float / fixed on M3: {soft / base:.1f}x fewer instructions for fixed point", file=out)
    print(f"fixed-point objects reference float helpers: {rows[('fixed', 'm3')]['float_refs'] or 'none'}", file=out)
    return results


def main(argv: list[str] | None = None) -> int:
    from host.config import load_config

    ap = argparse.ArgumentParser(prog="python3 -m codegen.bench", description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=None)
    ap.add_argument("--states", default="random", help="random | a scenario name (paper-stabilize, paper-terrain)")
    ap.add_argument("-n", type=int, default=300, help="number of states (default 300)")
    ap.add_argument("--tau-error", type=float, default=None, help="bench the law synthesised for this budget (N m)")
    a = ap.parse_args(argv)
    try:
        run(load_config(a.config), a.states, a.n, tau_error=a.tau_error)
    except UserError as exc:
        print(f"codegen bench: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
