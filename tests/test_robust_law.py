"""The [law] options (docs/robust-law.md): off by default, validated, and doing what they claim."""
import dataclasses
import math
import tomllib

import numpy as np
import pytest

from host import metrics
from host.config import CONFIG_DIR, DEFAULT_CONFIG, from_mapping, load_config
from host.controller import StatefulLaw, make_controller, make_law
from host.errors import ConfigError, UserError
from host.model import ARRAY
from host.scenario import load_scenario
from host.sim import ClosedLoop, run_loop, simulate

PAPER = load_config()
ROBUST = load_config(CONFIG_DIR / "robust.toml")
BASE = tomllib.loads(DEFAULT_CONFIG.read_text())


def _raw(**law):
    raw = {k: dict(v) for k, v in BASE.items()}
    raw["law"] = law
    return raw


def test_defaults_are_the_paper_law_bit_for_bit():
    explicit = from_mapping(_raw(boundary=1.0, observer_gain=0.0, observer_limit=3.0, theta_d_bandwidth=0.0,
                                 preview=0.0))
    assert not explicit.law.enabled
    assert explicit.digest() == PAPER.digest()          # stamped C code and golden files unchanged
    assert not isinstance(make_law(explicit), StatefulLaw)
    assert ROBUST.law.enabled and ROBUST.digest() != PAPER.digest()


def test_stateful_path_shares_the_paper_equations():
    """Every option at (nearly) its neutral value: the stateful law gives the paper's torques."""
    cfg = PAPER.replace(law={"boundary": 1.0 + 1e-12})
    law, ref = make_law(cfg), make_law(PAPER)
    rng = np.random.default_rng(3)
    for _ in range(200):
        s = (rng.uniform(-2, 2), rng.uniform(-1, 1), rng.uniform(-0.6, 0.6), rng.uniform(-3, 3),
             rng.uniform(-2, 2), rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-0.3, 0.3))
        assert law(*s) == pytest.approx(ref(*s), rel=1e-9, abs=1e-9)


def test_boundary_layer_changes_the_switching_term():
    s = (1.0, 0.0, 0.1, 0.0, 1.05, 0.0, 0.0, 0.0)         # S small: tanh(S / Phi) ~ S / Phi
    t1 = make_law(PAPER)(*s)
    t6 = make_law(PAPER.replace(law={"boundary": 6.0}))(*s)
    assert abs(t6 - t1) > 1e-3


@pytest.mark.parametrize("law,message", [
    ({"boundary": 0.0}, r"^law\.boundary: must be positive, got 0\.0$"),
    ({"observer_gain": -1.0}, r"^law\.observer_gain: must be non-negative"),
    ({"observer_gain": 200.0}, r"^law\.observer_gain: T L g1 reaches .* at most 0\.5"),
    ({"observer_gain": 10.0, "observer_limit": 20.0}, r"^law\.observer_limit: must not exceed limits\.torque"),
    ({"theta_d_bandwidth": 600.0}, r"^law\.theta_d_bandwidth: T omega = 0\.6"),
    ({"preview": 3.0}, r"^law\.preview: at most 2 s, got 3\.0$"),
    ({"preview": "0.3"}, r"^law\.preview: must be a number"),
    ({"gain": 1.0}, r"^law\.gain: unknown field"),
    ({"tilt_observer_gain": 1.0}, r"^law\.tilt_observer_gain: needs the torque-channel observer"),
    ({"observer_gain": 10.0, "tilt_observer_gain": -1.0}, r"^law\.tilt_observer_gain: must be non-negative"),
    ({"observer_gain": 10.0, "tilt_observer_gain": 20.0}, r"^law\.tilt_observer_gain: T L2 \|g2\| reaches .* at most 0\.5"),
    ({"observer_gain": 10.0, "tilt_observer_gain": 1.0, "tilt_offset_limit": 0.0},
     r"^law\.tilt_offset_limit: must be positive"),
    ({"observer_gain": 10.0, "tilt_observer_gain": 1.0, "tilt_offset_limit": 5.0},
     r"^law\.tilt_offset_limit: must not exceed law\.observer_limit"),
    ({"observer_gain": 10.0, "tilt_observer_gain": 1.0, "tilt_gain": 5.0},
     r"^law\.tilt_gain: kappa \* tilt_offset_limit = 0\.5 rad"),
    ({"observer_gain": 10.0, "tilt_gain": 1.0}, r"^law\.tilt_gain: needs the tilt-channel observer"),
])
def test_bad_law_fields(law, message):
    with pytest.raises(ConfigError, match=message):
        from_mapping(_raw(**law))


def test_law_must_be_a_table():
    raw = _raw()
    raw["law"] = 3
    with pytest.raises(ConfigError, match=r"^law: must be a table"):
        from_mapping(raw)


