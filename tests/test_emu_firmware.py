"""`--dut emu`: the very STM32 ELFs that `codegen build --target stm32` writes, run by the
instruction-level emulator (hil/emu) with its register models, in closed loop.

- paper-stabilize on all three boards (F405 serial and CAN, F103 CAN, F100 serial): every
  torque bit-identical to the cffi law and within the proven bound of the float reference;
- the same F405 and F100 images over serial give the very same torques in QEMU;
- lockstep runs repeat bit for bit (torques and per-step cycle counts);
- a starved IWDG resets the core and the firmware comes back in its safe state;
- a broken bxCAN driver (filter bank in mask mode instead of list mode, a mailbox written
  while not empty, the CAN clock never enabled) fails;
- the `hil run --dut emu` command line, its report and its bad-input errors.
The `vcan`-marked tests run the acceptance command over a real vcan0 (inside the UML guest).
"""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
import uuid

import pytest

from codegen import firmware
from codegen.generate import generate
from hil import dut_emu, dut_qemu
from hil.codec import LAW_INPUTS, Codec
from hil.links import parse_link
from hil.runner import RunOptions, Runner, load_law
from host.config import load_config
from host.scenario import load_scenario

pytestmark = [pytest.mark.arm,
              pytest.mark.skipif(shutil.which("arm-none-eabi-gcc") is None, reason="arm-none-eabi-gcc missing")]

SCENARIO = "paper-stabilize"
REPLY_TIMEOUT_S = 10.0     # liveness only: emulated time decides every verdict


def _law_cfg():
    # the QEMU images need a long TIMEOUT (hil/dut_qemu.py); the same law serves both emulators
    return load_config().replace(limits={"timeout_ms": dut_qemu.QEMU_TIMEOUT_MS})


def _device_torques(runner) -> list[float]:
    """The device's torque per step, N m (0 where no reply came)."""
    tr = runner.trace
    return list(tr.tau_raw[:tr.steps] * 2.0 ** -runner.law.qformats["tau"])


@pytest.fixture(scope="module")
def law_dir(tmp_path_factory):
    return generate(_law_cfg(), tmp_path_factory.mktemp("law"))


@pytest.fixture(scope="module")
def builds(law_dir, tmp_path_factory):
    return {b: firmware.build_stm32(law_dir, tmp_path_factory.mktemp(b), board=b) for b in ("f405", "f103", "f100")}


def closed_loop(elf, board, link, law_dir, steps=None, profile="full"):
    """Runner against an EmuDut; returns (report, profile, device torques)."""
    sc = load_scenario(SCENARIO)
    law, _ = load_law(str(law_dir), "on", sc.config, also_accept=(_law_cfg().digest(),))
    opts = RunOptions(steps=steps, reply_timeout=REPLY_TIMEOUT_S, tolerance=law.tolerance, check_cffi=True,
                      progress=False, deadline=float("inf"), profile=profile)
    with dut_emu.EmuDut(elf, board, control_hz=sc.config.rate.control_hz) as dut:
        spec = dut.start(link)
        with parse_link(spec) as lk:
            runner = Runner(sc, lk, law, opts, label=f"emu {board}")
            rep = runner.run()
        prof = dut.profile()
        steps_cycles = list(dut.session.steps)
    return rep, prof, _device_torques(runner), steps_cycles


def assert_all_checks(rep, n):
    assert rep["pass"], (rep["failures"], rep["events"][:5])
    assert rep["replies"] == n and rep["no_reply"] == 0 and rep["stale_seq"] == 0
    assert rep["cffi_check"]["checked"] == n and rep["cffi_check"]["bit_mismatches"] == 0
    ref = rep["reference_check"]
    assert ref["violations"] == 0 and ref["max_abs_err"] <= ref["tolerance"] < 1e-3
    assert rep["faults_seen"] == {}


def assert_profile(prof, build, n):
    assert prof["replies"] == n and prof["resets"] == [] and prof["faults"] == [] and prof["violations"] == []
    for k in ("isr_cycles", "law_cycles", "busy_cycles", "latency_cycles"):
        assert 0 < prof[k]["min"] <= prof[k]["mean"] <= prof[k]["max"], k
    # the painted stack never went deeper than the call-graph analysis of the build allows
    assert 0 < prof["stack_high_water_bytes"] <= build.stack_worst, (prof["stack_high_water_bytes"], build.stack_worst)


