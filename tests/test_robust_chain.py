"""The [law] options through the chain: generated fixed-point law (boundary layer, observer
state), its reset, the firmware's safe state and the harness's stateful checks."""
from __future__ import annotations

import numpy as np
import pytest

from codegen.generate import design, generate
from hil import dut_host
from hil.links import parse_link
from hil.runner import FLAG_FRESH, RunOptions, Runner, load_law
from codegen import claw
from host.config import CONFIG_DIR, load_config
from host.controller import make_controller
from host.errors import UserError
from host.scenario import load_scenario
from host.sim import ClosedLoop, simulate

from test_hil_e2e import PAUSE_S, StallingLink

ROBUST = load_config(CONFIG_DIR / "robust.toml")
PREVIEW = load_config(CONFIG_DIR / "robust-preview.toml")
PAPER = load_config()


@pytest.fixture(scope="module")
def law():
    return claw.load(ROBUST)


@pytest.fixture(scope="module")
def preview_law():
    return claw.load(PREVIEW)


@pytest.mark.parametrize("overrides,arith,message", [
    ({"theta_d_bandwidth": 5.0}, "fixed", r"law\.theta_d_bandwidth: the theta_d filter is in the float reference only"),
    ({}, "float32", r"law\.observer_gain: the disturbance observer is generated in fixed point only"),
])
def test_generator_refuses_what_it_does_not_carry(overrides, arith, message):
    cfg = ROBUST.replace(law=overrides) if overrides else ROBUST
    with pytest.raises(UserError, match=message):
        design(cfg, arith)


def _trace_inputs(law, scenario, cfg):
    """The law inputs of a simulated run (no preview: phi_ahead = phi)."""
    assert cfg.law.preview == 0
    tr = simulate(load_scenario(scenario, config=cfg))
    cols = [tr[c] for c in ("x", "xdot", "theta_meas", "thetadot", "x_d", "xdot_d", "xddot_d", "phi", "phi")]
    return law.quantize(np.stack(cols, 1))


def test_preview_law_reads_phi_ahead_and_keeps_phi_for_the_model(preview_law):
    """law.preview > 0: theta_d = theta_s(phi_ahead) (the same polynomial as theta_s(phi)), the
    nominal model keeps phi. Checked against the float law, within the proven bound, where the two
    slopes differ; without the preview phi_ahead changes nothing."""
    c = preview_law
    rng = np.random.default_rng(5)
    n = 2000
    phys = np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-1, 1, n), rng.uniform(-0.6, 0.6, n),
                            rng.uniform(-3, 3, n), rng.uniform(-2, 2, n), rng.uniform(-1, 1, n),
                            rng.uniform(-1, 1, n), rng.uniform(-0.3, 0.3, n), rng.uniform(-0.3, 0.3, n)])
    raw = c.quantize(phys)
    ref = make_controller(PREVIEW).scalar
    reset = np.ones(n, dtype=bool)                  # independent steps: each starts the observer afresh
    tau, flags = c.step_batch(raw, reset)
    want = np.array([ref.torque_from(None, *p) for p in c.dequantize(raw)])
    assert not np.any(flags & (claw.FLAG_ENVELOPE | claw.FLAG_REJECTED))
    assert np.max(np.abs(c.dequantize_tau(tau) - want)) <= c.error_bound
    same = raw.copy()
    same[:, 8] = same[:, 7]
    tau_same, _ = c.step_batch(same, reset)
    assert np.mean(tau_same != tau) > 0.9            # phi_ahead matters to this law ...
    nopre = claw.load(ROBUST)
    np.testing.assert_array_equal(nopre.step_batch(raw, reset)[0], nopre.step_batch(same, reset)[0])  # ... not here


def test_stateful_law_and_its_reset(law):
    assert law.stateful and not claw.load(PAPER).stateful
    raw = _trace_inputs(law, "robust-stabilize", ROBUST)[:3000]
    whole, _ = law.step_batch(raw)
    cut = np.zeros(len(raw), dtype=bool)
    cut[1800] = True
    tail, _ = law.step_batch(raw[1800:])
    reset_mid, _ = law.step_batch(raw, cut)
    np.testing.assert_array_equal(reset_mid[:1800], whole[:1800])
    np.testing.assert_array_equal(reset_mid[1800:], tail)          # afresh after the reset
    assert np.any(reset_mid[1800:] != whole[1800:])                 # the state mattered


