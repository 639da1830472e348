"""`hil sim`: run a scenario with the float reference controller; metrics, trace, plots."""
from __future__ import annotations

import csv
import json
import math
import time
from pathlib import Path

from host.errors import UserError


def add_parser(sub) -> None:
    p = sub.add_parser("sim", help="run a scenario in the Python reference (no device)",
                       description="Run a scenario closed-loop with the float64 reference controller.")
    p.add_argument("scenario", help="scenario name (host/scenarios/*.toml) or path to a .toml file")
    p.add_argument("--controller", choices=("tss", "ss"), default="tss", help="HSMC-TSS (default) or conventional HSMC")
    p.add_argument("--config", help="configuration TOML (default: the one the scenario names)")
    p.add_argument("--json", metavar="FILE", help="write the metrics as JSON")
    p.add_argument("--trace", metavar="FILE.csv", help="write one row per control step")
    p.add_argument("--plot", metavar="DIR", help="write the paper's figures (TSS and SS) as PNG")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.set_defaults(func=run)


def _writable(path: str, what: str) -> Path:
    p = Path(path)
    if p.exists() and p.is_dir():
        raise UserError(f"{what} {path}: is a directory")
    if not p.parent.exists():
        raise UserError(f"{what} {path}: folder {p.parent} does not exist")
    return p


def plot_dir(path: str, what: str = "--plot") -> Path:
    """An output folder for plots: created now, so a bad path fails before a long run."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise UserError(f"{what} {path}: exists and is not a folder")
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"{what} {path}: cannot create ({exc.strerror or exc})") from None
    return p


def write_trace(path: Path, tr: dict) -> None:
    from host.sim import TRACE_COLUMNS

    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(TRACE_COLUMNS)
        cols = [tr[c] for c in TRACE_COLUMNS]
        for row in zip(*cols):
            w.writerow([repr(float(v)) for v in row])
    tmp.replace(path)          # never leave a half-written trace behind


def _clean(obj):
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _clean(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_clean(v) for v in obj]
    return obj


def run(args) -> int:
    from host import metrics
    from host.config import load_config
    from host.scenario import load_scenario
    from host.sim import PlantLeftDomain, simulate

    json_path = _writable(args.json, "--json") if args.json else None
    trace_path = _writable(args.trace, "--trace") if args.trace else None
    if args.plot:
        plot_dir(args.plot)
    cfg = load_config(args.config) if args.config else None
    sc = load_scenario(args.scenario, config=cfg)
    t0 = time.perf_counter()
    try:
        tr = simulate(sc, args.controller, progress=None if not args.quiet else False)
    except PlantLeftDomain as exc:
        # a result, not bad input: the robot fell or the state diverged (exit 1, like a failed check)
        print(f"{sc.name} [{args.controller}]: {exc} after {exc.step} steps: FAIL")
        if json_path:
            json_path.write_text(json.dumps(_clean({"scenario": sc.name, "controller": args.controller, "pass": False,
                                                    "ended": str(exc), "t_end": exc.t, "steps": exc.step}),
                                            indent=2) + "\n")
        if trace_path and exc.trace is not None:
            write_trace(trace_path, exc.trace)
        return 1
    wall = time.perf_counter() - t0
    m = metrics.compute(tr, sc)
    report = {"scenario": sc.name, "controller": args.controller, "friction": sc.friction,
              "steps": int(tr["t"].size), "wall_s": wall, "metrics": m}
    print(f"{sc.name} [{args.controller}] {tr['t'].size} steps in {wall:.2f} s")
    for k, v in m.items():
        if k != "segments":
            print(f"  {k:24s} {v if not isinstance(v, float) else f'{v:.5g}'}")
    for s in m.get("segments", []):
        print(f"  segment {s['from_m']:6.1f}-{s['to_m'] if s['to_m'] is not None else 'end':>6} m "
              f"{s['slope_deg']:+7.2f} deg: theta mean {s['theta_mean']:+.4f} vs theta_s {s['theta_s']:+.4f} rad")
    if json_path:
        json_path.write_text(json.dumps(_clean(report), indent=2) + "\n")
    if trace_path:
        write_trace(trace_path, tr)
    if args.plot:
        from host.plots import plot_scenario

        from host.sim import paper_law_beside

        other = "ss" if args.controller == "tss" else "tss"
        beside = paper_law_beside(sc)     # a [law] variant: the paper law beside it, not SS
        traces = {args.controller.upper() + (" (robust law)" if beside else ""): tr,
                  **(beside or {other.upper(): simulate(sc, other)})}
        for p in plot_scenario(sc, traces, Path(args.plot)):
            print(f"  wrote {p}")
    return 0