RUNS = [("f405", "serial"), ("f100", "serial"), ("f103", "virtual"), ("f405", "virtual")]


@pytest.fixture(scope="module")
def emu_runs(builds, law_dir):
    out = {}
    for board, kind in RUNS:
        link = "serial" if kind == "serial" else f"virtual:emu-{uuid.uuid4().hex[:8]}"
        t0 = time.monotonic()
        out[(board, kind)] = (*closed_loop(builds[board].elf, board, link, law_dir), time.monotonic() - t0)
    return out


@pytest.mark.slow
@pytest.mark.parametrize("board,kind", RUNS, ids=[f"{b}-{k}" for b, k in RUNS])
def test_paper_stabilize_bit_exact_on_every_board(board, kind, emu_runs, builds):
    rep, prof, taus, _, wall = emu_runs[(board, kind)]
    n = load_scenario(SCENARIO).n_steps
    assert_all_checks(rep, n)
    assert_profile(prof, builds[board], n)
    print(f"\n{board} over {kind}: {n / wall:.0f} steps/s (incl. start-up), ISR {prof['isr_cycles']['mean']:.0f} "
          f"law {prof['law_cycles']['mean']:.0f} busy {prof['busy_cycles']['mean']:.0f} cycles/step, "
          f"stack {prof['stack_high_water_bytes']} B")


@pytest.mark.slow
@pytest.mark.qemu
@pytest.mark.parametrize("board", ["f405", "f100"])
def test_qemu_and_emulator_give_the_same_torques(board, emu_runs, builds, law_dir):
    if shutil.which("qemu-system-arm") is None:
        pytest.skip("qemu-system-arm missing (./run setup installs it)")
    sc = load_scenario(SCENARIO)
    law, _ = load_law(str(law_dir), "on", sc.config, also_accept=(_law_cfg().digest(),))
    opts = RunOptions(reply_timeout=REPLY_TIMEOUT_S, tolerance=law.tolerance, progress=False,
                      deadline=float("inf"))
    with dut_qemu.QemuDut(builds[board].elf, board) as q:
        q.start()
        q.connect(sync=True)
        q.disconnect()
        with parse_link(f"serial:{q.url}") as lk:
            runner = Runner(sc, lk, law, opts, label=f"qemu {board}")
            rep = runner.run()
    assert rep["pass"], rep["failures"]
    qemu_taus = _device_torques(runner)
    emu_taus = emu_runs[(board, "serial")][2]
    assert len(qemu_taus) == len(emu_taus) == sc.n_steps
    first = next((i for i, (a, b) in enumerate(zip(qemu_taus, emu_taus)) if a != b), None)
    assert first is None, f"step {first}: QEMU tau {qemu_taus[first]} != emulator tau {emu_taus[first]}"


def test_lockstep_is_repeatable_bit_for_bit(builds, law_dir):
    a = closed_loop(builds["f103"].elf, "f103", f"virtual:emu-{uuid.uuid4().hex[:8]}", law_dir, steps=400)
    b = closed_loop(builds["f103"].elf, "f103", f"virtual:emu-{uuid.uuid4().hex[:8]}", law_dir, steps=400)
    assert a[0]["pass"] and b[0]["pass"]
    assert a[2] == b[2]                       # torques
    assert a[3] == b[3]                       # (isr, law, busy, latency) cycles of every step


