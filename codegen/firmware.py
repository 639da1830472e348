"""Build the firmware around a generated law: STM32 images and the Linux host port.

``build_stm32(law_dir, out_dir, board)`` compiles firmware/{app,common,stm32} plus the
law in ``law_dir`` (uprise_law.h, uprise_law.c, uprise_proto.h) with arm-none-eabi-gcc
(-Werror), links, writes ELF/BIN/HEX/map and a report (flash/RAM against the budgets of
docs/firmware.md, worst stack from -fstack-usage/-fcallgraph-info, floating-point library
calls). ``build_hostport(law_dir, out_dir)`` builds the same application for Linux.
"""
from __future__ import annotations

import json
import re
import shutil
import subprocess
from dataclasses import asdict, dataclass, field
from pathlib import Path

from host.errors import UserError

from codegen.paths import FIRMWARE_DIR  # noqa: E402 -- checkout or installed wheel
LAW_FILES = ("uprise_law.h", "uprise_law.c", "uprise_proto.h")

WARN = ["-std=c99", "-Wall", "-Wextra", "-Wconversion", "-Werror"]
M3 = ["-mcpu=cortex-m3", "-mthumb", "-mfloat-abi=soft"]
M4F = ["-mcpu=cortex-m4", "-mthumb", "-mfpu=fpv4-sp-d16", "-mfloat-abi=hard"]


@dataclass(frozen=True)
class Board:
    name: str
    cpu_flags: tuple[str, ...]
    has_can: bool
    qemu_machine: str | None  # None: QEMU has no model of this part
    flash_budget: int         # bytes; docs/firmware.md "Budgets"
    ram_budget: int
    exc_frame: int            # bytes pushed on exception entry (FP context with lazy stacking)
    description: str


BOARDS: dict[str, Board] = {
    "f405": Board("f405", tuple(M4F), True, "netduinoplus2", 32 * 1024, 8 * 1024, 104,
                  "STM32F405 Cortex-M4F 168 MHz, USART1 + CAN1"),
    "f103": Board("f103", tuple(M3), True, None, 16 * 1024, 4 * 1024, 32,
                  "STM32F103 Cortex-M3 72 MHz, USART1 + CAN (PB8/PB9); not emulated by QEMU"),
    "f100": Board("f100", tuple(M3), False, "stm32vldiscovery", 16 * 1024, 4 * 1024, 32,
                  "STM32F100 Cortex-M3 24 MHz, USART1 only (no CAN on the value line)"),
}

def uart_baud() -> int:
    """The STM32 images' USART1 baud rate (UART_BAUD in firmware/stm32/board.h, its one source)."""
    import re

    m = re.search(r"#define\s+UART_BAUD\s+(\d+)u", (FIRMWARE_DIR / "stm32" / "board.h").read_text())
    if m is None:
        raise UserError("firmware/stm32/board.h: no UART_BAUD")
    return int(m.group(1))


# libgcc helpers (64-bit division, soft float) are not in the call graph: allowance for them.
LIBGCC_STACK_ALLOWANCE = 64
# Indirect calls: serlink_t.write is the only function pointer, set to usart_write.
INDIRECT_TARGETS = ("usart_write",)
ISR_ROOTS = ("SysTick_Handler", "USART1_IRQHandler", "CAN1_RX0_IRQHandler")
FLOAT_SYMBOL = re.compile(r"^__aeabi_(f|d|[ilu]2[fd]|[fd]2)|^__(add|sub|mul|div)[sd]f3$")


class ToolchainMissing(UserError):
    """arm-none-eabi-gcc (or a sibling tool) is not installed."""


