"""Invariants of the plant model: energy, friction power, equilibrium, symmetry."""
import math

import numpy as np
import pytest

from host.config import load_config
from host.errors import UserError
from host.model import (Coeffs, energy, equilibrium, make_accel, make_nominal_fg, max_slope,
                        switching_denominator)
from host.sim import rk4

CFG = load_config()
K = Coeffs.of(CFG.plant)


def _independent_accel(state, phi, tau, tau_f):
    """Eq. (10) solved with numpy's linear solver, straight from the Lagrangian terms."""
    x, xd, th, thd = state
    p = CFG.plant
    a = p.m_w + p.m_p + p.i_w / p.r ** 2
    b = p.m_p * p.l * math.cos(th + phi)
    c = p.i_p + p.m_p * p.l ** 2
    M = np.array([[a, b], [b, c]])
    rhs = np.array([(tau + tau_f) / p.r + p.m_p * p.l * math.sin(th + phi) * thd ** 2 - p.g * (p.m_p + p.m_w) * math.sin(phi),
                    -(tau + tau_f) + p.m_p * p.l * p.g * math.sin(th)])
    return np.linalg.solve(M, rhs)


@pytest.mark.parametrize("phi", [0.0, 0.17, -0.26])
def test_energy_conserved_without_input_or_friction(phi):
    accel = make_accel(K, "none")
    state = (0.3, 0.4, 0.05, -0.1)
    e0 = energy(K, *state, phi)
    h = 1e-4
    drift = 0.0
    for _ in range(int(2.0 / h)):
        state = rk4(accel, lambda x: phi, *state, 0.0, h)
        drift = max(drift, abs(energy(K, *state, phi) - e0))
    assert abs(state[2]) > 0.5, "the unactuated pendulum should have fallen well away from upright"
    assert drift / abs(e0) <= 1e-9


@pytest.mark.parametrize("mode,sign", [("as-printed", +1), ("dissipative", -1), ("none", 0)])
def test_friction_power_sign(mode, sign):
    """dE/dt = tau*w + tau_f*w with w = xd/r - thd: friction feeds (+) or drains (-) energy."""
    rng = np.random.default_rng(3)
    accel = make_accel(K, mode)
    for _ in range(50):
        phi = rng.uniform(-0.3, 0.3)
        x, xd, th, thd = rng.uniform(-1, 1, 4)
        tau = rng.uniform(-2, 2)
        xdd, thdd = accel(xd, th, thd, phi, tau)
        h = 1e-6
        ep = energy(K, x + h * xd, xd + h * xdd, th + h * thd, thd + h * thdd, phi)
        em = energy(K, x - h * xd, xd - h * xdd, th - h * thd, thd - h * thdd, phi)
        dedt = (ep - em) / (2 * h)
        w = xd / K.r - thd
        friction_power = dedt - tau * w
        assert friction_power == pytest.approx(sign * K.c_f * w * w, abs=1e-5)
        if sign:
            assert np.sign(friction_power) == sign or abs(w) < 1e-6


def test_accel_matches_independent_solution():
    rng = np.random.default_rng(1)
    for mode, s in (("as-printed", 1.0), ("dissipative", -1.0)):
        accel = make_accel(K, mode)
        for _ in range(20):
            st = rng.uniform(-1, 1, 4)
            phi, tau = rng.uniform(-0.3, 0.3), rng.uniform(-3, 3)
            tau_f = s * K.c_f * (st[1] / K.r - st[3])
            np.testing.assert_allclose(accel(st[1], st[2], st[3], phi, tau), _independent_accel(st, phi, tau, tau_f), rtol=1e-12, atol=1e-12)


def test_nominal_f_g_decompose_the_friction_free_plant():
    fg = make_nominal_fg(K)
    accel = make_accel(K, "none")
    for th, thd, phi, tau in [(0.1, 0.2, 0.0, 1.0), (-0.4, 1.5, 0.2, -2.0), (0.3, -0.7, -0.26, 0.5)]:
        f1, g1, f2, g2 = fg(th, thd, phi)
        xdd, thdd = accel(0.0, th, thd, phi, tau)
        assert xdd == pytest.approx(f1 + g1 * tau, rel=1e-12)
        assert thdd == pytest.approx(f2 + g2 * tau, rel=1e-12)


@pytest.mark.parametrize("deg", [0.0, 5.0, 10.0, -15.1, 30.0, -45.0])
def test_equilibrium_of_eq14(deg):
    phi = math.radians(deg)
    ths, taus = equilibrium(CFG.plant, phi)
    assert math.sin(ths) == pytest.approx(K.slope_ratio * math.sin(phi))
    for mode in ("as-printed", "dissipative", "none"):
        xdd, thdd = make_accel(K, mode)(0.0, ths, 0.0, phi, taus)
        assert abs(xdd) < 1e-12 and abs(thdd) < 1e-12


def test_largest_slope_and_error_beyond_it():
    phimax = max_slope(CFG.plant)
    assert math.sin(phimax) * K.slope_ratio == pytest.approx(1.0)
    assert math.degrees(phimax) == pytest.approx(55.60, abs=0.01)
    with pytest.raises(UserError, match=r"slope 60\.00 deg has no equilibrium: the largest is 55\.60 deg"):
        equilibrium(CFG.plant, math.radians(60))


def test_mirror_symmetry():
    """Negating the state, the slope and the torque negates the accelerations."""
    accel = make_accel(K, "as-printed")
    for st, phi, tau in [((0.0, 0.3, 0.2, -0.4), 0.1, 0.7), ((0.0, -1.0, -0.5, 2.0), -0.2, -1.5)]:
        a = accel(st[1], st[2], st[3], phi, tau)
        b = accel(-st[1], -st[2], -st[3], -phi, -tau)
        assert a[0] == pytest.approx(-b[0], abs=1e-14) and a[1] == pytest.approx(-b[1], abs=1e-14)


def test_switching_denominator_negative_and_bounded_over_envelope():
    psi = np.linspace(-(CFG.envelope.theta + CFG.envelope.phi), CFG.envelope.theta + CFG.envelope.phi, 1001)
    d = switching_denominator(K, CFG.controller.k1, CFG.controller.k2, psi, 0.0)
    assert d.max() < -5.0
