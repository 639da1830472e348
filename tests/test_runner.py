"""The harness must fail when the device misbehaves: fake devices on a python-can virtual bus.

Each fake device is a thread with its own python-can Bus answering real frames; it computes
the torque with the float controller quantised to the wire format (so it is not bit-identical
with the C law: these runs switch the cffi check off, and the report must say so).
"""
from __future__ import annotations

import json
import threading
import time
import uuid

import pytest

from hil.commands import run as cmd_run
import numpy as np

from hil.codec import LAW_INPUTS, Codec
from hil.links import parse_link
from hil.links.reference import reference_reply
from hil.runner import Law, RunOptions, Runner, default_qformats
from host.controller import make_controller
from host.scenario import load_scenario

SCENARIO = "paper-stabilize"
BAD_STEP = 10


@pytest.fixture(scope="module")
def scenario():
    return load_scenario(SCENARIO)


class FakeDevice(threading.Thread):
    """A device on virtual:CHANNEL; ``mode`` picks how it misbehaves at step BAD_STEP."""

    def __init__(self, channel: str, mode: str = "ok", cfg=None):
        super().__init__(daemon=True)
        cfg = cfg or load_scenario(SCENARIO).config
        self.codec = Codec(default_qformats(cfg)[0])
        self.ctl = make_controller(cfg, "tss")
        self.link = parse_link(f"virtual:{channel}")
        self.mode = mode
        self.stop = threading.Event()
        self.commits = 0

    def run(self):
        parts = {}
        try:
            while not self.stop.is_set():
                got = self.link.recv(0.02)
                if got is None:
                    continue
                can_id, data = got
                vals = self.codec.unpack(can_id, data)
                if can_id != self.codec.ids["COMMIT"]:
                    parts.update(vals)
                    continue
                self.commits += 1
                step = vals["seq"] - 1
                ctr = vals["e2e_ctr"] & 0x0F    # TORQUE echoes the request's E2E counter
                reply_id, reply = reference_reply(self.codec, self.ctl, parts, ctr)
                parts = {}
                self.answer(step, vals["seq"], reply_id, reply, ctr)
        finally:
            self.link.close()

    def answer(self, step, seq, reply_id, reply, ctr):
        bad, m = step == BAD_STEP, self.mode
        if bad and m == "wrong":
            t = self.codec.unpack(reply_id, reply)
            t["tau"] += 1 << (self.codec.qformats["tau"] - 6)  # 1/64 N*m
            reply = self.codec.protect("TORQUE", self.codec.pack("TORQUE", t))
        elif bad and m == "lsb":
            t = self.codec.unpack(reply_id, reply)
            t["tau"] += 1        # invisible to the float check, caught bit-exact
            reply = self.codec.protect("TORQUE", self.codec.pack("TORQUE", t))
        elif bad and m == "stale":
            self.link.send_frames([self.codec.torque_frame(ctr - 1, 0)])
        elif bad and m == "late":
            time.sleep(0.15)
        elif m == "silent" and step >= BAD_STEP:
            return
        elif bad and m == "malformed":
            self.link.send_frames([(reply_id, reply[:6]), (0x555, bytes(8))])
        elif bad and m == "false_timeout":   # says TIMEOUT although steps keep coming every ms
            self.link.send_frames([(0x131, self.codec.pack("STATUS", fault=3, mode=2, last_seq=seq,
                                                           bad_frames=0, counter=0))])
        elif bad and m == "fault":
            reply = self.codec.pack("TORQUE", flags=0, fault=4, tau=0, counter=ctr)
            self.link.send_frames([(0x131, self.codec.pack("STATUS", fault=4, mode=2, last_seq=seq,
                                                           bad_frames=0, counter=0))])
        self.link.send_frames([(reply_id, reply)])


def run_cli(tmp_path, mode, *extra, steps=40):
    ch = "r" + uuid.uuid4().hex[:8]
    dev = FakeDevice(ch, mode)
    dev.start()
    out = tmp_path / f"{mode}.json"
    try:
        # the fake device speaks the full-precision profile: 94 % of a 1 Mbit/s bus (189 % of
        # 500 kbit/s would be refused)
        rc = cmd_run.main([SCENARIO, "--dut", "board", "--link", f"virtual:{ch}", "--steps", str(steps),
                           "--deadline-ms", "60", "--timeout-ms", "400", "--json", str(out),
                           "--no-progress", "--profile", "full", "--bitrate", "1000000", *extra])
    finally:
        dev.stop.set()
        dev.join(2.0)
    return rc, json.loads(out.read_text())


