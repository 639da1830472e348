"""Both paper scenarios with the generated C law in the loop instead of the float controller."""
from __future__ import annotations

import shutil

import numpy as np
import pytest

from codegen.claw import load
from host.scenario import load_scenario
from host.sim import ClosedLoop, simulate

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc not installed")


def _run_c(scenario, law):
    loop = ClosedLoop(scenario)
    scale = 2.0 ** -law.q_tau
    q = law.q
    while not loop.done:
        o = loop.observe()
        raw = law.quantize(np.array(o.law_inputs()))
        tau, flags = law.step([int(v) for v in raw])
        assert flags & 0b1110 == 0, (o, flags)
        loop.advance(tau * scale)
    del q
    return loop.trace()


@pytest.mark.parametrize("name", ["paper-stabilize", "paper-terrain"])
def test_closed_loop_matches_float(name):
    sc = load_scenario(name)
    law = load(sc.config)
    ref = simulate(sc)
    got = _run_c(sc, law)
    dx = float(np.max(np.abs(got["x"] - ref["x"])))
    dth = float(np.max(np.abs(got["theta"] - ref["theta"])))
    print(f"\n{name}: C law in the loop, {len(got['x'])} steps: max |dx| = {dx:.2e} m, max |dtheta| = {dth:.2e} rad")
    assert dx <= 1e-3 and dth <= 1e-3
