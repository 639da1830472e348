"""The generated C law (through codegen.claw) against the float64 reference and its contract."""
from __future__ import annotations

import shutil

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from codegen.bench import states
from codegen.claw import FLAG_ENVELOPE, FLAG_OVERFLOW, FLAG_REJECTED, FLAG_SATURATED, ORDER, load, quantize
from host.config import load_config
from host.controller import make_controller

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc not installed")
TOL = 1e-3   # N m, acceptance
INT32_MIN, INT32_MAX = -(1 << 31), (1 << 31) - 1


@pytest.fixture(scope="module")
def cfg():
    return load_config()


@pytest.fixture(scope="module")
def law(cfg):
    return load(cfg, "fixed")


@pytest.fixture(scope="module")
def law32(cfg):
    return load(cfg, "float32")


@pytest.fixture(scope="module")
def ref(cfg):
    return make_controller(cfg, "tss")


@pytest.fixture(scope="module", params=["paper", "preview"])
def pure(request, cfg):
    """(law, reference, inputs the law reads) of a pure law: the shipped one, and the same with a
    slope preview (law.preview = 0.3 s: theta_d from phi_ahead, which it then also checks)."""
    from codegen.numeric import law_reads

    c = cfg if request.param == "paper" else cfg.replace(law={"preview": 0.3})
    return load(c, "fixed"), make_controller(c, "tss"), law_reads(c)


def _compare(law, ref, phys):
    raw = law.quantize(phys)
    tau, flags = law.step_batch(raw)
    want = ref.torque(*law.dequantize(raw).T)
    return raw, tau, flags, np.abs(law.dequantize_tau(tau) - want), want


def test_random_envelope_states(law, ref, cfg):
    phys = states(cfg, "random", 200_000, seed=7)
    raw, tau, flags, d, want = _compare(law, ref, phys)
    assert not np.any(flags & (FLAG_ENVELOPE | FLAG_REJECTED | FLAG_OVERFLOW))
    worst = float(d.max())
    print(f"\nfixed-point C vs float64 reference, 200000 random envelope states: max |dtau| = {worst:.3e} N m "
          f"(proven bound {law.error_bound:.2e})")
    assert worst <= TOL
    assert worst <= law.error_bound          # the static bound holds on every sample
    # SATURATED exactly when the reference clips (away from the limit by more than the bound)
    lim = cfg.limits.torque
    # the largest limit a configuration may have (host.config.MAX_TORQUE): unclipped as far as "> lim" goes
    unclipped = make_controller(cfg.replace(limits={"torque": 1e4}), "tss").torque(*law.dequantize(raw).T)
    clear = np.abs(np.abs(unclipped) - lim) > 2 * law.error_bound
    assert np.array_equal((flags[clear] & FLAG_SATURATED) != 0, np.abs(unclipped[clear]) > lim)
    assert np.all(np.abs(tau) <= law.tau_limit_raw)


@pytest.mark.parametrize("scenario", ["paper-stabilize", "paper-terrain"])
def test_scenario_states(law, law32, ref, cfg, scenario):
    phys = states(cfg, scenario, 1_000_000)
    _raw, _tau, flags, d, _ = _compare(law, ref, phys)
    assert not np.any(flags & (FLAG_ENVELOPE | FLAG_REJECTED | FLAG_OVERFLOW))
    _r, _t, _f, d32, _ = _compare(law32, ref, phys)
    print(f"\n{scenario}: {len(phys)} states, max |dtau| fixed {d.max():.3e} N m, float32 {d32.max():.3e} N m")
    assert d.max() <= TOL
    assert d32.max() <= TOL


def test_float32_variant_random(law32, ref, cfg):
    phys = states(cfg, "random", 100_000, seed=3)
    _raw, _tau, flags, d, _ = _compare(law32, ref, phys)
    print(f"\nfloat32 C vs float64 reference, 100000 random states: max |dtau| = {d.max():.3e} N m")
    assert d.max() <= TOL


