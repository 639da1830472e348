"""Pareto table of the error-budget synthesis: precision against cost, one command.

    python3 -m codegen.pareto [--config FILE] [--budgets 1e-5,1e-4,1e-3,5e-3] [-n 200]
                              [--quick] [--no-closed-loop] [--markdown]

For the default plan and each torque error budget E (codegen/synth.py): the proven bound
(codegen/proof.py), the worst error found by the targeted search (codegen/search.py), their
ratio, instructions per uprise_law_step on Cortex-M3 and M4F (unicorn, codegen/bench.py; mean
over n random envelope states) beside the static estimate the synthesis used, flash
(.text + .data of the law's object) and RAM (static .data + .bss, and the stack of
uprise_law_step from gcc -fstack-usage), and the closed-loop deviation from the float loop
(max |dx|, |dtheta|) on paper-stabilize and paper-terrain. The float32 law on the M4F FPU is
the reference row. Instructions, not cycles.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from host.errors import UserError

BUDGETS = (1e-5, 1e-4, 1e-3, 5e-3)


def closed_loop(scenario, law) -> tuple[float, float]:
    """max |dx| (m), max |dtheta| (rad) of the loop with the C law against the float loop."""
    from host.sim import ClosedLoop, simulate

    ref = simulate(scenario)
    loop = ClosedLoop(scenario)
    scale = 2.0 ** -law.q_tau
    while not loop.done:
        o = loop.observe()
        raw = law.quantize(np.array(o.law_inputs()))
        tau, _flags = law.step([int(v) for v in raw])
        loop.advance(tau * scale)
    got = loop.trace()
    return float(np.max(np.abs(got["x"] - ref["x"]))), float(np.max(np.abs(got["theta"] - ref["theta"])))


def stack_usage(law_dir: Path, cpu: str, work: Path) -> int:
    from codegen.bench import ARM_CFLAGS, CPUS, arm_tool

    obj = work / f"su-{law_dir.name}-{cpu}.o"
    subprocess.run([arm_tool("gcc"), *CPUS[cpu], *ARM_CFLAGS, "-fstack-usage", "-I", str(law_dir), "-c",
                    str(law_dir / "uprise_law.c"), "-o", str(obj)], check=True, capture_output=True)
    for line in obj.with_suffix(".su").read_text().splitlines():
        if "uprise_law_step" in line:
            return int(line.split()[-2])
    return -1


def row(cfg, label: str, law_dir: Path, work: Path, raw: np.ndarray, search: dict, loops: bool,
        arith: str = "fixed") -> dict:
    from codegen.bench import count
    from codegen.search import worst_case
    from codegen.claw import load
    from host.scenario import load_scenario

    law = load(law_dir)
    tau_c, _f = law.step_batch(raw)
    r = {"label": label, "arith": arith}
    for cpu in ("m3", "m4f"):
        c = count(law_dir, cpu, raw, work, tau_check=tau_c)
        r[cpu] = c["mean"]
        if cpu == "m3":
            r["flash"] = c["size"]["text"] + c["size"]["data"]
            r["ram"] = c["size"]["data"] + c["size"]["bss"]
    r["stack"] = stack_usage(law_dir, "m3", work)
    if arith == "fixed":
        m = law.manifest
        r["bound"] = m["error_bound_tau"]
        r["interval"] = m["error_bound_interval"]
        w = worst_case(law, cfg, **search)
        r["worst"], r["worst_raw"] = w.err, w.raw
        r["ratio"] = r["bound"] / w.err
        from codegen.numeric import Plan, build_law
        from codegen.synth import estimate

        r["estimate"] = estimate(build_law(cfg, "fixed", plan=Plan(**m["plan"])))
    if loops:
        for sc in ("paper-stabilize", "paper-terrain"):
            r[sc] = closed_loop(load_scenario(sc, cfg), law)
    return r


def run(cfg, budgets=BUDGETS, n: int = 200, quick: bool = False, loops: bool = True, out=sys.stdout) -> list[dict]:
    from codegen.bench import states
    from codegen.generate import generate
    from codegen.synth import synthesize
    from host.signals import quantize

    search = dict(n_phi=16, n_random=500, refine=3, iters=20) if quick else dict(n_phi=128, n_random=20000, refine=12,
                                                                                  iters=80)
    rows = []
    with tempfile.TemporaryDirectory(prefix="uprise-pareto-") as tmp:
        tmp = Path(tmp)
        from codegen.numeric import WIRE, wire_formats

        q = wire_formats(cfg)
        raw = quantize(states(cfg, "random", n), np.array([q[k] for k in WIRE]))
        law_dir = generate(cfg, tmp / "default", "fixed", proto=False)
        rows.append(row(cfg, "default", law_dir, tmp, raw, search, loops))
        print(_fmt(rows[-1]), file=out, flush=True)
        for e in budgets:
            try:
                c = synthesize(cfg, e)
            except ValueError as exc:
                rows.append({"label": f"{e:g}", "arith": "none", "why": str(exc)})
                print(f"{e:>8g}: {exc}", file=out, flush=True)
                continue
            law_dir = generate(cfg, tmp / f"e{e:g}", "fixed", proto=False, plan=c.plan)
            r = row(cfg, f"{e:g}", law_dir, tmp, raw, search, loops)
            r["plan"] = c.plan.describe()
            rows.append(r)
            print(_fmt(rows[-1]), file=out, flush=True)
        law_dir = generate(cfg, tmp / "float32", "float32", proto=False)
        rows.append(row(cfg, "float32", law_dir, tmp, raw, search, False, arith="float32"))
        print(_fmt(rows[-1]), file=out, flush=True)
    return rows


def _fmt(r: dict) -> str:
    s = f"{r['label']:>8}: M3 {r['m3']:6.1f}  M4F {r['m4f']:6.1f}  flash {r['flash']} B  RAM {r['ram']} B + stack {r['stack']} B"
    if r["arith"] == "fixed":
        s += (f"  bound {r['bound']:.2e} (interval pass {r['interval']:.2e})  worst {r['worst']:.2e}  "
              f"ratio {r['ratio']:.2f}  est {r['estimate']:.0f}")
    for sc in ("paper-stabilize", "paper-terrain"):
        if sc in r:
            s += f"  {sc} dx {r[sc][0]:.1e} m dth {r[sc][1]:.1e} rad"
    return s


def markdown(rows: list[dict]) -> str:
    head = ("| budget E (N m) | proven bound | worst found | ratio | M3 instr (est.) | M4F instr | flash B | "
            "RAM B (static + stack) | stabilize max dx / dtheta | terrain max dx / dtheta |")
    lines = [head, "|" + " --- |" * 10]
    for r in rows:
        if r["arith"] == "none":
            lines.append(f"| {r['label']} | {r['why']} |" + " |" * 8)
            continue
        if r["arith"] == "fixed":
            cells = [r["label"], f"{r['bound']:.2e}", f"{r['worst']:.2e}", f"{r['ratio']:.2f}",
                     f"{r['m3']:.1f} ({r['estimate']:.0f})"]
        else:
            cells = ["float32 (FPU on M4F, soft-float on M3)", "-", "-", "-", f"{r['m3']:.1f}"]
        cells += [f"{r['m4f']:.1f}", str(r["flash"]), f"{r['ram']} + {r['stack']}"]
        for sc in ("paper-stabilize", "paper-terrain"):
            cells.append(f"{r[sc][0]:.1e} m / {r[sc][1]:.1e} rad" if sc in r else "-")
        lines.append("| " + " | ".join(cells) + " |")
    plans = [f"- {r['label']}: {r['plan']}" for r in rows if "plan" in r]
    return "\n".join(lines + ["", "Plans chosen:"] + plans) + "\n"


def main(argv: list[str] | None = None) -> int:
    from host.config import load_config

    ap = argparse.ArgumentParser(prog="python3 -m codegen.pareto", description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=None)
    ap.add_argument("--budgets", default=",".join(f"{b:g}" for b in BUDGETS))
    ap.add_argument("-n", type=int, default=200, help="random states for the instruction counts (default 200)")
    ap.add_argument("--quick", action="store_true", help="a small worst-case search (the tests' size)")
    ap.add_argument("--no-closed-loop", action="store_true")
    ap.add_argument("--markdown", action="store_true", help="also print the docs' table")
    a = ap.parse_args(argv)
    try:
        try:
            budgets = [float(b) for b in a.budgets.split(",") if b.strip()]
        except ValueError:
            raise UserError(f"--budgets: comma-separated numbers, got {a.budgets!r}") from None
        rows = run(load_config(a.config), budgets, a.n, a.quick, not a.no_closed_loop)
    except (UserError, ValueError) as exc:
        print(f"codegen pareto: {exc}", file=sys.stderr)
        return 2
    if a.markdown:
        print(markdown(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
