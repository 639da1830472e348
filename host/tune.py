"""Design of host/config/robust.toml: `python3 -m host.tune --search` and `--ablation`.

--search  runs a grid over the [law] options and epsilon on robust-stabilize and
          robust-terrain (float reference, process pool) and prints every candidate with its
          metrics, marking those that meet the issue's targets; the one with the largest
          worst-case margin (min over targets of 1 - value/target) is printed last.
--ablation  prints docs/robust-law.md's table: what each term buys.
"""
from __future__ import annotations

import argparse
import itertools
import math
import os
from concurrent.futures import ProcessPoolExecutor

from host import metrics
from host.config import CONFIG_DIR, load_config
from host.scenario import load_scenario
from host.sim import PlantLeftDomain, simulate

#: torque total variation of the paper gains on the dissipative plant (robust-stabilize and
#: robust-terrain run with paper.toml): the 1.3x budget of the targets is relative to these
TV_PAPER = {"stabilize": 33.83, "terrain": 26.88}

# target: (metric key, scenario, bound, sense); "max" means value <= bound
TARGETS = {
    "4.1 x settles": ("settling_time_x", "stabilize", 2.0, "max"),
    "4.1 dip": ("pulse_min_theta_err", "stabilize", -0.10, "min"),
    "4.1 peak tau": ("peak_abs_tau", "stabilize", 5.0, "max"),
    "4.1 tau TV": ("tau_tv_per_s", "stabilize", 1.3 * TV_PAPER["stabilize"], "max"),
    "4.2 max x err": ("max_abs_x_err", "terrain", 0.05, "max"),
    "4.2 peak tau": ("peak_abs_tau", "terrain", 5.0, "max"),
    "4.2 tau TV": ("tau_tv_per_s", "terrain", 1.3 * TV_PAPER["terrain"], "max"),
    # not in the table: the firmware latches FALL beyond envelope.theta = 1.0 rad
    "4.1 peak theta": ("peak_abs_theta", "stabilize", 1.0, "max"),
}

GRID = {   # the search of docs/robust-law.md
    ("controller", "epsilon"): (1.5, 2.0, 2.5, 3.0),
    ("law", "boundary"): (3.0, 6.0, 10.0),
    ("law", "observer_gain"): (10.0, 20.0),
    ("law", "theta_d_bandwidth"): (0.0, 5.0),
    ("law", "preview"): (0.2, 0.3, 0.4),
}


def margin(name: str, value) -> float:
    """1 - value/bound (positive: met with that relative margin; the dip's bound is negative, so
    the same ratio works for it); -inf when undefined (never settled, fell)."""
    key, _, bound, _ = TARGETS[name]
    if value is None:
        return float("-inf")
    return 1.0 - value / bound


def _both_scenarios(cfg) -> dict:
    """Metrics of robust-stabilize and robust-terrain run with ``cfg`` (an end of the plant's
    domain is a result too: {"ended": why})."""
    out = {}
    for kind in ("stabilize", "terrain"):
        sc = load_scenario(f"robust-{kind}", config=cfg)
        try:
            out[kind] = metrics.compute(simulate(sc), sc)
        except PlantLeftDomain as exc:
            out[kind] = {"ended": str(exc)}
    return out


def evaluate(overrides: dict) -> dict:
    """Both scenarios with robust-preview.toml plus overrides {section: {field: value}}; metrics by scenario."""
    base = load_config(CONFIG_DIR / "robust-preview.toml")
    return _both_scenarios(base.replace(**overrides) if overrides else base)


def scores(res: dict) -> dict:
    return {n: margin(n, res[sc].get(key)) for n, (key, sc, _, _) in TARGETS.items()}


def _candidates():
    keys = list(GRID)
    for values in itertools.product(*GRID.values()):
        ov: dict = {}
        for (sec, f), v in zip(keys, values):
            ov.setdefault(sec, {})[f] = v
        yield ov


