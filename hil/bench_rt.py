"""Timing benchmark of the HIL engine against the host-port firmware over a pty, in one run.

    python3 -m hil.bench_rt                     # lockstep + real time at 1, 2 and 5 kHz, 60 s each
    python3 -m hil.bench_rt --seconds 10 --rates 1000 --json out.json
    python3 -m hil.bench_rt --kworkers on      # only with the kernel's kworkers at SCHED_FIFO

For each row: steps/s (lockstep), reply latency p50/p99/max, late replies (over one
period), missed periods (by the loop, and waiting for late replies), and the machine's load
average beside it. Numbers, not verdicts: docs/hil.md quotes them with the command line.
A rate other than the configuration's is a configuration with that rate.control_hz (and
plant_dt = its period); the law and the firmware are generated for it.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
from pathlib import Path

from host.errors import UserError


def _scenario(rate: int | None, seconds: float):
    from host.scenario import load_scenario

    sc = load_scenario("paper-stabilize")
    cfg = sc.config
    if rate is not None and rate != cfg.rate.control_hz:
        cfg = cfg.replace(rate={"control_hz": rate, "plant_dt": 1.0 / rate})
    return dataclasses.replace(sc, config=cfg, duration=seconds)


def run_row(rate: int | None, seconds: float, realtime: bool, tmp: Path, kworkers: bool = False) -> dict:
    from codegen.generate import generate
    from hil import dut_host
    from hil.commands.run import _cpus
    from hil.links import parse_link
    from hil.runner import RunOptions, Runner, load_law

    sc = _scenario(rate, seconds)
    law_dir = generate(sc.config, tmp / f"law-{sc.config.rate.control_hz}")
    law, _ = load_law(str(law_dir), "on", sc.config)
    dev_cpu, loop_cpu = _cpus()
    opts = RunOptions(realtime=realtime, reply_timeout=0.25 if realtime else 1.0, tolerance=law.tolerance,
                      progress=False, rt_cpu=loop_cpu, rt_kworkers=kworkers)
    load0 = os.getloadavg()[0]
    with dut_host.launch(link="pty", law_dir=law_dir, config=sc.config,
                         rt=(opts.rt_priority, dev_cpu) if realtime else None) as spec:
        with parse_link(spec) as link:
            rep = Runner(sc, link, law, opts, label="bench").run()
    lat = rep["latency_ms"]
    n = rep["steps"]
    missed = rep["missed_periods"]
    return {"mode": "realtime" if realtime else "lockstep", "kworkers": "FIFO" if kworkers else "-", "hz": sc.config.rate.control_hz, "steps": n,
            "steps_per_s": rep["steps_per_s"], "p50_ms": lat["p50"], "p99_ms": lat["p99"], "max_ms": lat["max"],
            "late": rep["late_replies"], "missed_loop": missed["loop"], "missed_device": missed["device"],
            "missed_pct": round(100.0 * (missed["loop"] + missed["device"]) / max(n, 1), 4),
            "rt": ",".join(rep["realtime_setup"]) or "-", "pass": rep["pass"],
            "load_before": round(load0, 2), "load_after": round(os.getloadavg()[0], 2)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python3 -m hil.bench_rt", description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=60.0, help="simulated seconds per real-time row (default 60)")
    p.add_argument("--lockstep-seconds", type=float, default=60.0, help="simulated seconds of the lockstep row")
    p.add_argument("--rates", default="1000,2000,5000", help="real-time control rates, Hz (default 1000,2000,5000)")
    p.add_argument("--kworkers", choices=("off", "on", "both"), default="both",
                   help="kernel kworkers at SCHED_FIFO during the rows (hil run --rt-kworkers): off, on, or "
                        "every row twice, off then on (default)")
    p.add_argument("--json", metavar="FILE", help="also write the rows as JSON")
    a = p.parse_args(argv)
    try:
        rates = [int(r) for r in a.rates.split(",") if r]
        if not rates or any(r <= 0 for r in rates) or not (a.seconds > 0 and a.lockstep_seconds > 0):
            raise ValueError
    except ValueError:
        print("bench_rt: error: --rates must be positive integers and durations positive", file=sys.stderr)
        return 2
    rows = []
    try:
        with tempfile.TemporaryDirectory(prefix="uprise-bench-rt-") as tmp:
            for kw in {"off": (False,), "on": (True,), "both": (False, True)}[a.kworkers]:
                rows.append(run_row(None, a.lockstep_seconds, False, Path(tmp), kw))
                for hz in rates:
                    rows.append(run_row(hz, a.seconds, True, Path(tmp), kw))
    except UserError as exc:
        print(f"bench_rt: error: {exc}", file=sys.stderr)
        return 2
    cols = ["mode", "kworkers", "hz", "steps", "steps_per_s", "p50_ms", "p99_ms", "max_ms", "late", "missed_loop",
            "missed_device", "missed_pct", "rt", "load_before", "load_after"]
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for r in rows:
        print("| " + " | ".join(str(r[c]) for c in cols) + " |")
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
