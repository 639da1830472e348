"""Processor in the loop: the STM32 images in qemu-system-arm (netduinoplus2 = F405,
stm32vldiscovery = F100 Cortex-M3) answer >= 10,000 steps bit-identically to the host port
of the same firmware, including the fault paths QEMU can exercise (bad CRC, incomplete,
fall latch + reset, timeout). The F103 image cannot run in QEMU (no machine for it)."""
from __future__ import annotations

import shutil
import time

import pytest
import serial

from test_firmware_proto import (FAULT, ID_STATUS, PacketReader, law_define, law_dir_or_skip, make_script,
                                 packet, run_script, step_records, unpack_status, unpack_torque)

from codegen import firmware

N_STEPS = 10_000

pytestmark = [
    pytest.mark.qemu, pytest.mark.arm,
    pytest.mark.skipif(shutil.which("qemu-system-arm") is None, reason="qemu-system-arm missing (apt-get install qemu-system-arm)"),
    pytest.mark.skipif(shutil.which("arm-none-eabi-gcc") is None, reason="arm-none-eabi-gcc missing (apt-get install gcc-arm-none-eabi)"),
]


@pytest.fixture(scope="module")
def law_dir(tmp_path_factory):
    return law_dir_or_skip(tmp_path_factory)


@pytest.fixture(scope="module")
def script(law_dir):
    return make_script(N_STEPS, law_define(law_dir, "UPRISE_THETA_FALL"))


@pytest.fixture(scope="module")
def host_replies(law_dir, script, tmp_path_factory):
    from hil.dut_host import HostDut

    exe = firmware.build_hostport(law_dir, tmp_path_factory.mktemp("host"))
    with HostDut(exe) as dut:
        port = serial.Serial(dut.start("pty")["pty"], timeout=0.01)
        torques, _ = run_script(port, script)
        port.close()
    return torques


BOARDS = ("f405", "f100")


@pytest.fixture(scope="module")
def qemus(law_dir, tmp_path_factory):
    from hil.dut_qemu import QemuDut

    duts, ports = [], {}
    try:
        for board in BOARDS:
            rep = firmware.build_stm32(law_dir, tmp_path_factory.mktemp(board), board=board)
            dut = QemuDut(rep.elf, board)
            duts.append(dut)
            dut.start()
            ports[board] = dut.connect(sync=True)
        yield ports
    finally:
        for dut in duts:
            dut.stop()


@pytest.fixture(scope="module")
def pil_runs(qemus, script):
    """Both machines at once (one QEMU per core): the serial byte rate, not the CPU, is the limit."""
    from concurrent.futures import ThreadPoolExecutor

    def one(board):
        t0 = time.monotonic()
        res = run_script(qemus[board], script)
        return res, time.monotonic() - t0

    with ThreadPoolExecutor(len(BOARDS)) as pool:
        futs = {b: pool.submit(one, b) for b in BOARDS}
        return {b: f.result() for b, f in futs.items()}


@pytest.fixture(params=BOARDS)
def qemu(request, qemus):
    return request.param, qemus[request.param]


@pytest.mark.parametrize("board", BOARDS)
def test_pil_bit_identical_to_host_port(board, pil_runs, host_replies):
    (torques, statuses), dt = pil_runs[board]
    print(f"\n{board}: {len(torques)} replies in {dt:.1f} s ({len(torques) / dt:.0f} steps/s)")
    assert len(torques) == len(host_replies) >= 0.9 * N_STEPS
    first_diff = next((i for i, (a, b) in enumerate(zip(torques, host_replies)) if a != b), None)
    assert first_diff is None, f"step {first_diff}: qemu {torques[first_diff]} != host {host_replies[first_diff]}"
    faults = {t[2] for t in torques}
    # the script exercised the fault paths, and every fault reply carries zero torque
    assert {FAULT["NONE"], FAULT["INCOMPLETE"], FAULT["FALL"]} <= faults
    assert all(t[3] == 0 for t in torques if t[2] != FAULT["NONE"])
    assert any(s[0] == FAULT["BAD_FRAME"] for s in statuses), "bad-CRC packets must be announced by STATUS"


@pytest.mark.parametrize("board", BOARDS)
def test_pil_loses_no_byte(board, pil_runs, script):
    """The device counted no more bad frames than the script sent bad packets: no byte of a
    good packet was dropped on the way (an RX ring overrun would show here first)."""
    (_, statuses), _ = pil_runs[board]
    sent_bad = sum(1 for _, expects in script if not expects)
    assert max(s[3] for s in statuses) <= sent_bad   # (fault, mode, last_seq, bad_frames)


def test_pil_fault_paths(qemu, law_dir, pil_runs):
    board, port = qemu
    rd = PacketReader(port)
    fall = law_define(law_dir, "UPRISE_THETA_FALL")
    zero = (0,) * 8

    def torque_for(seq):
        return [r for r in rd.until(lambda r: r[0] == 0x130 and unpack_torque(r[1])[0] == seq, 2.0) if r[0] == 0x130][-1]

    # one write: the bad packet lands well inside the timeout after the good step
    port.write(packet(step_records(100, zero, cmd=1)) + packet(step_records(101, zero), corrupt_crc=True))
    assert torque_for(100)[1][3] == FAULT["NONE"]
    st = [unpack_status(d) for rid, d in rd.until(lambda r: r[0] == ID_STATUS and r[1][2] == FAULT["BAD_FRAME"])
          if rid == ID_STATUS][-1]
    assert st[0] == FAULT["BAD_FRAME"] and st[1] == 2
    # silence: TIMEOUT announced, torque command is zero (guest time runs slower than host time)
    st = [unpack_status(d) for rid, d in rd.until(lambda r: r[0] == ID_STATUS and r[1][2] == FAULT["TIMEOUT"], 3.0)
          if rid == ID_STATUS][-1]
    assert st[0] == FAULT["TIMEOUT"] and st[2] == 100
    # fall latches across a valid step, reset clears it
    port.write(packet(step_records(102, (0, 0, -fall - 1, 0, 0, 0, 0, 0))))
    assert torque_for(102)[1][3] == FAULT["FALL"]
    port.write(packet(step_records(103, zero)))
    r = torque_for(103)[1]
    assert r[3] == FAULT["FALL"] and r[4:] == bytes(4)
    port.write(packet(step_records(104, zero, cmd=1)))
    assert torque_for(104)[1][3] == FAULT["NONE"]