def test_fixed_and_float_agree_on_flags(law, law32, cfg):
    phys = states(cfg, "random", 20_000, seed=5) * 1.3        # some outside the envelope
    raw = law.quantize(phys)
    _t1, f1 = law.step_batch(raw)
    _t2, f2 = law32.step_batch(raw)
    assert np.array_equal(f1 & (FLAG_ENVELOPE | FLAG_REJECTED), f2 & (FLAG_ENVELOPE | FLAG_REJECTED))


def test_step_and_batch_agree(law, cfg):
    raw = law.quantize(states(cfg, "random", 50, seed=11))
    tau, flags = law.step_batch(raw)
    for i, r in enumerate(raw):
        assert law.step([int(v) for v in r]) == (int(tau[i]), int(flags[i]))
        assert law.step(dict(zip(ORDER, (int(v) for v in r)))) == (int(tau[i]), int(flags[i]))


def test_quantize_rounding():
    q = np.array([0, 1, 2, 3, 4, 5, 6, 7])
    v = np.array([0.5, -0.25, 0.125, 1.0 / 16, -1.5, 1e12, -1e12, 0.0])
    r = quantize(v, q)
    assert list(r[:5]) == [1, -1, 1, 1, -24]                   # half away from zero
    assert r[5] == INT32_MAX and r[6] == -INT32_MAX


# ---- properties --------------------------------------------------------------------------

def _env_strategy(law, frac=1.0):
    e = law.envelope_raw
    return st.tuples(*[st.integers(-int(e[n] * frac), int(e[n] * frac)) for n in ORDER])


def _inside(law, r):
    return abs(r[0] - r[4]) <= law.envelope_raw["x_err"]


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_odd_symmetry(pure, data):
    """Negating every input (phi, phi_ahead included) negates the exact law; on flat ground phi =
    phi_ahead = 0 too. The C law is odd up to its rounding: |tau(-u) + tau(u)| <= 2 * error bound."""
    law = pure[0]
    r = list(data.draw(_env_strategy(law)))
    if data.draw(st.booleans()):
        r[7] = r[8] = 0
    t1, f1 = law.step(r)
    t2, f2 = law.step([-v for v in r])
    assert f1 == f2
    tol = 2 * law.error_bound * 2.0 ** law.q_tau + 2
    assert abs(t1 + t2) <= tol


@settings(max_examples=300, deadline=None)
@given(r=st.lists(st.integers(INT32_MIN, INT32_MAX), min_size=9, max_size=9))
def test_any_input_is_safe(pure, r):
    """Arbitrary raw ints: never a wrap, the documented flags, tau 0 outside the envelope (of the
    inputs the law reads: phi_ahead only with a preview)."""
    law, _ref, reads = pure
    tau, flags = law.step(r)
    e = law.envelope_raw
    read = [(v, e[n]) for v, n in zip(r, ORDER) if n in reads]
    rejected = any(v == INT32_MIN for v, _lim in read)
    outside = rejected or any(abs(v) > lim for v, lim in read) or abs(r[0] - r[4]) > e["x_err"]
    assert bool(flags & FLAG_REJECTED) == rejected
    assert bool(flags & FLAG_ENVELOPE) == outside
    assert not flags & FLAG_OVERFLOW
    if outside:
        assert tau == 0 and not flags & FLAG_SATURATED
    assert abs(tau) <= law.tau_limit_raw
    if flags & FLAG_SATURATED:
        assert abs(tau) == law.tau_limit_raw


@settings(max_examples=300, deadline=None)
@given(data=st.data())
def test_saturation_never_wraps(pure, data):
    """Inside the envelope the sign of tau is the reference's whenever |tau_ref| is clear of 0."""
    law, ref, _reads = pure
    r = list(data.draw(_env_strategy(law)))
    if not _inside(law, r):
        r[4] = r[0]
    tau, flags = law.step(r)
    want = ref.torque(*law.dequantize(np.array(r)))
    got = law.dequantize_tau(tau)
    assert abs(got - want) <= law.error_bound + 1e-9
    if flags & FLAG_SATURATED:
        assert np.sign(got) == np.sign(want) and abs(want) >= law.tau_limit_raw * 2.0 ** -law.q_tau - law.error_bound


