"""Targeted search for the generated law's worst error |tau_C - tau_exact| (raw inputs).

Uniform sampling misses the worst case: it sits where e3 = theta - theta_d(phi) is ~0
(the Hoelder error of |e3|^gamma) with |thetadot| at its limit. ``worst_case`` seeds
(1) a grid in phi (edges included) with theta at the raw values around theta_d(phi), so
    that the computed e3 is 0 or a few LSB, every other input at its extremes;
(2) the corners and edges of the envelope;
(3) on the edges of (theta, phi) (and at ``centers``, e.g. the proof's worst box), thetadot
    solved so that the switching variable S = k1 s1 + k2 s2 sweeps tanh's whole non-saturated
    range (its approximation error is realised only there, while det/|D| is worst at the
    edges);
(4) uniform random states;
then refines the best seeds by a gradient-free local search (random coordinate moves of
shrinking size on the raw integers, accepted when the error grows). Used by
``python -m codegen.pareto`` (large) and tests/test_fixed_law.py (bounded).
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from host import signals

ORDER = signals.NAMES   # uprise_law_in_t order


@dataclass
class Worst:
    err: float
    raw: list[int]
    tau_c: float
    tau_ref: float
    evaluated: int


def _errors(law, ref, raw: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    tau, _flags = law.step_batch(raw)
    got = law.dequantize_tau(tau)
    want = ref.torque(*law.dequantize(raw).T)
    return np.abs(got - want), got, want


def _clip_env(law, raw: np.ndarray) -> np.ndarray:
    e = law.envelope_raw
    lim = np.array([e[n] for n in ORDER], dtype=np.int64)
    raw = np.clip(raw, -lim, lim)
    # |x - x_d| <= x_err
    de = np.clip(raw[:, 0] - raw[:, 4], -e["x_err"], e["x_err"])
    raw[:, 4] = np.clip(raw[:, 0] - de, -lim[4], lim[4])
    raw[:, 0] = raw[:, 4] + de
    return raw


def seeds(law, cfg, n_phi: int = 64, n_random: int = 2000, seed: int = 1, centers=None) -> np.ndarray:
    from host.model import Coeffs

    e = law.envelope_raw
    q = law.qformats
    rng = np.random.default_rng(seed)
    ratio = Coeffs.of(cfg.plant).slope_ratio
    rows = []
    ph_raw = np.unique(np.concatenate([np.linspace(-e["phi"], e["phi"], n_phi).astype(np.int64),
                                       [-e["phi"], e["phi"], 0]]))
    ext = [(-1, 1)] * 4
    for p in ph_raw:
        thd = np.arcsin(ratio * np.sin(p * 2.0 ** -q["phi"]))
        t0 = int(round(thd * 2.0 ** q["theta"]))
        for dt in range(-3, 4):
            for s_td, s_e2, s_e1, s_xdd in itertools.product(*ext):
                x = int(rng.integers(-e["x"] + e["x_err"], e["x"] - e["x_err"]))
                rows.append([x + s_e1 * e["x_err"], s_e2 * e["xdot"], t0 + dt, s_td * e["thetadot"], x,
                             -s_e2 * e["xdot"], s_xdd * e["xddot_d"], p])
    # corners of the envelope (x_d follows x within x_err)
    for signs in itertools.product((-1, 0, 1), repeat=6):
        sx, sxd, sth, std, sxdd, sph = signs
        rows.append([sx * e["x_err"], sxd * e["xdot"], sth * e["theta"], std * e["thetadot"], 0,
                     -sxd * e["xdot"], sxdd * e["xddot_d"], sph * e["phi"]])
    rows += _s_sweep(law, cfg, rng, n_phi, centers)
    # phi_ahead (the 9th input) = phi on the structured rows: theta stays at theta_d of the slope
    # theta_d is taken from, with or without a preview; the random rows draw it on its own
    st = np.array(rows, dtype=np.int64)
    st = np.column_stack([st, st[:, ORDER.index("phi")]])
    lim = np.array([e[n] for n in ORDER], dtype=np.int64)
    rnd = (rng.uniform(-1, 1, (n_random, len(ORDER))) * lim).astype(np.int64)
    return _clip_env(law, np.concatenate([st, rnd]))


def _s_sweep(law, cfg, rng, n_phi: int, centers) -> list[list[int]]:
    """States at chosen (theta, phi) whose S takes n_phi values in [-9, 9] (tanh saturates
    beyond): thetadot from S = k1 s1 + k2 (thetadot + alpha2 e3 + beta2 sig(e3)^rho2)."""
    from host.model import Coeffs

    g = cfg.controller
    e = law.envelope_raw
    q = law.qformats
    ratio = Coeffs.of(cfg.plant).slope_ratio
    th_max, ph_max = e["theta"] * 2.0 ** -q["theta"], e["phi"] * 2.0 ** -q["phi"]
    pts = [(t, p) for t in (-th_max, -0.5 * th_max, 0.0, 0.5 * th_max, th_max) for p in (-ph_max, 0.0, ph_max)]
    pts += [tuple(c) for c in (centers or [])]
    rows = []
    for th, ph in pts:
        e3 = th - np.arcsin(ratio * np.sin(ph))
        for _ in range(4):
            e1 = rng.uniform(-1, 1) * e["x_err"] * 2.0 ** -q["x"]
            e2 = rng.uniform(-1, 1) * 2 * e["xdot"] * 2.0 ** -q["xdot"]
            s1 = e2 + g.alpha1 * e1 + g.beta1 * np.sign(e1) * abs(e1) ** (g.q1 / g.p1)
            base2 = g.alpha2 * e3 + g.beta2 * np.sign(e3) * abs(e3) ** (g.q2 / g.p2)
            for st in np.linspace(-9, 9, n_phi):
                td = (st - g.k1 * s1) / g.k2 - base2
                if abs(td) * 2.0 ** q["thetadot"] > e["thetadot"]:
                    continue
                xd = float(rng.uniform(-0.5, 0.5)) * e["x"] * 2.0 ** -q["x"]
                rows.append([int(round((xd + e1) * 2.0 ** q["x"])), int(round(e2 / 2 * 2.0 ** q["xdot"])),
                             int(round(th * 2.0 ** q["theta"])), int(round(td * 2.0 ** q["thetadot"])),
                             int(round(xd * 2.0 ** q["x"])), int(round(-e2 / 2 * 2.0 ** q["xdot"])),
                             int(rng.integers(-e["xddot_d"], e["xddot_d"] + 1)), int(round(ph * 2.0 ** q["phi"]))])
    return rows


def worst_case(law, cfg, n_phi: int = 64, n_random: int = 2000, refine: int = 8, iters: int = 60,
               batch: int = 256, seed: int = 1, centers=None) -> Worst:
    """The largest |tau_C - tau_ref| found (tau_ref: the float64 reference at the same
    quantised inputs). Cost ~ seeds + refine * iters * batch law evaluations."""
    from host.controller import make_controller

    if centers is None:
        # the proof's worst box (manifest), where the bound is largest
        box = (getattr(law, "manifest", None) or {}).get("proof_worst_box")
        if box:
            centers = [(0.5 * sum(box["th"]), 0.5 * sum(box["ph"]))]
    ref = make_controller(cfg, "tss")
    rng = np.random.default_rng(seed + 1)
    raw = seeds(law, cfg, n_phi, n_random, seed, centers)
    err, _g, _w = _errors(law, ref, raw)
    count = len(raw)
    order = np.argsort(err)[::-1][:refine]
    e = law.envelope_raw
    lim = np.array([e[n] for n in ORDER], dtype=np.float64)
    best_raw, best_err = raw[order[0]].copy(), float(err[order[0]])
    for i in order:
        cur, cur_err = raw[i].copy(), float(err[i])
        scale = 1e-3
        for _ in range(iters):
            cand = np.repeat(cur[None, :], batch, axis=0)
            k = rng.integers(0, len(ORDER), batch)
            step = rng.normal(0, 1, batch) * scale * lim[k]
            step = np.where(np.abs(step) < 1, np.sign(rng.normal(size=batch)) * rng.integers(1, 4, batch), step)
            cand[np.arange(batch), k] += step.astype(np.int64)
            cand = _clip_env(law, cand)
            ce, _g, _w = _errors(law, ref, cand)
            count += batch
            j = int(np.argmax(ce))
            if ce[j] > cur_err:
                cur, cur_err = cand[j].copy(), float(ce[j])
            else:
                scale *= 0.7
        if cur_err > best_err:
            best_raw, best_err = cur, cur_err
    _e, g, w = _errors(law, ref, best_raw[None, :])
    return Worst(best_err, [int(v) for v in best_raw], float(g[0]), float(w[0]), count)
