"""Robustness campaigns: one scenario over many plant variations (docs/robust-law.md).

A *variant* scales the simulated plant's m_w, m_p, i_w, i_p, c_f and picks a friction model;
the controller keeps the configuration's nominal model, as on a real robot whose parameters
are known only roughly. Variants:

* corners: every combination of 1 - spread and 1 + spread on the five parameters (2^5 = 32);
* Monte-Carlo: N draws, each factor independent and uniform on [1 - spread, 1 + spread]
  (numpy default_rng(seed));

each under one or both friction models. Every run is one closed loop (``run_variant``) with the
float reference or the generated C law; they run on a local process pool, or on a Dask cluster
(``scheduler="tcp://HOST:PORT"``, dask.distributed), which maps the same function.
"""
from __future__ import annotations

import dataclasses
import functools
import itertools
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from host.errors import UserError

PARAMS = ("m_w", "m_p", "i_w", "i_p", "c_f")
LAWS = ("float", "c")

#: the issue's robustness targets: (metric, bound, sense) per scenario kind; "max": value <= bound
#: (peak_abs_theta: below envelope.theta = 1.0 rad, where the firmware latches FALL)
TARGETS = {
    "stabilize": {"settling_time_x": (2.5, "max"), "pulse_min_theta_err": (-0.17, "min"),
                  "peak_abs_tau": (5.0, "max"), "peak_abs_theta": (1.0, "max")},
    "terrain": {"max_abs_x_err": (0.2, "max"), "peak_abs_tau": (5.0, "max"), "peak_abs_theta": (1.0, "max")},
}


@dataclass(frozen=True)
class Variant:
    label: str
    scale: tuple[tuple[str, float], ...]     # (parameter, factor)
    friction: str


def corners(spread: float) -> list[tuple[str, dict]]:
    out = []
    for signs in itertools.product((-1, 1), repeat=len(PARAMS)):
        lab = "".join("+" if s > 0 else "-" for s in signs)
        out.append((f"corner {lab}", {p: 1.0 + s * spread for p, s in zip(PARAMS, signs)}))
    return out


def monte_carlo(n: int, spread: float, seed: int) -> list[tuple[str, dict]]:
    rng = np.random.default_rng(seed)
    draws = rng.uniform(1.0 - spread, 1.0 + spread, size=(n, len(PARAMS)))
    return [(f"mc {i}", {p: float(v) for p, v in zip(PARAMS, row)}) for i, row in enumerate(draws)]


def variants(use_corners: bool, mc: int, spread: float, seed: int, frictions: tuple[str, ...]) -> list[Variant]:
    if not 0.0 <= spread < 1.0:
        raise UserError(f"--spread: must be in [0, 1), got {spread!r}")
    if mc < 0:
        raise UserError(f"--mc: must be non-negative, got {mc!r}")
    plants = (corners(spread) if use_corners else []) + (monte_carlo(mc, spread, seed) if mc else [])
    if not plants:
        raise UserError("nothing to run: give --corners and/or --mc N")
    return [Variant(lab, tuple(sorted(sc.items())), fr) for fr in frictions for lab, sc in plants]


@functools.lru_cache(maxsize=8)
def _scenario(scenario: str, config: str | None):
    from host.config import load_config
    from host.scenario import load_scenario

    return load_scenario(scenario, config=load_config(config) if config else None)


def run_variant(scenario: str, config: str | None, variant: Variant, law: str = "float") -> dict:
    """One closed loop of the scenario on the varied plant; its metrics (or how it ended)."""
    return run_on(_scenario(scenario, config), variant, law)


def run_on(sc, variant: Variant, law: str = "float") -> dict:
    """run_variant on a loaded scenario (its configuration may be built in memory: host.tune)."""
    from host import metrics
    from host.controller import make_controller
    from host.sim import ClosedLoop, PlantLeftDomain, run_loop

    plant = dataclasses.replace(sc.config.plant, **{p: getattr(sc.config.plant, p) * f for p, f in variant.scale})
    loop = ClosedLoop(sc, plant=plant, friction=variant.friction)
    if law == "float":
        fn = make_controller(sc.config).scalar
        torque = lambda o: fn(*o.law_inputs())  # noqa: E731
    else:
        from codegen import claw

        c = claw.load(sc.config)
        c.reset()                      # a stateful law: its state is per process (static in the C)
        scale = 2.0 ** -c.q_tau

        def torque(o):
            tau, _flags = c.step([int(v) for v in c.quantize(np.array(o.law_inputs()))])
            return tau * scale
    out = {"label": variant.label, "friction": variant.friction, "scale": dict(variant.scale)}
    try:
        tr = run_loop(loop, torque)
    except PlantLeftDomain as exc:
        out["ended"] = str(exc)
        return out
    out["metrics"] = {k: v for k, v in metrics.compute(tr, sc).items() if k != "segments"}
    return out


