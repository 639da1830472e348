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
    """law(x, xd, th, thd, x_d, xd_d, xdd_d, phi[, phi_ahead]) -> tau, written once for scalars
    and arrays (phi_ahead, the 9th input of the signal contract, only matters with law.preview).

    With a [law] section (cfg.law.enabled) the law has state: a :class:`StatefulLaw`."""
    if variant not in VARIANTS:
        raise UserError(f"controller: must be one of {', '.join(VARIANTS)}, got {variant!r}")
    if cfg.law.enabled:
        return StatefulLaw(cfg, variant, lib)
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

    def law(x, xd, th, thd, x_d, xd_d, xdd_d, phi, phi_ahead=None):   # no preview: phi_ahead unused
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


class StatefulLaw:
    """The law with the [law] options (docs/robust-law.md), one control step per call.

    State (per variant, arrays with the batch engine): the disturbance observer's z and the
    theta_d filter's (theta_f, thetadot_f). ``reset()`` empties it; the next call starts it
    from that step's inputs (d_hat = 0, theta_f = theta_s, thetadot_f = 0), as the C law does
    after the firmware's safe state.

    Observer (x channel, where g1 > 0 over the whole envelope): with w = xdot,
        d_hat = z + L w,   z' = -L (f1 + g1 (tau + d_hat))   =>   d_hat' = L g1 (d - d_hat)
    for a disturbance d that enters with the motor torque (friction, the pulse). Forward Euler
    at the control period T; d_hat clamped to +-observer_limit, z to the range that keeps it
    so. theta_d filter: theta_f'' = w^2 (theta_r - theta_f) - 2 w theta_f', Euler, poles 1 - T w.

    Tilt observer (law.tilt_observer_gain = L2; theta channel, where g2 < 0): with v = thetadot,
        d_hat2 = z2 - L2 v,   z2' = L2 (f2 + g2 (tau + d_hat2))   =>   d_hat2' = L2 |g2| (d2 - d_hat2)
    the torque that would explain the theta channel. A torque disturbance gives d_hat2 = d_hat1;
    their clamped difference delta = d_hat2 - d_hat1 is a model error of the tilt equilibrium. The
    law then uses each channel's own estimate (the SMC of the model f_i + g_i d_hat_i) and shifts
    theta_d by kappa delta (law.tilt_gain): at rest S = 0 and e3 = O(delta^2), so e1 -> 0.
    """

    def __init__(self, cfg: Config, variant: str = "tss", lib=SCALAR) -> None:
        g, w = cfg.controller, cfg.law
        k = Coeffs.of(cfg.plant)
        self.fg = make_nominal_fg(k, lib)
        self.ths = make_theta_s(k, lib)
        self.lib, self.T, self.limit = lib, cfg.rate.control_dt, cfg.limits.torque
        self.a1, self.a2, self.k1, self.k2, self.eta, self.eps = g.alpha1, g.alpha2, g.k1, g.k2, g.eta, g.epsilon
        self.b1, self.b2 = (g.beta1, g.beta2) if variant == "tss" else (0.0, 0.0)
        self.rho1, self.rho2 = g.q1 / g.p1, g.q2 / g.p2
        self.floor1 = g.e_floor if self.rho1 < 1.0 else 0.0
        self.floor2 = g.e_floor if self.rho2 < 1.0 else 0.0
        self.switch = lib.tanh if g.switching == "tanh" else lib.sign
        self.phi_b, self.L, self.dlim = w.boundary, w.observer_gain, w.observer_limit
        self.zlim = w.observer_limit + w.observer_gain * cfg.envelope.xdot
        self.wf, self.preview = w.theta_d_bandwidth, w.preview
        self.L2, self.tlim, self.kappa = w.tilt_observer_gain, w.tilt_offset_limit, w.tilt_gain
        self.z2lim = w.observer_limit + w.tilt_observer_gain * cfg.envelope.thetadot
        self.reset()

    @property
    def has_state(self) -> bool:
        """False for a boundary layer alone: then every call is independent (pure)."""
        return self.L > 0 or self.wf > 0

    def reset(self) -> None:
        self.z = self.z2 = self.thf = self.thfd = None

    def torque_from(self, z, *inputs) -> float:
        """One step's torque from a given observer state z (with the tilt observer the pair
        (z, z2); None: afresh), state unchanged: the harness checks the C law's torque from the
        C law's own state (codegen.claw.CLaw.state_value)."""
        saved = (self.z, self.z2, self.thf, self.thfd)
        self.z, self.z2 = z if isinstance(z, tuple) else (z, None)
        try:
            return self(*inputs)
        finally:
            self.z, self.z2, self.thf, self.thfd = saved

    def _clip(self, v, lim):
        return min(max(v, -lim), lim) if self.lib is SCALAR else np.clip(v, -lim, lim)

    def __call__(self, x, xd, th, thd, x_d, xd_d, xdd_d, phi, phi_ahead=None):
        lib = self.lib
        f1, g1, f2, g2 = self.fg(th, thd, phi)
        th_r = self.ths(phi if phi_ahead is None or self.preview == 0 else phi_ahead)
        if self.wf > 0:
            if self.thf is None:
                self.thf, self.thfd = th_r, 0.0 * th_r
            th_d, thd_d = self.thf, self.thfd
            thdd_d = self.wf * self.wf * (th_r - th_d) - 2.0 * self.wf * thd_d
        else:
            th_d, thd_d, thdd_d = th_r, 0.0, 0.0
        delta = 0.0
        if self.L2 > 0:
            if self.z is None:
                self.z = -self.L * xd
            if self.z2 is None:
                self.z2 = self.L2 * thd
            d_hat = self._clip(self.z + self.L * xd, self.dlim)
            d_hat2 = self._clip(self.z2 - self.L2 * thd, self.dlim)
            delta = self._clip(d_hat2 - d_hat, self.tlim)
            th_f, th_d = th_d, th_d + self.kappa * delta     # the filter's own state stays unshifted
        a1, a2, b1, b2, rho1, rho2 = self.a1, self.a2, self.b1, self.b2, self.rho1, self.rho2
        e1, e2 = x - x_d, xd - xd_d
        e3, e4 = th - th_d, thd - thd_d
        m1, m3 = abs(e1), abs(e3)
        s1 = e2 + a1 * e1 + b1 * lib.copysign(m1 ** rho1, e1)
        s2 = e4 + a2 * e3 + b2 * lib.copysign(m3 ** rho2, e3)
        t1 = -(f1 + a1 * e2 + rho1 * b1 * lib.maximum(m1, self.floor1) ** (rho1 - 1.0) * e2 - xdd_d) / g1
        t2 = -(f2 + a2 * e4 + rho2 * b2 * lib.maximum(m3, self.floor2) ** (rho2 - 1.0) * e4 - thdd_d) / g2
        S = self.k1 * s1 + self.k2 * s2
        kg = self.k1 * g1 + self.k2 * g2
        tsw = -(self.k1 * g1 * t2 + self.k2 * g2 * t1 + self.eta * self.switch(S / self.phi_b) + self.eps * S) / kg
        u = t1 + t2 + tsw
        if self.L2 > 0:
            # the SMC of f_i + g_i d_hat_i: u - (k1 g1 d_hat + k2 g2 (d_hat + delta)) / kg
            tau = self._clip(u - d_hat - self.k2 * g2 * delta / kg, self.limit)
            self.z = self._clip(self.z - self.T * self.L * (f1 + g1 * (tau + d_hat)), self.zlim)
            self.z2 = self._clip(self.z2 + self.T * self.L2 * (f2 + g2 * (tau + d_hat2)), self.z2lim)
        elif self.L > 0:
            if self.z is None:
                self.z = -self.L * xd
            d_hat = self._clip(self.z + self.L * xd, self.dlim)
            tau = self._clip(u - d_hat, self.limit)
            self.z = self._clip(self.z - self.T * self.L * (f1 + g1 * (tau + d_hat)), self.zlim)
        else:
            tau = self._clip(u, self.limit)
        if self.wf > 0:
            self.thf = (th_d if self.L2 == 0 else th_f) + self.T * thd_d
            self.thfd = thd_d + self.T * thdd_d
        return tau