def test_c_torque_from_its_own_state_is_within_the_proven_bound(law):
    raw = _trace_inputs(law, "robust-stabilize", ROBUST)
    tau, _flags, z, valid = law.step_batch(raw, state=True)
    assert valid[1:].all() and not valid[0]
    ref = make_controller(ROBUST).scalar
    phys = law.dequantize(raw)
    assert law.tilt and z.shape == (len(raw), 2)
    err = [abs(law.dequantize_tau(int(t)) - ref.torque_from(law.state_value(zz, v), *p))
           for t, zz, v, p in zip(tau[::7], z[::7], valid[::7], phys[::7])]
    assert max(err) <= law.error_bound
    # the observers really work in the C law: |d_hat| reaches the friction + pulse level, and
    # the tilt observer's d_hat2 follows it (the nominal plant: they agree within the clamp)
    w = ROBUST.law
    d_hat = z[:, 0] * 2.0 ** -law.q_z + w.observer_gain * phys[:, 1]
    d_hat2 = z[:, 1] * 2.0 ** -law.q_z2 - w.tilt_observer_gain * phys[:, 3]
    assert np.max(np.abs(d_hat)) > 1.5 and np.max(np.abs(d_hat2)) > 1.5
    assert np.max(np.abs(d_hat2 - d_hat)[valid]) < w.tilt_offset_limit


@pytest.mark.parametrize("scenario,config", [("robust-stabilize", "robust"), ("robust-terrain", "robust"),
                                             ("robust-terrain", "robust-preview")])
def test_fixed_law_closed_loop_tracks_the_float_law(law, preview_law, scenario, config):
    """Within 1 mm / 1 mrad (issue 13); robust-terrain with its own configuration
    (robust-preview.toml: the preview through the C law) and with robust.toml (no preview)."""
    cfg = PREVIEW if config == "robust-preview" else ROBUST
    c = preview_law if config == "robust-preview" else law
    sc = load_scenario(scenario, config=cfg)
    ref = simulate(sc)
    loop = ClosedLoop(sc)
    c.reset()
    scale = 2.0 ** -c.q_tau
    while not loop.done:
        tau, _ = c.step([int(v) for v in c.quantize(np.array(loop.observe().law_inputs()))])
        loop.advance(tau * scale)
    got = loop.trace()
    dx, dth = np.max(np.abs(got["x"] - ref["x"])), np.max(np.abs(got["theta"] - ref["theta"]))
    print(f"\n{scenario} ({config}.toml): C law vs float law in closed loop: max |dx| {dx:.2e} m, "
          f"|dtheta| {dth:.2e} rad, |dtau| {np.max(np.abs(got['tau'] - ref['tau'])):.2e} N m")
    assert dx < 1e-3 and dth < 1e-3


def test_boundary_layer_in_the_generated_law():
    cfg = PAPER.replace(law={"boundary": 6.0})
    c = claw.load(cfg)
    assert not c.stateful
    rng = np.random.default_rng(2)
    phys = np.column_stack([rng.uniform(-2, 2, 400), rng.uniform(-1, 1, 400), rng.uniform(-0.6, 0.6, 400),
                            rng.uniform(-3, 3, 400), rng.uniform(-2, 2, 400), rng.uniform(-1, 1, 400),
                            rng.uniform(-1, 1, 400), rng.uniform(-0.3, 0.3, 400)])
    phys = np.column_stack([phys, phys[:, 7]])      # phi_ahead = phi (no preview)
    raw = c.quantize(phys)
    tau, _ = c.step_batch(raw)
    want = make_controller(cfg).torque(*c.dequantize(raw).T)
    paper = make_controller(PAPER).torque(*c.dequantize(raw).T)
    assert np.max(np.abs(c.dequantize_tau(tau) - want)) <= c.error_bound
    assert np.max(np.abs(want - paper)) > 100 * c.error_bound        # Phi changed the law


@pytest.fixture(scope="module")
def robust_law_dir(tmp_path_factory):
    return generate(ROBUST, tmp_path_factory.mktemp("robust-law"))


def _run(robust_law_dir, steps, wrap=None, sc=None, link="pty", raw=None):
    sc = sc or load_scenario("robust-stabilize")
    law, _ = load_law(str(robust_law_dir), "on", sc.config)
    options = RunOptions(steps=steps, reply_timeout=1.0, tolerance=law.tolerance, check_cffi=True, progress=False)
    with dut_host.launch(link=link, law_dir=robust_law_dir, config=sc.config) as spec:
        with parse_link(spec) as lk:
            runner = Runner(sc, wrap(lk) if wrap else lk, law, options, label=sc.name)
            rep = runner.run()
            fresh = np.flatnonzero((runner.trace.flags[:runner.trace.steps].astype(int) & FLAG_FRESH) != 0)
            if raw is not None:
                raw.append(runner.trace.raw[:runner.trace.steps].copy())
            return rep, runner.trace.columns(sc), fresh