def _meets(value, bound: float, sense: str) -> bool:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return False
    return value <= bound if sense == "max" else value >= bound


def summarise(results: list[dict], kind: str) -> dict:
    """Fraction of runs meeting each target, and the worst run of each metric."""
    targets = TARGETS[kind]
    n = len(results)
    summary: dict = {"runs": n, "fell": sum(1 for r in results if "ended" in r), "targets": {}}
    for key, (bound, sense) in targets.items():
        vals = [(r.get("metrics", {}).get(key), r) for r in results]
        ok = sum(1 for v, _ in vals if _meets(v, bound, sense))

        def badness(item):
            v = item[0]
            if v is None:
                return math.inf
            return v if sense == "max" else -v
        worst_v, worst_r = max(vals, key=badness)
        summary["targets"][key] = {
            "bound": bound, "sense": "<=" if sense == "max" else ">=", "met": ok, "fraction": ok / n if n else 0.0,
            "worst": worst_v, "worst_run": f"{worst_r['label']} ({worst_r['friction']})",
        }
    summary["all_met"] = all(t["met"] == n for t in summary["targets"].values())
    return summary


def _pool_map(args: list[tuple], workers: int) -> list[dict]:
    if workers == 1:
        return [run_variant(*a) for a in args]
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(workers) as pool:
        return list(pool.map(run_variant, *zip(*args)))


def _dask_map(args: list[tuple], scheduler: str) -> list[dict]:
    try:
        from dask.distributed import Client
    except ImportError:
        raise UserError("--scheduler: dask.distributed is not installed (pip install 'dask[distributed]')") from None
    try:
        client = Client(scheduler, timeout=10)
    except (OSError, TimeoutError, ValueError) as exc:
        raise UserError(f"--scheduler {scheduler}: cannot connect ({exc})") from None
    try:
        futures = client.map(run_variant, *zip(*args), pure=False)
        return client.gather(futures)
    finally:
        client.close()


def run_campaign(scenario: str, config: str | None = None, *, use_corners: bool = True, mc: int = 0,
                 spread: float = 0.2, seed: int = 0, frictions: tuple[str, ...] = ("dissipative",),
                 law: str = "float", workers: int | None = None, scheduler: str | None = None) -> dict:
    """Every variant of the scenario; {"scenario", "law", "results", "summary"}."""
    from host.model import FRICTION_MODES

    if law not in LAWS:
        raise UserError(f"--law: must be one of {', '.join(LAWS)}, got {law!r}")
    for f in frictions:
        if f not in FRICTION_MODES:
            raise UserError(f"--friction: must be one of {', '.join(FRICTION_MODES)} or both, got {f!r}")
    sc = _scenario(scenario, config)           # bad scenario/config: one line, before any work
    if law == "c":
        from codegen import claw

        claw.load(sc.config)                   # generate + build once here, not in every worker
    vs = variants(use_corners, mc, spread, seed, frictions)
    args = [(scenario, config, v, law) for v in vs]
    if scheduler:
        results = _dask_map(args, scheduler)
    else:
        results = _pool_map(args, max(1, workers or os.cpu_count() or 1))
    return {"scenario": sc.name, "config": sc.config.source, "law": law, "spread": spread, "seed": seed,
            "frictions": list(frictions), "results": results, "summary": summarise(results, sc.metrics),
            "kind": sc.metrics}


def plot_histograms(report: dict, out: Path) -> list[Path]:
    """One PNG: a histogram per target metric, runs split by friction model, bound marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    targets = TARGETS[report["kind"]]
    fig, axes = plt.subplots(1, len(targets), figsize=(4.2 * len(targets), 3.2))
    axes = np.atleast_1d(axes)
    for ax, (key, (bound, sense)) in zip(axes, targets.items()):
        for fr in report["frictions"]:
            runs = [r for r in report["results"] if r["friction"] == fr]
            vals = [r["metrics"][key] for r in runs if "metrics" in r and r["metrics"].get(key) is not None]
            missing = len(runs) - len(vals)          # never settled, or fell
            label = f"{fr} ({len(vals)}" + (f"; {missing} never/fell)" if missing else ")")
            if vals:
                ax.hist(vals, bins=min(30, max(5, len(vals) // 2)), alpha=0.6, label=label)
        ax.axvline(bound, color="k", ls="--", lw=1, label=f"target {'<=' if sense == 'max' else '>='} {bound:g}")
        ax.set_xlabel(key)
        ax.set_ylabel("runs")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    fig.suptitle(f"{report['scenario']} ({report['law']} law): {len(report['results'])} runs, "
                 f"+-{100 * report['spread']:.0f} %")
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"campaign-{report['scenario']}-{report['law']}.png"
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [path]