def _constant_disturbance_run(cfg, d):
    """Nominal friction-free plant, a constant torque disturbance d from t = 0: the observer's
    d_hat must converge to d (its error decays at L g1 ~ 50 rad/s)."""
    sc = load_scenario("robust-stabilize", config=cfg)
    sc = dataclasses.replace(sc, friction="none", noise_std=0.0,
                             disturbances=(type(sc.disturbances[0])(0.0, 100.0, d),), duration=3.0)
    law = make_law(cfg)
    loop = ClosedLoop(sc)
    run_loop(loop, lambda o: law(*o.law_inputs()))
    return law.z + law.L * loop.state[1]            # d_hat of the step after the last


def test_observer_estimates_a_constant_torque_disturbance():
    assert _constant_disturbance_run(ROBUST, 0.7) == pytest.approx(0.7, abs=2e-3)
    assert _constant_disturbance_run(ROBUST, -0.4) == pytest.approx(-0.4, abs=2e-3)


def _tilt_run(cfg, d, plant=None, duration=3.0):
    """The tilt observer after a run with a constant torque disturbance d (friction-free, no
    noise), on the nominal plant or a varied one: (d_hat, d_hat2) of the step after the last."""
    sc = load_scenario("robust-stabilize", config=cfg)
    sc = dataclasses.replace(sc, friction="none", noise_std=0.0,
                             disturbances=(type(sc.disturbances[0])(0.0, 100.0, d),), duration=duration)
    law = make_law(cfg)
    loop = ClosedLoop(sc, plant=plant)
    run_loop(loop, lambda o: law(*o.law_inputs()))
    xd, thd = loop.state[1], loop.state[3]
    return law.z + law.L * xd, law.z2 - law.L2 * thd


def test_tilt_observer_agrees_with_the_torque_observer_on_the_nominal_plant():
    """A torque disturbance enters both channels alike: d_hat2 = d_hat = d, delta = 0, and the
    law is the torque observer's (theta_d unshifted)."""
    for d in (0.7, -0.4):
        d1, d2 = _tilt_run(ROBUST, d)
        assert d1 == pytest.approx(d, abs=2e-3) and d2 == pytest.approx(d, abs=2e-3)
        assert abs(d2 - d1) < 1e-3


def test_tilt_observer_sees_the_equilibrium_model_error():
    """m_p up, m_w down (a +-20 % corner): the real theta_s is 0.04 rad below the law's; at rest
    the two observers differ by h(theta) = f2/g2 - f1/g1 (the nominal model's imbalance), and
    kappa times it is the tilt error, so the robot stops on x_d (docs/robust-law.md)."""
    from host.model import equilibrium

    plant = dataclasses.replace(ROBUST.plant, m_p=ROBUST.plant.m_p * 1.2, m_w=ROBUST.plant.m_w * 0.8)
    d1, d2 = _tilt_run(ROBUST, 0.0, plant, duration=6.0)
    th_real = equilibrium(plant, math.radians(10))[0]
    th_nom = equilibrium(ROBUST.plant, math.radians(10))[0]
    delta = d2 - d1
    assert 0.02 < abs(delta) < ROBUST.law.tilt_offset_limit                  # inside the clamp
    assert th_nom + ROBUST.law.tilt_gain * delta == pytest.approx(th_real, abs=3e-3)


def test_tilt_observer_state_is_clamped_and_reset():
    law = make_law(ROBUST)
    no_tilt = make_law(ROBUST.replace(law={"tilt_observer_gain": 0.0, "tilt_gain": 0.0}))
    s = (0.0, 0.1, 0.2, 0.3, 1.0, 0.0, 0.0, 0.17)
    assert law(*s) == no_tilt(*s)                        # fresh start: d_hat2 = d_hat = 0, delta = 0
    law.z2 = 1e3
    law(*s)
    assert abs(law.z2) <= law.z2lim == pytest.approx(3.0 + 1.38 * ROBUST.envelope.thetadot)
    law.reset()
    assert law.z is None and law.z2 is None


def test_observer_estimate_is_clamped():
    cfg = ROBUST.replace(law={"observer_limit": 0.5})
    law = make_law(cfg)
    law(0.0, 0.0, 0.2, 0.0, 1.0, 0.0, 0.0, 0.17)
    law.z = 1e3                                      # as if a long saturation had wound it up
    law(0.0, 0.0, 0.2, 0.0, 1.0, 0.0, 0.0, 0.17)
    assert abs(law.z) <= law.zlim
    assert law.zlim == pytest.approx(0.5 + 10.0 * cfg.envelope.xdot)


def test_reset_restarts_from_the_next_inputs():
    law, fresh = make_law(ROBUST), make_law(ROBUST)
    s = (0.0, 0.3, 0.25, 0.1, 1.0, 0.0, 0.0, 0.17)
    for _ in range(50):
        law(*s, 0.0)
    assert law(*s, 0.0) != fresh(*s, 0.0)
    law.reset()
    fresh.reset()
    assert law(*s, 0.0) == fresh(*s, 0.0)