def test_envelope_edges(pure):
    law, ref, reads = pure
    e = law.envelope_raw
    base = [0] * len(ORDER)
    for i, n in enumerate(ORDER):
        for v, inside in ((e[n], True), (-e[n], True), (e[n] + 1, n not in reads), (-e[n] - 1, n not in reads)):
            r = list(base)
            r[i] = v
            if n == "x":
                r[4] = v if abs(v) <= e["x"] else 0
            if n == "x_d":
                r[0] = v if abs(v) <= e["x"] else 0
            tau, flags = law.step(r)
            assert bool(flags & FLAG_ENVELOPE) == (not inside), (n, v)
            if inside and abs(v) <= e[n]:
                assert abs(law.dequantize_tau(tau) - ref.torque(*law.dequantize(np.array(r)))) <= TOL
    # |x - x_d| just inside / outside
    rest = [0] * (len(ORDER) - 1)
    assert law.step([e["x_err"], *rest])[1] & FLAG_ENVELOPE == 0
    assert law.step([e["x_err"] + 1, *rest])[1] & FLAG_ENVELOPE
    assert law.step([INT32_MIN, *rest]) == (0, FLAG_ENVELOPE | FLAG_REJECTED)
    # phi_ahead = "no value" is refused by a law that reads it, ignored by one that does not
    flags = law.step([*rest, INT32_MIN])[1]
    assert flags == ((FLAG_ENVELOPE | FLAG_REJECTED) if "phi_ahead" in reads else flags & FLAG_SATURATED)


# ---- the approximations, densely against numpy (through the C probes) ----------------------

def test_approximations_dense(law):
    man = law.manifest
    ap = man["approximations"]
    for p in man["probes"]:
        qi, qo = p["q_in"], p["q_out"]
        if p["kind"] == "pow":
            a = ap[p["name"]]
            gam = a["gamma_value"]
            lo, hi = a["raw_min"], a["raw_max"]
            x = np.unique(np.concatenate([np.geomspace(lo, hi, 200_000).astype(np.int64),
                                          np.arange(lo, lo + 2000)]))
            x = x[(x >= lo) & (x <= min(hi, INT32_MAX))]
            y = law.probe(p["index"], x) / 2.0 ** qo
            want = (x / 2.0 ** qi) ** gam
            err = np.abs(y - want)
            print(f"\n{p['name']}: |u|^{a['gamma']} over {len(x)} points: max error {err.max():.2e} "
                  f"(stated {a['max_abs_error']:.2e})")
            assert err.max() <= a["max_abs_error"]
        elif p["kind"] == "tanh":
            x = np.linspace(-(1 << 31) + 1, (1 << 31) - 1, 400_001).astype(np.int64)
            x = np.concatenate([x, np.arange(-5000, 5000)])
            y = law.probe(p["index"], x) / 2.0 ** qo
            err = np.abs(y - np.tanh(x / 2.0 ** qi))
            print(f"\ntanh over {len(x)} points: max error {err.max():.2e} (stated {ap['tanh']['max_error']:.2e})")
            assert err.max() <= ap["tanh"]["max_error"]
            assert np.array_equal(law.probe(p["index"], -x), -law.probe(p["index"], x))   # exactly odd
        elif p["kind"] == "recip":
            from codegen.generate import design
            r = design(load_config()).recip
            x = np.linspace(r.raw_min, r.raw_max, 300_001).astype(np.int64)
            y = law.probe(p["index"], x) / 2.0 ** qo
            rel = np.abs(y * (x / 2.0 ** qi) - 1)
            print(f"\n1/D over {len(x)} points: max relative error {rel.max():.2e} (stated {ap['recip']['relative_error']:.2e})")
            assert rel.max() <= ap["recip"]["relative_error"]