@dataclass
class BuildReport:
    board: str
    elf: str
    bin: str
    hex: str
    map: str
    report: str
    flash_bytes: int
    ram_bytes: int
    flash_budget: int
    ram_budget: int
    stack_reserved: int
    stack_worst: int
    stack_detail: dict = field(default_factory=dict)
    float_calls: list = field(default_factory=list)
    qemu_machine: str | None = None

    @property
    def within_budget(self) -> bool:
        return self.flash_bytes <= self.flash_budget and self.ram_bytes <= self.ram_budget \
            and self.stack_worst <= self.stack_reserved

    def summary(self) -> str:
        fp = ", ".join(self.float_calls) if self.float_calls else "none"
        return "\n".join([
            f"board {self.board}: {self.elf}",
            f"  flash {self.flash_bytes} B of budget {self.flash_budget} B",
            f"  RAM   {self.ram_bytes} B of budget {self.ram_budget} B (incl. {self.stack_reserved} B stack)",
            f"  worst stack {self.stack_worst} B ({self.stack_detail.get('path', '')})",
            f"  floating-point library calls: {fp}",
            f"  within budget: {'yes' if self.within_budget else 'NO'}",
        ])


def _tool(name: str) -> str:
    path = shutil.which(name)
    if path is None:
        raise ToolchainMissing(f"{name} not found: install the Debian packages gcc-arm-none-eabi "
                               f"libnewlib-arm-none-eabi (apt-get install gcc-arm-none-eabi libnewlib-arm-none-eabi)")
    return path


def _check_law_dir(law_dir) -> Path:
    d = Path(law_dir)
    missing = [f for f in LAW_FILES if not (d / f).is_file()]
    if missing:
        raise UserError(f"law folder {d}: missing {', '.join(missing)} (run `codegen generate --out {d}` first)")
    return d


def _run(cmd: list[str], what: str) -> str:
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        msg = (res.stderr or res.stdout).strip().splitlines()
        first = next((ln for ln in msg if "error" in ln), msg[0] if msg else "failed")
        raise UserError(f"{what} failed: {first}")
    return res.stdout


def _sources(board: Board, law: Path) -> list[Path]:
    fw = FIRMWARE_DIR
    src = [fw / "stm32" / "startup.c", fw / "stm32" / "main.c", fw / "stm32" / "usart.c",
           fw / "stm32" / f"board_{board.name}.c", fw / "app" / "app.c",
           fw / "common" / "cobs.c", fw / "common" / "crc16.c", fw / "common" / "serlink.c",
           law / "uprise_law.c"]
    if board.has_can:
        src.append(fw / "stm32" / "bxcan.c")
    return src


def _includes(law: Path) -> list[str]:
    fw = FIRMWARE_DIR
    return [f"-I{fw / 'app'}", f"-I{fw / 'common'}", f"-I{law}"]


# ---------------------------------------------------------------- stack analysis

_NODE = re.compile(r'node: \{ title: "([^"]+)" label: "([^"]*)"')
_EDGE = re.compile(r'edge: \{ sourcename: "([^"]+)" targetname: "([^"]+)"')


def _parse_callgraph(ci_files: list[Path]):
    frames: dict[str, int] = {}
    dynamic: set[str] = set()
    edges: dict[str, set[str]] = {}
    for ci in ci_files:
        text = ci.read_text()
        for title, label in _NODE.findall(text):
            m = re.search(r"\\n(\d+) bytes \(([^)]*)\)", label)
            if m:
                frames[title] = int(m.group(1))
                if "dynamic" in m.group(2) and "bounded" not in m.group(2):
                    dynamic.add(title)
        for src, dst in _EDGE.findall(text):
            edges.setdefault(src, set()).add(dst)
    return frames, dynamic, edges


