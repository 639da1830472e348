"""hil.uml and hil vcan-run: a real vcan0 (natively or in a UML guest) and its command line.

The guest tests boot the guest (about 1 s each here) unless the running kernel already has
vcan0, in which case they run natively. They are *not* marked ``vcan``: they drive the
guest from outside, so ``./run test`` runs them in its host stage, where this kernel has no
CAN and the UML path is the one exercised.
"""
from __future__ import annotations

import argparse
import io
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from hil import uml as vcan
from hil.commands import vcan_run

REPO = Path(__file__).resolve().parents[1]
TRICKY = "a b 'c' \"d\" $HOME `x`\nline2"

GUEST_PROBE = textwrap.dedent("""
    import json, os, pty, sys
    import can
    out = {"vcan0": os.path.isdir("/sys/class/net/vcan0"), "cwd": os.getcwd(),
           "token": os.environ.get("UPRISE_TEST_TOKEN"), "exe": sys.executable,
           "guest": os.environ.get("UPRISE_VCAN_GUEST", "native")}
    with can.Bus(interface="socketcan", channel="vcan0") as tx, \\
         can.Bus(interface="socketcan", channel="vcan0") as rx:
        tx.send(can.Message(arbitration_id=0x124, data=bytes(range(1, 9)), is_extended_id=False))
        m = rx.recv(2.0)
        out["frame"] = None if m is None else [m.arbitration_id, list(m.data)]
    master, slave = pty.openpty()          # the HIL harness needs ptys in the guest
    os.write(master, b"ping\\n")
    out["pty"] = os.read(slave, 16).decode()
    with open("/dev/shm/uprise-probe", "w") as f:
        f.write("x")
    out["shm"] = open("/dev/shm/uprise-probe").read()
    out["rmem"] = int(open("/proc/sys/net/core/rmem_default").read())
    with open(sys.argv[1], "w") as f:     # a writable host folder: must come back
        json.dump(out, f)
    print("hello from the guest")
    print("to stderr", file=sys.stderr)
    sys.exit(3)
""")


def _vcan_or_skip() -> None:
    pytest.importorskip("can", reason="python-can is not installed")
    if vcan.native_vcan(create=False):
        return
    reason = vcan.uml_unavailable_reason()
    if reason:
        pytest.skip(f"no vcan0 and no UML guest: {reason}")


@pytest.fixture(scope="module")
def probe(tmp_path_factory):
    """One guest run of GUEST_PROBE shared by the checks below (one boot, not five)."""
    _vcan_or_skip()
    d = tmp_path_factory.mktemp("vcan")
    script, result = d / "probe.py", d / "result.json"
    script.write_text(GUEST_PROBE)
    out, err = io.BytesIO(), io.BytesIO()
    env = dict(os.environ, UPRISE_TEST_TOKEN=TRICKY)
    res = vcan.run([sys.executable, str(script), str(result)], cwd=str(REPO), env=env,
                   stdout=out, stderr=err, rw_dirs=[str(d)], timeout=60)
    data = json.loads(result.read_text()) if result.exists() else None
    return res, out.getvalue().decode(), err.getvalue().decode(), data


def test_guest_has_vcan0_and_frames_flow(probe):
    res, _, err, data = probe
    assert data is not None, f"no result file came back; stderr: {err}"
    assert data["vcan0"] is True
    assert data["frame"] == [0x124, [1, 2, 3, 4, 5, 6, 7, 8]]


def test_exit_status_and_output_come_back(probe):
    res, out, err, _ = probe
    assert res.returncode == 3
    assert out == "hello from the guest\n"
    assert "to stderr" in err


def test_guest_keeps_cwd_env_and_has_pty_shm_rmem(probe):
    res, _, _, data = probe
    assert data["cwd"] == str(REPO)
    assert data["token"] == TRICKY
    assert data["pty"] == "ping\n"
    assert data["shm"] == "x"
    if res.mode == "uml":
        assert data["guest"] == "uml"
        assert data["rmem"] == vcan.RMEM_BYTES
        assert res.boot_s is not None and res.boot_s < 10


def test_missing_command_and_timeout():
    _vcan_or_skip()
    err = io.BytesIO()
    res = vcan.run(["uprise-no-such-command"], stderr=err, timeout=60)
    assert res.returncode == 127
    assert b"uprise-no-such-command" in err.getvalue()
    with pytest.raises(vcan.VcanError, match="timed out after 2 s"):
        vcan.run(["sleep", "30"], timeout=2)


