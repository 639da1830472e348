"""End-to-end protection (docs/protocol.md, "End-to-end protection").

The generated C (uprise_proto.h: CRC-8 J1850 / CRC-16 CCITT, E2E P11 and P05 headers) is
compiled and cross-checked against the autosar-e2e package on random frames; the harness
codec rejects replies with a wrong CRC, data ID or STATUS counter.
"""
from __future__ import annotations

import random
import shutil
import subprocess

import pytest

from codegen import proto
from hil.codec import Codec, E2EReceiver, e2e_check, e2e_protect
from host.errors import UserError

QF = {"x": 20, "xdot": 22, "theta": 28, "thetadot": 24, "x_d": 20, "xdot_d": 22, "xddot_d": 22,
      "phi": 28, "phi_ahead": 28, "tau": 24}

C_MAIN = r"""
#include <stdio.h>
#include "uprise_proto.h"
/* stdin: lines "name counter hexbytes"; stdout: the protected bytes and the check result */
int main(void)
{
    char name[32], hex[200];
    unsigned ctr;
    while (scanf("%31s %u %199s", name, &ctr, hex) == 3) {
        uint8_t d[64];
        unsigned n = 0;
        for (; hex[2 * n] != 0; n++) {
            unsigned b;
            sscanf(&hex[2 * n], "%2x", &b);
            d[n] = (uint8_t)b;
        }
        uint8_t got = 0;
        int chk = -1;
#define CASE(NAME, lname) if (name[0] == #NAME[0] && __builtin_strcmp(name, #NAME) == 0) { \
            chk = uprise_e2e_check_##lname(d, &got); uprise_e2e_protect_##lname(d, (uint8_t)ctr); }
        CASE(COMMIT, commit)
        CASE(STATE_FD, state_fd)
        CASE(TORQUE, torque)
        CASE(STATUS, status)
        CASE(STATUS_E2E, status_e2e)
        CASE(SENSE, sense)
        CASE(REF_TRAJ, ref_traj)
        CASE(REF_SLOPE, ref_slope)
        CASE(CONTROL, control)
        CASE(TORQUE_C, torque_c)
        for (unsigned i = 0; i < n; i++) {
            printf("%02x", d[i]);
        }
        printf(" %d\n", chk);
    }
    return 0;
}
"""


@pytest.fixture(scope="module")
def schema():
    return proto.load_schema()


def e2e_messages(schema):
    return [m for m in schema.messages if m.e2e_profile]


def test_c_matches_autosar_e2e(schema, tmp_path):
    """Protect in C and in autosar-e2e: the same bytes; C's check of the package's frames is OK,
    of a frame with one bit flipped is not."""
    cc = shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        pytest.fail("no C compiler")
    proto.render_c_header(schema, QF, tmp_path)
    (tmp_path / "t.c").write_text(C_MAIN)
    exe = tmp_path / "t"
    subprocess.run([cc, "-std=c99", "-Wall", "-Wextra", "-Werror", "-fsanitize=undefined,address",
                    "-I", str(tmp_path), str(tmp_path / "t.c"), "-o", str(exe)], check=True)
    rng = random.Random(11)
    lines, want = [], []
    for i in range(3000):
        m = rng.choice(e2e_messages(schema))
        mod = 15 if m.e2e_profile == "P11" else 256
        ctr = rng.randrange(mod)
        data = bytearray(rng.randbytes(m.length))
        ref = e2e_protect(m, bytes(data), ctr)
        if i % 2:                       # the C check sees the package's frame (OK) ...
            data = bytearray(ref)
            ok = True
        else:                           # ... or that frame with one bit flipped (not OK)
            data = bytearray(ref)
            bit = rng.randrange(8 * m.length)
            data[bit // 8] ^= 1 << (bit % 8)
            ok = False
        lines.append(f"{m.name} {ctr} {data.hex()}")
        want.append((e2e_protect(m, bytes(data), ctr).hex(), ok))
    out = subprocess.run([str(exe)], input="\n".join(lines) + "\n", capture_output=True, text=True,
                         check=True).stdout.split("\n")
    for (ref, ok), line in zip(want, out):
        got, chk = line.split()
        assert got == ref                                    # protect: the package's bytes
        assert (int(chk) == 0) is ok, line                   # check: CRC-8 P11 / CRC-16 P05 catch 1-bit errors


def test_crc_catalogue_values():
    from e2e.crc import calculate_crc8, calculate_crc16

    assert calculate_crc16(b"123456789") == 0x29B1       # CRC-16/CCITT-FALSE
    assert calculate_crc8(b"123456789") == 0x4B          # CRC-8/SAE-J1850


def test_codec_checks_replies(schema):
    codec = Codec(QF, schema)
    t_id, s_id = codec.ids["TORQUE"], codec.ids["STATUS"]
    good = codec.pack("TORQUE", flags=0, fault=0, tau=123, counter=4)
    assert codec.decode_reply(t_id, good).ctr == 4 and codec.decode_reply(t_id, good).tau == 123
    bad = bytearray(good)
    bad[5] ^= 0x10
    with pytest.raises(UserError, match="wrong E2E CRC"):
        codec.decode_reply(t_id, bytes(bad))
    foreign = bytearray(good)
    foreign[1] = (foreign[1] & 0x0F) | 0x70           # data-ID nibble of another sender
    with pytest.raises(UserError, match="wrong E2E data ID"):
        codec.decode_reply(t_id, bytes(foreign))
    st = [codec.pack("STATUS", fault=0, mode=1, last_seq=1, bad_frames=0, counter=c) for c in (3, 4, 4, 14, 5)]
    assert codec.decode_reply(s_id, st[0]).ctr == 3
    assert codec.decode_reply(s_id, st[1]).ctr == 4
    with pytest.raises(UserError, match="counter 4 repeated"):
        codec.decode_reply(s_id, st[2])
    with pytest.raises(UserError, match="counter 14 out of window"):
        codec.decode_reply(s_id, st[3])               # 10 ahead > max_delta 7
    assert codec.decode_reply(s_id, st[4]).ctr == 5


def test_receiver_window(schema):
    rx = E2EReceiver(schema)
    m = schema.by_name("STATE_FD")
    assert rx.check(m, 250) == "ok"
    assert rx.check(m, 250) == "repeated"
    assert rx.check(m, 10) == "ok"                    # 16 ahead across the wrap
    assert rx.check(m, 27) == "window"
    assert rx.check(m, 27, resync=True) == "ok"


def test_request_frames_carry_e2e(schema):
    codec = Codec(QF, schema)
    raw = {k: i * 1000 - 3000 for i, k in enumerate(("x", "xdot", "theta", "thetadot", "x_d", "xdot_d",
                                                      "xddot_d", "phi", "phi_ahead"))}
    ctrs = []
    for seq in range(1, 20):
        frames = codec.request_frames(raw, seq, fd=False)
        m = schema.by_name("COMMIT")
        assert e2e_check(m, frames[-1][1]) == "ok"
        ctrs.append(codec.reply_counter(frames))
        assert codec.unpack("COMMIT", frames[-1][1])["parts_crc"] == codec.parts_crc(raw)
    assert ctrs == [i % 15 for i in range(19)]
    fd = codec.request_frames(raw, 1, fd=True)
    assert e2e_check(schema.by_name("STATE_FD"), fd[0][1]) == "ok" and fd[0][1][2] == 0
