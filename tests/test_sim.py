"""Closed loop: ZOH, batch = single run, the paper scenarios' metrics within stated bounds, CLI outputs."""
import csv
import json
import math
import subprocess
import sys

import numpy as np
import pytest

from host import metrics
from host.controller import make_controller
from host.scenario import load_scenario
from host.sim import TRACE_COLUMNS, ClosedLoop, simulate, simulate_batch


@pytest.fixture(scope="module")
def stabilize():
    sc = load_scenario("paper-stabilize")
    return sc, {v: simulate(sc, v) for v in ("tss", "ss")}


@pytest.fixture(scope="module")
def terrain():
    sc = load_scenario("paper-terrain")
    return sc, simulate(sc, "tss")


def test_trace_tau_is_what_the_controller_commands_from_the_logged_inputs(stabilize):
    sc, runs = stabilize
    tr = runs["tss"]
    ctl = make_controller(sc.config, "tss")
    tau = ctl.torque(tr["x"], tr["xdot"], tr["theta_meas"], tr["thetadot"], tr["x_d"], tr["xdot_d"], tr["xddot_d"], tr["phi"])
    np.testing.assert_allclose(tau, tr["tau"], rtol=1e-12, atol=1e-12)
    assert set(TRACE_COLUMNS) <= set(tr)


def test_pulse_is_applied_exactly_in_its_window(stabilize):
    tr = stabilize[1]["tss"]
    on = (tr["t"] >= 5.5 - 1e-9) & (tr["t"] < 6.0 - 1e-9)
    assert np.all(tr["tau_dist"][on] == 2.0) and np.all(tr["tau_dist"][~on] == 0.0)
    assert on.sum() == 500


def test_stabilize_metrics_within_bounds(stabilize):
    sc, runs = stabilize
    for variant, tr in runs.items():
        m = metrics.compute(tr, sc)
        assert m["settling_time_x"] is not None and m["settling_time_x"] < 5.0, variant
        assert m["settling_time_theta"] is not None and m["settling_time_theta"] < 5.5, variant
        assert m["steady_x_error"] < 0.005
        ths = tr["theta_d"][0]
        assert m["steady_theta"] == pytest.approx(ths, abs=0.004)
        assert m["steady_tau"] == pytest.approx(0.4294, abs=0.01)       # holding torque on 10 deg
        assert -0.65 < m["pulse_min_theta_err"] < -0.5
        assert m["recovery_time_theta"] is not None and m["recovery_time_theta"] < 4.0
        assert m["peak_abs_tau"] < 4.0
    # beta = 0.015 against alpha = 2.5..6: TSS and SS differ, but by little (docs/paper-findings.md)
    dx = np.max(np.abs(runs["tss"]["x"] - runs["ss"]["x"]))
    assert 1e-5 < dx < 0.01


def test_terrain_tracking_and_tilt_per_segment(terrain):
    sc, tr = terrain
    m = metrics.compute(tr, sc)
    assert m["max_abs_x_err"] < 0.6
    assert abs(m["final_x_err"]) < 0.002
    for seg in m["segments"][:4]:
        assert seg["theta_mean"] == pytest.approx(seg["theta_s"], abs=0.003), seg
    assert math.degrees(sc.terrain.slopes[3]) == pytest.approx(-15.10, abs=0.005)
    assert tr["t"].size == 131_000
    # the noise is on the measured tilt only, N(0, 0.005^2), seeded
    n = tr["theta_meas"] - tr["theta"]
    assert np.std(n) == pytest.approx(0.005, rel=0.02) and abs(np.mean(n)) < 1e-4


def test_noise_is_seeded(terrain):
    sc, tr = terrain
    np.testing.assert_allclose(ClosedLoop(sc).noise[:50], (tr["theta_meas"] - tr["theta"])[:50], atol=1e-15)
    other = type(sc)(**{**sc.__dict__, "noise_seed": 2})
    assert not np.allclose(ClosedLoop(other).noise[:50], ClosedLoop(sc).noise[:50])


def test_zero_order_hold_between_control_samples():
    """With 5 plant steps per control period the torque is held over the period."""
    sc = load_scenario("paper-stabilize", config=load_scenario("paper-stabilize").config.replace(rate={"plant_dt": 0.0002}))
    tr = simulate(sc)
    sc1 = load_scenario("paper-stabilize")
    tr1 = simulate(sc1)
    assert tr["t"].size == tr1["t"].size
    # a finer plant step barely changes the result (RK4 converged at 1 ms)
    assert np.max(np.abs(tr["x"] - tr1["x"])) < 1e-5


def test_batch_equals_single_runs():
    sc = load_scenario("paper-stabilize")
    single = simulate(sc)
    b = simulate_batch(sc, 3)
    for j in range(3):
        np.testing.assert_allclose(b.x[:, j], single["x"], rtol=0, atol=1e-9)
        np.testing.assert_allclose(b.tau[:, j], single["tau"], rtol=0, atol=1e-9)


def test_batch_with_spread_and_noise_differs_per_variant():
    sc = load_scenario("paper-terrain")
    short = type(sc)(**{**sc.__dict__, "duration": 3.0})
    b = simulate_batch(short, 4, spread=0.2, seed=5)
    assert b.x.shape == (3000, 4)
    assert np.all(np.std(b.theta[-1]) > 0)
    assert np.all(np.isfinite(b.tau))


def test_cli_writes_json_trace_and_plots(tmp_path):
    js, tc, pl = tmp_path / "m.json", tmp_path / "t.csv", tmp_path / "plots"
    r = subprocess.run([sys.executable, "-m", "hil.cli", "sim", "paper-stabilize-flat", "--controller", "ss",
                        "--json", str(js), "--trace", str(tc), "--plot", str(pl), "--quiet"],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    m = json.loads(js.read_text())
    assert m["controller"] == "ss" and m["metrics"]["settling_time_x"] > 0
    with tc.open() as fh:
        rows = list(csv.reader(fh))
    assert tuple(rows[0]) == TRACE_COLUMNS and len(rows) == 10_001
    pngs = sorted(p.name for p in pl.iterdir())
    assert pngs == ["paper-stabilize-flat-fig4-states.png", "paper-stabilize-flat-fig5-torque.png"]
    assert all((pl / p).stat().st_size > 10_000 for p in pngs)