def _worst_path(root: str, frames, edges) -> tuple[int, list[str], set[str]]:
    """Deepest stack from root; returns (bytes, path, unanalysed callees). No recursion allowed."""
    unknown: set[str] = set()
    memo: dict[str, tuple[int, list[str]]] = {}

    def resolve(name: str) -> list[str]:
        if name == "__indirect_call":
            return list(INDIRECT_TARGETS)
        if name in frames:
            return [name]
        local = [t for t in frames if t.endswith(":" + name)]
        return local or []

    def visit(node: str, stack: tuple[str, ...]) -> tuple[int, list[str]]:
        if node in stack:
            raise UserError(f"stack analysis: recursion through {node} (not allowed in the firmware)")
        if node in memo:
            return memo[node]
        best, best_path = 0, []
        for callee in edges.get(node, ()):
            targets = resolve(callee)
            if not targets:
                if callee not in ("memset", "memcpy") or callee not in frames:
                    unknown.add(callee)
                cost, path = LIBGCC_STACK_ALLOWANCE, [callee + "(allowance)"]
                if cost > best:
                    best, best_path = cost, path
                continue
            for t in targets:
                cost, path = visit(t, stack + (node,))
                if cost > best:
                    best, best_path = cost, path
        memo[node] = (frames.get(node, 0) + best, [node.split(":")[-1]] + best_path)
        return memo[node]

    cost, path = visit(root, ())
    return cost, path, unknown


def stack_report(ci_files: list[Path], exc_frame: int) -> dict:
    frames, dynamic, edges = _parse_callgraph(ci_files)
    if dynamic:
        raise UserError(f"stack analysis: dynamic stack in {', '.join(sorted(dynamic))}")
    main_cost, main_path, unk = _worst_path("main", frames, edges)
    isr = {}
    for root in ISR_ROOTS:
        if root in frames:
            cost, path, u = _worst_path(root, frames, edges)
            isr[root] = (cost, path)
            unk |= u
    fault_cost, _, _ = _worst_path("Fault_Handler", frames, edges) if "Fault_Handler" in frames else (0, [], set())
    # All IRQs share one priority (no nesting): main + the worst ISR + one exception frame,
    # and a fault on top of that (HardFault preempts everything) + its frame.
    worst_isr = max(isr.values(), default=(0, []))
    total = main_cost + exc_frame + worst_isr[0] + exc_frame + fault_cost
    return {
        "worst": total,
        "main": main_cost,
        "worst_isr": worst_isr[0],
        "fault_handler": fault_cost,
        "exception_frame": exc_frame,
        "path": " > ".join(main_path) + " | ISR " + " > ".join(worst_isr[1]),
        "unanalysed_callees": sorted(c for c in unk if not c.startswith("__builtin")),
        "libgcc_allowance": LIBGCC_STACK_ALLOWANCE,
    }


# ---------------------------------------------------------------- builds

def _section_sizes(size_tool: str, elf: Path) -> dict[str, int]:
    out = _run([size_tool, "-A", str(elf)], "arm-none-eabi-size")
    sizes = {}
    for line in out.splitlines():
        parts = line.split()
        if len(parts) >= 3 and parts[0].startswith(".") and parts[1].isdigit():
            sizes[parts[0]] = int(parts[1])
    return sizes


def float_calls(elf: Path) -> list[str]:
    """Soft-float/double library symbols linked into the image (arm-none-eabi-nm)."""
    nm = _tool("arm-none-eabi-nm")
    out = _run([nm, str(elf)], "arm-none-eabi-nm")
    syms = sorted({ln.split()[-1] for ln in out.splitlines() if ln.split()})
    return [s for s in syms if FLOAT_SYMBOL.search(s)]