@pytest.fixture(scope="module")
def preview_law_dir(tmp_path_factory):
    return generate(PREVIEW, tmp_path_factory.mktemp("preview-law"))


def _early_kink():
    """robust-terrain (robust-preview.toml) with its first kink at 2 m instead of 20 m: the
    robot reaches it within 6 s."""
    import dataclasses
    import math

    from host.terrain import Terrain

    sc = load_scenario("robust-terrain")
    return dataclasses.replace(sc, terrain=Terrain(ends=(2.0,), slopes=(0.0, math.radians(10.0))))


def test_firmware_runs_the_preview_bit_exact(preview_law_dir):
    """The slope preview on the device: phi_ahead travels in REF_P, the firmware's law uses it,
    every torque is the cffi law's bit for bit (and within the proven bound of the float law)."""
    sc = _early_kink()
    raw = []
    rep, tr, _fresh = _run(preview_law_dir, 6000, sc=sc, raw=raw)
    assert rep["pass"], rep["failures"]
    assert rep["cffi_check"]["checked"] == 6000 and rep["cffi_check"]["bit_mismatches"] == 0
    assert rep["reference_check"]["violations"] == 0
    ahead = np.flatnonzero(raw[0][:, 8] != raw[0][:, 7])
    assert len(ahead) > 100 and raw[0][ahead[0], 8] > 0 == raw[0][ahead[0], 7]   # the slope ahead, first
    ref = simulate(sc)
    assert np.max(np.abs(tr["x"] - ref["x"][:6000])) < 1e-3


def test_firmware_runs_the_stateful_law_bit_exact(robust_law_dir):
    rep, tr, fresh = _run(robust_law_dir, 3000)
    assert rep["pass"], rep["failures"]
    assert fresh.tolist() == [0]                  # started afresh once, at the first step
    assert rep["cffi_check"]["checked"] == 3000 and rep["cffi_check"]["bit_mismatches"] == 0
    assert rep["reference_check"]["violations"] == 0
    ref = simulate(load_scenario("robust-stabilize"))
    assert np.max(np.abs(tr["x"] - ref["x"][:3000])) < 1e-3


def test_device_timeout_resets_the_law_and_the_harness_follows(robust_law_dir):
    """Our pause makes the device time out (safe state: law reset); the replay must reset at
    the same step, else the torques after it would not be bit-identical."""
    rep, _, fresh = _run(robust_law_dir, 600, wrap=lambda lk: StallingLink(lk, 300, PAUSE_S))
    assert rep["pass"], rep["failures"]
    assert rep["harness_stalls"] >= 1
    assert rep["cffi_check"]["bit_mismatches"] == 0
    # the device did reset in its safe state (its TORQUE says FRESH right after our pause)
    assert fresh[0] == 0 and 299 in fresh.tolist(), fresh


class _Stats:
    bit_mismatches = 0


def _resets(idx, fault, flags, events=()):
    """Runner._law_resets on a recorded run (no device needed)."""
    from types import SimpleNamespace

    r = Runner.__new__(Runner)
    r.ctl, r.stats, r._timeout_code = make_controller(ROBUST), _Stats(), 3
    seen = []
    r._event = lambda step, kind, text: seen.append((step, kind))
    tr = SimpleNamespace(events=list(events))
    mask = r._law_resets(tr, np.array(idx), np.array(fault), np.array(flags, dtype=np.uint8))
    return mask.tolist(), r.stats.bit_mismatches, seen


def test_replay_resets_where_the_device_says_and_only_where_that_is_explained():
    F = FLAG_FRESH
    # first step; after a faulted reply; after a missing reply; after a TIMEOUT STATUS at step 6
    mask, bad, _ = _resets([0, 1, 2, 3, 5, 6, 7], [0, 1, 0, 0, 0, 0, 0], [F, 0, F, 0, F, 0, F],
                           events=[(6, 1, 3, 0, 0.0)])
    assert mask == [True, False, True, False, True, False, True] and bad == 0
    # a FRESH nothing explains: the device reset on its own
    mask, bad, seen = _resets([0, 1, 2, 3], [0, 0, 0, 0], [F, 0, F, 0])
    assert bad == 1 and seen == [(2, "bit_mismatch")]
