"""issue 11: every bad input is one line (exit 2) and leaves nothing behind; a plant that leaves
the model's domain ends the run with a clear result (exit 1), not a traceback."""
import json
import os
import subprocess
import sys
import tomllib
import warnings

import pytest

from host.config import DEFAULT_CONFIG, from_mapping, load_config
from host.errors import ConfigError, InputWarning, UserError
from host.scenario import MAX_STEPS, SCENARIO_DIR, from_mapping as scenario_from_mapping

BASE = tomllib.loads(DEFAULT_CONFIG.read_text())


def _cfg(section, field, value):
    raw = {k: dict(v) for k, v in BASE.items()}
    raw[section][field] = value
    return raw


@pytest.mark.parametrize("section,field,value,message", [
    ("limits", "timeout_ms", 0.3, r"^limits\.timeout_ms: at least one control period \(1 ms\)"),
    ("limits", "timeout_ms", 1e9, r"^limits\.timeout_ms: at most 10000 ms"),
    ("limits", "torque", 1e6, r"^limits\.torque: at most 10000 N m, got 1000000\.0$"),
    ("envelope", "xdot", 1e-12, r"^envelope\.xdot: at least 3\.05e-05"),
    ("envelope", "x", 1e12, r"^envelope\.x: at most 100000, got"),
    ("envelope", "x_err", 600.0, r"^envelope\.x_err: must not exceed envelope\.x = 512\.0"),
])
def test_semantic_config_errors(section, field, value, message):
    with pytest.raises(ConfigError, match=message) as err:
        from_mapping(_cfg(section, field, value))
    assert "\n" not in str(err.value)


@pytest.mark.parametrize("section,field,value,name", [
    ("limits", "timeout_ms", 2.5, "limits.timeout_ms"),         # rounds up to 3 ticks
    ("limits", "timeout_ms", 2000.0, "limits.timeout_ms"),      # legal, but the drive keeps torque 2 s
    ("envelope", "xdot", 0.01, "envelope.xdot"),
    ("plant", "g", 98.1, "plant.g"),
])
def test_suspicious_config_warns_naming_the_field(section, field, value, name):
    with pytest.warns(InputWarning) as rec:
        from_mapping(_cfg(section, field, value))
    assert any(str(w.message).startswith(name + ":") and "\n" not in str(w.message) for w in rec)


def test_paper_config_and_scenarios_give_no_warning():
    from host.scenario import available, load_scenario

    with warnings.catch_warnings():
        warnings.simplefilter("error", InputWarning)
        load_config()
        for name in available():
            load_scenario(name)


def _sc(name="paper-stabilize"):
    return tomllib.loads((SCENARIO_DIR / f"{name}.toml").read_text())


@pytest.mark.parametrize("patch,message", [
    (lambda r: r["terrain"].update(segments=[{"slope_deg": float("nan")}]), r"terrain\.segments\[0\]\.slope_deg: must be a finite number, got nan"),
    (lambda r: r["terrain"].update(segments=[{"until": float("inf"), "slope_deg": 0.0}, {"slope_deg": 0.0}]), r"segments\[0\]\.until: must be a finite"),
    (lambda r: r["initial"].update(theta=5.0), r"initial\.theta: \|5\| is beyond envelope\.theta = 1 \(the fall angle"),
    (lambda r: r["initial"].update(xdot=9.0), r"initial\.xdot: \|9\| is beyond envelope\.xdot"),
    (lambda r: r["reference"].update(x=1.0e9), r"reference\.x: \|1e\+09\| m is beyond envelope\.x = 512 m"),
    (lambda r: r.update(duration=1.0e6), r"duration: 1e\+06 s is 1,000,000,000 control steps at 1000 Hz; the limit is 2,000,000"),
    (lambda r: r.update(duration=1e-5), r"duration: 1e-05 s is shorter than one control period"),
    (lambda r: r["disturbance"][0].update(t_start=-1.0), r"disturbance\[0\]\.t_start: must be >= 0"),
])
def test_semantic_scenario_errors(patch, message):
    raw = _sc()
    patch(raw)
    with pytest.raises(UserError, match=message) as err:
        scenario_from_mapping(raw, name="s")
    assert "\n" not in str(err.value)