def build_stm32(law_dir, out_dir, board: str = "f405", opt: str = "-O2") -> BuildReport:
    if board not in BOARDS:
        raise UserError(f"unknown board {board!r}: choose one of {', '.join(BOARDS)}")
    if opt not in ("-O0", "-O1", "-O2", "-O3", "-Os", "-Og"):
        raise UserError(f"bad optimisation flag {opt!r}: use -O0/-O1/-O2/-O3/-Os/-Og")
    b = BOARDS[board]
    gcc = _tool("arm-none-eabi-gcc")
    objcopy = _tool("arm-none-eabi-objcopy")
    size = _tool("arm-none-eabi-size")
    law = _check_law_dir(law_dir).resolve()
    out = Path(out_dir).resolve()
    obj_dir = out / f"obj-{board}"
    obj_dir.mkdir(parents=True, exist_ok=True)
    for stale in obj_dir.glob("*"):
        stale.unlink()

    cflags = [*b.cpu_flags, *WARN, opt, "-g", "-ffunction-sections", "-fdata-sections",
              "-ffreestanding", "-fno-common", "-fno-unwind-tables", "-fno-asynchronous-unwind-tables",
              "-fstack-usage", "-fcallgraph-info=su", f"-DUPRISE_BOARD_{board.upper()}",
              *_includes(law), f"-I{FIRMWARE_DIR / 'stm32'}"]
    objs = []
    for src in _sources(b, law):
        o = obj_dir / (src.stem + ".o")
        _run([gcc, *cflags, "-c", str(src), "-o", str(o)], f"compiling {src.name} for {board}")
        objs.append(o)

    stem = out / f"uprise-{board}"
    elf, binf, hexf, mapf = (Path(f"{stem}.{ext}") for ext in ("elf", "bin", "hex", "map"))
    ld_dir = FIRMWARE_DIR / "stm32" / "ld"
    _run([gcc, *b.cpu_flags, "-nostdlib", "-Wl,--gc-sections", f"-L{ld_dir}", f"-T{ld_dir / (board + '.ld')}",
          f"-Wl,-Map={mapf}", "-Wl,--fatal-warnings", *map(str, objs), "-lgcc", "-o", str(elf)],
         f"linking {board}")
    _run([objcopy, "-O", "binary", str(elf), str(binf)], "objcopy (bin)")
    _run([objcopy, "-O", "ihex", str(elf), str(hexf)], "objcopy (hex)")

    sec = _section_sizes(size, elf)
    flash = sum(sec.get(s, 0) for s in (".isr_vector", ".text", ".ARM.exidx", ".data"))
    ram = sum(sec.get(s, 0) for s in (".data", ".bss", ".noinit", ".stack"))
    stack = stack_report(sorted(obj_dir.glob("*.ci")), b.exc_frame)
    rep = BuildReport(board=board, elf=str(elf), bin=str(binf), hex=str(hexf), map=str(mapf),
                      report=str(stem) + ".report.txt", flash_bytes=flash, ram_bytes=ram,
                      flash_budget=b.flash_budget, ram_budget=b.ram_budget,
                      stack_reserved=sec.get(".stack", 0), stack_worst=stack["worst"], stack_detail=stack,
                      float_calls=float_calls(elf), qemu_machine=b.qemu_machine)
    Path(rep.report).write_text(rep.summary() + "\n" + json.dumps({"sections": sec, "stack": stack}, indent=2) + "\n")
    Path(str(stem) + ".report.json").write_text(json.dumps({**asdict(rep), "sections": sec,
                                                            "within_budget": rep.within_budget}, indent=2))
    return rep


def build_hostport(law_dir, out_dir, cc: str | None = None) -> Path:
    """Linux build of the firmware application (SocketCAN / tty / pty): path to the executable."""
    cc = cc or shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        raise UserError("no host C compiler: install the Debian package gcc")
    law = _check_law_dir(law_dir).resolve()
    out = Path(out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    exe = out / "uprise-fw-host"
    fw = FIRMWARE_DIR
    src = [fw / "hostport" / "main.c", fw / "app" / "app.c", fw / "common" / "cobs.c",
           fw / "common" / "crc16.c", fw / "common" / "serlink.c", law / "uprise_law.c"]
    _run([cc, *WARN, "-O2", *_includes(law), *map(str, src), "-o", str(exe)], "building the host port")
    return exe


def _main(argv=None) -> int:
    import argparse
    import sys

    p = argparse.ArgumentParser(prog="python -m codegen.firmware", description="build the uprise firmware")
    p.add_argument("law_dir")
    p.add_argument("out_dir")
    p.add_argument("--board", default="f405", help=f"one of {', '.join(BOARDS)} or 'host'")
    p.add_argument("--opt", default="-O2")
    a = p.parse_args(argv)
    try:
        if a.board == "host":
            print(build_hostport(a.law_dir, a.out_dir))
        else:
            print(build_stm32(a.law_dir, a.out_dir, a.board, a.opt).summary())
    except UserError as exc:
        print(f"codegen: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
