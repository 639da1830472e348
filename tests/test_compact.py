"""The compact classic profile (docs/protocol.md, "Compact profile").

The device's decoding (firmware/app/compact.h, C) and the harness's copy (hil/compact.py)
agree bit for bit on random frame sequences (wraps, gaps, saturation, re-anchoring), under
-fsanitize=undefined,address; the sender's frames fit the bus budget; bad configurations
are refused in one line.
"""
from __future__ import annotations

import random
import shutil
import subprocess
from pathlib import Path

import pytest

from codegen import proto
from hil import compact
from hil.codec import Codec

FW_APP = Path(__file__).resolve().parents[1] / "firmware" / "app"
PAPER_Q = {"x": 20, "xdot": 27, "theta": 29, "thetadot": 26, "x_d": 20, "xdot_d": 27, "xddot_d": 27,
           "phi": 31, "phi_ahead": 31, "tau": 26}
ODD_Q = {"x": 22, "xdot": 24, "theta": 20, "thetadot": 21, "x_d": 23, "xdot_d": 19, "xddot_d": 30,
         "phi": 16, "phi_ahead": 17, "tau": 12}

C_MAIN = r"""
#include <stdio.h>
#include "uprise_proto.h"
#include "compact.h"
/* stdin: "R hz" | "T x_d v16" | "S a16 p16 pa16" | "N d enc th16 thd16" | "Q tau" | "F fault flags" */
int main(void)
{
    uprise_compact_t c;
    char op[4];
    uprise_compact_reset(&c, 1000u);
    while (scanf("%3s", op) == 1) {
        long a = 0, b = 0, e = 0, f = 0;
        if (op[0] == 'R' && scanf("%ld", &a) == 1) {
            uprise_compact_reset(&c, (uint32_t)a);
        } else if (op[0] == 'T' && scanf("%ld %ld", &a, &b) == 2) {
            uprise_compact_traj(&c, (int32_t)a, (int16_t)b);
        } else if (op[0] == 'S' && scanf("%ld %ld %ld", &a, &b, &e) == 3) {
            uprise_compact_slope(&c, (int16_t)a, (int16_t)b, (int16_t)e);
        } else if (op[0] == 'N' && scanf("%ld %ld %ld %ld", &a, &b, &e, &f) == 4) {
            uprise_compact_in_t in;
            int ok = uprise_compact_sense(&c, (uint32_t)a, (uint16_t)b, (int16_t)e, (int16_t)f, &in);
            printf("%ld %ld %ld %ld %ld %ld %ld %ld %ld %d\n", (long)in.x, (long)in.xdot, (long)in.theta,
                   (long)in.thetadot, (long)in.x_d, (long)in.xdot_d, (long)in.xddot_d, (long)in.phi,
                   (long)in.phi_ahead, ok);
        } else if (op[0] == 'Q' && scanf("%ld", &a) == 1) {
            printf("%d\n", (int)uprise_compact_tau((int32_t)a));
        } else if (op[0] == 'F' && scanf("%ld %ld", &a, &b) == 2) {
            printf("%u\n", (unsigned)uprise_compact_status((uint8_t)a, (uint32_t)b));
        } else {
            return 2;
        }
    }
    return 0;
}
"""


def _build(tmp_path: Path, q: dict) -> Path:
    cc = shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        pytest.fail("no C compiler")
    proto.render_c_header(proto.load_schema(), q, tmp_path)
    (tmp_path / "t.c").write_text(C_MAIN)
    exe = tmp_path / "t"
    subprocess.run([cc, "-std=c99", "-Wall", "-Wextra", "-Werror", "-Wconversion", "-Wshadow",
                    "-fsanitize=undefined,address", "-fno-sanitize-recover=all",
                    "-I", str(tmp_path), "-I", str(FW_APP), str(tmp_path / "t.c"), "-o", str(exe)], check=True)
    return exe


