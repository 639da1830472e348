"""codegen.firmware: STM32 images build warning-free within budget; the host port builds
and behaves per docs/interfaces.md s.3 (fault paths), without any emulator."""
from __future__ import annotations

import os
import shutil
import subprocess
import time

import pytest
import serial

from test_firmware_proto import (FAULT, ID_STATUS, ID_TORQUE, PacketReader, law_define, law_dir_or_skip,
                                 packet, step_records, unpack_status, unpack_torque)

from codegen import firmware
from host.errors import UserError

HAVE_ARM = shutil.which("arm-none-eabi-gcc") is not None
needs_arm = pytest.mark.skipif(not HAVE_ARM, reason="arm-none-eabi-gcc missing (apt-get install gcc-arm-none-eabi)")


@pytest.fixture(scope="module")
def law_dir(tmp_path_factory):
    return law_dir_or_skip(tmp_path_factory)


@pytest.fixture(scope="module")
def images(law_dir, tmp_path_factory):
    if not HAVE_ARM:
        pytest.skip("arm-none-eabi-gcc missing (apt-get install gcc-arm-none-eabi)")
    out = tmp_path_factory.mktemp("fw")
    return {b: firmware.build_stm32(law_dir, out, board=b) for b in firmware.BOARDS}


@pytest.mark.arm
@needs_arm
@pytest.mark.parametrize("board", sorted(firmware.BOARDS))
def test_board_builds_within_budget(images, board):
    rep = images[board]
    print("\n" + rep.summary())
    for f in (rep.elf, rep.bin, rep.hex, rep.map, rep.report):
        assert os.path.getsize(f) > 0, f
    assert rep.flash_bytes <= rep.flash_budget
    assert rep.ram_bytes <= rep.ram_budget
    assert 0 < rep.stack_worst <= rep.stack_reserved, rep.stack_detail
    assert rep.within_budget
    # the BIN is the flash image: vectors + text + data
    assert abs(os.path.getsize(rep.bin) - rep.flash_bytes) < 16


@pytest.mark.arm
@needs_arm
@pytest.mark.parametrize("board", ["f100", "f103"])
def test_m3_image_has_no_float_library_calls(images, board):
    nm = subprocess.run(["arm-none-eabi-nm", images[board].elf], capture_output=True, text=True, check=True).stdout
    bad = [ln.split()[-1] for ln in nm.splitlines()
           if ln.split() and (ln.split()[-1].startswith("__aeabi_f") or ln.split()[-1].startswith("__aeabi_d"))]
    assert bad == [], f"soft-float calls in the Cortex-M3 image: {bad}"
    assert images[board].float_calls == []


@pytest.mark.arm
@needs_arm
def test_vector_table_and_entry(images):
    from elftools.elf.elffile import ELFFile

    for board, rep in images.items():
        with open(rep.elf, "rb") as f:
            elf = ELFFile(f)
            sym = {s.name: s["st_value"] for s in elf.get_section_by_name(".symtab").iter_symbols()}
            vec = elf.get_section_by_name(".isr_vector")
            assert vec["sh_addr"] == 0x08000000, board
            sp, reset = int.from_bytes(vec.data()[0:4], "little"), int.from_bytes(vec.data()[4:8], "little")
            assert sp == sym["_estack"] and sp % 8 == 0
            assert reset == sym["Reset_Handler"] | 1, "reset vector must be a Thumb address"
            assert elf.get_section_by_name(".bss")["sh_type"] == "SHT_NOBITS"


def test_missing_toolchain_is_one_line(tmp_path, monkeypatch, law_dir):
    monkeypatch.setenv("PATH", str(tmp_path))
    with pytest.raises(firmware.ToolchainMissing) as exc:
        firmware.build_stm32(law_dir, tmp_path / "out", board="f405")
    msg = str(exc.value)
    assert "\n" not in msg and "gcc-arm-none-eabi" in msg and "libnewlib-arm-none-eabi" in msg
    assert isinstance(exc.value, UserError)


def test_bad_inputs_are_one_line_errors(tmp_path, law_dir):
    with pytest.raises(UserError, match="unknown board 'f999'"):
        firmware.build_stm32(law_dir, tmp_path, board="f999")
    with pytest.raises(UserError, match="missing uprise_law.h, uprise_law.c, uprise_proto.h"):
        firmware.build_hostport(tmp_path, tmp_path / "out")
    with pytest.raises(UserError, match="bad optimisation"):
        firmware.build_stm32(law_dir, tmp_path, opt="-O9; rm -rf /")


