"""The two-wheeled robot on a slope: Euler-Lagrange model, re-derived (docs/model.md).

Generalised coordinates q = (x, theta): x along the slope, theta of the pendulum from the
true vertical; phi is the slope angle. With a = m_w + m_p + I_w/r^2, b = m_p l cos(theta+phi),
c = I_p + m_p l^2 the equations of motion are (paper eq. 10, confirmed):

    a xdd + b thdd - m_p l sin(theta+phi) thd^2 + g (m_p+m_w) sin(phi) = (tau + tau_f) / r
    b xdd + c thdd - m_p g l sin(theta)                                = -(tau + tau_f)

tau_f is the axle friction torque. As printed, tau_f = +c_f (xd/r - thd): its power
tau_f * (xd/r - thd) = c_f (xd/r - thd)^2 >= 0 feeds energy in. The dissipative sign is
tau_f = -c_f (xd/r - thd). Both are offered (``friction``), plus "none".

Every function is written once for both scalars and numpy arrays: the math library is a
parameter (``SCALAR`` or ``ARRAY``) so the fast single-run loop and the batch engine share
the same equations.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np

from host.errors import ConfigError, UserError

SCALAR = SimpleNamespace(sin=math.sin, cos=math.cos, tanh=math.tanh, copysign=math.copysign,
                         maximum=max, asin=math.asin, sign=lambda v: (v > 0) - (v < 0))
ARRAY = SimpleNamespace(sin=np.sin, cos=np.cos, tanh=np.tanh, copysign=np.copysign,
                        maximum=np.maximum, asin=np.arcsin, sign=np.sign)

FRICTION_MODES = ("dissipative", "as-printed", "none")


@dataclass(frozen=True)
class Coeffs:
    """Constant combinations of the plant parameters used by every equation."""

    a: float      # m_w + m_p + I_w / r^2
    c: float      # I_p + m_p l^2
    mpl: float    # m_p l   (b = mpl cos(theta + phi))
    mplg: float   # m_p l g
    mg: float     # (m_p + m_w) g: weight pulling along the slope, times sin(phi)
    r: float
    c_f: float

    @classmethod
    def of(cls, plant) -> "Coeffs":
        return cls(a=plant.m_w + plant.m_p + plant.i_w / plant.r ** 2,
                   c=plant.i_p + plant.m_p * plant.l ** 2,
                   mpl=plant.m_p * plant.l, mplg=plant.m_p * plant.l * plant.g,
                   mg=(plant.m_p + plant.m_w) * plant.g, r=plant.r, c_f=plant.c_f)

    @property
    def slope_ratio(self) -> float:
        """sin(theta_s) / sin(phi) of eq. (14): r (m_p + m_w) / (m_p l)."""
        return self.r * self.mg / self.mplg


def friction_sign(mode: str) -> float:
    """tau_f = sign * c_f * (xd/r - thd)."""
    try:
        return {"as-printed": 1.0, "dissipative": -1.0, "none": 0.0}[mode]
    except KeyError:
        raise UserError(f"friction: must be one of {', '.join(FRICTION_MODES)}, got {mode!r}") from None


def make_accel(k: Coeffs, friction: str = "dissipative", lib=SCALAR):
    """accel(xd, th, thd, phi, tau) -> (xdd, thdd) of the full plant with friction."""
    sin, cos = lib.sin, lib.cos
    a, c, mpl, mplg, mg, r = k.a, k.c, k.mpl, k.mplg, k.mg, k.r
    cfs = friction_sign(friction) * k.c_f

    def accel(xd, th, thd, phi, tau):
        psi = th + phi
        b = mpl * cos(psi)
        u = tau + cfs * (xd / r - thd)              # torque across the axle, friction included
        r1 = u / r + mpl * sin(psi) * thd * thd - mg * sin(phi)
        r2 = -u + mplg * sin(th)
        inv = 1.0 / (a * c - b * b)                  # det M > 0: M is positive definite
        return (c * r1 - b * r2) * inv, (a * r2 - b * r1) * inv

    return accel


def make_nominal_fg(k: Coeffs, lib=SCALAR):
    """fg(th, thd, phi) -> (f1, g1, f2, g2) of eq. (25) for the friction-free model."""
    sin, cos = lib.sin, lib.cos
    a, c, mpl, mplg, mg, r = k.a, k.c, k.mpl, k.mplg, k.mg, k.r

    def fg(th, thd, phi):
        psi = th + phi
        b = mpl * cos(psi)
        r1 = mpl * sin(psi) * thd * thd - mg * sin(phi)
        r2 = mplg * sin(th)
        inv = 1.0 / (a * c - b * b)
        return ((c * r1 - b * r2) * inv, (c / r + b) * inv,
                (a * r2 - b * r1) * inv, -(a + b / r) * inv)

    return fg


def energy(k: Coeffs, x, xd, th, thd, phi):
    """T + V for a uniform slope phi (reference height at the slope's base, eq. 4-6)."""
    b = k.mpl * np.cos(th + phi)
    kinetic = 0.5 * k.a * xd ** 2 + b * xd * thd + 0.5 * k.c * thd ** 2
    potential = k.mplg * np.cos(th) + k.mg * x * np.sin(phi)
    return kinetic + potential


def max_slope(plant) -> float:
    """Largest |phi| that has an equilibrium: |sin theta_s| = ratio |sin phi| <= 1."""
    ratio = Coeffs.of(plant).slope_ratio
    return math.pi / 2 if ratio <= 1.0 else math.asin(1.0 / ratio)


def equilibrium(plant, phi: float) -> tuple[float, float]:
    """(theta_s, tau_s) of eq. (13)-(14) on slope phi; a clear error beyond the largest slope."""
    k = Coeffs.of(plant)
    s = k.slope_ratio * math.sin(phi)
    if abs(s) > 1.0:
        raise UserError(
            f"slope {math.degrees(phi):.2f} deg has no equilibrium: the largest is "
            f"{math.degrees(max_slope(plant)):.2f} deg for this plant (r (m_p+m_w) / (m_p l) = {k.slope_ratio:.4f})"
        )
    theta_s = math.asin(s)
    return theta_s, k.mg * k.r * math.sin(phi)


def theta_s(k: Coeffs, phi, lib=SCALAR):
    """Equilibrium tilt of eq. (14) (phi already checked to be within the envelope)."""
    return lib.asin(k.slope_ratio * lib.sin(phi))


def make_theta_s(k: Coeffs, lib=SCALAR):
    """theta_s(phi) for one plant; the scalar version memoises (terrain has few distinct slopes)."""
    if lib is not SCALAR:
        return lambda phi: theta_s(k, phi, lib)
    memo: dict[float, float] = {}

    def ths(phi: float) -> float:
        v = memo.get(phi)
        if v is None:
            if len(memo) > 4096:
                memo.clear()
            v = memo[phi] = theta_s(k, phi)
        return v

    return ths


def switching_denominator(k: Coeffs, k1: float, k2: float, th, phi):
    """k1 g1 + k2 g2 of eq. (32): the law divides by it."""
    b = k.mpl * np.cos(np.asarray(th) + phi)
    return (k1 * (k.c / k.r + b) - k2 * (k.a + b / k.r)) / (k.a * k.c - b * b)


# The denominator must keep one sign over the envelope and stay this far from zero,
# relative to its largest magnitude there; below it the torque blows up near the edge.
DENOMINATOR_MARGIN = 0.05


def check_envelope(cfg) -> None:
    """Refuse an envelope with no equilibrium or where k1 g1 + k2 g2 can vanish."""
    plant, env, ctl = cfg.plant, cfg.envelope, cfg.controller
    phimax = max_slope(plant)
    if env.phi >= phimax:
        raise ConfigError(
            f"envelope.phi: {env.phi:.4f} rad ({math.degrees(env.phi):.2f} deg) is beyond the largest slope with "
            f"an equilibrium, {phimax:.4f} rad ({math.degrees(phimax):.2f} deg)"
        )
    ths, _ = equilibrium(plant, env.phi)
    if abs(ths) >= env.theta:
        raise ConfigError(
            f"envelope.theta: {env.theta:.4f} rad does not contain the equilibrium tilt {abs(ths):.4f} rad "
            f"of the steepest slope envelope.phi = {env.phi:.4f} rad"
        )
    k = Coeffs.of(plant)
    # theta + phi spans [-(theta+phi)max, +(theta+phi)max]; the denominator depends on cos of it only.
    psi = np.linspace(0.0, env.theta + env.phi, 2001)
    d = switching_denominator(k, ctl.k1, ctl.k2, psi, 0.0)
    lo, hi = float(d.min()), float(d.max())
    if lo <= 0.0 <= hi:
        raise ConfigError(
            f"controller.k1/k2: k1 g1 + k2 g2 changes sign over the envelope (from {lo:.4g} to {hi:.4g} for "
            f"|theta + phi| <= {env.theta + env.phi:.3f} rad); choose gains or a smaller envelope where it keeps one sign"
        )
    small, big = min(abs(lo), abs(hi)), max(abs(lo), abs(hi))
    if small < DENOMINATOR_MARGIN * big:
        raise ConfigError(
            f"controller.k1/k2: k1 g1 + k2 g2 comes within {small:.4g} of zero over the envelope (largest "
            f"{big:.4g}; need at least {DENOMINATOR_MARGIN:.0%} of it)"
        )


def observer_rate_range(cfg) -> tuple[float, float]:
    """(min, max) of L g1 over the envelope: the disturbance observer's error decays at this rate
    (continuous time). g1 = (c/r + b)/det depends on theta + phi only, through b = m_p l cos."""
    k = Coeffs.of(cfg.plant)
    psi = np.linspace(0.0, min(cfg.envelope.theta + cfg.envelope.phi, math.pi / 2), 2001)
    b = k.mpl * np.cos(psi)
    g1 = (k.c / k.r + b) / (k.a * k.c - b * b)
    L = cfg.law.observer_gain
    return float(L * g1.min()), float(L * g1.max())


def tilt_observer_rate_range(cfg) -> tuple[float, float]:
    """(min, max) of L2 |g2| over the envelope: the tilt-channel observer's error rate.
    g2 = -(a + b/r)/det < 0 everywhere (a, b > 0 for |theta + phi| < pi/2)."""
    k = Coeffs.of(cfg.plant)
    psi = np.linspace(0.0, min(cfg.envelope.theta + cfg.envelope.phi, math.pi / 2), 2001)
    b = k.mpl * np.cos(psi)
    g2 = (k.a + b / k.r) / (k.a * k.c - b * b)
    L2 = cfg.law.tilt_observer_gain
    return float(L2 * g2.min()), float(L2 * g2.max())
