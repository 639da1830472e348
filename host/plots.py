"""The paper's figures, from traces: Fig. 4-5 (stabilisation) and Fig. 6-11 (terrain).

``traces`` maps a label ("TSS", "SS", "C law", "device", ...) to a trace dict; the first
one is the main run. Every function writes PNGs and returns their paths.
"""
from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

STYLES = ["-", "--", ":", "-."]


def _save(fig, out: Path, name: str) -> Path:
    path = out / name
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _lines(ax, traces, y, ylabel, ref=None, ref_label=None, scale=1.0):
    for i, (label, tr) in enumerate(traces.items()):
        ax.plot(tr["t"], scale * y(tr), STYLES[i % 4], lw=1.2, label=label)
    if ref is not None:
        first = next(iter(traces.values()))
        ax.plot(first["t"], scale * ref(first), "k", lw=0.9, alpha=0.7, label=ref_label)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)


def plot_stabilize(scenario, traces: dict, out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    _lines(a1, {f"x {k}": v for k, v in traces.items()}, lambda tr: tr["x"], "x (m)", lambda tr: tr["x_d"], "x_d")
    _lines(a2, {f"θ {k}": v for k, v in traces.items()}, lambda tr: tr["theta"], "θ (rad)",
           lambda tr: tr["theta_d"], "θ_d = θ_s(φ)")
    for p in scenario.disturbances:
        for ax in (a1, a2):
            ax.axvspan(p.t_start, p.t_end, color="red", alpha=0.08)
    a2.set_xlabel("t (s)")
    a1.set_title(f"Fig. 4 — state response, {scenario.name} (shaded: {scenario.disturbances[0].torque:g} N·m pulse)"
                 if scenario.disturbances else f"Fig. 4 — state response, {scenario.name}")
    paths = [_save(fig, out, f"{scenario.name}-fig4-states.png")]
    fig, ax = plt.subplots(figsize=(8, 3.5))
    _lines(ax, {f"τ {k}": v for k, v in traces.items()}, lambda tr: tr["tau"], "τ (N·m)")
    ax.set_xlabel("t (s)")
    ax.set_title("Fig. 5 — control signal")
    paths.append(_save(fig, out, f"{scenario.name}-fig5-torque.png"))
    return paths


def plot_terrain(scenario, traces: dict, out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    first = next(iter(traces.values()))
    paths = []
    xs = np.linspace(0.0, max(130.0, float(first["x"].max()) + 5.0), 2000)
    fig, ax = plt.subplots(figsize=(8, 3))
    ax.fill_between(xs, scenario.terrain.height(xs), -1.0, color="0.8")
    ax.plot(xs, scenario.terrain.height(xs), "k", lw=1.2)
    for e, s in zip((0.0,) + scenario.terrain.ends, scenario.terrain.slopes):
        ax.annotate(f"{math.degrees(s):+.2f}°", (e + 2, float(scenario.terrain.height(e + 2)) + 0.3), fontsize=8)
    ax.set_xlabel("x along the path (m)")
    ax.set_ylabel("height (m)")
    ax.set_title("Fig. 6 — cross-section of the terrain")
    ax.grid(alpha=0.3)
    paths.append(_save(fig, out, f"{scenario.name}-fig6-terrain.png"))

    fig, ax = plt.subplots(figsize=(8, 3.5))
    _lines(ax, {f"ẋ {k}": v for k, v in traces.items()}, lambda tr: tr["xdot"], "ẋ (m/s)", lambda tr: tr["xdot_d"], "ẋ_d")
    ax.set_xlabel("t (s)")
    ax.set_title("Fig. 7 — velocity reference and response")
    paths.append(_save(fig, out, f"{scenario.name}-fig7-velocity.png"))

    fig, ax = plt.subplots(figsize=(8, 3))
    ax.plot(first["t"], np.degrees(first["phi"]), "k", lw=1.2)
    ax.set_xlabel("t (s)")
    ax.set_ylabel("φ (deg)")
    ax.set_title("Fig. 8 — slope under the robot over time")
    ax.grid(alpha=0.3)
    paths.append(_save(fig, out, f"{scenario.name}-fig8-slope.png"))

    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    _lines(a1, {f"x {k}": v for k, v in traces.items()}, lambda tr: tr["x"], "x (m)", lambda tr: tr["x_d"], "x_d")
    _lines(a2, {f"θ {k}": v for k, v in traces.items()}, lambda tr: tr["theta"], "θ (rad)",
           lambda tr: tr["theta_d"], "θ_d = θ_s(φ)")
    a2.set_xlabel("t (s)")
    a1.set_title("Fig. 9 — state response")
    paths.append(_save(fig, out, f"{scenario.name}-fig9-states.png"))

    fig, ax = plt.subplots(figsize=(8, 3.5))
    _lines(ax, {f"x − x_d {k}": v for k, v in traces.items()}, lambda tr: tr["x"] - tr["x_d"], "x − x_d (m)")
    ax.set_xlabel("t (s)")
    ax.set_title("Fig. 10 — error of the translational state")
    paths.append(_save(fig, out, f"{scenario.name}-fig10-error.png"))

    fig, ax = plt.subplots(figsize=(8, 3.5))
    _lines(ax, {f"τ {k}": v for k, v in traces.items()}, lambda tr: tr["tau"], "τ (N·m)")
    ax.set_xlabel("t (s)")
    ax.set_title("Fig. 11 — control signal")
    paths.append(_save(fig, out, f"{scenario.name}-fig11-torque.png"))
    return paths


def plot_scenario(scenario, traces: dict, out: str | Path) -> list[Path]:
    out = Path(out)
    fn = plot_terrain if scenario.metrics == "terrain" else plot_stabilize
    return fn(scenario, traces, out)