def test_stack_analysis_rejects_recursion(tmp_path):
    ci = tmp_path / "x.ci"
    ci.write_text('node: { title: "main" label: "main\\nx.c:1:5\\n8 bytes (static)" }\n'
                  'node: { title: "f" label: "f\\nx.c:2:5\\n16 bytes (static)" }\n'
                  'edge: { sourcename: "main" targetname: "f" }\nedge: { sourcename: "f" targetname: "f" }\n')
    with pytest.raises(UserError, match="recursion"):
        firmware.stack_report([ci], 32)
    ci.write_text('node: { title: "main" label: "main\\nx.c:1:5\\n8 bytes (static)" }\n'
                  'node: { title: "f" label: "f\\nx.c:2:5\\n16 bytes (static)" }\n'
                  'edge: { sourcename: "main" targetname: "f" }\n')
    assert firmware.stack_report([ci], 32)["main"] == 24


# ---------------------------------------------------------------- host port (no emulator)

@pytest.fixture(scope="module")
def host_exe(law_dir, tmp_path_factory):
    return firmware.build_hostport(law_dir, tmp_path_factory.mktemp("hostport"))


@pytest.fixture
def host(host_exe):
    from hil.dut_host import HostDut

    dut = HostDut(host_exe)
    info = dut.start("pty")
    port = serial.Serial(info["pty"], timeout=0.01)
    rd = PacketReader(port)
    yield port, rd
    port.close()
    assert dut.stop() == 0, "SIGTERM must give a clean exit"
    # the pty is open from the first byte on: every packet the host port sent must decode
    assert rd.bad == [], f"undecodable reply packets: {rd.bad[:3]!r}"


def torque(rd):
    return unpack_torque(rd.until(lambda r: r[0] == ID_TORQUE)[-1][1])


def status_with(rd, fault, timeout_s=2.0):
    return unpack_status(rd.until(lambda r: r[0] == ID_STATUS and r[1][2] == fault, timeout_s)[-1][1])


ZERO = (0,) * 8


def test_host_step_and_fault_paths(host, law_dir):
    port, rd = host
    fall = law_define(law_dir, "UPRISE_THETA_FALL")
    port.write(packet(step_records(1, ZERO)))
    assert torque(rd) == (1, 0, FAULT["NONE"], 0)

    # bad CRC: dropped whole, STATUS announces BAD_FRAME, next valid step clears it
    port.write(packet(step_records(2, ZERO), corrupt_crc=True))
    st = status_with(rd, FAULT["BAD_FRAME"])
    assert st[1] == 2 and st[3] >= 1  # mode FAULT, bad_frames counted
    port.write(packet(step_records(3, ZERO)))
    assert torque(rd)[2] == FAULT["NONE"]

    # incomplete: STATE_TH missing -> zero torque, INCOMPLETE (self-clearing)
    port.write(packet(step_records(4, ZERO, parts=(0, 2, 3))))
    assert torque(rd) == (4, 0, FAULT["INCOMPLETE"], 0)

    # wrong length, unknown id, bad cmd: BAD_FRAME
    port.write(packet([(0x120, b"\x01\x02\x03")]))
    status_with(rd, FAULT["BAD_FRAME"])
    port.write(packet(step_records(5, ZERO)))
    assert torque(rd)[2] == FAULT["NONE"]
    port.write(packet([(0x7FF, bytes(8))]))
    status_with(rd, FAULT["BAD_FRAME"])
    port.write(packet(step_records(6, ZERO, cmd=7)))  # cmd 7 is no command: no step at all
    port.write(packet(step_records(7, ZERO)))
    assert torque(rd)[0] == 7

    # fall: latches through valid steps until cmd = 1
    port.write(packet(step_records(8, (0, 0, fall + 1, 0, 0, 0, 0, 0))))
    seq, _flags, fault, tau = torque(rd)
    assert (seq, fault, tau) == (8, FAULT["FALL"], 0)
    port.write(packet(step_records(9, ZERO)))
    t9 = torque(rd)
    assert t9[2] == FAULT["FALL"] and t9[3] == 0
    port.write(packet(step_records(10, ZERO, cmd=1)))
    assert torque(rd)[2] == FAULT["NONE"]