def test_velocity_profile_beyond_envelope():
    raw = _sc("paper-terrain")
    raw["reference"]["v_max"] = 9.0
    with pytest.raises(UserError, match=r"reference\.v_max: 9 m/s is beyond envelope\.xdot"):
        scenario_from_mapping(raw, name="s")
    raw = _sc("paper-terrain")
    raw["reference"]["distance"] = 1000.0
    with pytest.raises(UserError, match=r"reference\.distance: 1000 m from x = 0 m leaves envelope\.x"):
        scenario_from_mapping(raw, name="s")


def test_huge_disturbance_warns():
    raw = _sc()
    raw["disturbance"][0]["torque"] = 1e9
    with pytest.warns(InputWarning, match=r"disturbance\[0\]\.torque: 1e\+09 N m is more than 10x limits\.torque"):
        scenario_from_mapping(raw, name="s")


def test_duration_guard_under_a_memory_limit(tmp_path):
    """duration = 1e6 s is refused while loading, so even under a 1.5 GiB address-space limit it is
    the one-line error, not a numpy MemoryError (the trace was allocated up front: 7.45 GiB)."""
    import resource

    sc = tmp_path / "long.toml"
    sc.write_text((SCENARIO_DIR / "paper-stabilize.toml").read_text().replace("duration = 10.0", "duration = 1.0e6"))
    assert "duration = 1.0e6" in sc.read_text()

    def limit():
        resource.setrlimit(resource.RLIMIT_AS, (3 << 29, 3 << 29))

    r = subprocess.run([sys.executable, "-m", "hil.cli", "sim", str(sc), "--quiet"], capture_output=True, text=True,
                       timeout=120, preexec_fn=limit)
    assert r.returncode == 2, r.stderr[-2000:]
    assert r.stderr == (f"hil: error: long: duration: 1e+06 s is 1,000,000,000 control steps at 1000 Hz; the limit "
                        f"is {MAX_STEPS:,} (about 0.5 kB of trace per step)\n")


DIVERGING = """config = "paper"
duration = 3.0
[initial]
theta = 0.2
[terrain]
segments = [{slope_deg = 10}]
[reference]
kind = "step"
x = 1.0
[[disturbance]]
t_start = 1.0
t_end = 1.5
torque = 1.0e9
"""


def _hil(*argv, cwd=None):
    return subprocess.run([sys.executable, "-m", "hil.cli", *argv], capture_output=True, text=True, timeout=120,
                          cwd=cwd)


def test_sim_of_a_falling_plant_is_a_result_not_a_traceback(tmp_path):
    sc = tmp_path / "div.toml"
    sc.write_text(DIVERGING)
    js = tmp_path / "r.json"
    r = _hil("sim", str(sc), "--quiet", "--json", str(js))
    assert r.returncode == 1, r.stderr
    assert "Traceback" not in r.stderr
    assert r.stderr.strip().startswith("hil: warning: div: disturbance[0].torque") and r.stderr.count("\n") == 1
    line = r.stdout.strip()
    assert line.startswith("div [tss]: fell at t = 1.0") and line.endswith("FAIL") and "\n" not in line
    rep = json.loads(js.read_text())
    assert rep["pass"] is False and rep["ended"].startswith("fell at t = 1.0")


def test_run_reference_of_a_falling_plant_fails_cleanly(tmp_path):
    sc = tmp_path / "div.toml"
    sc.write_text(DIVERGING)
    js = tmp_path / "r.json"
    r = _hil("run", str(sc), "--dut", "reference", "--json", str(js))
    assert r.returncode == 1 and "Traceback" not in r.stderr
    rep = json.loads(js.read_text())
    assert rep["aborted"].startswith("plant fell at t = 1.0")
    assert rep["steps"] == 1001


