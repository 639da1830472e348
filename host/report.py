"""The reproduction table: `python3 -m host.report [--out DIR]`.

Runs the paper's scenarios with both controllers and prints, next to each claim of the
paper, what this model measures (markdown). With --out it also writes the figures and a
JSON of all metrics there.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from host import metrics
from host.scenario import load_scenario
from host.sim import simulate


def _f(v, unit="", nd=3):
    return "never" if v is None else f"{v:.{nd}f}{unit}"


def collect() -> dict:
    out = {}
    for name in ("paper-stabilize", "paper-stabilize-flat", "paper-terrain"):
        sc = load_scenario(name)
        runs = {v: simulate(sc, v) for v in ("tss", "ss")}
        out[name] = {"scenario": sc, "traces": runs, "metrics": {v: metrics.compute(tr, sc) for v, tr in runs.items()}}
    return out


def table(res: dict) -> str:
    s, f, t = (res[n]["metrics"] for n in ("paper-stabilize", "paper-stabilize-flat", "paper-terrain"))
    rows = [
        ("4.1 convergence of x (2 % band), TSS", "~2 s", _f(s["tss"]["settling_time_x"], " s"), _f(f["tss"]["settling_time_x"], " s")),
        ("4.1 convergence of x (2 % band), SS", "~3 s", _f(s["ss"]["settling_time_x"], " s"), _f(f["ss"]["settling_time_x"], " s")),
        ("4.1 convergence of θ (±0.004 rad), TSS", "~2 s", _f(s["tss"]["settling_time_theta"], " s"), _f(f["tss"]["settling_time_theta"], " s")),
        ("4.1 convergence of θ (±0.004 rad), SS", "~3 s", _f(s["ss"]["settling_time_theta"], " s"), _f(f["ss"]["settling_time_theta"], " s")),
        ("4.1 overshoot of x, TSS vs SS", "TSS larger", f"{s['tss']['overshoot_x_pct']:.2f} % vs {s['ss']['overshoot_x_pct']:.2f} %",
         f"{f['tss']['overshoot_x_pct']:.2f} % vs {f['ss']['overshoot_x_pct']:.2f} %"),
        ("4.1 θ − θ_d dip in the pulse, TSS", "−0.17 rad", _f(s["tss"]["pulse_min_theta_err"], " rad"), _f(f["tss"]["pulse_min_theta_err"], " rad")),
        ("4.1 θ − θ_d dip in the pulse, SS", "−0.32 rad", _f(s["ss"]["pulse_min_theta_err"], " rad"), _f(f["ss"]["pulse_min_theta_err"], " rad")),
        ("4.1 θ recovery after the pulse, TSS / SS", "TSS shorter", f"{_f(s['tss']['recovery_time_theta'], ' s')} / {_f(s['ss']['recovery_time_theta'], ' s')}",
         f"{_f(f['tss']['recovery_time_theta'], ' s')} / {_f(f['ss']['recovery_time_theta'], ' s')}"),
        ("4.1 holding torque at rest, TSS", "non-zero", _f(s["tss"]["steady_tau"], " N·m"), _f(f["tss"]["steady_tau"], " N·m")),
        ("4.1 peak torque, TSS", "(Fig. 5)", _f(s["tss"]["peak_abs_tau"], " N·m", 2), _f(f["tss"]["peak_abs_tau"], " N·m", 2)),
        ("4.2 max tracking error, TSS", "0.2 m", _f(t["tss"]["max_abs_x_err"], " m"), ""),
        ("4.2 max tracking error, SS", "—", _f(t["ss"]["max_abs_x_err"], " m"), ""),
        ("4.2 final position error, TSS", "—", _f(t["tss"]["final_x_err"], " m", 4), ""),
        ("4.2 peak torque, TSS", "(Fig. 11)", _f(t["tss"]["peak_abs_tau"], " N·m", 2), ""),
    ]
    for seg in t["tss"]["segments"]:
        end = "end" if seg["to_m"] is None else f"{seg['to_m']:.0f} m"
        rows.append((f"4.2 θ on {seg['slope_deg']:+.2f}° ({seg['from_m']:.0f} m – {end})",
                     "θ_s of the slope", f"{seg['theta_mean']:+.4f} rad (θ_s {seg['theta_s']:+.4f})", ""))
    lines = ["| quantity | paper | this model, 10° slope | flat |", "| --- | --- | --- | --- |"]
    lines += [f"| {a} | {b} | {c} | {d} |" for a, b, c, d in rows]
    return "\n".join(lines)


ABLATIONS = [
    ("paper gains, p = 9, q = 13 (as printed)", {}, None),
    ("p = 13, q = 9 (p > q as the text says)", {"p1": 13, "q1": 9, "p2": 13, "q2": 9}, None),
    ("p = 13, q = 9, beta = 1", {"p1": 13, "q1": 9, "p2": 13, "q2": 9, "beta1": 1.0, "beta2": 1.0}, None),
    ("paper gains, dissipative friction", {}, "dissipative"),
    ("paper gains, no friction", {}, "none"),
]


def ablation() -> str:
    """paper-stabilize (10 deg) under the variants docs/paper-findings.md discusses."""
    import dataclasses

    base = load_scenario("paper-stabilize")
    lines = ["| variant (paper-stabilize, TSS) | x settles | θ settles | x overshoot | θ dip in pulse | θ recovery | peak τ |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for label, gains, friction in ABLATIONS:
        sc = dataclasses.replace(base, config=base.config.replace(controller=gains) if gains else base.config,
                                 friction=friction or base.friction)
        m = metrics.compute(simulate(sc, "tss"), sc)
        lines.append(f"| {label} | {_f(m['settling_time_x'], ' s', 2)} | {_f(m['settling_time_theta'], ' s', 2)} | "
                     f"{m['overshoot_x_pct']:.1f} % | {_f(m['pulse_min_theta_err'], ' rad')} | "
                     f"{_f(m['recovery_time_theta'], ' s', 2)} | {m['peak_abs_tau']:.2f} N·m |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python3 -m host.report", description=__doc__.splitlines()[0])
    ap.add_argument("--out", help="folder for the figures and metrics.json")
    ap.add_argument("--ablation", action="store_true", help="also the variants of docs/paper-findings.md")
    args = ap.parse_args(argv)
    res = collect()
    print(table(res))
    if args.ablation:
        print()
        print(ablation())
    if args.out:
        from host.plots import plot_scenario

        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        for name, r in res.items():
            plot_scenario(r["scenario"], {"TSS": r["traces"]["tss"], "SS": r["traces"]["ss"]}, out)
        (out / "metrics.json").write_text(json.dumps({n: r["metrics"] for n, r in res.items()}, indent=2, default=str) + "\n")
        print(f"\nfigures and metrics.json written to {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