def _script(rng: random.Random, n: int) -> list[tuple]:
    """A random life of the decoder: resets, REFs, SENSEs with wraps, gaps and extremes."""
    ops: list[tuple] = [("R", rng.choice([1000, 500, 2000, 1000]))]
    enc = rng.randrange(65536)
    for _ in range(n):
        r = rng.random()
        if r < 0.01:
            ops.append(("R", rng.choice([1000, 250, 4000])))
        elif r < 0.06:
            x = rng.choice([rng.randrange(-2**31 + 1, 2**31), rng.randrange(-2**24, 2**24), 2**31 - 1, -2**31 + 1])
            ops.append(("T", x, rng.randrange(-32768, 32768)))
        elif r < 0.10:
            ops.append(("S", rng.randrange(-32768, 32768), rng.randrange(-32768, 32768), rng.randrange(-32768, 32768)))
        else:
            d = 1 if rng.random() < 0.85 else rng.randrange(1, 8)
            step = rng.choice([rng.randrange(-3000, 3000), rng.randrange(-32768, 32768), 0])
            enc = (enc + step) & 0xFFFF
            ext = [-32768, 32767, 0]
            ops.append(("N", d, enc, rng.choice([rng.randrange(-32768, 32768)] * 3 + ext),
                        rng.choice([rng.randrange(-32768, 32768)] * 3 + ext)))
    return ops


def _python(ops, q, shifts) -> list[str]:
    dec = compact.Decoder(dict(q), shifts, 1000)
    out = []
    for op in ops:
        if op[0] == "R":
            dec.hz = op[1]
            dec.reset()
        elif op[0] == "T":
            dec.traj(op[1], op[2])
        elif op[0] == "S":
            dec.slope(op[1], op[2], op[3])
        else:
            inputs, ok = dec.sense(*op[1:])
            order = ("x", "xdot", "theta", "thetadot", "x_d", "xdot_d", "xddot_d", "phi", "phi_ahead")
            out.append(" ".join(str(inputs[k]) for k in order) + f" {int(ok)}")
    return out


@pytest.mark.parametrize("q", [PAPER_Q, ODD_Q], ids=["paper", "odd"])
def test_decoder_c_equals_python(tmp_path, q):
    """20,000 random operations per Q set: the C and Python decoders give the same inputs."""
    exe = _build(tmp_path, q)
    shifts = compact.shifts_of(proto.load_schema(), q)
    rng = random.Random(5)
    ops = _script(rng, 20000)
    text = "\n".join(" ".join(map(str, op)) for op in ops) + "\n"
    res = subprocess.run([str(exe)], input=text, capture_output=True, text=True, check=True)
    got = res.stdout.splitlines()
    want = _python(ops, q, shifts)
    assert len(got) == len(want) > 15000
    bad = [i for i, (a, b) in enumerate(zip(got, want)) if a != b]
    assert not bad, f"{len(bad)} differ, first: C {got[bad[0]]} / Python {want[bad[0]]}"


def test_torque_rounding_and_status_fold(tmp_path):
    from host.signals import FLAG

    exe = _build(tmp_path, PAPER_Q)
    rng = random.Random(3)
    taus = [rng.randrange(-2**31 + 1, 2**31) for _ in range(3000)] + [0, 16384, -16384, 16383, 32768 * 2**15 - 1,
                                                                       2**31 - 1, -2**31 + 1, 49151, -49152]
    flags = [(rng.randrange(16), rng.randrange(32)) for _ in range(500)]
    text = "".join(f"Q {t}\n" for t in taus) + "".join(f"F {a} {b}\n" for a, b in flags)
    out = subprocess.run([str(exe)], input=text, capture_output=True, text=True, check=True).stdout.split()
    sh = compact.shifts_of(proto.load_schema(), PAPER_Q)[("TORQUE_C", "tau")]
    assert out[:len(taus)] == [str(compact.tau16(t, sh)) for t in taus]
    assert out[len(taus):] == [str(compact.status_byte(a, b, FLAG)) for a, b in flags]
    for a, b in flags:   # the harness reads back what the fold keeps
        assert compact.unfold_status(compact.status_byte(a, b, FLAG), FLAG) == (a, compact.fold_flags(b, FLAG))
    assert compact.tau16(16384, 15) == 1 and compact.tau16(-16384, 15) == -1 and compact.tau16(16383, 15) == 0