def test_nonfinite_state_is_diverged():
    from host.sim import domain_check

    assert domain_check([0.0, float("nan"), 0.1, 0.0], 0.0, 2.5).startswith("diverged at t = 2.5000 s")
    assert domain_check([0.0, 0.0, 1.4, 0.0], 0.2, 1.0).startswith("fell at t = 1.0000 s")
    assert domain_check([0.0, 0.0, 1.3, 0.0], 0.2, 1.0) is None


# -- codegen generate: all or nothing -------------------------------------------------------

def _snapshot(d):
    return {p.name: p.read_bytes() for p in sorted(d.iterdir())}


def test_generate_failure_leaves_previous_output_untouched(tmp_path, monkeypatch):
    from codegen import proto
    from codegen.generate import generate

    out = tmp_path / "law"
    generate(load_config(), out)
    good = _snapshot(out)
    other = load_config(overrides={"controller": {"eta": 2.0}})

    def boom(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(proto, "render_dbc_text", boom)     # fails after the law files were rendered
    with pytest.raises(UserError, match=r"output folder .*law: cannot write \(No space left on device\)"):
        generate(other, out)
    assert _snapshot(out) == good                      # not one byte changed, no new file
    assert sorted(p.name for p in tmp_path.iterdir()) == ["law"]   # no temporary folder left
    monkeypatch.undo()
    generate(other, out)                               # a good run replaces every file
    m = json.loads((out / "manifest.json").read_text())
    assert m["config_sha256"] == other.digest()
    for name in ("uprise_law.c", "uprise_law.h", "uprise_fix.h"):
        assert other.digest() in (out / name).read_text()


def test_generate_failure_into_a_new_folder_creates_nothing(tmp_path, monkeypatch):
    from codegen import proto
    from codegen.generate import generate

    monkeypatch.setattr(proto, "render_c_header_text", lambda *a, **k: (_ for _ in ()).throw(ValueError("bad Q")))
    with pytest.raises(UserError, match=r"generation failed .*bad Q \(nothing written"):
        generate(load_config(), tmp_path / "new")
    assert list(tmp_path.iterdir()) == []


def test_generate_cli_rejects_bad_envelope_and_writes_nothing(tmp_path):
    bad = tmp_path / "c.toml"
    bad.write_text(DEFAULT_CONFIG.read_text().replace("x = 512.0", "x = 1.0e12"))
    out = tmp_path / "o"
    r = subprocess.run([sys.executable, "-m", "codegen.cli", "generate", "--config", str(bad), "--out", str(out)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "envelope.x: at most" in r.stderr
    assert not out.exists()


def test_generated_folder_mode_follows_umask(tmp_path):
    from codegen.generate import generate

    out = generate(load_config(), tmp_path / "law")
    umask = os.umask(0)
    os.umask(umask)
    assert (out.stat().st_mode & 0o777) == 0o777 & ~umask


# -- links ---------------------------------------------------------------------------------

def test_host_dut_pty_with_baud_is_one_line():
    from hil.dut_host import HostDut

    dut = HostDut.__new__(HostDut)
    dut.proc = None
    with pytest.raises(UserError, match=r"^bad host DUT link 'serial:pty@9600': a pty has no baud rate; use serial:pty$"):
        dut.start("serial:pty@9600")
    with pytest.raises(UserError, match=r"the host port takes no baud rate"):
        dut.start("serial:/dev/ttyS0@9600")


def test_socket_link_nobody_answers_is_one_line(tmp_path):
    """A listener that accepts and closes at once (what an unroutable address gave here)."""
    import socket
    import threading

    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    port = srv.getsockname()[1]

    def serve():
        c, _ = srv.accept()
        c.close()

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    r = _hil("run", "paper-stabilize", "--dut", "board", "--link", f"serial:socket://127.0.0.1:{port}", "--steps", "5")
    srv.close()
    assert r.returncode == 2, r.stdout + r.stderr
    err = [ln for ln in r.stderr.splitlines() if ln.startswith("hil: error:")]
    assert len(err) == 1 and "no device answered" in err[0] and "the other end closed the connection" in err[0]
    assert "read failed: read failed" not in err[0]
