"""Study for the bus-budgeted classic profile of issue 10 (docs/protocol.md, "Compact profile:
study"): how far a loop fed what a compact profile can carry drifts from the float loop.

The fast frame carries what the MCU would measure itself each period (the harness plays the
sensors): a wheel-encoder position quantised to 2^-Q_ENC m, the IMU tilt (2^-Q_TH rad) and
rate (2^-Q_THD rad/s); the MCU estimates xdot from the encoder (first- or second-order
backward difference). The set-points (x_d, xdot_d, xddot_d, phi) travel in a REF frame only
when the MCU's own extrapolation x_d0 + xdot_d0 s + xddot_d0 s^2/2 would be off by more than
one x LSB, when phi changes, or after 100 ms (keepalive); the MCU extrapolates in between.
The torque comes back quantised to 2^-Q_TAU N*m. Floating point here (a study of the
information the profile carries, not of the integer implementation).

    python3 tools/compact_profile_study.py            # the table of docs/protocol.md
"""
from __future__ import annotations

import sys

import numpy as np

from host.controller import make_law
from host.model import ARRAY, Coeffs, make_accel
from host.scenario import load_scenario
from host.sim import rk4

KEEPALIVE_S = 0.1


def q(v, bits):
    return np.round(v * 2.0 ** bits) / 2.0 ** bits


def run(name: str, q_enc: int, q_th: int, q_thd: int, q_tau: int, vel: str, ref: str):
    """(max |x - x_float| m, max |theta - theta_float| rad, REF frames sent, steps)."""
    sc = load_scenario(name)
    cfg = sc.config
    accel = make_accel(Coeffs.of(cfg.plant), sc.friction, ARRAY)
    law = make_law(cfg, "tss", ARRAY)
    n, sub, dt = sc.n_steps, cfg.rate.substeps, cfg.rate.control_dt
    h = dt / sub
    noise = np.random.default_rng(sc.noise_seed).normal(0.0, sc.noise_std, n) if sc.noise_std > 0 else np.zeros(n)
    runs, n_ref = [], 0
    for compact in (False, True):
        x, xd, th, thd = (np.full(1, v, dtype=float) for v in sc.initial)
        xs, ths = np.empty(n), np.empty(n)
        hist: list = []
        held = None
        for i in range(n):
            t = i * dt
            phi = sc.terrain.phi_array(x)
            x_d, xd_d, xdd_d = sc.reference(t)
            if not compact:
                tau = law(x, xd, th + noise[i], thd, x_d, xd_d, xdd_d, phi)
            else:
                xq = q(x, q_enc)
                hist = ([xq] + hist)[:3]
                p1 = hist[1] if len(hist) > 1 else xq
                p2 = hist[2] if len(hist) > 2 else p1
                v = (xq - p1) / dt if vel == "diff1" else (3 * xq - 4 * p1 + p2) / (2 * dt)
                send = held is None
                if held is not None:
                    s = t - held[0]
                    if ref == "100Hz":
                        send = i % 10 == 0
                    else:
                        ex = held[1] + held[2] * s + 0.5 * held[3] * s * s
                        send = bool(np.any(phi != held[4])) or abs(ex - x_d) > 2.0 ** -20 or s >= KEEPALIVE_S - 1e-12
                if send:
                    held = (t, x_d, xd_d, xdd_d, phi)
                    n_ref += 1
                s = t - held[0]
                xr, vr = held[1] + held[2] * s + 0.5 * held[3] * s * s, held[2] + held[3] * s
                tau = q(law(xq, v, q(th + noise[i], q_th), q(thd, q_thd), xr, vr, held[3], held[4]), q_tau)
            xs[i], ths[i] = x[0], th[0]
            for j in range(sub):
                x, xd, th, thd = rk4(accel, sc.terrain.phi_array, x, xd, th, thd, tau + sc.disturbance(t + j * h), h)
        runs.append((xs, ths))
    (xf, tf), (xc, tc) = runs
    return float(np.max(np.abs(xc - xf))), float(np.max(np.abs(tc - tf))), n_ref, n


VARIANTS = [  # (label, q_enc, q_th, q_thd, q_tau, velocity estimate, REF policy)
    ("encoder 2^-20 m, xdot first-order difference, REF at 100 Hz (hold)", 20, 16, 12, 11, "diff1", "100Hz"),
    ("encoder 2^-20 m, xdot first-order difference, REF on change", 20, 16, 12, 11, "diff1", "change"),
    ("encoder 2^-20 m, xdot second-order difference, REF on change", 20, 16, 12, 11, "diff2", "change"),
    ("encoder 2^-16 m, xdot second-order difference, REF on change", 16, 16, 12, 11, "diff2", "change"),
]


def main() -> int:
    print("| variant | scenario | max \\|dx\\| mm | max \\|dtheta\\| mrad | REF frames / step |")
    print("| --- | --- | ---: | ---: | ---: |")
    for label, *args in VARIANTS:
        for name in ("paper-stabilize", "paper-terrain"):
            dx, dth, n_ref, n = run(name, *args)
            print(f"| {label} | {name} | {dx * 1e3:.3f} | {dth * 1e3:.3f} | {n_ref / n:.4f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