def test_host_ref_p_is_the_fifth_part(host):
    """REF_P (phi_ahead) is a part like the other four: a step without it is INCOMPLETE, one
    with a non-zero reserved byte in it is a bad frame (the step then INCOMPLETE), and
    COMMIT.parts_crc covers phi_ahead (a changed phi_ahead alone fails the group CRC)."""
    import struct

    from test_firmware_proto import ID_REF_P, commit

    port, rd = host
    port.write(packet(step_records(30, ZERO, cmd=1)))
    assert torque(rd) == (30, 0, FAULT["NONE"], 0)
    port.write(packet(step_records(31, ZERO, parts=(0, 1, 2, 3))))          # no REF_P
    assert torque(rd) == (31, 0, FAULT["INCOMPLETE"], 0)
    recs = step_records(32, ZERO)
    recs[4] = (ID_REF_P, struct.pack("<iI", 0, 1))                          # reserved byte 4 = 1
    port.write(packet(recs))
    seen = rd.until(lambda r: r[0] == ID_TORQUE)
    assert any(r[0] == ID_STATUS and r[1][2] == FAULT["BAD_FRAME"] for r in seen)
    assert unpack_torque(seen[-1][1]) == (32, 0, FAULT["INCOMPLETE"], 0)
    recs = step_records(33, ZERO)
    recs[4] = (ID_REF_P, struct.pack("<ii", 5, 0))                          # phi_ahead 5, crc over 0
    recs[5] = (recs[5][0], commit(33, 0, ZERO))
    port.write(packet(recs))
    assert torque(rd) == (33, 0, FAULT["E2E_CRC"], 0)
    port.write(packet(step_records(34, (*ZERO, 5))))                        # the same, sealed right
    assert torque(rd) == (34, 0, FAULT["NONE"], 0)


def test_host_fall_reply_exact(host, law_dir):
    port, rd = host
    fall = law_define(law_dir, "UPRISE_THETA_FALL")
    for theta in (fall + 1, -fall - 1, -2**31):
        port.write(packet(step_records(20, (0, 0, theta, 0, 0, 0, 0, 0), cmd=1)))
        seq, _flags, fault, tau = torque(rd)
        assert (seq, fault, tau) == (20, FAULT["FALL"], 0)
    port.write(packet(step_records(21, (0, 0, fall, 0, 0, 0, 0, 0), cmd=1)))  # exactly at the limit: no fall
    assert torque(rd)[2] != FAULT["FALL"]


def test_host_timeout(host, law_dir):
    port, rd = host
    ticks = law_define(law_dir, "UPRISE_TIMEOUT_TICKS")
    hz = law_define(law_dir, "UPRISE_CONTROL_HZ")
    port.write(packet(step_records(1, ZERO)))
    torque(rd)
    t0 = time.monotonic()
    st = status_with(rd, FAULT["TIMEOUT"], timeout_s=2.0)
    waited = time.monotonic() - t0
    assert waited >= 0.8 * ticks / hz, f"TIMEOUT after {waited * 1e3:.1f} ms, configured {ticks / hz * 1e3:.1f} ms"
    assert st[2] == 1  # last_seq
    port.write(packet(step_records(2, ZERO)))
    assert torque(rd)[2] == FAULT["NONE"]  # self-clearing


# ---------------------------------------------------------------- freshness (docs/firmware.md)
# Each of these computed a torque from old or replayed state before the firmware dropped
# pending parts on TIMEOUT / bad frames / rejected COMMITs / age, and checked the seq window.

def _theta(law_dir, rad):
    return int(round(rad * 2 ** law_define(law_dir, "UPRISE_Q_THETA")))


def _parts_only(state):
    return step_records(0, state)[:-1]


def _commit(seq, cmd=0):
    return step_records(seq, ZERO, cmd=cmd, parts=())


def _no_torque(rd, seq, within_s=0.3):
    """No TORQUE(seq) arrives (records are drained for that long)."""
    seen = []
    for recs in rd.packets(within_s):
        seen += recs
    assert not any(r[0] == ID_TORQUE and unpack_torque(r[1])[0] == seq for r in seen), seen
    return seen


def test_parts_older_than_a_period_never_become_torque(host, law_dir):
    """Parts with theta = 0.3 rad, no COMMIT, the device times out; a lone COMMIT later must
    not compute a torque from them."""
    port, rd = host
    state = (0, 0, _theta(law_dir, 0.3), 0, 0, 0, 0, 0)
    port.write(packet(step_records(1, ZERO, cmd=1)))
    assert torque(rd)[2] == FAULT["NONE"]
    port.write(packet(_parts_only(state)))
    status_with(rd, FAULT["TIMEOUT"])
    time.sleep(0.1)
    port.write(packet(_commit(2)))
    assert torque(rd) == (2, 0, FAULT["INCOMPLETE"], 0)


