"""The compiled HIL engine: its C plant is the Python plant, and the loop records what happened.

The plant (hil/engine/plant.h.j2) is rendered from the same model and parameters as
host/model.py; both evaluate the same expressions in the same order on the same libm, so
the tolerance asked for (1e-12 per step, 1e-9 over whole scenarios) has room to spare.
"""
from __future__ import annotations

import numpy as np
import pytest

from hil import engine
from host.model import Coeffs, make_accel
from host.scenario import load_scenario
from host.sim import ClosedLoop, rk4, simulate


@pytest.fixture(scope="module", params=["dissipative", "as-printed", "none"])
def plant(request):
    sc = load_scenario("paper-terrain")
    from codegen.numeric import wire_formats

    mod = engine.build(sc.config, request.param, wire_formats(sc.config))
    return sc, request.param, mod


def _c_step(mod, state, tau, dist, h, ter):
    ffi, lib = mod.ffi, mod.lib
    s = ffi.new("double[4]", list(state))
    d = ffi.new("double[]", list(dist))
    ends = ffi.new("double[]", list(ter.ends) or [0.0])
    slopes = ffi.new("double[]", list(ter.slopes))
    lib.eng_plant_step(s, tau, d, len(dist), h, ends, slopes, len(ter.slopes))
    return list(s)


def test_c_plant_step_matches_python_within_1e12(plant):
    sc, friction, mod = plant
    k = Coeffs.of(sc.config.plant)
    accel = make_accel(k, friction)
    rng = np.random.default_rng(1)
    h = sc.config.rate.control_dt
    worst = 0.0
    for _ in range(2000):
        st = [rng.uniform(0, 120), rng.uniform(-4, 4), rng.uniform(-1, 1), rng.uniform(-8, 8)]
        tau = rng.uniform(-12, 12)
        py = rk4(accel, sc.terrain.phi, *st, tau, h)
        c = _c_step(mod, st, tau, [0.0], h, sc.terrain)
        worst = max(worst, max(abs(a - b) for a, b in zip(py, c)))
    assert worst <= 1e-12, worst


def test_c_plant_terrain_lookup_is_bisect_right(plant):
    sc, _, mod = plant
    ter = sc.terrain
    ffi = mod.ffi
    ends, slopes = ffi.new("double[]", list(ter.ends)), ffi.new("double[]", list(ter.slopes))
    for x in [-1.0, 0.0, *ter.ends, *(e - 1e-12 for e in ter.ends), 1e6]:
        assert mod.lib.eng_phi(x, ends, slopes, len(ter.slopes)) == ter.phi(x), x


@pytest.mark.parametrize("name", ["paper-stabilize", "paper-terrain"])
def test_c_plant_replays_whole_scenarios_within_1e9(name):
    """The float closed loop's torques replayed open-loop through the C plant."""
    sc = load_scenario(name)
    from codegen.numeric import wire_formats

    mod = engine.build(sc.config, sc.friction, wire_formats(sc.config))
    tr = simulate(sc)
    loop = ClosedLoop(sc)
    sub, h = sc.config.rate.substeps, sc.config.rate.control_dt / sc.config.rate.substeps
    state = list(sc.initial)
    worst = 0.0
    for i, tau in enumerate(tr["tau"]):
        ref = (tr["x"][i], tr["xdot"][i], tr["theta"][i], tr["thetadot"][i])
        worst = max(worst, max(abs(a - b) for a, b in zip(state, ref)))
        t0 = i * sc.config.rate.control_dt
        dist = [sc.disturbance(t0 if j == 0 else t0 + j * h) for j in range(sub)]
        state = _c_step(mod, state, float(tau), dist, h, sc.terrain)
    assert worst <= 1e-9, worst
    assert loop.n_steps == len(tr["tau"])


def test_quantiser_is_the_codecs(plant):
    from hil.codec import quantise

    _, _, mod = plant
    rng = np.random.default_rng(2)
    for v in [0.0, 0.5 / 2 ** 20, -0.5 / 2 ** 20, 1.5 / 2 ** 20, -2.5 / 2 ** 20, 1e12, -1e12, 2047.99999, -2048.0,
              *rng.normal(0, 100, 500)]:
        for q in (0, 20, 29, 31):
            assert mod.lib.eng_quantise(v, q) == quantise(v, q), (v, q)
