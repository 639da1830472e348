"""Design of host/config/robust.toml: `python3 -m host.tune --search` and `--ablation`.

--search  runs a grid over the [law] options and epsilon on robust-stabilize and
          robust-terrain (float reference, process pool) and prints every candidate with its
          metrics, marking those that meet the issue's targets; the one with the largest
          worst-case margin (min over targets of 1 - value/target) is printed last.
--search-tilt  the tilt observer's grid (law.tilt_*, with the boundary layer) around the
          shipped configuration: the nominal targets above plus the +-20 % corners of
          robust-stabilize under both friction models (what the tilt observer is for).
--ablation  prints docs/robust-law.md's table: what each term buys.
--poles   the closed loop linearised about its rest on 10 deg, with and without the tilt observer.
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


TILT_GRID = {   # --search-tilt (docs/robust-law.md, "Tilt observer")
    ("law", "boundary"): (3.0, 3.6),
    ("law", "tilt_observer_gain"): (1.0, 1.38, 1.7),
    ("law", "tilt_gain"): (1.0, 1.26, 1.5),
    ("law", "tilt_offset_limit"): (0.05, 0.1, 0.15),
}

# the corners' targets (host.campaign.TARGETS, robust-stabilize): worst run over the 64 corners
CORNER_TARGETS = {"corners settle": ("settling_time_x", 2.5), "corners dip": ("pulse_min_theta_err", -0.17),
                  "corners peak tau": ("peak_abs_tau", 5.0), "corners peak theta": ("peak_abs_theta", 1.0)}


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


def _candidates(grid=GRID):
    keys = list(grid)
    for values in itertools.product(*grid.values()):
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


def _corner_run(item):
    from host.campaign import run_on

    overrides, variant = item
    cfg = load_config(CONFIG_DIR / "robust.toml").replace(**overrides)
    return run_on(load_scenario("robust-stabilize", config=cfg), variant)


def search_tilt(workers: int) -> None:
    """Rank as --search, the corners' worst runs counted as four more targets."""
    from host.campaign import summarise, variants

    vs = variants(True, 0, 0.2, 0, ("dissipative", "as-printed"))
    cands = list(_candidates(TILT_GRID))
    ranked = []
    with ProcessPoolExecutor(workers) as pool:
        for ov in cands:
            res = evaluate(ov)
            summ = summarise(list(pool.map(_corner_run, [(ov, v) for v in vs])), "stabilize")["targets"]
            sc = scores(res)
            for name, (key, bound) in CORNER_TARGETS.items():
                t = summ[key]
                sc[name] = 1.0 - t["worst"] / bound if t["met"] == len(vs) else float("-inf")
            worst = min(sc.values())
            mean = sum(sc.values()) / len(sc) if math.isfinite(worst) else float("-inf")
            flat = " ".join(f"{f}={v:g}" for sec in ov.values() for f, v in sec.items())
            vals = " ".join(f"{TARGETS[n][0]}={_cell(res[TARGETS[n][1]].get(TARGETS[n][0]), 4)}" for n in TARGETS)
            corner = " ".join(f"{k}={summ[key]['met']}/{len(vs)},{_cell(summ[key]['worst'], 3)}"
                              for k, (key, _) in CORNER_TARGETS.items())
            print(f"{'MEETS' if worst >= 0 else '     '} margin {worst:+.3f} mean {mean:+.3f}  {flat}  |  {vals}  "
                  f"|  {corner}", flush=True)
            ranked.append((worst, mean, flat))
    ranked.sort(key=lambda r: (r[0], r[1]), reverse=True)
    print(f"{sum(1 for r in ranked if r[0] >= 0)} of {len(ranked)} candidates meet every target; best five:")
    for worst, mean, flat in ranked[:5]:
        print(f"  margin {worst:+.3f} mean {mean:+.3f}  {flat}")


NO_TILT = {"tilt_observer_gain": 0.0, "tilt_gain": 0.0}

