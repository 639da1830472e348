"""Error-budget synthesis, the proof by subdivision and the targeted worst-case search.

The heavy versions are the benchmark's (python -m codegen.pareto); here they are bounded:
a quick search, one budget (1e-3 N m, the issue's target) synthesised once per module.
"""
from __future__ import annotations

import re
import shutil

import numpy as np
import pytest

from codegen.cli import main as cli_main
from codegen.generate import generate
from codegen.numeric import WIRE, Plan, build_law
from codegen.proof import Replay, prove
from codegen.search import worst_case
from codegen.claw import FLAG_ENVELOPE, load
from host.config import load_config
from host.controller import make_controller
from host.errors import ConfigError

pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc not installed")
ARM = shutil.which("arm-none-eabi-gcc")
QUICK = dict(n_phi=24, n_random=1000, refine=4, iters=30)
TODAY_BOUND = 8.1e-5      # the interval pass's bound before issue 14 (default plan)
TODAY_WORST = 1.29e-5     # the worst error found for that law (issue 9)


@pytest.fixture(scope="module")
def cfg():
    return load_config()


@pytest.fixture(scope="module")
def law(cfg):
    return load(cfg)


@pytest.fixture(scope="module")
def budget_law(cfg, tmp_path_factory):
    """The law synthesised for 1e-3 N m through the CLI (the configuration key is tested below)."""
    out = tmp_path_factory.mktemp("e1e-3")
    assert cli_main(["generate", "--tau-error", "1e-3", "--out", str(out)]) == 0
    return load(out)


def test_default_at_least_as_precise_as_before(law):
    assert law.error_bound <= TODAY_BOUND
    assert law.manifest["error_bound_tau"] <= law.manifest["error_bound_interval"]
    assert law.manifest["plan"] == Plan().as_dict()