# ------------------------------------------------------------------ no guest needed

@pytest.mark.parametrize("argv", [[], ["--"], ["--cwd", str(REPO)], ["-v", "--"]])
def test_no_command_is_a_one_line_error(argv, capsys):
    assert vcan_run.main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no command given" in err


def test_module_entry_point_without_command():
    proc = subprocess.run([sys.executable, "-m", "hil.uml"], cwd=REPO, capture_output=True,
                          text=True, timeout=30)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "hil vcan-run: error: no command given (usage: hil vcan-run [options] -- CMD ARGS...)"]


def test_bad_cwd_is_a_one_line_error(tmp_path, capsys):
    assert vcan_run.main(["--cwd", str(tmp_path / "missing"), "--", "true"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not a directory" in err


def test_subcommand_registration_raises_user_error():
    parser = argparse.ArgumentParser(prog="hil")
    vcan_run.add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["vcan-run", "--"])
    with pytest.raises(vcan.VcanError, match="no command given"):
        args.func(args)


def test_native_mode_without_vcan_is_an_error():
    if vcan.native_vcan(create=False):
        pytest.skip("this kernel has vcan0: native mode works here")
    with pytest.raises(vcan.VcanError, match="vcan0 is not available"):
        vcan.run(["true"], mode="native")


def test_missing_uml_names_the_package(monkeypatch, tmp_path):
    monkeypatch.setattr(vcan, "UML_BINARY", tmp_path / "linux.uml")
    with pytest.raises(vcan.VcanError, match="install the Debian package user-mode-linux"):
        vcan.uml_kit(install=False)


def test_resolve_modules_puts_dependencies_first(tmp_path):
    (tmp_path / "modules.dep").write_text(
        "kernel/net/can/can.ko:\n"
        "kernel/net/can/can-raw.ko: kernel/net/can/can.ko\n"
        "kernel/drivers/net/can/vcan.ko: kernel/drivers/net/can/dev/can-dev.ko\n"
        "kernel/drivers/net/can/dev/can-dev.ko:\n"
        "kernel/x/top.ko: kernel/x/mid.ko kernel/x/low.ko\n"
        "kernel/x/mid.ko: kernel/x/low.ko\n"
        "kernel/x/low.ko:\n")
    got = [p.relative_to(tmp_path).name for p in
           vcan.resolve_modules(tmp_path, ["can-raw", "vcan", "can", "top"])]
    assert got == ["can.ko", "can-raw.ko", "can-dev.ko", "vcan.ko", "low.ko", "mid.ko", "top.ko"]
    with pytest.raises(vcan.VcanError, match="can-isotp not found"):
        vcan.resolve_modules(tmp_path, ["can-isotp"])


def test_real_uml_modules_resolve():
    if not vcan.UML_MODULE_ROOT.is_dir():
        pytest.skip("user-mode-linux is not installed")
    linux = vcan.UML_BINARY
    mods = vcan.resolve_modules(vcan._module_dir(linux), vcan.GUEST_MODULES)
    names = [m.name for m in mods]
    assert all(m.is_file() for m in mods)
    assert names.index("can.ko") < names.index("can-raw.ko")
    assert names.index("can-dev.ko") < names.index("vcan.ko")


def test_command_script_quotes_env_and_args(tmp_path):
    """Run the generated guest script with the host's /bin/sh: what CMD sees must be exact."""
    env = {"UPRISE_TEST_TOKEN": TRICKY, "PATH": os.environ["PATH"], "bad-name": "skipped"}
    genv = vcan.guest_env(env, str(tmp_path))
    assert "bad-name" not in genv
    assert genv["PATH"].split(os.pathsep)[0] == vcan.guest_python_dir()
    code = ("import os, sys, json; print(json.dumps([os.getcwd(), sys.argv[1:], "
            "os.environ['UPRISE_TEST_TOKEN'], os.environ['UPRISE_VCAN_GUEST']]))")
    script = vcan.command_script(["python3", "-c", code, "x y", "$z"], str(tmp_path), genv,
                                 tmp_path)
    (tmp_path / "cmd.sh").write_text(script)
    proc = subprocess.run(["/bin/sh", str(tmp_path / "cmd.sh")], env={}, timeout=30)
    assert proc.returncode == 0, (tmp_path / "stderr").read_text()
    cwd, args, token, guest = json.loads((tmp_path / "stdout").read_text())
    assert (cwd, args, token, guest) == (str(tmp_path), ["x y", "$z"], TRICKY, "uml")


def test_writable_dirs_drop_nested_and_root(tmp_path):
    sub = tmp_path / "a" / "b"
    sub.mkdir(parents=True)
    dirs = vcan.writable_dirs(str(tmp_path), [str(sub), "/", str(tmp_path / "a")])
    assert "/" not in dirs
    assert str(tmp_path) in dirs and str(sub) not in dirs and str(tmp_path / "a") not in dirs
    # a folder inside a git checkout makes the whole checkout writable
    assert str(REPO) in vcan.writable_dirs(str(REPO / "hil"))


def test_shim_builds_and_is_cached(tmp_path):
    if not (os.path.exists("/usr/bin/gcc") or os.path.exists("/usr/bin/cc")):
        pytest.skip("no host C compiler")
    first = vcan.build_shim(out_dir=tmp_path)
    assert first.exists() and first.stat().st_size > 0
    mtime = first.stat().st_mtime_ns
    assert vcan.build_shim(out_dir=tmp_path) == first and first.stat().st_mtime_ns == mtime


def test_shim_pads_short_xstate_writes(tmp_path):
    """The reason the shim exists: a short NT_X86_XSTATE write fails bare, works preloaded."""
    import platform
    import shutil

    if platform.machine() != "x86_64" or not shutil.which("gcc"):
        pytest.skip("needs x86_64 and gcc")
    exe = tmp_path / "check"
    subprocess.run(["gcc", "-O1", "-o", str(exe), str(vcan.HERE / "ptrace_shim_check.c")],
                   check=True, timeout=60)
    bare = subprocess.run([str(exe)], capture_output=True, text=True, timeout=30)
    if bare.returncode == 2:
        pytest.skip(f"ptrace XSAVE check cannot run here: {bare.stdout.strip()}")
    shim = vcan.build_shim(out_dir=tmp_path)
    padded = subprocess.run([str(exe)], capture_output=True, text=True, timeout=30,
                            env=dict(os.environ, LD_PRELOAD=str(shim)))
    assert padded.returncode == 0, padded.stdout  # the shim hands the kernel its full size
    if bare.returncode == 0:
        pytest.skip("this kernel accepts short XSAVE writes: the shim is not needed here")
    assert bare.returncode == 1, bare.stdout


@pytest.mark.may_skip  # on a machine with native vcan0 there is no guest to stop
def test_sigterm_stops_the_guest(tmp_path):
    """A CI job killed with SIGTERM must not leave linux.uml running."""
    import signal
    import time

    _vcan_or_skip()
    if vcan.native_vcan(create=False):
        pytest.skip("vcan0 is native here: no guest to stop")
    env = dict(os.environ, UPRISE_VCAN_SHARED=str(tmp_path))
    proc = subprocess.Popen([sys.executable, "-m", "hil.uml", "--", "sleep", "30"], cwd=REPO,
                            env=env, stderr=subprocess.PIPE)

    def guests() -> list[int]:
        found = []
        for d in Path("/proc").iterdir():
            try:
                if d.name.isdigit() and str(tmp_path) in (d / "cmdline").read_text():
                    found.append(int(d.name))
            except OSError:
                pass
        return [p for p in found if p != proc.pid]

    deadline = time.monotonic() + 20
    while not list(tmp_path.glob("run-*/ready")) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert guests(), "the guest did not start"
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(10) == 128 + signal.SIGTERM
    assert guests() == []
    assert list(tmp_path.glob("run-*")) == []


@pytest.mark.parametrize("opts, message", [
    (["--cpu", "4096"], "--cpu 4096: not one of the CPUs"),
    (["--mem", "lots"], "--mem 'lots': expected a size"),
    (["--timeout", "0"], "--timeout 0: must be positive"),
])
def test_bad_guest_options_are_one_line_errors(opts, message, capsys):
    if vcan.native_vcan(create=False):
        pytest.skip("vcan0 is native here: guest options are not checked")
    assert vcan_run.main(opts + ["--mode", "uml", "--", "true"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err