ABLATION = [   # (label, config file, overrides on it)
    ("paper gains (paper.toml)", "paper", {}),
    ("paper + epsilon 2 (retune alone)", "paper", {"controller": {"epsilon": 2.0}}),
    ("paper + observer (L = 10)", "paper", {"law": {"observer_gain": 10.0}}),
    ("paper + observer + preview 0.3 s", "paper", {"law": {"observer_gain": 10.0, "preview": 0.3}}),
    ("... + epsilon 2", "paper", {"controller": {"epsilon": 2.0}, "law": {"observer_gain": 10.0, "preview": 0.3}}),
    ("... + boundary 3 (the design before the tilt observer)", "robust-preview", {"law": NO_TILT | {"boundary": 3.0}}),
    ("... + tilt observer (boundary 3)", "robust-preview", {"law": {"boundary": 3.0}}),
    ("... + boundary 3.6 = robust-preview.toml", "robust-preview", {}),
    ("robust.toml (no preview)", "robust", {}),
    ("robust-preview without the tilt observer", "robust-preview", {"law": NO_TILT}),
    ("robust-preview without the observers", "robust-preview", {"law": NO_TILT | {"observer_gain": 0.0}}),
    ("robust-preview without the boundary layer", "robust-preview", {"law": {"boundary": 1.0}}),
    ("robust-preview, tilt observer without the theta_d shift (kappa 0)", "robust-preview", {"law": {"tilt_gain": 0.0}}),
    ("robust-preview with epsilon 1 (paper)", "robust-preview", {"controller": {"epsilon": 1.0}}),
    ("robust-preview + theta_d filter 5 rad/s", "robust-preview", {"law": {"theta_d_bandwidth": 5.0}}),
    ("robust-preview + theta_d filter 10 rad/s", "robust-preview", {"law": {"theta_d_bandwidth": 10.0}}),
]


def rest_poles(cfg, scale: dict | None = None, phi: float = math.radians(10.0)):
    """(x at rest, continuous-time poles) of the closed loop linearised about its rest on a
    uniform slope: friction-free plant (optionally scaled), RK4 at the control period, the law's
    observer state in the loop; numerical Jacobian of the one-step map, log(eig) / T."""
    import dataclasses

    import numpy as np

    from host.controller import make_law
    from host.model import Coeffs, make_accel
    from host.sim import rk4

    plant = dataclasses.replace(cfg.plant, **(scale or {}))
    accel = make_accel(Coeffs.of(plant), "none")
    law, T = make_law(cfg), cfg.rate.control_dt
    tilt = cfg.law.tilt_observer_gain > 0

    def step(s):
        law.z, law.z2 = s[4], (s[5] if tilt else None)
        tau = law(s[0], s[1], s[2], s[3], 0.0, 0.0, 0.0, phi)
        return np.array(list(rk4(accel, lambda _x: phi, *s[:4], tau, T)) + [law.z, law.z2 if tilt else 0.0])

    from host.model import equilibrium

    th = equilibrium(plant, phi)[0]
    law(0.0, 0.0, th, 0.0, 0.0, 0.0, 0.0, phi)          # a fresh start, then iterate to the rest
    s = np.array([0.0, 0.0, th, 0.0, law.z, law.z2 if tilt else 0.0])
    for _ in range(200000):
        nxt = step(s)
        if np.max(np.abs(nxt - s)) < 1e-14:
            break
        s = nxt
    n = 6 if tilt else 5
    J = np.zeros((n, n))
    for i in range(n):
        d = np.zeros(6)
        d[i] = 1e-7
        J[:, i] = ((step(s + d) - step(s - d)) / 2e-7)[:n]
    poles = np.log(np.linalg.eigvals(J).astype(complex)) / T
    return float(s[0]), sorted(poles, key=lambda p: -p.real)


def poles_table() -> str:
    cfg = load_config(CONFIG_DIR / "robust.toml")
    rows = ["| law | plant | x at rest | poles (rad/s) |", "| --- | --- | --- | --- |"]
    for label, c in (("robust.toml", cfg), ("robust.toml without the tilt observer", cfg.replace(law=NO_TILT))):
        for plab, sc in (("nominal", None), ("m_p +20 %, m_w -20 %", {"m_p": 1.2 * cfg.plant.m_p, "m_w": 0.8 * cfg.plant.m_w}),
                         ("m_p -20 %, m_w +20 %", {"m_p": 0.8 * cfg.plant.m_p, "m_w": 1.2 * cfg.plant.m_w})):
            x, p = rest_poles(c, sc)
            txt = ", ".join(f"{z.real:.2f}" + (f" ± {abs(z.imag):.2f}j" if abs(z.imag) > 1e-6 else "")
                            for z in p if z.imag >= -1e-6)
            rows.append(f"| {label} | {plab} | {x * 1e3:+.2f} mm | {txt} |")
    return "\n".join(rows)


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
    ap.add_argument("--search-tilt", action="store_true", help="the tilt observer's grid, with the +-20 %% corners")
    ap.add_argument("--ablation", action="store_true", help="the ablation table (markdown)")
    ap.add_argument("--poles", action="store_true", help="closed-loop poles linearised about the rest (markdown)")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1, help="processes (default: all cores)")
    args = ap.parse_args(argv)
    if args.workers < 1:
        ap.error("--workers: must be at least 1")
    if not (args.search or args.search_tilt or args.ablation or args.poles):
        ap.error("give --search, --search-tilt, --ablation and/or --poles")
    if args.search:
        search(args.workers)
    if args.search_tilt:
        search_tilt(args.workers)
    if args.ablation:
        print(ablation(args.workers))
    if args.poles:
        print(poles_table())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