def test_worst_found_within_bound_and_tight(law, cfg):
    """The targeted search never beats the proof, and finds at least a third of it."""
    w = worst_case(law, cfg, **QUICK)
    print(f"\ndefault law: worst found {w.err:.3e} at {w.raw}, bound {law.error_bound:.3e}, "
          f"ratio {law.error_bound / w.err:.2f}")
    assert w.err <= law.error_bound
    assert law.error_bound / w.err <= 3.0
    # it beats uniform sampling of the same size
    from codegen.bench import states

    phys = states(cfg, "random", w.evaluated // 4, seed=9)
    raw = law.quantize(phys)
    tau, _ = law.step_batch(raw)
    uni = np.max(np.abs(law.dequantize_tau(tau) - make_controller(cfg, "tss").torque(*law.dequantize(raw).T)))
    assert w.err > uni


def test_issue_worst_state(law, cfg):
    """The worst case quoted in issue 9 (e3 ~ 0, |thetadot| = 8, phi at the edge)."""
    r = np.array([[0, 0, 230083925, -536870912, 0, 0, 0, 751619276, 751619276]])
    tau, flags = law.step_batch(r)
    want = make_controller(cfg, "tss").torque(*law.dequantize(r).T)
    assert flags[0] == 0
    assert abs(law.dequantize_tau(tau)[0] - want[0]) <= law.error_bound


def test_replay_bounds_every_point(law, cfg):
    """Soundness of the replay: over a point box (the exact quantised state) its bound is
    at least the error the C law makes there, at random states and at the worst found."""
    from codegen.bench import states

    d = build_law(cfg, plan=Plan(**law.manifest["plan"]))
    rp = Replay(d)
    raw = law.quantize(states(cfg, "random", 150, seed=21))
    w = worst_case(law, cfg, n_phi=8, n_random=100, refine=2, iters=10)
    raw = np.concatenate([raw, np.array([w.raw])])
    tau, _ = law.step_batch(raw)
    phys = law.dequantize(raw)
    err = np.abs(law.dequantize_tau(tau) - make_controller(cfg, "tss").torque(*phys.T))
    v = dict(zip(WIRE, phys.T))
    pts = {"e1": v["x"] - v["x_d"], "e2": v["xdot"] - v["xdot_d"], "th": v["theta"], "e4": v["thetadot"],
           "ph": v["phi"], "xdd": v["xddot_d"]}
    for i in range(len(raw)):
        box = {k: (float(a[i]), float(a[i])) for k, a in pts.items()}
        assert err[i] <= rp.tau_bound(box), (i, raw[i].tolist())


def test_proof_refines_and_covers(cfg):
    d = build_law(cfg)
    p = prove(d, 40)
    assert p.bound <= p.whole <= d.err_bound * 1.01
    assert p.boxes == 40


def test_budget_1e3_under_sanitizers(budget_law):
    """The budget law's C (truncating products, the no-Newton reciprocal, the one-smull pow
    tables) under -fsanitize=undefined,address, as tests/test_claw_sanitize.py runs the default."""
    from test_claw_sanitize import _run

    r = _run(budget_law.law_dir)
    assert r.returncode == 0 and "SANITIZED-OK" in r.stdout, r.stderr[-3000:]


def test_budget_1e3(budget_law, cfg):
    """1e-3 N m: proven, and the targeted search stays below the proof, tightness <= 3."""
    b = budget_law.error_bound
    w = worst_case(budget_law, cfg, **QUICK)
    print(f"\n1e-3 law: bound {b:.3e}, worst found {w.err:.3e}, ratio {b / w.err:.2f}; "
          f"plan {budget_law.manifest['plan']}")
    assert b <= 1e-3
    assert w.err <= b
    assert b / w.err <= 3.0


@pytest.mark.arm
@pytest.mark.skipif(ARM is None, reason="arm-none-eabi-gcc not installed (Debian gcc-arm-none-eabi)")
def test_budget_1e3_instructions(budget_law, law, cfg, tmp_path):
    """Instruction counts (deterministic: unicorn, not time): <= 300 on M3 at 1e-3 N m, fewer
    than the float32 law on the M4F FPU; the default <= 400; the estimate within 10 %."""
    from codegen.bench import count, states
    from codegen.synth import estimate

    raw = budget_law.quantize(states(cfg, "random", 40, seed=4))
    m3 = count(budget_law.law_dir, "m3", raw, tmp_path)["mean"]
    m4 = count(budget_law.law_dir, "m4f", raw, tmp_path)["mean"]
    f32 = count(generate(cfg, tmp_path / "f32", "float32", proto=False), "m4f", raw, tmp_path)["mean"]
    dm3 = count(law.law_dir, "m3", raw, tmp_path)["mean"]
    print(f"\ninstructions: 1e-3 M3 {m3:.1f}, M4F {m4:.1f}; float32 M4F FPU {f32:.1f}; default M3 {dm3:.1f}")
    assert m3 <= 300
    assert m4 < f32
    assert dm3 <= 400
    est = estimate(build_law(cfg, plan=Plan(**budget_law.manifest["plan"])))
    assert abs(est - m3) <= 0.1 * m3


@pytest.mark.slow
def test_budget_1e3_closed_loop(budget_law, cfg):
    from codegen.pareto import closed_loop
    from host.scenario import load_scenario

    for name in ("paper-stabilize", "paper-terrain"):
        dx, dth = closed_loop(load_scenario(name), budget_law)
        print(f"\n1e-3 law in the loop, {name}: max |dx| {dx:.2e} m, max |dtheta| {dth:.2e} rad")
        assert dx <= 1e-3 and dth <= 1e-3


def test_config_key_selects_the_plan(cfg):
    c2 = cfg.replace(codegen={"tau_error": 1e-3})
    assert c2.digest() != cfg.digest()
    assert cfg.replace(codegen={"tau_error": None}).digest() == cfg.digest()
    from codegen.generate import choose

    plan, bound = choose(c2)
    assert plan is not None and bound <= 1e-3


@pytest.mark.parametrize("value", ["-1", "0", "nan", "abc", "1e9"])
def test_cli_bad_tau_error(tmp_path, capsys, value):
    assert cli_main(["generate", "--tau-error", value, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--tau-error" in err
    assert not (tmp_path / "o").exists()


def test_cli_tau_error_needs_fixed(tmp_path, capsys):
    assert cli_main(["generate", "--tau-error", "1e-3", "--arith", "float32", "--out", str(tmp_path / "o")]) == 2
    assert "only with --arith fixed" in capsys.readouterr().err


def test_cli_unreachable_budget(tmp_path, capsys):
    assert cli_main(["generate", "--tau-error", "1e-9", "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no plan reaches" in err


@pytest.mark.parametrize("section, msg", [
    ({"tau_error": "x"}, "codegen.tau_error: must be a number"),
    ({"tau_error": -1.0}, "codegen.tau_error: must be a number"),
    ({"tau_error": True}, "codegen.tau_error: must be a number"),
    ({"budget": 1.0}, "codegen.budget: unknown field"),
    ("1e-3", "codegen: must be a table"),
])
def test_config_bad_codegen_section(tmp_path, section, msg):
    import tomllib

    from host.config import DEFAULT_CONFIG, from_mapping

    raw = tomllib.loads(DEFAULT_CONFIG.read_text())
    raw["codegen"] = section
    with pytest.raises(ConfigError, match=re.escape(msg)):
        from_mapping(raw)


def test_envelope_edges_inclusive(law):
    """phi = +-0.35 rad (the envelope's edge) quantises to the raw limit and is accepted."""
    q = law.quantize(np.array([[0, 0, 0, 0, 0, 0, 0, 0.35, 0.35], [0, 0, 0, 0, 0, 0, 0, -0.35, -0.35]]))
    _tau, flags = law.step_batch(q)
    assert not np.any(flags & FLAG_ENVELOPE)
    assert q[0, 7] == law.envelope_raw["phi"]


def test_comments_agree_with_signal_table(law):
    """Every inline comment of the C carries the same Q, interval and error as the header's
    signal table (one source: the node's final numbers)."""
    text = (law.law_dir / "uprise_law.c").read_text()
    table = {m.group(1): m.group(2) for m in re.finditer(r"^ \*   (\w+)\s+Q(\d+)\s+\[", text, re.M)}
    stmts = re.findall(r"const int32_t (\w+) = .*\[([-+\d.e]+), ([-+\d.e]+)\] \+-([\d.e+-]+) Q(\d+) \*/", text)
    assert len(stmts) > 40
    rows = {m.group(1): m.groups()[1:] for m in
            re.finditer(r"^ \*   (\w+)\s+Q(\d+)\s+\[([-+\d.e]+), ([-+\d.e]+)\]\s+\+-([\d.e+-]+)", text, re.M)}
    for name, lo, hi, err, q in stmts:
        assert table[name] == q, name
        tq, tlo, thi, terr = rows[name]
        assert (float(lo), float(hi), float(err)) == (float(tlo), float(thi), float(terr)), name
    assert "|e3|" in text and "m2 = (e3 < 0" in text


@pytest.mark.parametrize("pq", [(9, 5), (13, 9)])
def test_other_exponents_worst_within_bound(pq):
    """rho < 1 (the floored negative power, the sign of sig(e)^rho): the targeted search stays
    within the proof."""
    p, q = pq
    c = load_config().replace(controller={"p1": p, "q1": q, "p2": p, "q2": q})
    lw = load(c)
    w = worst_case(lw, c, **QUICK)
    print(f"\nrho = {q}/{p}: worst found {w.err:.3e}, bound {lw.error_bound:.3e}, ratio {lw.error_bound / w.err:.2f}")
    assert w.err <= lw.error_bound


def test_budget_5e3(cfg, tmp_path):
    """The loosest budget of the Pareto table: proven, and tight by the targeted search."""
    from codegen.synth import synthesize

    c = synthesize(cfg, 5e-3)
    lw = load(generate(cfg, tmp_path / "e5e-3", "fixed", proto=False, plan=c.plan))
    w = worst_case(lw, cfg, **QUICK)
    print(f"\n5e-3 law: bound {lw.error_bound:.3e}, worst found {w.err:.3e}, ratio {lw.error_bound / w.err:.2f}")
    assert lw.error_bound <= 5e-3
    assert w.err <= lw.error_bound <= 3.0 * w.err