def test_correct_device_passes_and_says_cffi_was_not_checked(tmp_path, capsys):
    rc, rep = run_cli(tmp_path, "ok", "--log", str(tmp_path / "t.log"))
    assert rep["engine"] == "python"          # a virtual bus has no file descriptor
    assert rep["bus"]["kind"] == "can" and rep["bus"]["frame_bytes"] == [8] * 7
    assert rep["bus"]["load_worst_pct"] == 94.5    # the full-precision classic profile (7 frames) at 1 Mbit/s
    cap = capsys.readouterr()
    assert "94.5 % of 1000 kbit/s" in cap.out and "warning" not in cap.err
    assert rc == 0, rep["failures"]
    assert rep["pass"] and rep["steps"] == 40 and rep["replies"] == 40
    assert rep["reference_check"]["max_abs_err"] <= 2.0 ** -rep["qformats"]["tau"]
    assert rep["cffi_check"]["enabled"] is False and rep["cffi_check"]["reason"]
    assert "cffi law: NOT CHECKED" in cap.out
    assert rep["latency_ms"]["p50"] is not None
    lines = (tmp_path / "t.log").read_text().splitlines()
    assert len(lines) == 40 * 7 and lines[5].split()[2].startswith("124#")
    commit = bytes.fromhex(lines[5].split()[2][4:])
    assert commit[1] == 0x50 and commit[2:5] == b"\x01\x00\x01"   # E2E counter 0, nibble 5; seq 1, cmd 1


@pytest.mark.parametrize("mode, counter, extra", [
    ("wrong", ("reference_check", "violations"), ()),
    ("stale", ("stale_seq",), ()),
    ("late", ("late_replies",), ("--realtime",)),     # late replies fail in real time only
    ("malformed", ("bad_frames",), ()),
    ("fault", ("fault_steps",), ()),
    ("false_timeout", ("faults_seen", "TIMEOUT"), ()),
])
def test_misbehaving_device_fails_the_run(tmp_path, mode, counter, extra):
    rc, rep = run_cli(tmp_path, mode, *extra)
    assert rc == 1 and not rep["pass"]
    v = rep
    for k in counter:
        v = v[k]
    assert v >= 1, rep["failures"]
    assert any(e["step"] == BAD_STEP for e in rep["events"]), rep["events"]
    if mode == "fault":
        assert rep["faults_seen"] == {"FALL": 2}  # the TORQUE and the STATUS both report it


def test_lockstep_reports_a_late_reply_but_does_not_fail_on_it(tmp_path):
    """In lockstep the plant waits for the reply, so a slow one changes nothing: measured only."""
    rc, rep = run_cli(tmp_path, "late")
    assert rc == 0 and rep["pass"], rep["failures"]
    assert rep["late_replies"] >= 1 and rep["late_fails"] is False     # a busy machine may add some
    assert rep["latency_ms"]["max"] >= 150      # the 0.15 s pause of the fake device is seen
    assert sum(rep["latency_histogram"]["counts"]) == rep["replies"] == 40


def test_silent_device_is_reported_and_the_run_stops(tmp_path):
    t0 = time.perf_counter()
    rc, rep = run_cli(tmp_path, "silent", "--timeout-ms", "30", steps=200)
    assert rc == 1
    assert rep["no_reply"] == 20 and rep["aborted"] and rep["steps"] == BAD_STEP + 20
    assert time.perf_counter() - t0 < 5


def test_bit_exact_check_catches_one_lsb(tmp_path, scenario):
    """A law stand-in with the device's own arithmetic: 1 LSB off passes (a) but fails (b)."""
    qf = default_qformats(scenario.config)[0]
    codec = Codec(qf)
    ctl = make_controller(scenario.config, "tss")

    class SameArithmetic:
        def step(self, raw):
            t = codec.unpack("TORQUE", reference_reply(codec, ctl, raw, 0)[1])
            return t["tau"], t["flags"]

        def step_batch(self, rows):
            out = [self.step(dict(zip(LAW_INPUTS, map(int, r)))) for r in rows]
            return np.array([o[0] for o in out]), np.array([o[1] for o in out])

    for mode, mismatches in (("ok", 0), ("lsb", 1)):
        ch = "b" + uuid.uuid4().hex[:8]
        dev = FakeDevice(ch, mode)
        dev.start()
        try:
            with parse_link(f"virtual:{ch}") as link:
                law = Law(dict(qf), claw=SameArithmetic())
                rep = Runner(scenario, link, law, RunOptions(steps=30, deadline=0.06, progress=False)).run()
        finally:
            dev.stop.set()
            dev.join(2.0)
        assert rep["cffi_check"]["enabled"] and rep["cffi_check"]["checked"] == 30
        assert rep["cffi_check"]["bit_mismatches"] == mismatches
        assert rep["reference_check"]["violations"] == 0
        assert rep["pass"] is (mismatches == 0)


