"""HSMC-TSS / HSMC-SS reference: hand-checked torques, SS = TSS at beta = 0, q < p singular case."""
import math

import numpy as np
import pytest

from host.config import load_config
from host.controller import make_controller
from host.model import equilibrium

CFG = load_config()


def _by_hand(cfg, x, xd, th, thd, x_d, xd_d, xdd_d, phi, beta=True):
    """Eq. (26)-(33) written out term by term with M^-1 from numpy (independent of host.model)."""
    p, g = cfg.plant, cfg.controller
    a = p.m_w + p.m_p + p.i_w / p.r ** 2
    b = p.m_p * p.l * math.cos(th + phi)
    c = p.i_p + p.m_p * p.l ** 2
    Minv = np.linalg.inv(np.array([[a, b], [b, c]]))
    # M qdd = [m_p l sin(th+phi) thd^2 - g(m_p+m_w) sin(phi), m_p g l sin(th)] + [1/r, -1] tau
    f1, f2 = Minv @ np.array([p.m_p * p.l * math.sin(th + phi) * thd ** 2 - p.g * (p.m_p + p.m_w) * math.sin(phi),
                              p.m_p * p.g * p.l * math.sin(th)])
    g1, g2 = Minv @ np.array([1 / p.r, -1.0])
    th_d = math.asin(p.r * (p.m_p + p.m_w) * math.sin(phi) / (p.m_p * p.l))
    e1, e2, e3, e4 = x - x_d, xd - xd_d, th - th_d, thd
    b1, b2 = (g.beta1, g.beta2) if beta else (0.0, 0.0)
    r1, r2 = g.q1 / g.p1, g.q2 / g.p2
    s1 = e2 + g.alpha1 * e1 + b1 * math.copysign(abs(e1) ** r1, e1)
    s2 = e4 + g.alpha2 * e3 + b2 * math.copysign(abs(e3) ** r2, e3)
    teq1 = -(f1 + g.alpha1 * e2 + r1 * b1 * abs(e1) ** (r1 - 1) * e2 - xdd_d) / g1
    teq2 = -(f2 + g.alpha2 * e4 + r2 * b2 * abs(e3) ** (r2 - 1) * e4) / g2
    S = g.k1 * s1 + g.k2 * s2
    tsw = -(g.k1 * g1 * teq2 + g.k2 * g2 * teq1 + g.eta * math.tanh(S) + g.epsilon * S) / (g.k1 * g1 + g.k2 * g2)
    return teq1 + teq2 + tsw


STATES = [
    (0.0, 0.0, 0.2, 0.0, 1.0, 0.0, 0.0, math.radians(10)),     # sec. 4.1 initial state
    (0.5, 0.3, -0.1, 0.4, 0.45, 0.35, 0.2, 0.0),
    (30.0, 1.0, 0.25, -0.3, 30.1, 1.0, 0.0, math.radians(10)),
    (90.0, 0.9, -0.3, 0.2, 90.05, 1.0, -0.1, math.asin(-5.2094 / 20)),
]


@pytest.mark.parametrize("state", STATES)
@pytest.mark.parametrize("variant", ["tss", "ss"])
def test_torque_matches_hand_computation(state, variant):
    tau = make_controller(CFG, variant).torque(*state)
    assert tau == pytest.approx(_by_hand(CFG, *state, beta=variant == "tss"), rel=1e-10, abs=1e-12)


def test_known_torque_values():
    """Pinned numbers (checked by hand from eq. 26-33) so a silent change in the law shows up."""
    ctl = make_controller(CFG, "tss")
    # sec. 4.1 start: f1 = -2.1057, g1 = 4.9654, f2 = 15.044, g2 = -36.295, S = -42.97 (tanh = -1),
    # tau_eq1 = 0.42407, tau_eq2 = 0.41451, tau_sw = -2.3356  ->  tau = -1.4971
    assert ctl.torque(*STATES[0]) == pytest.approx(-1.4971, abs=5e-4)
    # at the equilibrium of eq. (14) the law commands exactly the holding torque
    ths, taus = equilibrium(CFG.plant, math.radians(10))
    assert ctl.torque(1.0, 0.0, ths, 0.0, 1.0, 0.0, 0.0, math.radians(10)) == pytest.approx(taus, rel=1e-12)


def test_ss_is_tss_with_beta_zero():
    cfg0 = CFG.replace(controller={"beta1": 0.0, "beta2": 0.0})
    rng = np.random.default_rng(7)
    args = [rng.uniform(-0.5, 0.5, 500) for _ in range(8)]
    np.testing.assert_array_equal(make_controller(cfg0, "tss").torque(*args), make_controller(CFG, "ss").torque(*args))
    assert not np.allclose(make_controller(CFG, "tss").torque(*args), make_controller(CFG, "ss").torque(*args), atol=1e-9)


def test_array_and_scalar_paths_agree():
    rng = np.random.default_rng(2)
    ctl = make_controller(CFG, "tss")
    args = [rng.uniform(-0.3, 0.3, 200) for _ in range(8)]
    arr = ctl.torque(*args)
    for i in range(0, 200, 17):
        assert arr[i] == pytest.approx(ctl.torque(*(float(a[i]) for a in args)), rel=1e-13, abs=1e-13)


def test_odd_symmetry_on_flat_ground():
    ctl = make_controller(CFG, "tss")
    s = (0.3, -0.2, 0.1, 0.5, 0.0, 0.1, 0.3, 0.0)
    neg = tuple(-v for v in s)
    assert ctl.torque(*neg) == pytest.approx(-ctl.torque(*s), rel=1e-13)


def test_q_less_than_p_stays_finite_at_zero_error():
    cfg = CFG.replace(controller={"p1": 13, "q1": 9, "p2": 13, "q2": 9})
    ctl = make_controller(cfg, "tss")
    for e in (0.0, 1e-300, -1e-12, 1e-6):
        tau = ctl.torque(1.0 + e, 0.3, e, 0.7, 1.0, 0.0, 0.0, 0.0)
        assert math.isfinite(tau)
    # with the floor, |e|^(q/p-1) is capped at e_floor^(q/p-1): the torque is continuous across e = 0
    t0 = ctl.torque(1.0, 0.3, 0.0, 0.7, 1.0, 0.0, 0.0, 0.0)
    t1 = ctl.torque(1.0 + 1e-9, 0.3, 1e-9, 0.7, 1.0, 0.0, 0.0, 0.0)
    assert abs(t0 - t1) < 1e-5


def test_torque_is_saturated_to_the_limit():
    raw = make_controller(CFG, "tss")
    ctl = make_controller(CFG.replace(limits={"torque": 1.0}), "tss")
    for state in [(0.0, 3.0, 0.5, 6.0, 3.9, 0.0, 0.0, 0.0), (0.0, -3.0, -0.5, -6.0, -3.9, 0.0, 0.0, 0.0)]:
        assert abs(raw.torque(*state)) > 8.0
        assert ctl.torque(*state) == pytest.approx(math.copysign(1.0, raw.torque(*state)))
