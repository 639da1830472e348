"""Generator: determinism, compile on gcc and arm-none-eabi-gcc, no float in the fixed law,
golden files, the CLI, other exponents."""
from __future__ import annotations

import json
import re
import shutil
import subprocess

import numpy as np
import pytest

from codegen import golden
from codegen.cli import main as cli_main
from codegen.generate import generate
from host.config import load_config

WARN = ["-std=c99", "-Wall", "-Wextra", "-Wconversion", "-Werror", "-O2"]
ARM = shutil.which("arm-none-eabi-gcc")
GCC = shutil.which("gcc")


def test_deterministic(tmp_path):
    cfg = load_config()
    for arith in ("fixed", "float32"):
        a = generate(cfg, tmp_path / f"a-{arith}", arith)
        b = generate(cfg, tmp_path / f"b-{arith}", arith)
        for p in sorted(a.iterdir()):
            assert p.read_bytes() == (b / p.name).read_bytes(), p.name


def test_header_contents(tmp_path):
    cfg = load_config()
    d = generate(cfg, tmp_path / "law")
    h = (d / "uprise_law.h").read_text()
    assert cfg.digest() in h
    man = json.loads((d / "manifest.json").read_text())
    for k, q in man["qformats"].items():
        assert re.search(rf"#define UPRISE_Q_{k.upper()} {q}\n", h)
    assert f"#define UPRISE_CONTROL_HZ {int(cfg.rate.control_hz)}u" in h
    assert f"#define UPRISE_TIMEOUT_TICKS {int(cfg.limits.timeout_ms * cfg.rate.control_hz / 1000)}u" in h
    fall = int(np.floor(cfg.envelope.theta * 2 ** man["qformats"]["theta"]))
    assert f"#define UPRISE_THETA_FALL {fall}" in h
    assert "#define UPRISE_TAU_LIMIT" in h
    c = (d / "uprise_law.c").read_text()
    assert "malloc" not in c and "math.h" not in c and "float" not in c and "double" not in c
    assert (d / "uprise_proto.h").exists() and (d / "uprise.dbc").exists()
    assert set(man["files"]) >= {"uprise_law.h", "uprise_law.c", "uprise_fix.h", "uprise_proto.h", "uprise.dbc"}
    assert man["error_bound_tau"] < 1e-3 and man["saturating_ops"] == []


@pytest.mark.skipif(GCC is None, reason="gcc not installed")
@pytest.mark.parametrize("arith", ["fixed", "float32"])
def test_compiles_host(tmp_path, arith):
    d = generate(load_config(), tmp_path / arith, arith)
    for extra in ([], ["-DUPRISE_LAW_PROBE"], ["-O0"], ["-Os"]):
        subprocess.run([GCC, *WARN, *extra, "-I", str(d), "-c", str(d / "uprise_law.c"), "-o", str(tmp_path / "x.o")],
                       check=True)


@pytest.mark.arm
@pytest.mark.skipif(ARM is None, reason="arm-none-eabi-gcc not installed (Debian gcc-arm-none-eabi)")
@pytest.mark.parametrize("arith", ["fixed", "float32"])
def test_compiles_arm_and_no_float(tmp_path, arith):
    from codegen.bench import compile_object, float_helper_refs, undefined_symbols

    d = generate(load_config(), tmp_path / arith, arith)
    for cpu in ("m3", "m4f"):
        obj = compile_object(d, cpu, tmp_path / f"{cpu}.o")
        if arith == "fixed":
            assert float_helper_refs(obj) == []
            assert undefined_symbols(obj) == []          # no libgcc/libc/libm at all
    if arith == "float32":
        assert float_helper_refs(tmp_path / "m3.o")    # the soft-float baseline does use them


def test_golden():
    d = golden.diff()
    assert not d, "generated C differs from tests/golden (review, then python3 -m codegen.golden --update):\n" + \
        "".join(d[:80])


def test_cli_errors(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text((load_config().source and open(load_config().source).read()).replace("p1 = 9", "p1 = 8"))
    assert cli_main(["generate", "--config", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "controller.p1" in err
    assert cli_main(["generate", "--config", str(tmp_path / "none.toml")]) == 2
    assert cli_main(["generate", "--out", str(tmp_path / "ok")]) == 0
    assert (tmp_path / "ok" / "uprise_law.c").exists()
    capsys.readouterr()
    # a bad build request is refused before anything is written
    assert cli_main(["build", "--target", "stm32", "--board", "f999", "--out", str(tmp_path / "b1")]) == 2
    assert capsys.readouterr().err == "codegen: error: unknown board 'f999': choose one of f405, f103, f100\n"
    assert not (tmp_path / "b1").exists()
    assert cli_main(["build", "--target", "host", "--board", "f405", "--out", str(tmp_path / "b2")]) == 2
    assert "only with --target stm32" in capsys.readouterr().err and not (tmp_path / "b2").exists()
    # an output folder that cannot be written: one line, no traceback
    (tmp_path / "file").write_text("x")
    for out in ("/proc/uprise-no-such-dir", str(tmp_path / "file")):
        assert cli_main(["generate", "--out", out]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"codegen: error: output folder {out}: cannot write") and err.count("\n") == 1


def test_cli_missing_arm_toolchain_names_the_packages(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("PATH", "/nonexistent")
    assert cli_main(["build", "--target", "stm32", "--out", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "gcc-arm-none-eabi libnewlib-arm-none-eabi" in err
    assert not (tmp_path / "b").exists()


@pytest.mark.skipif(GCC is None, reason="gcc not installed")
@pytest.mark.parametrize("pq", [(9, 5), (13, 9)])
def test_other_exponents(tmp_path, pq):
    """rho = 5/9 and 9/13 (q < p: the floored negative power and a separate |e|^rho)."""
    from codegen.claw import FLAG_ENVELOPE, load
    from host.controller import make_controller
    from codegen.bench import states

    p, q = pq
    cfg = load_config().replace(controller={"p1": p, "q1": q, "p2": p, "q2": q})
    law = load(cfg)
    phys = states(cfg, "random", 50_000, seed=2)
    raw = law.quantize(phys)
    tau, flags = law.step_batch(raw)
    want = make_controller(cfg, "tss").torque(*law.dequantize(raw).T)
    d = np.abs(law.dequantize_tau(tau) - want)
    print(f"\nrho = {q}/{p}: max |dtau| = {d.max():.3e} N m over 50000 random states (bound {law.error_bound:.2e})")
    assert not np.any(flags & FLAG_ENVELOPE)
    assert d.max() <= 1e-3


@pytest.mark.skipif(GCC is None, reason="gcc not installed")
def test_symmetric_rounding_is_exactly_odd(tmp_path):
    from codegen.claw import load

    d = generate(load_config(), tmp_path / "sym", rounding="symmetric", proto=False)
    law = load(d)
    rng = np.random.default_rng(4)
    from codegen.bench import states
    raw = law.quantize(states(load_config(), "random", 20_000, seed=9))
    raw[::3, 7] = 0
    t1, _ = law.step_batch(raw)
    t2, _ = law.step_batch(-raw)
    assert np.array_equal(t1, -t2)
    del rng
