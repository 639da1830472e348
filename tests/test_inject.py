"""issue 11: `hil run --inject` against the real host-port firmware: every injected fault's
expected reaction is verified and reported; a device that reacts otherwise fails the run."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys

import pytest

from codegen.generate import generate
from hil.inject import CLASSES, EXPECTED, parse_inject
from host.config import load_config
from host.errors import UserError

ACCEPTANCE = "drop=0.01,corrupt=0.001,silence=5.0s+0.1"
ALL = ("drop=0.01,duplicate=0.005,reorder=0.005,corrupt=0.003,delay=0.002+0.003,delay=@1200+0.06,"
       "silence=1.5s+0.1,envelope=@800,nonfinite=2.2s,kill=@2600")


@pytest.fixture(scope="module")
def law_dir(tmp_path_factory):
    return generate(load_config(), tmp_path_factory.mktemp("law"))


def hil_run(*argv, json_path=None):
    cmd = [sys.executable, "-m", "hil.cli", "run", *argv]
    if json_path is not None:
        cmd += ["--json", str(json_path)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    rep = json.loads(json_path.read_text()) if json_path is not None and json_path.exists() else None
    return r, rep


def test_acceptance_command_passes_with_every_fault_caught_and_reported(tmp_path):
    js = tmp_path / "r.json"
    r, rep = hil_run("paper-stabilize", "--dut", "host", "--link", "serial:pty", "--inject", ACCEPTANCE, json_path=js)
    assert r.returncode == 0, r.stdout + r.stderr
    inj = rep["injection"]
    cls = inj["classes"]
    assert set(cls) == {"drop", "corrupt", "silence"}
    assert cls["drop"]["injected"] >= 50 and cls["corrupt"]["injected"] >= 3 and cls["silence"]["injected"] == 1
    for c in cls.values():
        assert c["verified"] == c["injected"] and c["failed"] == 0
    assert inj["unexplained_total"] == 0
    # injected faults and observed reactions side by side, in the JSON and in the summary
    f = next(f for f in inj["faults"] if f["class"] == "corrupt")
    assert f["expected"] == "rejected" and "no TORQUE" in f["observed"] and "STATUS BAD_FRAME" in f["observed"]
    f = next(f for f in inj["faults"] if f["class"] == "silence")
    assert f["step"] == 5000 and "STATUS TIMEOUT (last_seq 5000" in f["observed"]
    assert "reaction(s) verified, 0 unexplained" in r.stdout
    assert rep["steps"] == 10000 and rep["pass"] is True


def test_every_class_against_the_firmware(tmp_path, law_dir):
    js = tmp_path / "r.json"
    # the seed: one whose rate faults leave the one-shot items (envelope, nonfinite, kill) unblocked;
    # the draws depend on the frames per step (seed 7 until REF_P made it six: nonfinite blocked)
    r, rep = hil_run("paper-stabilize", "--dut", "host", "--law", str(law_dir), "--steps", "3000",
                     "--inject", ALL, "--inject-seed", "1", json_path=js)
    assert r.returncode == 0, r.stdout + r.stderr
    cls = rep["injection"]["classes"]
    assert set(cls) == set(CLASSES)
    for name, c in cls.items():
        assert c["injected"] >= 1 and c["verified"] == c["injected"], (name, c)
    kinds = {f["expected"].removesuffix("_fall") for f in rep["injection"]["faults"]}   # theta latches FALL
    # both branches of drop/reorder/duplicate and the timeout branch of delay were exercised
    assert {"incomplete", "no_reply", "rejected", "timeout", "latch_envelope", "latch_rejected", "restart",
            "normal"} <= kinds


def test_same_seed_same_faults(tmp_path, law_dir):
    reps = []
    for i in range(2):
        js = tmp_path / f"r{i}.json"
        r, rep = hil_run("paper-stabilize", "--dut", "host", "--law", str(law_dir), "--steps", "1500",
                         "--inject", "drop=0.01,reorder=0.01,duplicate=0.01", "--inject-seed", "3", json_path=js)
        assert r.returncode == 0, r.stdout
        reps.append([(f["step"], f["class"], f["detail"]) for f in rep["injection"]["faults"]])
    assert reps[0] == reps[1] and len(reps[0]) > 10
    js = tmp_path / "other.json"
    _, rep = hil_run("paper-stabilize", "--dut", "host", "--law", str(law_dir), "--steps", "1500",
                     "--inject", "drop=0.01,reorder=0.01,duplicate=0.01", "--inject-seed", "4", json_path=js)
    assert [(f["step"], f["class"], f["detail"]) for f in rep["injection"]["faults"]] != reps[0]


def _misbuilt_law(law_dir, tmp_path, old, new):
    d = tmp_path / "law-misbuilt"
    shutil.copytree(law_dir, d)
    h = d / "uprise_law.h"
    text = h.read_text()
    assert old in text
    h.write_text(text.replace(old, new))
    return d


def test_a_device_without_its_timeout_fails_the_silence_check(tmp_path, law_dir):
    """Mis-built device: TIMEOUT 1000x too long. The silence then shows no TIMEOUT: exit 1."""
    import re

    ticks = re.search(r"#define UPRISE_TIMEOUT_TICKS (\d+)u?", (law_dir / "uprise_law.h").read_text())
    bad = _misbuilt_law(law_dir, tmp_path, ticks.group(0), ticks.group(0).replace(ticks.group(1), "20000"))
    js = tmp_path / "r.json"
    r, rep = hil_run("paper-stabilize", "--dut", "host", "--law", str(bad), "--cffi", "off", "--steps", "1200",
                     "--inject", "silence=1.0s+0.1", json_path=js)
    assert r.returncode == 1, r.stdout
    f = rep["injection"]["faults"][0]
    assert f["class"] == "silence" and f["ok"] is False and "STATUS TIMEOUT" not in f["observed"]
    assert "without the expected reaction" in rep["failures"][0]


def test_a_device_that_runs_incomplete_steps_fails_the_drop_check(tmp_path, law_dir, monkeypatch):
    """Mis-built firmware (app.c runs the law on a COMMIT whatever arrived): drops are not caught."""
    from codegen import firmware
    from hil.cli import main

    fw = tmp_path / "firmware"
    shutil.copytree(firmware.FIRMWARE_DIR, fw)
    app = fw / "app" / "app.c"
    text = app.read_text()
    assert "if (g.parts != PARTS_ALL) {" in text
    app.write_text(text.replace("if (g.parts != PARTS_ALL) {", "if (g.parts == 0xFFu) {"))
    monkeypatch.setattr(firmware, "FIRMWARE_DIR", fw)
    js = tmp_path / "r.json"
    rc = main(["run", "paper-stabilize", "--dut", "host", "--law", str(law_dir), "--steps", "1500",
               "--inject", "drop=0.02", "--json", str(js)])
    rep = json.loads(js.read_text())
    assert rc == 1
    bad = [f for f in rep["injection"]["faults"] if f["ok"] is False]
    assert bad and all(f["expected"] == "incomplete" for f in bad)
    assert "TORQUE fault NONE" in bad[0]["observed"]


def test_expected_reaction_table():
    """The promises the checker holds the firmware to (docs/faults.md states the same)."""
    assert CLASSES == ("drop", "duplicate", "reorder", "corrupt", "delay", "silence", "envelope", "nonfinite", "kill")
    assert "INCOMPLETE" in EXPECTED["drop"] and "no TORQUE" in EXPECTED["drop"]
    assert "BAD_FRAME" in EXPECTED["corrupt"] and "rejected" in EXPECTED["corrupt"]
    assert "TIMEOUT" in EXPECTED["silence"] and "zero torque" in EXPECTED["silence"]
    assert "latched" in EXPECTED["envelope"] and "cmd=1" in EXPECTED["envelope"]
    assert "REJECTED" in EXPECTED["nonfinite"]
    from pathlib import Path

    doc = (Path(__file__).parent.parent / "docs" / "faults.md").read_text()
    for c in CLASSES:
        assert f"`{c}`" in doc


@pytest.mark.parametrize("spec,message", [
    ("bogus=0.1", r"unknown class 'bogus'"),
    ("drop", r"needs a value"),
    ("drop=2", r"rate must be in \(0, 1\]"),
    ("drop=nan", r"rate must be finite"),
    ("drop=x", r"rate 'x' is not a number"),
    ("silence=0.1", r"silence needs a duration"),
    ("silence=0.01+0.1", r"silence is at a time or step"),
    ("delay=@5", r"delay needs a duration"),
    ("delay=@5+20", r"duration must be in \(0, 10\] s"),
    ("drop=@0", r"step 0 is the reset step"),
    ("drop=@9-3", r"is empty"),
    ("kill=1.0s+2", r"kill takes no duration"),
])
def test_bad_inject_spec(spec, message):
    with pytest.raises(UserError, match=message) as err:
        parse_inject(spec)
    assert "\n" not in str(err.value) and str(err.value).startswith("--inject ")


@pytest.mark.parametrize("argv,message", [
    (["--dut", "host", "--inject", "silence=1.0s+0.01"], "less than twice the device's TIMEOUT"),
    (["--dut", "host", "--inject", "drop=0.1", "--realtime"], "runs in lockstep"),
    (["--dut", "reference", "--inject", "drop=0.1"], "the reference DUT has no firmware"),
    (["--dut", "board", "--link", "virtual:inj", "--bitrate", "1000000", "--inject", "corrupt=0.1"],
     "corrupt: needs a serial link"),
    (["--dut", "board", "--link", "virtual:inj", "--bitrate", "1000000", "--inject", "kill=@3"], "kill: needs --dut host"),
])
def test_bad_inject_use_is_one_line(argv, message, law_dir):
    r = subprocess.run([sys.executable, "-m", "hil.cli", "run", "paper-stabilize", "--law", str(law_dir),
                        "--steps", "10", *argv], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stdout + r.stderr
    err = [ln for ln in r.stderr.splitlines() if ln.startswith("hil: error:")]
    assert len(err) == 1 and message in err[0], r.stderr


def _has_vcan0() -> bool:
    from hil.links import parse_link

    try:
        with parse_link("socketcan:vcan0"):
            return True
    except Exception:  # noqa: BLE001 -- any failure means: not here
        return False


@pytest.mark.vcan
@pytest.mark.parametrize("link,spec", [
    ("socketcan:vcan0", "drop=0.01,duplicate=0.01,reorder=0.01,silence=0.8s+0.1,envelope=@1200,nonfinite=@1500"),
    ("socketcan:vcan0,fd", "drop=0.01,duplicate=0.01,delay=@900+0.06,envelope=@1200"),
], ids=["classic", "fd"])
def test_inject_over_vcan0(tmp_path, law_dir, link, spec):
    if not _has_vcan0():
        pytest.skip("no vcan0 here: run inside `python3 -m hil.uml -- pytest -m vcan` (./run test does)")
    js = tmp_path / "r.json"
    # --inject runs the full-precision profile: 189 % of 500 kbit/s, so a 1 Mbit/s bus (94 %)
    r, rep = hil_run("paper-stabilize", "--dut", "host", "--link", link, "--law", str(law_dir), "--steps", "2000",
                     "--bitrate", "1000000", "--inject", spec, json_path=js)
    assert r.returncode == 0, r.stdout + r.stderr
    inj = rep["injection"]
    assert inj["unexplained_total"] == 0 and inj["injected_total"] >= 10
    assert all(c["verified"] == c["injected"] >= 1 for c in inj["classes"].values()), inj["classes"]


@pytest.mark.qemu
def test_inject_against_the_stm32_image_in_qemu(tmp_path):
    """The STM32F405 image (TIMEOUT 250 ms there): drops, corrupted bytes on its USART, a silence."""
    if shutil.which("qemu-system-arm") is None or shutil.which("arm-none-eabi-gcc") is None:
        pytest.skip("needs qemu-system-arm and arm-none-eabi-gcc")
    js = tmp_path / "r.json"
    r, rep = hil_run("paper-stabilize", "--dut", "qemu", "--steps", "1500",
                     "--inject", "drop=0.01,corrupt=0.005,silence=1.0s+0.6", json_path=js)
    assert r.returncode == 0, r.stdout + r.stderr
    cls = rep["injection"]["classes"]
    assert cls["silence"]["verified"] == 1 and cls["corrupt"]["verified"] == cls["corrupt"]["injected"] >= 2
    assert rep["injection"]["unexplained_total"] == 0


def _checker_link():
    from codegen.numeric import wire_formats
    from hil.codec import Codec
    from hil.inject import InjectingLink
    from hil.links import Link

    class Null(Link):
        ser = None

        def _send(self, frames):
            pass

        def _recv(self, timeout):
            return None

    codec = Codec(wire_formats(load_config()))
    return InjectingLink(Null("null"), parse_inject("corrupt=0.5"), codec, dt=1e-3, device_timeout=0.02), codec


@pytest.mark.parametrize("later_count,ok", [(4, True), (3, False)])
def test_corrupt_while_a_timeout_is_current_is_judged_by_the_counter(later_count, ok):
    """A pause on our side left the device in TIMEOUT; a corrupted packet then does not change the
    reported fault (garbage does not mask TIMEOUT), it is only counted: the verdict follows the counter,
    not the load that caused the TIMEOUT."""
    from hil.codec import Status
    from hil.inject import Fault, SeqTorque as Torque

    lk, codec = _checker_link()
    F = codec.schema.enums["fault"]
    f = Fault(5, "corrupt", "rejected", "test")
    lk.faults, lk.expect = [f], {5: f}
    for k in range(5):
        lk.seen[k].torques.append(Torque(seq=k + 1, flags=0, fault=0, tau=1))
    lk.seen[4].statuses.append(Status(ctr=0, fault=F["TIMEOUT"], mode=2, last_seq=5, bad_frames=3))
    lk.seen[6].torques.append(Torque(seq=7, flags=0, fault=0, tau=1))
    lk.seen[6].statuses.append(Status(ctr=1, fault=F["NONE"], mode=1, last_seq=7, bad_frames=later_count))
    faults, unexplained = lk.evaluate(7)
    assert faults[0].ok is ok and unexplained == []