def test_reference_dut_realtime_pacing(tmp_path):
    out = tmp_path / "rt.json"
    t0 = time.perf_counter()
    rc = cmd_run.main([SCENARIO, "--dut", "reference", "--realtime", "--steps", "200", "--json", str(out),
                       "--no-progress"])
    wall = time.perf_counter() - t0
    rep = json.loads(out.read_text())
    assert rep["mode"] == "realtime" and rep["steps"] == 200
    assert wall >= 0.19   # 200 steps at 1 kHz cannot finish faster than 0.2 s
    assert rep["steps_per_s"] <= 1000 * 1.05
    # missed periods (ours or the device's) are reported; only --max-missed makes them fail,
    # so this run passes however many periods this machine missed
    assert rc == 0 and rep["pass"] and isinstance(rep["missed_deadlines"], int)


def test_missed_periods_fail_only_beyond_max_missed(tmp_path):
    rc, rep = run_cli(tmp_path, "late", "--realtime", "--max-missed", "0", steps=30)
    assert rc == 1 and rep["missed_deadlines"] >= 1
    assert any(f.startswith(f"{rep['missed_deadlines']} missed deadline(s)") for f in rep["failures"])
    assert any("late reply" in f for f in rep["failures"])


def test_reference_dut_plot(tmp_path):
    pytest.importorskip("matplotlib")
    rc = cmd_run.main([SCENARIO, "--dut", "reference", "--steps", "300", "--plot", str(tmp_path), "--no-progress"])
    assert rc == 0
    assert list(tmp_path.glob("hil-run-*.png"))


@pytest.mark.parametrize("argv, msg", [
    (["--dut", "board"], "needs --link"),
    (["--dut", "board", "--link", "nonsense"], "bad link spec"),
    (["--dut", "board", "--link", "serial:/dev/nope-nope"], "no such device"),
    (["--law", "/nonexistent-law-dir"], "no manifest.json"),
    (["--dut", "reference", "--link", "virtual:x"], "drop --link"),
    (["--steps", "0"], "--steps must be positive"),
    (["--tolerance", "nan"], "--tolerance must be a finite number >= 0"),
    (["--tolerance", "-1"], "--tolerance must be a finite number >= 0"),
    (["--timeout-ms", "0"], "--timeout-ms must be positive"),
    (["--max-missed", "-1"], "--max-missed must be >= 0"),
    (["--bitrate", "0"], "--bitrate must be a positive integer"),
    (["--data-bitrate", "-5"], "--data-bitrate must be a positive integer"),
    (["--rt-priority", "100"], "--rt-priority must be in 0..99"),
    (["--engine", "on"], "--engine on: the link reference has no file descriptor"),
    (["--json", "/tmp"], "--json /tmp: is a directory"),
    (["--json", "/nonexistent-dir/r.json"], "folder /nonexistent-dir does not exist"),
    (["--plot", "/proc/no-such-dir"], "--plot /proc/no-such-dir: cannot create"),
], ids=lambda v: " ".join(v) if isinstance(v, list) else None)
def test_bad_input_is_a_one_line_error(capsys, argv, msg):
    rc = cmd_run.main([SCENARIO, *argv])
    err = capsys.readouterr().err
    assert rc == 2 and msg in err
    assert len([line for line in err.splitlines() if line.startswith("hil: error")]) == 1


def test_plot_path_that_is_a_file_is_refused_before_the_run(tmp_path, capsys):
    f = tmp_path / "f"
    f.write_text("")
    assert cmd_run.main([SCENARIO, "--plot", str(f), "--no-progress"]) == 2
    err = capsys.readouterr()
    assert err.err == f"hil: error: --plot {f}: exists and is not a folder\n" and "step" not in err.out


def test_unknown_scenario_is_a_user_error(capsys):
    assert cmd_run.main(["no-such-scenario"]) == 2


@pytest.mark.vcan
def test_closed_loop_over_socketcan_vcan0(tmp_path):
    """The same harness over a real SocketCAN socket pair (run inside `python3 -m hil.uml`)."""
    from hil.bench_hil import bench
    from host.errors import UserError

    try:
        parse_link("socketcan:vcan0").close()
    except UserError as exc:
        pytest.skip(f"no vcan0 here ({exc}); run: python3 -m hil.uml -- python3 -m pytest -m vcan")
    rep = bench("socketcan:vcan0", steps=300)
    assert rep["pass"], rep["failures"]
    assert rep["replies"] == 300


