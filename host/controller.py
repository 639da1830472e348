"""HSMC-TSS (eq. 26-33) and the conventional HSMC (s = e' + lambda e), float64 reference.

The conventional controller is exactly HSMC-TSS with beta1 = beta2 = 0 and lambda_i =
alpha_i, so both share one implementation. The controller knows only the nominal,
friction-free model: the friction is the uncertainty the sliding mode has to reject.

Fractional powers: for odd p, q the paper's e^(q/p) is the real odd root
sign(e)|e|^(q/p); its time derivative is (q/p)|e|^(q/p - 1) e'. When q < p that factor is
singular at e = 0; we evaluate it with |e| floored at ``e_floor`` (docs/paper-findings.md).
The commanded torque is saturated to ``limits.torque``, as the motor and the C law do.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from host.config import Config
from host.errors import UserError
from host.model import ARRAY, SCALAR, Coeffs, make_nominal_fg, make_theta_s

VARIANTS = ("tss", "ss")


def make_law(cfg: Config, variant: str = "tss", lib=SCALAR):
    """law(x, xd, th, thd, x_d, xd_d, xdd_d, phi) -> tau, written once for scalars and arrays."""
    if variant not in VARIANTS:
        raise UserError(f"controller: must be one of {', '.join(VARIANTS)}, got {variant!r}")
    g = cfg.controller
    k = Coeffs.of(cfg.plant)
    fg = make_nominal_fg(k, lib)
    ths = make_theta_s(k, lib)
    a1, a2, k1, k2, eta, eps = g.alpha1, g.alpha2, g.k1, g.k2, g.eta, g.epsilon
    b1, b2 = (g.beta1, g.beta2) if variant == "tss" else (0.0, 0.0)
    rho1, rho2 = g.q1 / g.p1, g.q2 / g.p2
    floor = g.e_floor
    limit = cfg.limits.torque
    copysign, maximum, tanh, sign = lib.copysign, lib.maximum, lib.tanh, lib.sign
    switch = tanh if g.switching == "tanh" else sign
    # |e|^(rho - 1): floored only where the exponent is negative (q < p).
    floor1 = floor if rho1 < 1.0 else 0.0
    floor2 = floor if rho2 < 1.0 else 0.0
    clip = (lambda v: min(max(v, -limit), limit)) if lib is SCALAR else (lambda v: np.clip(v, -limit, limit))

    def law(x, xd, th, thd, x_d, xd_d, xdd_d, phi):
        f1, g1, f2, g2 = fg(th, thd, phi)
        th_d = ths(phi)           # theta_d(dot) = theta_d(ddot) = 0: phi is piecewise constant
        e1, e2 = x - x_d, xd - xd_d
        e3, e4 = th - th_d, thd
        m1, m3 = abs(e1), abs(e3)
        s1 = e2 + a1 * e1 + b1 * copysign(m1 ** rho1, e1)
        s2 = e4 + a2 * e3 + b2 * copysign(m3 ** rho2, e3)
        t1 = -(f1 + a1 * e2 + rho1 * b1 * maximum(m1, floor1) ** (rho1 - 1.0) * e2 - xdd_d) / g1
        t2 = -(f2 + a2 * e4 + rho2 * b2 * maximum(m3, floor2) ** (rho2 - 1.0) * e4) / g2
        S = k1 * s1 + k2 * s2
        tsw = -(k1 * g1 * t2 + k2 * g2 * t1 + eta * switch(S) + eps * S) / (k1 * g1 + k2 * g2)
        return clip(t1 + t2 + tsw)

    return law


@dataclass
class Controller:
    """A configured controller: ``torque`` takes floats or numpy arrays (broadcast)."""

    cfg: Config
    variant: str

    def __post_init__(self) -> None:
        self.scalar = make_law(self.cfg, self.variant, SCALAR)
        self._array = make_law(self.cfg, self.variant, ARRAY)

    def torque(self, x, xdot, theta, thetadot, x_d, xdot_d, xddot_d, phi):
        args = (x, xdot, theta, thetadot, x_d, xdot_d, xddot_d, phi)
        if all(isinstance(v, (int, float)) for v in args):
            return self.scalar(*(float(v) for v in args))
        return self._array(*(np.asarray(v, dtype=float) for v in args))


def make_controller(cfg: Config, variant: str = "tss") -> Controller:
    return Controller(cfg, variant)