def test_array_law_matches_scalar_law_step_by_step():
    rng = np.random.default_rng(5)
    steps = [tuple(rng.uniform(-0.3, 0.3, 8)) + (rng.uniform(-0.3, 0.3),) for _ in range(30)]
    sc_law, arr_law = make_law(ROBUST), make_law(ROBUST, lib=ARRAY)
    for s in steps:
        a = arr_law(*(np.array([v, v]) for v in s))
        assert a[0] == pytest.approx(sc_law(*s), rel=1e-12, abs=1e-12) and a[0] == a[1]


def test_theta_d_filter_is_smooth_and_reaches_theta_s():
    law = make_law(PAPER.replace(law={"theta_d_bandwidth": 5.0}))
    law(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)        # starts at theta_s(0) = 0
    seen = []
    for _ in range(3000):                               # then the slope steps to 10 deg
        law(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, math.radians(10))
        seen.append(law.thf)
    ths = math.asin(1.2119 * math.sin(math.radians(10)))
    assert np.all(np.diff(seen) >= 0)                   # critically damped: no overshoot
    assert seen[-1] == pytest.approx(ths, abs=1e-4)


def test_theta_d_filter_with_the_tilt_observer_filters_theta_s_only():
    """The tilt observer's shift kappa delta is added after the filter: the filter's state stays
    a filter of theta_s(phi) (it once integrated the shift and the robot fell)."""
    cfg = ROBUST.replace(law={"theta_d_bandwidth": 5.0})
    sc = load_scenario("robust-stabilize", config=cfg)
    law = make_law(cfg)
    loop = ClosedLoop(sc)
    tr = run_loop(loop, lambda o: law(*o.law_inputs()))
    assert law.thf == pytest.approx(math.asin(1.2119 * math.sin(math.radians(10))), abs=1e-4)
    assert metrics.compute(tr, sc)["settling_time_x"] <= 2.0


# The shipped design meets the targets (docs/robust-law.md), float reference.
TV_PAPER = {"stabilize": 33.83, "terrain": 26.88}       # paper gains, dissipative (docs/robust-law.md)


def test_robust_stabilize_meets_targets():
    sc = load_scenario("robust-stabilize")
    m = metrics.compute(simulate(sc), sc)
    assert m["settling_time_x"] is not None and m["settling_time_x"] <= 2.0
    assert m["pulse_min_theta_err"] >= -0.10
    assert m["peak_abs_tau"] <= 5.0
    assert m["tau_tv_per_s"] <= 1.3 * TV_PAPER["stabilize"]


def test_robust_terrain_meets_targets():
    sc = load_scenario("robust-terrain")
    m = metrics.compute(simulate(sc), sc)
    assert m["max_abs_x_err"] <= 0.05
    assert m["peak_abs_tau"] <= 5.0
    assert m["tau_tv_per_s"] <= 1.3 * TV_PAPER["terrain"]


def test_paper_gains_on_the_dissipative_plant_miss_them():
    """The targets are not met without the [law] options: the comparison is not vacuous."""
    sc = load_scenario("robust-stabilize", config=PAPER)
    m = metrics.compute(simulate(sc), sc)
    assert m["tau_tv_per_s"] == pytest.approx(TV_PAPER["stabilize"], abs=0.05)
    assert m["pulse_min_theta_err"] < -0.4 and m["settling_time_x"] > 3.0


def test_batch_of_unrelated_states_is_refused_for_a_law_with_state():
    import numpy as np

    args = [np.zeros(3)] * 7 + [np.full(3, 0.1)]
    with pytest.raises(UserError, match=r"the law has state .* not on a batch of states"):
        make_controller(ROBUST).torque(*args)
    make_controller(PAPER.replace(law={"boundary": 3.0})).torque(*args)     # no state: fine


def test_linearised_rest_is_stable_and_on_target_with_the_tilt_observer():
    """host.tune --poles (docs/robust-law.md): about the rest on 10 deg, every closed-loop pole in
    the left half plane; the corner m_p -20 %, m_w +20 % rests 61 mm short without the tilt
    observer and within 1 mm with it."""
    from host.tune import NO_TILT, rest_poles

    corner = {"m_p": 0.8 * ROBUST.plant.m_p, "m_w": 1.2 * ROBUST.plant.m_w}
    x_with, p_with = rest_poles(ROBUST, corner)
    x_without, p_without = rest_poles(ROBUST.replace(law=NO_TILT), corner)
    assert max(p.real for p in p_with) < -1.0 and max(p.real for p in p_without) < -1.0
    assert abs(x_with) < 1e-3 and abs(x_without) > 0.05