def test_closed_loop_over_a_serial_pty(tmp_path):
    """Same run over the serial framing: a pty whose far end is the reference device."""
    import os
    import select
    import tty

    from hil import framing
    from hil.links.reference import ReferenceLink

    sc = load_scenario(SCENARIO)
    qf = default_qformats(sc.config)[0]
    codec = Codec(qf)
    inner = ReferenceLink(codec, make_controller(sc.config, "tss"))
    master, slave = os.openpty()
    tty.setraw(slave)
    stop = threading.Event()

    def serve():
        dec = framing.StreamDecoder()
        while not stop.is_set():
            if not select.select([master], [], [], 0.02)[0]:
                continue
            for packet in dec.feed(os.read(master, 4096)):
                inner.send_frames(packet)
                out = []
                while (f := inner.recv(0)) is not None:
                    out.append(f)
                os.write(master, framing.encode_packet(out))

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    out = tmp_path / "ser.json"
    try:
        rc = cmd_run.main([SCENARIO, "--dut", "board", "--link", f"serial:{os.ttyname(slave)}@921600",
                           "--steps", "200", "--deadline-ms", "100", "--json", str(out), "--no-progress"])
    finally:
        stop.set()
        t.join(2.0)
        os.close(master)
        os.close(slave)
    rep = json.loads(out.read_text())
    assert rc == 0, rep["failures"]
    assert rep["replies"] == 200 and rep["link_stats"]["bad_packets"] == 0
    assert rep["link_stats"]["rx_packets"] == 200


def _excusal_runner(scenario):
    from hil.links.reference import ReferenceLink
    from hil.trace import Trace

    qf = default_qformats(scenario.config)[0]
    codec = Codec(qf)
    link = ReferenceLink(codec, make_controller(scenario.config, "tss"))
    r = Runner(scenario, link, Law(dict(qf)), RunOptions(progress=False))
    tr = Trace.prepare(scenario, 10)
    tr.steps = 10
    tr.got[:] = 1
    tr.t_send[:] = np.arange(10) * 1e-3
    tr.t_rx[:] = tr.t_send + 1e-4
    return r, tr


def test_incomplete_is_excused_only_when_the_step_can_have_spread_over_the_timeout(scenario):
    """The firmware drops parts as old as its timeout (20 ticks), so a correct device answers
    INCOMPLETE to a step we sent whole only if its frames reached it over 19 periods or more;
    t_rx - t_send bounds that spread from above."""
    r, tr = _excusal_runner(scenario)
    tr.fault[4] = r._incomplete_code
    assert not r._incomplete_excused(tr, 4)          # answered 0.1 ms after we sent: the device's error
    tr.t_rx[4] = tr.t_send[4] + 0.018
    assert not r._incomplete_excused(tr, 4)
    tr.t_rx[4] = tr.t_send[4] + 0.01885
    assert r._incomplete_excused(tr, 4)              # 19 periods less 1 % clock slack
    tr.tau_raw[4] = 5
    assert not r._incomplete_excused(tr, 4)          # and INCOMPLETE must come with zero torque


def test_timeout_is_excused_only_when_a_correct_device_could_have_timed_out(scenario):
    """TIMEOUT about seq j needs (ticks - 1) periods after we sent j, bounded by when we read
    the STATUS and by the device's answer to j + 1."""
    r, tr = _excusal_runner(scenario)
    need = r._timeout_earliest
    assert 0.018 < need < 0.019                       # 20 ms timeout, 1 kHz: 19 ticks less 1 %
    j = 3                                            # STATUS names seq j + 1
    ok, _ = r._timeout_excused(tr, 5, j + 1, tr.t_send[j] + 0.5 * need)
    assert not ok                                    # read too early for any correct device
    tr.t_send[j + 1:] += 0.1                         # we paused 100 ms before step j + 1
    tr.t_rx[j + 1:] += 0.1
    ok, _ = r._timeout_excused(tr, 5, j + 1, tr.t_send[j] + 0.05)
    assert ok
    tr.t_rx[j + 1] = tr.t_send[j] + 0.5 * need       # ... but it answered j + 1 before it could time out
    ok, _ = r._timeout_excused(tr, 5, j + 1, tr.t_send[j] + 0.05)
    assert not ok
    ok, _ = r._timeout_excused(tr, 0, 40000, 0.0)    # about a step before this run: not ours to judge
    assert ok
