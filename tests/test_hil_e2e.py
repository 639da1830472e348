"""End to end: the paper scenarios closed-loop against the real firmware (host port over a
pty and over vcan0, the STM32 image in QEMU over serial). Every torque must be bit-identical
to the cffi build of the same C and within the manifest's error bound of the float
reference, and the closed-loop trajectory within 1 mm / 1 mrad of the float reference run.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from codegen.generate import generate
from hil import dut_host, dut_qemu
from hil.links import parse_link
from hil.runner import RunOptions, Runner, load_law
from host.config import load_config
from host.scenario import load_scenario
from host.sim import simulate


@pytest.fixture(scope="module")
def law_dir(tmp_path_factory):
    return generate(load_config(), tmp_path_factory.mktemp("law"))


def _has_vcan0() -> bool:
    try:
        with parse_link("socketcan:vcan0"):
            return True
    except Exception:  # noqa: BLE001 -- any failure means: not here
        return False


def run_closed_loop(scenario_name, launcher, link, law_dir, steps=None, wrap=None, accept=(), **opts):
    """The runner against a launched device; returns (report, closed-loop trace)."""
    sc = load_scenario(scenario_name)
    law, _ = load_law(str(law_dir), "on", sc.config, also_accept=accept)
    options = RunOptions(steps=steps, reply_timeout=1.0, tolerance=law.tolerance, check_cffi=True,
                         progress=False, deadline=opts.pop("deadline", float("inf")), **opts)
    with launcher(link=link, law_dir=law_dir, config=sc.config) as spec:
        with parse_link(spec) as lk:
            runner = Runner(sc, wrap(lk) if wrap else lk, law, options, label=scenario_name)
            rep = runner.run()
    return rep, runner.trace.columns(sc)


def assert_all_checks(rep, n_steps):
    assert rep["pass"], rep["failures"]
    assert rep["replies"] == n_steps and rep["no_reply"] == 0 and rep["stale_seq"] == 0
    assert rep["cffi_check"]["checked"] == n_steps and rep["cffi_check"]["bit_mismatches"] == 0
    ref = rep["reference_check"]
    assert ref["violations"] == 0 and ref["max_abs_err"] <= ref["tolerance"] < 1e-3
    assert rep["faults_seen"] == {}


def assert_tracks_reference(scenario_name, trace, n=None):
    ref = simulate(load_scenario(scenario_name))
    n = n or trace["x"].size
    assert np.max(np.abs(trace["x"][:n] - ref["x"][:n])) < 1e-3
    assert np.max(np.abs(trace["theta"][:n] - ref["theta"][:n])) < 1e-3


@pytest.mark.parametrize("scenario", ["paper-stabilize", "paper-terrain"])
def test_host_firmware_over_pty(scenario, law_dir):
    rep, tr = run_closed_loop(scenario, dut_host.launch, "pty", law_dir)
    assert_all_checks(rep, load_scenario(scenario).n_steps)
    assert_tracks_reference(scenario, tr)
    print(f"\n{scenario} over pty: {rep['steps_per_s']:.0f} steps/s, p50 {rep['latency_ms']['p50']} ms, "
          f"max |dtau| {rep['reference_check']['max_abs_err']:.3g} N*m")


@pytest.mark.vcan
@pytest.mark.parametrize("scenario", ["paper-stabilize", "paper-terrain"])
def test_host_firmware_over_vcan0(scenario, law_dir):
    if not _has_vcan0():
        pytest.skip("no vcan0 here: run inside `python3 -m hil.uml -- pytest -m vcan` (./run test does)")
    rep, tr = run_closed_loop(scenario, dut_host.launch, "socketcan:vcan0", law_dir)
    assert_all_checks(rep, load_scenario(scenario).n_steps)
    assert_tracks_reference(scenario, tr)
    print(f"\n{scenario} over vcan0: {rep['steps_per_s']:.0f} steps/s, p50 {rep['latency_ms']['p50']} ms")


@pytest.mark.vcan
@pytest.mark.parametrize("scenario", ["paper-stabilize"])
def test_host_firmware_over_vcan0_can_fd(scenario, law_dir):
    """The same closed loop with CAN FD: one 48-byte STATE_FD frame per step, TORQUE back."""
    if not _has_vcan0():
        pytest.skip("no vcan0 here: run inside `python3 -m hil.uml -- pytest -m vcan` (./run test does)")
    rep, tr = run_closed_loop(scenario, dut_host.launch, "socketcan:vcan0,fd", law_dir)
    n = load_scenario(scenario).n_steps
    assert_all_checks(rep, n)
    assert_tracks_reference(scenario, tr)
    assert rep["can_fd"] is True and rep["link"] == "socketcan:vcan0,fd"
    assert rep["link_stats"]["tx_frames"] == n  # one request frame per step, not five
    print(f"\n{scenario} over vcan0 CAN FD: {rep['steps_per_s']:.0f} steps/s, p50 {rep['latency_ms']['p50']} ms")


@pytest.mark.vcan
def test_hil_run_cli_can_fd_with_readable_log(law_dir, tmp_path):
    """`hil run --dut host --link socketcan:vcan0 --fd --log run.log`: passes, and the log is
    candump -L with FD frames (`128##...`) that python-can and cantools read back."""
    if not _has_vcan0():
        pytest.skip("no vcan0 here: run inside `python3 -m hil.uml -- pytest -m vcan` (./run test does)")
    import json

    import can
    import cantools

    log, js = tmp_path / "run.log", tmp_path / "rep.json"
    r = subprocess.run([sys.executable, "-m", "hil.cli", "run", "paper-stabilize", "--dut", "host",
                        "--link", "socketcan:vcan0", "--fd", "--law", str(law_dir), "--steps", "200",
                        "--log", str(log), "--json", str(js)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, (r.stdout, r.stderr)
    rep = json.loads(js.read_text())
    assert rep["pass"] and rep["can_fd"] and rep["cffi_check"]["checked"] == 200
    bus = rep["bus"]          # 1 STATE_FD (48 B) + 1 TORQUE (8 B) at 500 kbit/s / 2 Mbit/s
    assert bus["kind"] == "can_fd" and bus["frame_bytes"] == [48, 8] and bus["data_bitrate"] == 2000000
    assert 0 < bus["load_pct"] < bus["load_worst_pct"] < 100
    assert "bus: 2 frames per step" in r.stdout
    text = log.read_text()
    assert " 128##" in text and " 120#" not in text and " 124#" not in text
    msgs = list(can.LogReader(str(log)))
    req = [m for m in msgs if m.arbitration_id == 0x128]
    tq = [m for m in msgs if m.arbitration_id == 0x130]
    assert len(req) == 200 and all(m.is_fd and len(m.data) == 48 and not m.is_rx for m in req)
    assert len(tq) == 200 and all(m.is_rx and len(m.data) == 8 for m in tq)
    db = cantools.database.load_file(os.path.join(str(law_dir), "uprise.dbc"))
    first = db.decode_message(0x128, bytes(req[0].data))
    assert first["seq"] == 1 and str(first["cmd"]) == "RESET"
    # TORQUE echoes the E2E counter of its STATE_FD (P05, 0..255) modulo 15 (P11)
    assert [db.decode_message(0x130, bytes(m.data))["e2e_ctr"] & 0x0F for m in tq] == [k % 15 for k in range(200)]
    assert [db.decode_message(0x128, bytes(m.data))["e2e_ctr"] for m in req] == list(range(200))


@pytest.mark.qemu
@pytest.mark.arm
def test_stm32_image_in_qemu_over_serial(tmp_path):
    if shutil.which("qemu-system-arm") is None or shutil.which("arm-none-eabi-gcc") is None:
        pytest.skip("needs qemu-system-arm and arm-none-eabi-gcc (./run setup installs them)")
    # the image for the emulator gets a longer TIMEOUT (see hil/dut_qemu.py), the law is the same
    cfg = load_config().replace(limits={"timeout_ms": dut_qemu.QEMU_TIMEOUT_MS})
    qemu_law = generate(cfg, tmp_path / "law-qemu")
    rep, tr = run_closed_loop("paper-stabilize", dut_qemu.launch, None, qemu_law, accept=(cfg.digest(),))
    assert_all_checks(rep, 10_000)
    assert_tracks_reference("paper-stabilize", tr)
    print(f"\npaper-stabilize in QEMU netduinoplus2: {rep['steps_per_s']:.0f} steps/s, "
          f"p50 {rep['latency_ms']['p50']} ms, p99 {rep['latency_ms']['p99']} ms")


#: Our own pauses in these tests. The host port counts its ticks only while it gets a CPU
#: (it drops missed ticks, see firmware/hostport/main.c), so on a busy machine a 60 ms pause
#: may give it fewer than the 20 ticks of its TIMEOUT; 0.3 s gives it enough however loaded.
PAUSE_S = 0.3


class StallingLink:
    """Our side pauses (before the frames of one step): the device must say TIMEOUT, and the
    runner must recognise it as its own stall, not as a device fault."""

    def __init__(self, link, at_send: int, pause: float):
        self.link, self.at, self.pause, self.sends = link, at_send, pause, 0

    def send_frames(self, frames):
        self.sends += 1
        if self.sends == self.at:
            time.sleep(self.pause)
        return self.link.send_frames(frames)

    def __getattr__(self, name):
        return getattr(self.link, name)


def test_own_stall_gives_device_timeout_that_is_not_a_failure(law_dir):
    rep, _ = run_closed_loop("paper-stabilize", dut_host.launch, "pty", law_dir, steps=300,
                             wrap=lambda lk: StallingLink(lk, 150, PAUSE_S))
    assert rep["pass"], rep["failures"]
    assert rep["faults_seen"] == {}
    # the pause before step 149 must show up; a loaded machine may add pauses of its own
    stalls = [e for e in rep["events"] if e["kind"] == "harness_stall"]
    assert rep["harness_stalls"] == len(stalls) >= 1
    assert any(e["step"] == 149 for e in stalls), stalls
    assert all(e["kind"] == "harness_stall" for e in rep["events"])


class SplittingLink(StallingLink):
    """Our side pauses *inside* one step, between its parts and its COMMIT (two packets)."""

    def send_frames(self, frames):
        self.sends += 1
        if self.sends != self.at:
            return self.link.send_frames(frames)
        self.link.send_frames(frames[:2])
        time.sleep(self.pause)
        return self.link.send_frames(frames[2:])


def test_own_pause_inside_a_step_gives_incomplete_that_is_not_a_failure(law_dir):
    """The firmware drops parts as old as its timeout; a 0.3 s pause of ours between the
    parts of step 149 and its COMMIT makes it answer INCOMPLETE (zero torque) after a
    TIMEOUT, and the runner proves that a correct device had to."""
    rep, _ = run_closed_loop("paper-stabilize", dut_host.launch, "pty", law_dir, steps=300,
                             wrap=lambda lk: SplittingLink(lk, 150, PAUSE_S))
    assert rep["pass"], rep["failures"]
    assert rep["faults_seen"] == {} and rep["fault_steps"] == 0
    assert any(e["kind"] == "harness_stall" and e["step"] == 149 and "INCOMPLETE" in e["detail"]
               for e in rep["events"]), rep["events"]


def test_missing_law_folder_is_a_one_line_error():
    r = subprocess.run([sys.executable, "-m", "hil.cli", "run", "paper-stabilize", "--dut", "host",
                        "--law", "/nonexistent/law"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.count("hil: error:") == 1 and "/nonexistent/law" in r.stderr


def test_replies_later_than_the_deadline_fail_the_run_in_real_time(law_dir):
    rep, _ = run_closed_loop("paper-stabilize", dut_host.launch, "pty", law_dir, steps=50, deadline=1e-6,
                             realtime=True)
    assert rep["engine"] == "compiled"
    assert not rep["pass"] and rep["late_replies"] == 50 and "50 late reply(ies)" in rep["failures"]


def test_lockstep_never_fails_on_latency(law_dir):
    """The same 1 us deadline in lockstep: every reply is late, and that is only reported."""
    rep, _ = run_closed_loop("paper-stabilize", dut_host.launch, "pty", law_dir, steps=50, deadline=1e-6)
    assert rep["engine"] == "compiled" and rep["late_replies"] == 50
    assert_all_checks(rep, 50)


def test_pause_inside_the_compiled_loop_is_excused_and_the_run_resumes(law_dir):
    """A signal interrupts the engine mid-run; its handler pauses 0.3 s (longer than the
    device's 20 ms TIMEOUT); the engine resumes where it stopped. The device rightly reports
    TIMEOUT; the harness proves the pause was long enough and excuses it."""
    import signal

    old = signal.signal(signal.SIGALRM, lambda *_: time.sleep(PAUSE_S))
    signal.setitimer(signal.ITIMER_REAL, 0.5, 0.5)     # every 0.5 s, during the run too
    try:
        rep, trace = run_closed_loop("paper-stabilize", dut_host.launch, "pty", law_dir)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
    assert rep["engine"] == "compiled"
    assert_all_checks(rep, 10000)
    assert rep["harness_stalls"] >= 1
    assert_tracks_reference("paper-stabilize", trace)


@pytest.mark.parametrize("argv,message", [
    (["--dut", "board", "--link", "serial:/dev/ttyNOPE0"], "/dev/ttyNOPE0"),
    (["--dut", "host", "--link", "socketcan:nope0"], "nope0"),
    (["--dut", "board", "--link", "socketcan:nope0"], "nope0"),
])
def test_missing_link_or_device_is_a_one_line_error(argv, message, law_dir):
    r = subprocess.run([sys.executable, "-m", "hil.cli", "run", "paper-stabilize", "--steps", "5",
                        "--law", str(law_dir), *argv], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("hil: error:") and message in lines[0], r.stderr


def test_compiled_loop_fails_a_device_built_from_another_law(law_dir, tmp_path):
    """The verdict can fail on the engine path: the device runs a law with other gains."""
    other = generate(load_config().replace(controller={"k1": 16.0}), tmp_path / "other")
    sc = load_scenario("paper-stabilize")
    law, _ = load_law(str(law_dir), "on", sc.config)
    opts = RunOptions(steps=200, tolerance=law.tolerance, progress=False)
    with dut_host.launch(link="pty", law_dir=other, config=sc.config) as spec:
        with parse_link(spec) as lk:
            rep = Runner(sc, lk, law, opts).run()
    assert rep["engine"] == "compiled" and not rep["pass"]
    assert rep["cffi_check"]["bit_mismatches"] > 100 and rep["reference_check"]["violations"] > 100


def test_real_time_overrun_is_counted_once_without_catch_up(law_dir):
    """Pauses of the loop in real time (30 ms, every 0.3 s): each is one event whose lost
    periods are counted as the loop's own, and the schedule moves on: consecutive periods
    start exactly one period apart, or (lost + 1) periods after an overrun, never sooner
    (no burst of catch-up steps)."""
    import signal

    sc = load_scenario("paper-stabilize")
    law, _ = load_law(str(law_dir), "on", sc.config)
    opts = RunOptions(steps=1500, realtime=True, reply_timeout=0.25, tolerance=law.tolerance, progress=False,
                      rt_priority=0)
    old = signal.signal(signal.SIGALRM, lambda *_: time.sleep(0.03))
    try:
        with dut_host.launch(link="pty", law_dir=law_dir, config=sc.config) as spec:
            with parse_link(spec) as lk:
                runner = Runner(sc, lk, law, opts)
                signal.setitimer(signal.ITIMER_REAL, 0.3, 0.3)
                rep = runner.run()
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
    tr = runner.trace
    assert rep["engine"] == "compiled" and rep["mode"] == "realtime" and rep["steps"] == 1500
    overruns = {e[0]: e[2] for e in tr.events if e[1] == 5}
    assert max(overruns.values()) >= 25 and rep["missed_periods"]["loop"] >= 25, overruns
    assert rep["missed_deadlines"] == sum(overruns.values())
    gaps = np.round(np.diff(tr.t_sched[:1500]) / runner.dt, 6)
    expect = np.array([1 + overruns.get(k, 0) for k in range(1, 1500)], dtype=float)
    assert np.array_equal(gaps, expect)
    assert rep["cffi_check"]["bit_mismatches"] == 0 and rep["reference_check"]["violations"] == 0


def test_law_from_another_configuration_is_refused_before_the_run(tmp_path):
    other = generate(load_config().replace(controller={"k1": 16.0}), tmp_path / "other")
    want = load_config().digest()[:16]
    have = __import__("json").loads((other / "manifest.json").read_text())["config_sha256"][:16]
    r = subprocess.run([sys.executable, "-m", "hil.cli", "run", "paper-stabilize", "--dut", "host", "--steps", "5",
                        "--law", str(other)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and want in lines[0] and have in lines[0] and want != have, r.stderr


def test_a_plant_that_falls_ends_the_compiled_run_as_a_failed_check(law_dir, tmp_path):
    """A 50 N m pulse throws the robot over: the device latches ENVELOPE or FALL (zero torque), the plant
    reaches |theta + phi| = pi/2 where the model ends, and the engine stops there."""
    import json

    src = (Path(__file__).resolve().parent.parent / "host" / "scenarios" / "paper-stabilize.toml").read_text()
    sc = tmp_path / "throw.toml"
    sc.write_text(src.replace("torque = 2.0", "torque = 50.0"))
    out = tmp_path / "r.json"
    r = subprocess.run([sys.executable, "-m", "hil.cli", "run", str(sc), "--dut", "host", "--law", str(law_dir),
                        "--json", str(out)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 1, (r.stdout, r.stderr)
    rep = json.loads(out.read_text())
    assert rep["engine"] == "compiled" and "plant fell" in rep["aborted"]
    assert set(rep["faults_seen"]) & {"FALL", "ENVELOPE"} and rep["steps"] < 10000
