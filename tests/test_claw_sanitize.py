"""The host-law checks under -fsanitize=undefined,address (-fno-sanitize-recover): run in a
subprocess with libasan preloaded. Also proves the harness catches an injected UB."""
from __future__ import annotations

import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from codegen.claw import build, sanitizer_env
from host.config import load_config

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc not installed")

SCRIPT = textwrap.dedent("""
    import sys, numpy as np
    from codegen.claw import Law, build
    from host.config import load_config
    from codegen.bench import states
    law_dir = sys.argv[1]
    from pathlib import Path
    law = Law(build(law_dir, sanitize=True), Path(law_dir))
    cfg = load_config()
    rng = np.random.default_rng(0)
    raw = law.quantize(states(cfg, "random", 20000, seed=1))
    law.step_batch(raw)
    law.step_batch(law.quantize(states(cfg, "random", 20000, seed=2) * 1.5))
    law.step_batch(rng.integers(-2**31, 2**31, size=(20000, 9)).astype(np.int32))
    edge = np.array([-2**31, -2**31 + 1, -1, 0, 1, 2**31 - 1], dtype=np.int64)
    law.step_batch(rng.choice(edge, size=(20000, 9)).astype(np.int32))
    if law.stateful:
        law.step_batch(raw, rng.random(20000) < 0.01)
    for p in law.manifest["probes"]:
        a = law.manifest["approximations"].get(p["name"], {})
        lo, hi = a.get("raw_min", 0), a.get("raw_max", 2**31 - 1)
        if p["kind"] == "recip" and "raw_min" not in a:
            from codegen.generate import design
            r = design(cfg).recip
            lo, hi = r.raw_min, r.raw_max
        if p["kind"] == "tanh":
            lo = -2**31 + 1
        law.probe(p["index"], np.linspace(lo, hi, 50001).astype(np.int64))
    print("SANITIZED-OK")
""")


# A stateful law against the float law, in the sanitized build: robust-stabilize's inputs, each
# step's torque from the C law's own state (torque and tilt observers) within the proven bound.
STATEFUL_SCRIPT = textwrap.dedent("""
    import sys, numpy as np
    from pathlib import Path
    from codegen.claw import Law, build
    from host.config import load_config
    from host.controller import make_controller
    from host.scenario import load_scenario
    from host.sim import simulate
    law_dir, cfg_path = sys.argv[1], sys.argv[2]
    law = Law(build(law_dir, sanitize=True), Path(law_dir))
    cfg = load_config(cfg_path)
    tr = simulate(load_scenario("robust-stabilize", config=cfg))
    cols = [tr[c] for c in ("x", "xdot", "theta_meas", "thetadot", "x_d", "xdot_d", "xddot_d", "phi", "phi")]  # no preview: phi_ahead = phi
    raw = law.quantize(np.stack(cols, 1))
    tau, _flags, z, valid = law.step_batch(raw, state=True)
    ref = make_controller(cfg).scalar
    err = max(abs(law.dequantize_tau(int(t)) - ref.torque_from(law.state_value(zz, v), *p))
              for t, zz, v, p in zip(tau, z, valid, law.dequantize(raw)))
    assert law.tilt and err <= law.error_bound, (err, law.error_bound)
    print("SANITIZED-OK", err)
""")


def _run(law_dir: Path, script: str = SCRIPT, *args: str) -> subprocess.CompletedProcess:
    build(law_dir, sanitize=True)     # compile here, import in the preloaded child
    env = sanitizer_env()
    env["PYTHONPATH"] = str(ROOT)
    return subprocess.run([sys.executable, "-c", script, str(law_dir), *args], env=env, capture_output=True,
                          text=True, timeout=300)


@pytest.mark.parametrize("arith", ["fixed", "float32"])
def test_law_under_sanitizers(tmp_path, arith):
    from codegen.generate import generate

    d = generate(load_config(), tmp_path / arith, arith, proto=False)
    r = _run(d)
    assert r.returncode == 0 and "SANITIZED-OK" in r.stdout, r.stderr[-3000:]


def test_stateful_law_under_sanitizers(tmp_path):
    """robust.toml: the observers' state carries across the rows of every batch above (random
    and edge inputs drive z and z2 into their clamps), plus resets in the middle; then the
    sanitized law against the float law from its own state."""
    from codegen.generate import generate
    from host.config import CONFIG_DIR

    d = generate(load_config(CONFIG_DIR / "robust.toml"), tmp_path / "robust", "fixed", proto=False)
    assert "UPRISE_LAW_STATEFUL" in (d / "uprise_law.h").read_text()
    assert "UPRISE_LAW_STATE_WORDS 2" in (d / "uprise_law.h").read_text()      # z and the tilt observer's z2
    r = _run(d)
    assert r.returncode == 0 and "SANITIZED-OK" in r.stdout, r.stderr[-3000:]
    r = _run(d, STATEFUL_SCRIPT, str(CONFIG_DIR / "robust.toml"))
    assert r.returncode == 0 and "SANITIZED-OK" in r.stdout, r.stderr[-3000:]


def test_sanitizer_catches_injected_ub(tmp_path):
    """Scratch experiment kept as a test: a signed overflow put into the law must abort the run."""
    from codegen.generate import generate

    d = generate(load_config(), tmp_path / "ub", "fixed", proto=False)
    c = (d / "uprise_law.c").read_text()
    needle = "const int32_t e2 = in->xdot - in->xdot_d;"
    assert needle in c
    (d / "uprise_law.c").write_text(c.replace(needle, "const int32_t e2 = (in->xdot - in->xdot_d) * 4096;"))
    r = _run(d)
    assert r.returncode != 0 and "runtime error" in r.stderr, (r.returncode, r.stderr[-2000:])