def test_parts_age_out_even_without_a_timeout(host, law_dir):
    """Before any step there is no TIMEOUT to clear them: the parts age out after two ticks."""
    port, rd = host
    port.write(packet(_parts_only((0, 0, _theta(law_dir, 0.3), 0, 0, 0, 0, 0))))
    time.sleep(0.5)      # 20 ticks of the host port, which only counts ticks while it gets a CPU
    port.write(packet(_commit(3, cmd=1)))
    assert torque(rd) == (3, 0, FAULT["INCOMPLETE"], 0)


@pytest.mark.parametrize("later_s", [0.0, 0.1])
def test_a_rejected_commit_drops_its_parts(host, law_dir, later_s):
    port, rd = host
    state = (0, 0, _theta(law_dir, 0.3), 0, 0, 0, 0, 0)
    port.write(packet(step_records(1, ZERO, cmd=1)))
    torque(rd)
    port.write(packet(_parts_only(state) + _commit(2, cmd=2)))     # cmd 2 is no command
    if later_s:
        time.sleep(later_s)
    port.write(packet(_commit(2)))
    assert torque(rd) == (2, 0, FAULT["INCOMPLETE"], 0)


def test_parts_split_around_a_bad_packet_are_dropped(host, law_dir):
    port, rd = host
    state = (0, 0, _theta(law_dir, 0.3), 0, 0, 0, 0, 0)
    port.write(packet(step_records(1, ZERO, cmd=1)))
    torque(rd)
    recs = _parts_only(state)
    port.write(packet(recs[:2]) + packet(recs[:1], corrupt_crc=True) + packet(recs[2:] + _commit(2)))
    assert torque(rd) == (2, 0, FAULT["INCOMPLETE"], 0)


def test_replayed_and_jumping_sequence_numbers_are_ignored(host, law_dir):
    port, rd = host
    port.write(packet(step_records(100, ZERO, cmd=1)))             # RESET: resynchronises at 100
    assert torque(rd)[0:3] == (100, 0, FAULT["NONE"])
    for seq in (100, 100, 50, 0, 65535, 0, 30000, 99, 117):        # repeats, older, far ahead
        port.write(packet(step_records(seq, ZERO)))
    st = status_with(rd, FAULT["SEQUENCE"])
    assert st[2] == 100                                            # last_seq: nothing accepted
    _no_torque(rd, 99)
    port.write(packet(step_records(116, ZERO)))                    # 16 ahead: inside the window
    assert torque(rd)[0:3] == (116, 0, FAULT["NONE"])
    port.write(packet(step_records(3, ZERO, cmd=1)))               # RESET may go anywhere
    assert torque(rd)[0:3] == (3, 0, FAULT["NONE"])


def test_host_port_never_blocks_on_a_link_nobody_reads(host_exe):
    """Flooded with steps while nobody reads its replies, the host port keeps consuming
    input at full speed (replies that do not fit are dropped and counted) instead of stalling
    its loop on writes. Compared with the same steps read back one by one, in one run: the
    old blocking write (up to 100 ms per packet) took ~100x longer."""
    from hil.dut_host import HostDut

    n = 3000
    wire = b"".join(packet(step_records(k, ZERO, cmd=1 if k == 1 else 0)) for k in range(1, n + 1))
    dut = HostDut(host_exe)
    info = dut.start("pty")
    port = serial.Serial(info["pty"], timeout=0.01, write_timeout=120)
    try:
        rd = PacketReader(port)
        t0 = time.monotonic()
        for k in range(1, 201):            # lockstep: one step, its reply, the next
            port.write(packet(step_records(k, ZERO, cmd=1 if k == 1 else 0)))
            rd.until(lambda r, k=k: r[0] == ID_TORQUE and unpack_torque(r[1])[0] == k)
        per_step = (time.monotonic() - t0) / 200
        t0 = time.monotonic()
        port.write(packet(step_records(1, ZERO, cmd=1)) + wire)   # nobody reads meanwhile
        port.flush()
        flood = (time.monotonic() - t0) / (n + 1)
    finally:
        port.close()
    assert dut.proc is not None
    dut.proc.send_signal(15)
    _, err = dut.proc.communicate(timeout=5)
    dut.proc = None
    assert flood < 10 * per_step, f"flood {flood * 1e3:.3f} ms/step vs lockstep {per_step * 1e3:.3f} ms/step"
    dropped = [ln for ln in err.splitlines() if "replies dropped" in ln]
    assert dropped and int(dropped[0].split(": ")[1].split()[0]) > 0, err