def test_velocity_and_reference_are_what_the_docs_say():
    """Second-order difference after two samples, first-order over a gap, x_d a parabola."""
    q = PAPER_Q
    dec = compact.Decoder(dict(q), compact.shifts_of(proto.load_schema(), q), 1000)
    dec.reset()
    v_true = 0.5   # m/s, 0.5 mm per period = 524.288 counts
    xs = [round(v_true * k * 1e-3 * 2**20) for k in range(6)]
    got = [dec.sense(1, x & 0xFFFF, 0, 0)[0]["xdot"] * 2.0 ** -q["xdot"] for x in xs]
    assert got[0] == 0.0                                    # armed at rest
    # within the difference of quantised samples: (3 + 4 + 1) half-counts over 2T = 1.9 mm/s
    assert abs(got[1] - v_true) < 2e-3 and all(abs(g - v_true) < 2e-3 for g in got[2:])
    inputs, _ = dec.sense(3, (xs[-1] + 3 * 524) & 0xFFFF, 0, 0)   # a gap of 3 periods
    assert abs(inputs["xdot"] * 2.0 ** -q["xdot"] - 524 / 2**20 * 1e3) < 1e-6        # (x_k - x_j) / 3T
    dec.traj(0, compact.sat16(round(1.0 * 2**12)))          # x_d = 0, v = 1 m/s
    dec.slope(compact.sat16(round(2.0 * 2**12)), 0, 0)      # a = 2 m/s^2
    for n in range(0, 200, 7):
        dec.n = n
        x_d, v_d = dec.ref()
        t = n * 1e-3
        assert abs(x_d * 2.0 ** -q["x_d"] - (t + t * t)) <= 2.0 ** -q["x_d"]
        assert abs(v_d * 2.0 ** -q["xdot_d"] - (1 + 2 * t)) <= 2.0 ** -q["xdot_d"]


def test_sender_frames_and_bus_budget():
    """Every step ends with SENSE; REF frames only on change or keepalive; one step's
    control traffic (SENSE + TORQUE_C) is 240 bits worst case, 48 % of 500 kbit/s."""
    from hil import busload

    codec = Codec(PAPER_Q)
    s = compact.Sender(codec, 1000)
    ids = codec.ids
    counts = []
    for k in range(1000):
        frames, inputs = s.step(k, 0.001 * k, 0.01, 0.0, 0.5 * (k * 1e-3) ** 2, k * 1e-3, 1.0, 0.1)
        assert frames[-1][0] == ids["SENSE"] and len(frames[-1][1]) == 8
        counts.append(len(frames))
        from host.signals import NAMES

        assert len(inputs) == len(NAMES)
    assert counts[0] == 4                                   # CONTROL, REF_SLOPE, REF_TRAJ, SENSE
    assert sum(counts[1:]) / 999 < 1.05                     # a REF now and then
    sense = codec.message("SENSE").length
    reply = codec.message("TORQUE_C").length
    r = busload.step_report("can", 1000, 500000, request=[(sense, False)], reply=[(reply, False)])
    assert (r["bits_per_step_worst"], r["load_worst_pct"]) == (240, 48.0)


def test_compact_refused_when_a_law_format_is_coarser():
    from host.errors import UserError

    q = dict(PAPER_Q, theta=12)      # the law holds theta at 2^-12: SENSE's 2^-14 does not fit
    with pytest.raises(UserError, match=r"^--profile compact: SENSE.theta has Q14, finer than the law's Q12"):
        compact.Sender(Codec(q), 1000)
    text = proto.render_c_header_text(proto.load_schema(), q)
    assert "#define UPRISE_COMPACT 0" in text


# -- the firmware (host port over a pty) ------------------------------------------------------

@pytest.fixture(scope="module")
def law_dir(tmp_path_factory):
    from codegen.generate import generate
    from host.config import load_config

    return generate(load_config(), tmp_path_factory.mktemp("law"))


@pytest.fixture
def dut(law_dir):
    """(send, replies, codec) against the real firmware application (host port on a pty)."""
    from codegen.manifest import read_manifest
    from hil.dut_host import launch
    from hil.links import parse_link

    codec = Codec(dict(read_manifest(law_dir).qformats))
    with launch(law_dir=law_dir) as spec, parse_link(spec) as link:
        def replies(until, timeout=2.0):
            import time

            got, end = [], time.monotonic() + timeout
            while time.monotonic() < end:
                f = link.recv(0.05)
                if f is None:
                    continue
                got.append(codec.decode_reply(*f))
                if until(got[-1]):
                    return got
            raise AssertionError(f"no such reply within {timeout} s; got {got[-5:]}")
        yield link.send_frames, replies, codec


def _torque_c(msg):
    from hil.codec import Torque

    return isinstance(msg, Torque)


def _status(fault):
    from hil.codec import Status

    return lambda m: isinstance(m, Status) and m.fault == fault