@dataclass
class Controller:
    """A configured controller: ``torque`` takes floats or numpy arrays (broadcast).
    With a [law] section the law has state: feed steps in order (``scalar``), ``reset()``."""

    cfg: Config
    variant: str

    def __post_init__(self) -> None:
        self.scalar = make_law(self.cfg, self.variant, SCALAR)
        self._array = make_law(self.cfg, self.variant, ARRAY)

    @property
    def stateful(self) -> bool:
        return isinstance(self.scalar, StatefulLaw)

    def reset(self) -> None:
        if self.stateful:
            self.scalar.reset()
            self._array.reset()

    def torque(self, x, xdot, theta, thetadot, x_d, xdot_d, xddot_d, phi, phi_ahead=None):
        """The signal contract's inputs (host/signals.py); phi_ahead None means phi (no preview)."""
        args = (x, xdot, theta, thetadot, x_d, xdot_d, xddot_d, phi, phi if phi_ahead is None else phi_ahead)
        if all(isinstance(v, (int, float)) for v in args):
            return self.scalar(*(float(v) for v in args))
        if self.stateful and self._array.has_state:
            # a batch of unrelated states has no step order: the observer/filter state is meaningless
            raise UserError(f"{self.cfg.source}: the law has state (law.observer_gain or law.theta_d_bandwidth): "
                            f"evaluate it step by step (host.controller.StatefulLaw), not on a batch of states")
        return self._array(*(np.asarray(v, dtype=float) for v in args))


def make_controller(cfg: Config, variant: str = "tss") -> Controller:
    return Controller(cfg, variant)