def test_host_port_bad_args(host_exe):
    res = subprocess.run([str(host_exe), "--bogus"], capture_output=True, text=True, timeout=5)
    assert res.returncode == 2 and res.stderr.count("\n") == 1 and "usage" in res.stderr
    res = subprocess.run([str(host_exe), "--serial", "/nonexistent/tty"], capture_output=True, text=True, timeout=5)
    assert res.returncode == 2 and "cannot open serial device" in res.stderr


def test_dut_host_missing_binary(tmp_path):
    from hil.dut_host import HostDut

    with pytest.raises(UserError, match="not found"):
        HostDut(tmp_path / "nope")


@pytest.mark.parametrize("link", ["serial:", "socketcan:", "virtual:x", "can:socketcan:vcan0", "a/b"])
def test_dut_host_bad_link_is_refused_before_start(host_exe, link):
    from hil.dut_host import HostDut

    dut = HostDut(host_exe)
    with pytest.raises(UserError, match="bad host DUT link"):
        dut.start(link)
    assert dut.proc is None


# ---------------------------------------------------------------- end-to-end protection

def _status_e2e(rd, timeout_s=2.0):
    from test_firmware_proto import ID_STATUS_E2E, unpack_status_e2e

    return unpack_status_e2e(rd.until(lambda r: r[0] == ID_STATUS_E2E, timeout_s)[-1][1])


def test_e2e_rejects_each_class_and_counts_it(host):
    """Wrong CRC, wrong data ID, a repeated and an out-of-window counter, and parts that do not
    match COMMIT.parts_crc: no torque from any of them, each reported with its own fault code
    in STATUS and counted by class in STATUS_E2E; the next fresh step runs normally."""
    from test_firmware_proto import ID_COMMIT, commit

    port, rd = host
    parts = step_records(0, ZERO)[:-1]

    def good(seq, ctr):
        port.write(packet(step_records(seq, ZERO, cmd=1 if seq == 1 else 0, ctr=ctr)))
        assert torque(rd)[0:3] == (seq, 0, FAULT["NONE"])

    def rejected(frame, fault):
        port.write(packet(parts + [(ID_COMMIT, frame)]))
        st = status_with(rd, fault)
        assert st[0] == fault and st[2] == seq_before[0]           # last_seq: nothing accepted

    seq_before = [1]
    good(1, 0)
    flipped = bytearray(commit(2, ctr=1))
    flipped[3] ^= 0x01                                             # one bit of seq: the CRC-8 catches it
    rejected(bytes(flipped), FAULT["E2E_CRC"])
    good(2, 1)
    seq_before[0] = 2
    rejected(commit(3, ctr=2, data_id=0x724), FAULT["E2E_DATA_ID"])  # a foreign sender
    good(3, 2)
    seq_before[0] = 3
    rejected(commit(4, ctr=2), FAULT["E2E_COUNTER"])                # the counter repeated: a replay
    good(4, 3)
    seq_before[0] = 4
    rejected(commit(5, ctr=3 + 8), FAULT["E2E_COUNTER"])            # 8 ahead > max_delta 7
    good(5, 4)
    port.write(packet(parts + [(ID_COMMIT, commit(6, ctr=5, state=(1,) + ZERO[1:]))]))  # parts != parts_crc
    assert torque(rd)[0:4] == (6, 0, FAULT["E2E_CRC"], 0)
    good(7, 6)
    rx, crc_err, id_err, ctr_err = _status_e2e(rd, 3.0)             # follows each STATUS
    assert (crc_err, id_err, ctr_err) == (2, 1, 2), (rx, crc_err, id_err, ctr_err)


def test_torque_and_status_carry_e2e(host):
    """Every reply passes the autosar-e2e check with its data ID (unpack_* assert it)."""
    port, rd = host
    for k in range(1, 20):
        port.write(packet(step_records(k, ZERO, cmd=1 if k == 1 else 0)))
        t = rd.until(lambda r: r[0] == ID_TORQUE)[-1][1]
        assert unpack_torque(t)[0] == k                  # a good E2E and the echoed counter
    st = unpack_status(rd.until(lambda r: r[0] == ID_STATUS, 3.0)[-1][1])   # the periodic (or TIMEOUT) one
    assert st[2] == 19