def _frames(codec, k, sender=None, **phys):
    s = dict(x=0.0, theta=0.01, thetadot=0.0, x_d=0.0, xdot_d=0.0, xddot_d=0.0, phi=0.1) | phys
    return sender.step(k, **s)


def test_firmware_compact_step_is_the_law_on_the_decoded_inputs(dut, law_dir):
    """CONTROL + REF + SENSE: TORQUE_C echoes the counter, carries the cffi law's torque on the
    inputs the harness's decoder computed, rounded to 2^-11 N m; 300 steps of a moving robot."""
    from codegen.claw import load

    send, replies, codec = dut
    law = load(str(law_dir))
    s = compact.Sender(codec, 1000)
    for k in range(300):
        frames, inputs = s.step(k, 0.3 * k * 1e-3, 0.02 - 1e-4 * k, 0.1, 0.5 * k * 1e-3, 0.5, 0.0, 0.1745)
        send(frames)
        t = replies(_torque_c)[-1]
        tau, flags = law.step(inputs)
        assert (t.ctr, t.fault) == (codec.reply_counter(frames), 0)
        assert t.tau == compact.tau16(tau, codec.tau_c_shift) << codec.tau_c_shift, k


def test_firmware_compact_sense_without_setpoints_is_incomplete(dut):
    """A SENSE before any REF (the device was just armed) gives tau 0 and INCOMPLETE."""
    send, replies, codec = dut
    send([(codec.ids["CONTROL"], codec.pack("CONTROL", cmd=1, counter=0))])
    send([(codec.ids["SENSE"], codec.pack("SENSE", enc=0, theta=100, thetadot=0, counter=0))])
    t = replies(_torque_c)[-1]
    assert (t.fault, t.tau) == (codec.fault("INCOMPLETE"), 0)


def test_firmware_compact_rejects_bad_sense_and_ref_frames(dut):
    """Wrong CRC, foreign data ID, a replayed and a far-jumping counter on SENSE: no torque,
    each class reported; a CONTROL that is not RESET is a bad frame; the next fresh SENSE
    runs normally."""
    from hil.codec import e2e_protect

    send, replies, codec = dut
    s = compact.Sender(codec, 1000)
    frames, _ = s.step(0, 0.0, 0.01, 0.0, 0.0, 0.0, 0.0, 0.1)
    send(frames)
    assert replies(_torque_c)[-1].fault == 0
    sense = codec.message("SENSE")

    def good(ctr):
        send([(sense.id, codec.pack("SENSE", enc=ctr, theta=50, thetadot=0, counter=ctr))])
        t = replies(_torque_c)[-1]
        assert (t.fault, t.ctr) == (0, ctr)

    def rejected(frame, fault):
        send([(sense.id, frame)])
        replies(_status(codec.fault(fault)))

    good(1)
    flipped = bytearray(codec.pack("SENSE", enc=2, theta=50, thetadot=0, counter=2))
    flipped[3] ^= 0x10
    rejected(bytes(flipped), "E2E_CRC")
    good(2)
    foreign = e2e_protect(codec.message("REF_TRAJ"), codec.pack("SENSE", enc=3, theta=50, thetadot=0, counter=3), 3)
    rejected(foreign, "E2E_CRC")            # REF_TRAJ's data ID 0x541: the same nibble, another CRC
    good(3)
    rejected(codec.pack("SENSE", enc=3, theta=50, thetadot=0, counter=3), "E2E_COUNTER")   # a replay
    good(4)
    rejected(codec.pack("SENSE", enc=5, theta=50, thetadot=0, counter=4 + 8), "E2E_COUNTER")  # 8 ahead
    good(5)
    e2e = replies(lambda m: type(m).__name__ == "StatusE2E" and m.counter_errors >= 2, 3.0)[-1]
    assert (e2e.crc_errors, e2e.counter_errors) == (2, 2)
    good(6)
    send([(codec.ids["CONTROL"], codec.pack("CONTROL", cmd=0, counter=1))])
    replies(_status(codec.fault("BAD_FRAME")))
    good(7)


