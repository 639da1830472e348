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


def _run(law_dir: Path) -> subprocess.CompletedProcess:
    build(law_dir, sanitize=True)     # compile here, import in the preloaded child
    env = sanitizer_env()
    env["PYTHONPATH"] = str(ROOT)
    return subprocess.run([sys.executable, "-c", SCRIPT, str(law_dir)], env=env, capture_output=True,
                          text=True, timeout=300)


@pytest.mark.parametrize("arith", ["fixed", "float32"])
def test_law_under_sanitizers(tmp_path, arith):
    from codegen.generate import generate

    d = generate(load_config(), tmp_path / arith, arith, proto=False)
    r = _run(d)
    assert r.returncode == 0 and "SANITIZED-OK" in r.stdout, r.stderr[-3000:]


def test_stateful_law_under_sanitizers(tmp_path):
    """robust.toml: the observer's state carries across the rows of every batch above (random
    and edge inputs drive z into its clamps), plus resets in the middle."""
    from codegen.generate import generate
    from host.config import CONFIG_DIR

    d = generate(load_config(CONFIG_DIR / "robust.toml"), tmp_path / "robust", "fixed", proto=False)
    assert "UPRISE_LAW_STATEFUL" in (d / "uprise_law.h").read_text()
    r = _run(d)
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