@pytest.mark.parametrize("board", ["f405", "f100"])
def test_serial_fast_path_is_the_python_models_cycle_for_cycle(board, builds, law_dir, monkeypatch):
    """The C hook's USART1/NVIC/WFI fast path (hil/emu/fast.py) against the Python models
    alone (UPRISE_EMU_SLOW=1): same torques and the same (ISR, law, busy, latency) cycles of
    every step, and both repeat bit for bit."""
    fast = closed_loop(builds[board].elf, board, "serial", law_dir, steps=300)
    again = closed_loop(builds[board].elf, board, "serial", law_dir, steps=300)
    monkeypatch.setenv("UPRISE_EMU_SLOW", "1")
    slow = closed_loop(builds[board].elf, board, "serial", law_dir, steps=300)
    for r in (fast, again, slow):
        assert r[0]["pass"] and r[0]["cffi_check"]["bit_mismatches"] == 0
    fp, sp = fast[1]["emulator_fast_path"], slow[1]["emulator_fast_path"]
    assert fp["on"] and fp["entries"] > 0.9 * fast[1]["exceptions_taken"] and fp["wfi_wakes"] > 10 * 300  # it did the work
    assert not sp["on"] and sp["entries"] == sp["returns"] == sp["wfi_wakes"] == 0
    assert fast[2] == again[2] == slow[2]
    assert fast[3] == again[3] == slow[3]
    # (the totals at the end, exceptions_taken and emulated_s, depend on whether the profile
    # is read before or after the emulator's slice up to the next gate: not compared)
    assert fast[1]["stack_high_water_bytes"] == slow[1]["stack_high_water_bytes"]