def test_firmware_compact_setpoints_expire(dut):
    """A set-point anchor older than 250 periods (no REF for 251 SENSEs): INCOMPLETE, tau 0."""
    send, replies, codec = dut
    s = compact.Sender(codec, 1000)
    frames, _ = s.step(0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    send(frames)
    assert replies(_torque_c)[-1].fault == 0
    faults = []
    for k in range(1, 252):
        send([(codec.ids["SENSE"], codec.pack("SENSE", enc=0, theta=0, thetadot=0, counter=k))])
        faults.append(replies(_torque_c)[-1].fault)
    assert faults[:250] == [0] * 250 and faults[250] == codec.fault("INCOMPLETE")


@pytest.mark.parametrize("scenario,steps", [("paper-stabilize", 3000), ("paper-terrain", 3000),
                                            ("robust-stabilize", 2000)])
def test_hil_run_compact_over_pty_is_bit_exact(scenario, steps, tmp_path):
    """`hil run SC --dut host --profile compact` (a stateful law too): every torque bit-exact."""
    import json

    from hil.cli import main

    js = tmp_path / "r.json"
    rc = main(["run", scenario, "--dut", "host", "--link", "serial:pty", "--profile", "compact",
               "--steps", str(steps), "--json", str(js)])
    rep = json.loads(js.read_text())
    assert rc == 0, rep["failures"]
    assert rep["profile"] == "compact" and rep["cffi_check"]["checked"] == steps
    assert rep["cffi_check"]["bit_mismatches"] == 0 and rep["compact"]["ref_frames"] >= 2


@pytest.mark.parametrize("name", ["paper-stabilize", "paper-terrain"])
def test_compact_closed_loop_within_1mm_1mrad_of_float(name):
    """The whole scenario with what the compact profile carries (C law, device decoding,
    TORQUE_C rounding) against the float loop: within 1 mm / 1 mrad (docs/protocol.md)."""
    import numpy as np

    from codegen.claw import load
    from host.scenario import load_scenario
    from host.sim import simulate

    sc = load_scenario(name)
    got, s = compact.closed_loop(sc, load(sc.config))
    ref = simulate(sc)
    dx = float(np.max(np.abs(got["x"] - ref["x"])))
    dth = float(np.max(np.abs(got["theta"] - ref["theta"])))
    print(f"\n{name}: compact loop vs float: max |dx| {dx * 1e3:.3f} mm, max |dtheta| {dth * 1e3:.3f} mrad, "
          f"{s.ref_frames / s.steps:.4f} REF frames per step")
    assert dx <= 1e-3 and dth <= 1e-3
    assert s.ref_frames / s.steps < 0.05          # the REF traffic stays small next to SENSE + TORQUE_C


@pytest.mark.parametrize("argv,message", [
    (["--profile", "full"], "the full profile needs 189.0 % of the bus worst case (7 frames per step"),
    (["--profile", "full", "--bitrate", "250000"], "the full profile needs 378.0 % of the bus"),
    (["--profile", "compact", "--bitrate", "125000"], "the compact profile needs 192.0 % of the bus"),
    (["--profile", "compact", "--fd"], "--profile compact is a classic CAN profile: drop --fd"),
])
def test_a_profile_the_bus_cannot_carry_is_refused_before_the_run(argv, message, capsys):
    """Over 100 % worst case at --bitrate (default 500 kbit/s): exit 2, one line naming the load."""
    from hil.cli import main

    rc = main(["run", "paper-stabilize", "--dut", "board", "--link", "virtual:uprise-refuse", *argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err[-1].startswith("hil: error: ") and message in err[-1], err


@pytest.mark.vcan
def test_default_classic_run_over_vcan0_is_two_frames_per_step(law_dir, tmp_path):
    """Acceptance (issue 10): `hil run paper-stabilize --dut host --link socketcan:vcan0` takes
    the compact profile by default; the candump log has one SENSE and one TORQUE_C per step,
    the REF and STATUS frames are rare, and the report's bus load is 48 % at 500 kbit/s."""
    import collections
    import json

    import can

    from hil.cli import main
    from hil.links import LinkError, parse_link

    try:
        parse_link("socketcan:vcan0").close()
    except (LinkError, OSError) as exc:
        pytest.skip(f"no vcan0 here ({exc}); run via python3 -m hil.uml -- pytest -m vcan")
    js, log = tmp_path / "r.json", tmp_path / "run.log"
    rc = main(["run", "paper-stabilize", "--dut", "host", "--link", "socketcan:vcan0", "--law", str(law_dir),
               "--log", str(log), "--json", str(js)])
    rep = json.loads(js.read_text())
    assert rc == 0, rep["failures"]
    steps = rep["steps"]
    assert rep["profile"] == "compact" and steps == 10000 and rep["cffi_check"]["bit_mismatches"] == 0
    by_id = collections.Counter(m.arbitration_id for m in can.LogReader(str(log)))
    codec = Codec(PAPER_Q)
    ids = codec.ids
    assert by_id[ids["SENSE"]] == steps and by_id[ids["TORQUE_C"]] == steps
    events = sum(by_id[ids[n]] for n in ("REF_TRAJ", "REF_SLOPE", "CONTROL", "STATUS", "STATUS_E2E"))
    assert set(by_id) <= {ids[n] for n in ("SENSE", "TORQUE_C", "REF_TRAJ", "REF_SLOPE", "CONTROL", "STATUS",
                                           "STATUS_E2E")}
    assert events / steps < 0.05, by_id
    import cantools           # ordinary tools decode the traffic with the generated DBC

    db = cantools.database.load_file(str(law_dir / "uprise.dbc"))
    decoded = [db.decode_message(m.arbitration_id, m.data) for m in can.LogReader(str(log))]
    thetas = [d["theta"] for d in decoded if set(d) >= {"enc", "theta", "thetadot"}]
    assert len(thetas) == steps and abs(thetas[0] - 0.2) < 1e-4 and max(map(abs, thetas)) < 1.0
    bus = rep["bus"]
    assert (bus["frames_per_step"], bus["bits_per_step_worst"], bus["load_worst_pct"]) == (2, 240, 48.0)
    assert bus["load_worst_with_ref_pct"] <= 50.0
    print(f"\nvcan0 candump: {dict(by_id)}; {sum(by_id.values()) / steps:.4f} frames per step in all; "
          f"bus {bus['load_worst_pct']} % worst, {bus['load_worst_with_ref_pct']} % with the REF frames")


@pytest.mark.parametrize("scenario", ["paper-stabilize", "paper-terrain"])
def test_compiled_and_python_loops_send_the_same_compact_steps(scenario, tmp_path):
    """The engine's copy of the sender (engine.c) and hil/compact.py's: over the host port,
    the same decoded inputs at every step, the same REF frames, the same torques. (Stateless
    laws: a stateful one restarts its observer after a device TIMEOUT, which a pause of the
    slower Python loop can cause; both runs are then correct but not the same trajectory.)"""
    import numpy as np

    from codegen.generate import generate
    from hil.dut_host import launch
    from hil.links import parse_link
    from hil.runner import RunOptions, Runner, load_law
    from host.scenario import load_scenario

    sc = load_scenario(scenario)
    law_dir = generate(sc.config, tmp_path / "law")
    law, _ = load_law(str(law_dir), "on", sc.config)
    out = {}
    for eng in ("on", "off"):
        opts = RunOptions(steps=2500, tolerance=law.tolerance, progress=False, deadline=float("inf"),
                          profile="compact", engine=eng)
        with launch(law_dir=law_dir, config=sc.config) as spec, parse_link(spec) as lk:
            runner = Runner(sc, lk, law, opts)
            rep = runner.run()
        assert rep["pass"] and rep["engine"] == ("compiled" if eng == "on" else "python"), rep["failures"]
        out[eng] = (runner.trace.raw[:2500].copy(), runner.trace.tau_raw[:2500].copy(), rep["compact"])
    assert np.array_equal(out["on"][0], out["off"][0]) and np.array_equal(out["on"][1], out["off"][1])
    assert out["on"][2] == out["off"][2] and out["on"][2]["ref_frames"] > 2


def test_serial_overload_is_refused_on_a_real_line_only():
    """A tty at 115200 baud cannot carry 1 kHz steps (27 bytes a step: 234 %): refused in one
    line; a pty or a TCP socket (QEMU) has no line, so the same figure is only reported."""
    from hil.commands.run import refuse_overload
    from host.errors import UserError

    bus = {"kind": "serial", "baud": 115200, "bytes_per_step": 27, "bits_per_step": 270, "load_pct": 234.38,
           "load_worst_pct": 234.38, "profile": "compact", "line": True}
    with pytest.raises(UserError, match=r"^the compact profile needs 234.4 % of the line worst case .* "
                                         r"use a higher --bitrate"):
        refuse_overload(bus)
    refuse_overload(dict(bus, line=False))
    refuse_overload(dict(bus, load_worst_pct=80.0))
