"""Scenario metrics, computed from a trace (one row per control step)."""
from __future__ import annotations

import math

import numpy as np

X_BAND = 0.02          # 2 % of the 1 m step
THETA_BAND = 0.004     # rad, |theta - theta_d|


def settling_time(t: np.ndarray, err: np.ndarray, band: float, t_from: float = 0.0, t_to: float = math.inf) -> float | None:
    """First time after which |err| stays within band until t_to; None if it never settles."""
    sel = (t >= t_from) & (t < t_to)
    tt, ee = t[sel], np.abs(err[sel])
    if tt.size == 0:
        return None
    outside = np.nonzero(ee > band)[0]
    if outside.size == 0:
        return 0.0
    last = outside[-1]
    if last == tt.size - 1:
        return None
    return float(tt[last + 1] - t_from)


def torque_variation(tr: dict) -> float:
    """Total variation of the commanded torque per second of run, sum |tau[k+1] - tau[k]| / T_run
    (N m/s): how hard the law works the motor, e.g. against measurement noise."""
    tau, t = tr["tau"], tr["t"]
    span = float(t[-1] - t[0]) if t.size > 1 else 0.0
    return float(np.sum(np.abs(np.diff(tau))) / span) if span > 0 else 0.0


def stabilize(tr: dict, scenario) -> dict:
    t, x, x_d = tr["t"], tr["x"], tr["x_d"]
    e_th = tr["theta"] - tr["theta_d"]
    pulses = scenario.disturbances
    t_pulse = min((p.t_start for p in pulses), default=math.inf)
    t_pulse_end = max((p.t_end for p in pulses), default=math.inf)
    step = float(x_d[0] - scenario.initial[0]) or 1.0
    before = t < t_pulse
    out = {
        "settling_time_x": settling_time(t, x - x_d, X_BAND * abs(step), 0.0, t_pulse),
        "settling_time_theta": settling_time(t, e_th, THETA_BAND, 0.0, t_pulse),
        "overshoot_x_pct": float(100.0 * max(0.0, np.max((x[before] - x_d[before]) / step))),
        "peak_abs_tau": float(np.max(np.abs(tr["tau"]))),
        "tau_tv_per_s": torque_variation(tr),
        "peak_abs_theta": float(np.max(np.abs(tr["theta"]))),
        "steady_x_error": float(abs(x[before][-1] - x_d[before][-1])) if before.any() else None,
        "steady_theta": float(tr["theta"][before][-1]) if before.any() else None,
        "steady_tau": float(tr["tau"][before][-1]) if before.any() else None,
    }
    if pulses:
        after = t >= t_pulse
        out.update({
            "pulse_min_theta_err": float(np.min(e_th[after])),
            "pulse_max_abs_x_err": float(np.max(np.abs(x[after] - x_d[after]))),
            # from the end of the pulse until theta is back in its band for good
            "recovery_time_theta": settling_time(t, e_th, THETA_BAND, t_pulse_end),
            "recovery_time_x": settling_time(t, x - x_d, X_BAND * abs(step), t_pulse_end),
        })
    return out


def terrain(tr: dict, scenario) -> dict:
    x, x_d = tr["x"], tr["x_d"]
    ter = scenario.terrain
    segs = []
    starts = (0.0,) + ter.ends
    for i, phi in enumerate(ter.slopes):
        lo = starts[i]
        hi = ter.ends[i] if i < len(ter.ends) else math.inf
        # the middle half of the segment: away from the transients at its ends
        span = (hi - lo) if math.isfinite(hi) else 0.0
        sel = (x >= lo + 0.25 * span) & (x < hi - 0.25 * span) if span else (x >= lo)
        theta_s = float(tr["theta_d"][np.argmax(tr["phi"] == phi)]) if np.any(tr["phi"] == phi) else None
        segs.append({
            "from_m": lo, "to_m": hi if math.isfinite(hi) else None, "slope_deg": math.degrees(phi),
            "theta_s": theta_s,
            "theta_mean": float(np.mean(tr["theta"][sel])) if sel.any() else None,
            "theta_std": float(np.std(tr["theta"][sel])) if sel.any() else None,
        })
    return {
        "max_abs_x_err": float(np.max(np.abs(x - x_d))),
        "max_abs_xdot_err": float(np.max(np.abs(tr["xdot"] - tr["xdot_d"]))),
        "final_x_err": float(x[-1] - x_d[-1]),
        "peak_abs_tau": float(np.max(np.abs(tr["tau"]))),
        "rms_tau": float(np.sqrt(np.mean(tr["tau"] ** 2))),
        "tau_tv_per_s": torque_variation(tr),
        "peak_abs_theta": float(np.max(np.abs(tr["theta"]))),
        "segments": segs,
    }


def compute(tr: dict, scenario) -> dict:
    fn = {"stabilize": stabilize, "terrain": terrain}[scenario.metrics]
    return fn(tr, scenario)