# -- direct CAN host for the fault tests ---------------------------------------------------------
class CanHost:
    def __init__(self, law_dir, channel):
        import can

        sc = load_scenario(SCENARIO)
        law, _ = load_law(str(law_dir), "off", sc.config, also_accept=(_law_cfg().digest(),))
        self.codec = Codec(law.qformats)
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        self.can = can

    def send(self, frames):
        for i, d in frames:
            self.bus.send(self.can.Message(arbitration_id=i, data=d, is_extended_id=i > 0x7FF))

    def step(self, seq, theta=0, cmd=0, timeout=REPLY_TIMEOUT_S):
        raw = dict.fromkeys(LAW_INPUTS, 0)
        raw["theta"] = theta
        frames = self.codec.request_frames(raw, seq, cmd=cmd)
        self.send(frames)
        return self.reply(self.codec.reply_counter(frames), timeout)

    def reply(self, ctr, timeout=REPLY_TIMEOUT_S):
        """The TORQUE echoing E2E counter ``ctr``."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            msg = self.bus.recv(0.05)
            if msg is not None and msg.arbitration_id == self.codec.ids["TORQUE"]:
                t = self.codec.decode_reply(msg.arbitration_id, bytes(msg.data))
                if t.ctr == ctr:
                    return t
        return None

    def close(self):
        self.bus.shutdown()


@pytest.fixture
def can_dut(builds, law_dir):
    duts = []

    def make(elf=None, board="f405"):
        ch = f"emu-{uuid.uuid4().hex[:8]}"
        dut = dut_emu.EmuDut(elf or builds[board].elf, board)
        dut.start(f"virtual:{ch}")
        host = CanHost(law_dir, ch)
        duts.append((dut, host))
        return dut, host

    yield make
    for dut, host in duts:
        host.close()
        dut.session.stop()


def test_starved_watchdog_resets_and_the_firmware_boots_into_its_safe_state(can_dut):
    dut, host = can_dut()
    m = dut.machine
    assert host.step(1, cmd=1).fault == 0
    # wedge the SysTick handler (a hung ISR): the main loop stops refreshing the IWDG
    addr = m.symbols["SysTick_Handler"]
    orig, t_wedge = dut.session.call(lambda mm: (mm.patch_code(addr, b"\xfe\xe7"), mm.cyc))   # b .
    reset = m.system_reset

    def unwedge_on_reset(cause):
        m.patch_code(addr, orig)                                           # the fault was transient
        reset(cause)

    m.system_reset = unwedge_on_reset                                      # called in the emulator thread
    seq = 2
    while not m.resets and seq < 6:                                        # the next tick hangs the core
        host.step(seq, timeout=2.0)
        seq += 1
    assert [c for _, c in m.resets] == ["IWDG"]
    fault = host.codec.schema.enums["fault"]
    t = host.step(seq)
    assert t.fault == fault["WATCHDOG"] and t.tau == 0                     # latched after the reboot
    assert host.step(seq + 1).fault == fault["WATCHDOG"]
    assert host.step(seq + 2, cmd=1).fault == 0                            # a RESET command clears it
    # the firmware's refresh stopped at the wedge: ~50 ms later (IWDG RLR 400, LSI 32 kHz / 4)
    assert 0.04 < (m.resets[0][0] - t_wedge) / m.hz < 0.06


def test_foreign_frames_are_filtered_by_the_hardware(can_dut):
    dut, host = can_dut(board="f103")
    assert host.step(1, cmd=1).fault == 0
    # another node's traffic: not in the identifier list, extended, remote
    host.send([(0x126, bytes(8)), (0x7FF, bytes(8)), (0x120 | 0x10000, bytes(8))])
    import can

    host.bus.send(can.Message(arbitration_id=0x120, is_remote_frame=True, is_extended_id=False, dlc=8))
    t = host.step(2)
    assert t is not None and t.fault == 0                                  # no BAD_FRAME: never reached the CPU
    assert dut.machine.can.stats["rx_filtered_out"] == 4


def patched_build(law_dir, tmp_path, monkeypatch, board, old, new):
    src = tmp_path / "firmware"
    shutil.copytree(firmware.FIRMWARE_DIR, src)
    path = src / "stm32" / ("bxcan.c" if "CAN" in old else f"board_{board}.c")
    text = path.read_text()
    assert old in text, old
    path.write_text(text.replace(old, new))
    monkeypatch.setattr(firmware, "FIRMWARE_DIR", src)
    return firmware.build_stm32(law_dir, tmp_path / "build", board=board).elf


def test_filter_bank_in_mask_mode_breaks_the_run(law_dir, tmp_path, monkeypatch):
    """bxcan.c sets its banks to identifier-list mode; in mask mode each pair of ids becomes an
    id and a mask (bank 1: id 0x125 mask 0x124, id 0x140 mask 0x141; bank 2: 0x142 / 0x143, ...),
    and no filter passes REF_TRAJ (0x141): no set-point ever arrives, every compact step is
    INCOMPLETE."""
    elf = patched_build(law_dir, tmp_path, monkeypatch, "f103", "CAN_FM1R |= RX_BANK_MASK;", "CAN_FM1R &= ~RX_BANK_MASK;")
    rep, prof, _, _ = closed_loop(elf, "f103", f"virtual:emu-{uuid.uuid4().hex[:8]}", law_dir, steps=30,
                                  profile="compact")
    assert not rep["pass"]
    assert rep["fault_steps"] == 30 and set(rep["faults_seen"]) == {"INCOMPLETE"}


def test_mailbox_written_while_not_empty_is_a_loud_failure(law_dir, tmp_path, monkeypatch, can_dut):
    """A bxcan_send that always uses mailbox 0: the TORQUE and the STATUS of a fall leave back
    to back, the second write hits a pending mailbox (write-protected on silicon)."""
    elf = patched_build(law_dir, tmp_path, monkeypatch, "f405",
                        "if ((CAN_TSR & (CAN_TSR_TME0 << m)) != 0u) {", "if (m == 0u) {")
    dut, host = can_dut(elf=elf)
    fall = 1 << 30                                                         # |theta| far beyond the fall limit
    host.step(1, theta=fall, cmd=1, timeout=3.0)
    deadline = time.monotonic() + REPLY_TIMEOUT_S
    while dut.session.error is None and time.monotonic() < deadline:
        time.sleep(0.05)
    with pytest.raises(Exception, match=r"TX mailbox 0 written while not empty"):
        dut.stop()


def test_can_clock_never_enabled_is_a_loud_failure(law_dir, tmp_path, monkeypatch):
    elf = patched_build(law_dir, tmp_path, monkeypatch, "f405", "RCC_APB1ENR |= (1u << 25);", "(void)0;")
    with pytest.raises(Exception, match=r"CAN1 accessed at 0x40006400 while its clock is off"):
        with dut_emu.EmuDut(elf, "f405") as dut:
            dut.start("serial")


# -- command line -----------------------------------------------------------------------------
@pytest.mark.parametrize("board,link,mhz", [("f103", "virtual", 72), ("f405", "serial", 168), ("f100", "serial", 24)])
def test_hil_run_cli_reports_cycles_and_stack(board, link, mhz, law_dir, tmp_path):
    js = tmp_path / "rep.json"
    link = f"virtual:cli-{uuid.uuid4().hex[:8]}" if link == "virtual" else link
    r = subprocess.run([sys.executable, "-m", "hil.cli", "run", SCENARIO, "--dut", "emu", "--board", board,
                        "--link", link, "--law", str(law_dir), "--steps", "300",
                        "--timeout-ms", "10000", "--json", str(js)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, (r.stdout, r.stderr)
    rep = json.loads(js.read_text())
    assert rep["pass"] and rep["dut"] == "emu" and rep["cffi_check"]["bit_mismatches"] == 0
    p = rep["device_profile"]
    assert p["board"] == board and p["sysclk_hz"] == mhz * 1_000_000 and p["replies"] == 300
    assert p["law_cycles"]["max"] > 0 and p["isr_cycles"]["max"] > 0 and p["busy_cycles"]["max"] > 0
    assert 0 < p["stack_high_water_bytes"] < p["stack_region_bytes"]
    assert {"exception_entry", "exception_exit", "flash_ws_non_sequential", "taken_branch_penalty"} <= set(p["cycle_model"])
    assert p["emulator_fast_path"]["on"] and (link != "serial" or p["emulator_fast_path"]["entries"] > 0)
    assert f"emulator ({board}, {mhz} MHz): cycles per step" in r.stdout
    if link == "serial":   # the line load is the image's USART1 rate, not the pty's nominal one
        from codegen.firmware import uart_baud

        assert rep["bus"]["kind"] == "serial" and rep["bus"]["baud"] == uart_baud() == 921600


@pytest.mark.parametrize("argv,message", [
    (["--board", "f100", "--link", "virtual:x"], "the f100 has no CAN controller"),
    (["--board", "f103", "--link", "virtual:x,fd"], "CAN FD"),
    (["--board", "f405", "--link", "tcp:1234"], "bad link 'tcp:1234'"),
    (["--board", "f405", "--realtime"], "--realtime: --dut emu runs on its own emulated clock"),
])
def test_bad_emu_options_are_one_line_errors(argv, message, law_dir):
    r = subprocess.run([sys.executable, "-m", "hil.cli", "run", SCENARIO, "--dut", "emu", "--steps", "5",
                        "--law", str(law_dir), *argv], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("hil: error:") and message in lines[0], r.stderr


# -- over a real vcan0 (UML guest) -----------------------------------------------------------------
def _has_vcan0() -> bool:
    try:
        with parse_link("socketcan:vcan0"):
            return True
    except Exception:  # noqa: BLE001
        return False


@pytest.mark.vcan
@pytest.mark.slow
@pytest.mark.parametrize("board", ["f103", "f405"])
def test_acceptance_command_over_vcan0(board, law_dir, tmp_path):
    """`hil run paper-stabilize --dut emu --board B --link socketcan:vcan0 --json F`."""
    if not _has_vcan0():
        pytest.skip("no vcan0 here: run inside `python3 -m hil.uml -- pytest -m vcan` (./run test does)")
    js = tmp_path / "rep.json"
    r = subprocess.run([sys.executable, "-m", "hil.cli", "run", SCENARIO, "--dut", "emu", "--board", board,
                        "--link", "socketcan:vcan0", "--law", str(law_dir), "--timeout-ms", "10000",
                        "--json", str(js)], capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, (r.stdout[-3000:], r.stderr[-3000:])
    rep = json.loads(js.read_text())
    n = load_scenario(SCENARIO).n_steps
    assert rep["pass"] and rep["replies"] == n and rep["cffi_check"]["checked"] == n
    assert rep["cffi_check"]["bit_mismatches"] == 0
    p = rep["device_profile"]
    assert p["replies"] == n and p["law_cycles"]["max"] > 0 and p["stack_high_water_bytes"] > 0
    # the default classic profile is the compact one: a SENSE each step, CONTROL, the REF frames
    assert rep["profile"] == "compact" and p["violations"] == []
    assert p["can"]["rx_frames"] == n + 1 + rep["compact"]["ref_frames"]
    print("\n" + "\n".join(line for line in r.stdout.splitlines() if "steps/s" in line or "emulator" in line))
