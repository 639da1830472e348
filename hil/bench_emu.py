"""Benchmark of `--dut emu`: lockstep steps/s and the device's cycle figures, per board and link.

    python3 -m hil.bench_emu [--steps N] [--boards f405,f103,f100] [--links serial,can] [--scenario NAME]
                             [--functions K] [--reference]

For each board and link (``serial``: USART1 over a pty; ``can``: bxCAN on python-can's
in-process ``virtual`` bus; ``socketcan:vcan0`` with ``--links vcan0`` inside ``hil vcan-run``)
it runs the closed loop with every torque checked and prints: steps/s (wall, this machine),
the emulator thread's CPU time per step (its own cost, less sensitive to other load), the
whole process's CPU time per step (emulator + harness: 1e6 / it is the steps/s that one
free core would give),
cycles per step in the ISR path / the law / busy (mean and max), the COMMIT -> TORQUE
latency in emulated time, and the painted-stack high-water mark. Numbers move with the load
of the machine: quote them with the load they were measured under. ``--functions K`` also
prints, per board and link, the K functions of the firmware that take the most busy cycles
per step (every basic block's cycles attributed to the function it starts in; the rest of
the busy cycles is exception entry/exit). ``--reference`` runs every row a second time
with the Python models alone (the C hook's serial fast path off, as UPRISE_EMU_SLOW=1 does)
and prints both: the same cycle figures, the speed-up in one run under one load.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
import uuid
from pathlib import Path


def run_one(board: str, link: str, law_dir: Path, build, steps: int, scenario: str, functions: int = 0,
            fast: bool = True) -> dict:
    from hil.dut_emu import EmuDut
    from hil.links import parse_link
    from hil.runner import RunOptions, Runner, load_law
    from host.scenario import load_scenario

    sc = load_scenario(scenario)
    law, _ = load_law(str(law_dir), "on", sc.config)
    spec_link = {"serial": "serial", "can": f"virtual:bench-{uuid.uuid4().hex[:8]}"}.get(link, link)
    opts = RunOptions(steps=steps, reply_timeout=10.0, tolerance=law.tolerance, progress=False,
                      deadline=float("inf"))
    with EmuDut(build.elf, board, control_hz=sc.config.rate.control_hz, fast=fast) as dut:
        spec = dut.start(spec_link)
        if functions:
            dut.session.call(lambda m: m.profile_functions())
            busy0 = dut.session.call(lambda m: m.cyc - m.sleep_cycles)
        with parse_link(spec) as lk:
            cpu0 = time.process_time()
            rep = Runner(sc, lk, law, opts, label=f"emu {board}").run()
            cpu = time.process_time() - cpu0
        prof = dut.profile()
        if functions:
            fc = dut.session.call(lambda m: m.function_cycles())
            prof["functions"] = {"busy": dut.session.call(lambda m: m.cyc - m.sleep_cycles) - busy0,
                                 "by_function": sorted(fc.items(), key=lambda kv: -kv[1])}
    return {"board": board, "link": link + ("" if fast else " (py)"), "pass": rep["pass"], "steps": rep["steps"],
            "steps_per_s": rep["steps_per_s"], "process_cpu_us_per_step": cpu / max(1, rep["steps"]) * 1e6, "bit_mismatches": rep["cffi_check"]["bit_mismatches"],
            "profile": prof}


def main(argv: list[str] | None = None) -> int:
    from codegen.firmware import build_stm32
    from codegen.generate import generate
    from host.config import load_config
    from host.errors import UserError

    ap = argparse.ArgumentParser(prog="python3 -m hil.bench_emu", description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--boards", default="f405,f103,f100")
    ap.add_argument("--links", default="serial,can", help="serial, can (virtual bus), or socketcan:IFACE")
    ap.add_argument("--scenario", default="paper-stabilize")
    ap.add_argument("--functions", type=int, default=0, metavar="K",
                    help="also print the K costliest firmware functions (busy cycles per step)")
    ap.add_argument("--reference", action="store_true",
                    help="also run every row with the Python models alone (fast path off)")
    a = ap.parse_args(argv)
    try:
        with tempfile.TemporaryDirectory(prefix="uprise-bench-emu-") as tmp:
            law = generate(load_config(), Path(tmp) / "law")
            rows = []
            for board in a.boards.split(","):
                build = build_stm32(law, Path(tmp) / board, board=board)
                for link in a.links.split(","):
                    if link != "serial" and board == "f100":
                        continue            # the value line has no CAN
                    rows.append(run_one(board, link, law, build, a.steps, a.scenario, a.functions))
                    if a.reference:
                        rows.append(run_one(board, link, law, build, a.steps, a.scenario, fast=False))
    except UserError as exc:
        print(f"hil bench-emu: {exc}", file=sys.stderr)
        return 2
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = float("nan")
    print(f"--dut emu, {a.scenario}, {a.steps} lockstep steps each, every torque checked "
          f"(load average {load:.1f} on {os.cpu_count()} cores)")
    print(f"{'board':<6}{'link':<16}{'pass':<6}{'steps/s':>9}{'cpu us/step':>13}{'proc us':>9}{'ISR cyc':>15}{'law cyc':>15}"
          f"{'busy cyc':>17}{'latency us':>12}{'stack B':>9}")
    for r in rows:
        p = r["profile"]

        def mm(k):
            v = p[f"{k}_cycles"]
            return f"{v['mean']:.0f}/{v['max']}" if v else "-"

        print(f"{r['board']:<6}{r['link']:<16}{str(r['pass'] and r['bit_mismatches'] == 0):<6}"
              f"{r['steps_per_s']:>9.0f}{p['emulator_cpu_us_per_step'] or 0:>13.0f}{r['process_cpu_us_per_step']:>9.0f}"
              f"{mm('isr'):>15}{mm('law'):>15}"
              f"{mm('busy'):>17}{(p.get('latency_us') or {}).get('p50', 0):>12.1f}{p['stack_high_water_bytes']:>9}")
    print("cpu us/step: the emulator thread; proc us: the whole process (emulator + harness) per step")
    print("cycles: mean/max per control step (ISR path = all exception handlers incl. entry/exit; busy = not "
          "sleeping); latency: end of COMMIT frame -> end of TORQUE frame, emulated time")
    for r in rows:
        f = r["profile"].get("functions")
        if not f:
            continue
        n = max(1, r["steps"])
        total = sum(c for _, c in f["by_function"])
        print(f"\n{r['board']} {r['link']}: busy cycles per step by function ({f['busy'] / n:.0f} busy, of which "
              f"{(f['busy'] - total) / n:.0f} exception entry/exit)")
        for name, c in f["by_function"][:a.functions]:
            print(f"  {c / n:>9.0f}  {100 * c / f['busy']:5.1f} %  {name}")
    return 0 if all(r["pass"] and r["bit_mismatches"] == 0 for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