def search(workers: int) -> None:
    """Rank: the worst margin first (every target met with the most room), then the mean
    margin (ties are common: the terrain error binds for most candidates)."""
    cands = list(_candidates())
    ranked = []
    with ProcessPoolExecutor(workers) as pool:
        for ov, res in zip(cands, pool.map(evaluate, cands)):
            sc = scores(res)
            worst = min(sc.values())
            mean = sum(sc.values()) / len(sc) if math.isfinite(worst) else float("-inf")
            flat = " ".join(f"{f}={v:g}" for sec in ov.values() for f, v in sec.items())
            vals = " ".join(f"{TARGETS[n][0]}={_cell(res[TARGETS[n][1]].get(TARGETS[n][0]), 4)}" for n in TARGETS)
            print(f"{'MEETS' if worst >= 0 else '     '} margin {worst:+.3f} mean {mean:+.3f}  {flat}  |  {vals}",
                  flush=True)
            ranked.append((worst, mean, flat))
    ranked.sort(key=lambda r: (r[0], r[1]), reverse=True)
    print(f"{sum(1 for r in ranked if r[0] >= 0)} of {len(ranked)} candidates meet every target; best five:")
    for worst, mean, flat in ranked[:5]:
        print(f"  margin {worst:+.3f} mean {mean:+.3f}  {flat}")


ABLATION = [   # (label, config file, overrides on it)
    ("paper gains (paper.toml)", "paper", {}),
    ("paper + epsilon 2 (retune alone)", "paper", {"controller": {"epsilon": 2.0}}),
    ("paper + observer (L = 10)", "paper", {"law": {"observer_gain": 10.0}}),
    ("paper + observer + preview 0.3 s", "paper", {"law": {"observer_gain": 10.0, "preview": 0.3}}),
    ("... + epsilon 2", "paper", {"controller": {"epsilon": 2.0}, "law": {"observer_gain": 10.0, "preview": 0.3}}),
    ("... + boundary 3 = robust-preview.toml", "robust-preview", {}),
    ("robust.toml (no preview)", "robust", {}),
    ("robust-preview without the observer", "robust-preview", {"law": {"observer_gain": 0.0}}),
    ("robust-preview without the boundary layer", "robust-preview", {"law": {"boundary": 1.0}}),
    ("robust-preview with epsilon 1 (paper)", "robust-preview", {"controller": {"epsilon": 1.0}}),
    ("robust-preview + theta_d filter 5 rad/s", "robust-preview", {"law": {"theta_d_bandwidth": 5.0}}),
    ("robust-preview + theta_d filter 10 rad/s", "robust-preview", {"law": {"theta_d_bandwidth": 10.0}}),
]


def _ablate(item):
    label, base, ov = item
    cfg = load_config(CONFIG_DIR / f"{base}.toml")
    return label, _both_scenarios(cfg.replace(**ov) if ov else cfg)


def _cell(v, nd=3, unit=""):
    return "never" if v is None else f"{v:.{nd}f}{unit}"


def ablation(workers: int) -> str:
    head = ("| variant (dissipative plant, noise) | 4.1 x settles | 4.1 dip | 4.1 peak τ | 4.1 τ TV | "
            "4.2 max x − x_d | 4.2 peak τ | 4.2 τ TV |\n| --- | --- | --- | --- | --- | --- | --- | --- |")
    rows = [head]
    with ProcessPoolExecutor(workers) as pool:
        for label, m in pool.map(_ablate, ABLATION):
            s, t = m["stabilize"], m["terrain"]
            if "ended" in s or "ended" in t:
                rows.append(f"| {label} | {s.get('ended', '')} {t.get('ended', '')} |")
                continue
            rows.append(f"| {label} | {_cell(s['settling_time_x'], 2, ' s')} | {_cell(s['pulse_min_theta_err'], 3, ' rad')} | "
                        f"{_cell(s['peak_abs_tau'], 2, ' N·m')} | {_cell(s['tau_tv_per_s'], 1)} | "
                        f"{_cell(t['max_abs_x_err'], 3, ' m')} | {_cell(t['peak_abs_tau'], 2, ' N·m')} | "
                        f"{_cell(t['tau_tv_per_s'], 1)} |")
    return "\n".join(rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python3 -m host.tune", description=__doc__.splitlines()[0])
    ap.add_argument("--search", action="store_true", help="the grid search (a few minutes on 2 cores)")
    ap.add_argument("--ablation", action="store_true", help="the ablation table (markdown)")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="processes (default: all cores)")
    args = ap.parse_args(argv)
    if args.workers < 1:
        ap.error("--workers: must be at least 1")
    if not (args.search or args.ablation):
        ap.error("give --search and/or --ablation")
    if args.search:
        search(args.workers)
    if args.ablation:
        print(ablation(args.workers))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
