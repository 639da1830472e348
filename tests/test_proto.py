"""The schema renders a C header and a DBC that agree, byte for byte, with the Python codec."""
from __future__ import annotations

import random
import shutil
import subprocess

import struct

import pytest

from codegen import proto
from hil.codec import Codec, quantise
from host.errors import UserError

QF = {"x": 20, "xdot": 22, "theta": 28, "thetadot": 24, "x_d": 20, "xdot_d": 22,
      "xddot_d": 20, "phi": 28, "phi_ahead": 28, "tau": 24}


@pytest.fixture(scope="module")
def schema():
    return proto.load_schema()


def vectors(schema, n=12, seed=7):
    """Raw values per message: the extremes of each type plus random ones."""
    rnd = random.Random(seed)
    out = []
    for m in schema.messages:
        for i in range(n):
            vals = {}
            for s in m.signals:
                if i == 0:
                    vals[s.name] = s.raw_min
                elif i == 1:
                    vals[s.name] = s.raw_max
                elif i == 2:
                    vals[s.name] = -1 if s.signed else 1
                else:
                    vals[s.name] = rnd.randint(s.raw_min, s.raw_max)
            out.append((m, vals))
    return out


def test_schema_matches_interfaces_table(schema):
    ids = {m.name: m.id for m in schema.messages}
    assert ids == {"STATE_X": 0x120, "STATE_TH": 0x121, "REF_X": 0x122, "REF_A": 0x123, "REF_P": 0x125,
                   "COMMIT": 0x124, "STATE_FD": 0x128, "TORQUE": 0x130, "STATUS": 0x131,
                   "STATUS_E2E": 0x132,
                   "SENSE": 0x140, "REF_TRAJ": 0x141, "REF_SLOPE": 0x142, "CONTROL": 0x143, "TORQUE_C": 0x150}
    assert {m.name for m in schema.messages if m.fd or m.length != 8} == {"STATE_FD", "CONTROL", "TORQUE_C"}
    qsig = {s.name for m in schema.messages for s in m.signals if isinstance(s.q, str)}
    assert qsig == set(proto.Q_KEYS)
    # the compact profile carries every law input but x_d (full int32) at a fixed resolution
    carried = {s.law for m in schema.messages for s in m.signals if s.fixed_q is not None}
    assert carried == set(proto.Q_KEYS) - {"x_d", "xdot"}
    t = schema.by_name("TORQUE")
    assert [(s.name, s.offset, s.ctype) for s in t.signals] == [
        ("e2e_crc", 0, "uint8_t"), ("e2e_ctr", 1, "uint8_t"), ("flags", 2, "uint8_t"), ("fault", 3, "uint8_t"),
        ("tau", 4, "int32_t")]
    assert {m.name: m.e2e_profile for m in schema.messages if m.e2e_profile} == {
        "COMMIT": "P11", "STATE_FD": "P05", "TORQUE": "P11", "STATUS": "P11", "STATUS_E2E": "P11",
        "SENSE": "P11", "REF_TRAJ": "P11", "REF_SLOPE": "P11", "CONTROL": "P11", "TORQUE_C": "P11"}
    assert schema.enums["fault"]["HARDFAULT"] == 8


def test_output_is_deterministic(schema, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    proto.render_c_header(schema, QF, a)
    proto.render_c_header(schema, dict(reversed(list(QF.items()))), b)
    assert (a / "uprise_proto.h").read_bytes() == (b / "uprise_proto.h").read_bytes()
    proto.render_dbc(schema, QF, a / "u.dbc")
    proto.render_dbc(schema, QF, b / "u.dbc")
    assert (a / "u.dbc").read_bytes() == (b / "u.dbc").read_bytes()
    other = dict(QF, tau=20)
    assert proto.render_dbc_text(schema, other) != (a / "u.dbc").read_text()


def test_header_names_of_interfaces_section6(schema, tmp_path):
    text = proto.render_c_header(schema, QF, tmp_path).read_text()
    for name in ["UPRISE_ID_STATE_X 0x120u", "UPRISE_ID_STATUS 0x131u", "UPRISE_FRAME_LEN 8u",
                 "UPRISE_FAULT_NONE 0u", "UPRISE_FAULT_HARDFAULT 8u", "UPRISE_CMD_RUN 0u",
                 "UPRISE_CMD_RESET 1u", "UPRISE_MODE_IDLE 0u", "UPRISE_MODE_RUN 1u",
                 "UPRISE_MODE_FAULT 2u",
                 "uprise_unpack_state_x(const uint8_t d[8], int32_t *x, int32_t *xdot)",
                 "uprise_pack_torque(uint8_t d[8], uint8_t e2e_crc, uint8_t e2e_ctr, uint8_t flags, uint8_t fault, int32_t tau)",
                 "uprise_e2e_check_commit(const uint8_t d[8], uint8_t *counter)"]:
        assert name in text
    assert "range [-128, 128] N*m" in text or "range [-128, 127.99999" in text


@pytest.mark.parametrize("bad, msg", [
    ({k: v for k, v in QF.items() if k != "phi"}, "missing fraction bits for phi"),
    (dict(QF, tau=32), "qformats.tau"),
    (dict(QF, x=1.5), "qformats.x"),
])
def test_bad_qformats_are_one_line_errors(schema, bad, msg):
    with pytest.raises(UserError, match=msg):
        proto.render_c_header_text(schema, bad)


def test_bad_schema_is_rejected(tmp_path):
    p = tmp_path / "m.toml"
    p.write_text('nodes=["HARNESS","DUT"]\n[[message]]\nid=0x120\nname="A"\nsender="HARNESS"\n'
                 'signals=[{name="a",offset=0,ctype="int32_t"},{name="b",offset=2,ctype="int32_t"}]\n')
    with pytest.raises(UserError, match="byte 2 already used by a"):
        proto.load_schema(p)
    p.write_text('[[message]]\nid=0x120\nname="A"\nsender="HARNESS"\nsignals=[{name="a",offset=0,ctype="int32_t"}]\n')
    with pytest.raises(UserError, match="byte 4 is neither"):
        proto.load_schema(p)
    with pytest.raises(UserError, match="not found"):
        proto.load_schema(tmp_path / "nope.toml")


def _c_program(schema, vecs):
    lines = ['#include <stdio.h>', '#include <string.h>', '#include "uprise_proto.h"',
             'static void dump(const char *n, const uint8_t *d, unsigned len) {',
             '  printf("%s", n); for (unsigned i = 0; i < len; i++) printf(" %02x", d[i]); printf("\\n"); }',
             'int main(void) {', '  int bad = 0;', '  uint8_t d[64], e[64];']
    for i, (m, vals) in enumerate(vecs):
        args = []
        for s in m.signals:
            v = vals[s.name]
            if s.ctype == "int32_t":
                lit = "INT32_MIN" if v == s.raw_min else f"{v}"
            else:
                lit = f"{v}u"
            args.append(f"({s.ctype}){lit}")
        decl = " ".join(f"{s.ctype} v{i}_{s.name};" for s in m.signals)
        outs = ", ".join(f"&v{i}_{s.name}" for s in m.signals)
        ins = ", ".join(f"v{i}_{s.name}" for s in m.signals)
        checks = " || ".join(f"v{i}_{s.name} != {a}" for s, a in zip(m.signals, args))
        lines += [
            "  {", f"    {decl}", "    memset(d, 0xAA, sizeof d);", "    memset(e, 0x55, sizeof e);",
            f"    uprise_pack_{m.lname}(d, {', '.join(args)});",
            f'    dump("{m.name}", d, UPRISE_LEN_{m.name});',
            f"    uprise_unpack_{m.lname}(d, {outs});",
            f"    if ({checks}) {{ printf(\"unpack mismatch {i}\\n\"); bad = 1; }}",
            f"    uprise_pack_{m.lname}(e, {ins});",
            f"    if (memcmp(d, e, UPRISE_LEN_{m.name}) != 0) {{ printf(\"repack mismatch {i}\\n\"); bad = 1; }}",
            f"    if (d[UPRISE_LEN_{m.name}] != 0xAA) {{ printf(\"pack wrote past the frame {i}\\n\"); bad = 1; }}",
            f"    if (!uprise_id_known(UPRISE_ID_{m.name})) bad = 1;"]
        if m.reserved:  # the generated reserved-byte check: 1 on a packed frame, 0 on any non-zero byte
            a, b = m.reserved[-1]
            lines += [f"    if (!uprise_reserved_zero_{m.lname}(d)) {{ printf(\"reserved check {i}\\n\"); bad = 1; }}",
                      f"    e[{b - 1}] = 0x01u;",
                      f"    if (uprise_reserved_zero_{m.lname}(e)) {{ printf(\"reserved miss {i}\\n\"); bad = 1; }}"]
        lines += ["  }"]
    lines += ["  if (uprise_id_known(0x7FFu)) bad = 1;", "  return bad;", "}"]
    return "\n".join(lines) + "\n"


@pytest.fixture(scope="module")
def c_output(schema, tmp_path_factory):
    if shutil.which("gcc") is None:
        pytest.skip("gcc not found: cannot compile uprise_proto.h")
    d = tmp_path_factory.mktemp("proto_c")
    proto.render_c_header(schema, QF, d)
    vecs = vectors(schema)
    (d / "t.c").write_text(_c_program(schema, vecs))
    cc = subprocess.run(["gcc", "-std=c99", "-Wall", "-Wextra", "-Wconversion", "-Wsign-conversion",
                         "-pedantic", "-Werror", "-I", str(d), "-o", str(d / "t"), str(d / "t.c")],
                        capture_output=True, text=True)
    assert cc.returncode == 0, cc.stderr
    run = subprocess.run([str(d / "t")], capture_output=True, text=True)
    assert run.returncode == 0, run.stdout
    rows = []
    for line in run.stdout.splitlines():
        name, *hexes = line.split()
        rows.append((name, bytes(int(h, 16) for h in hexes)))
    assert len(rows) == len(vecs)
    return vecs, rows


def test_c_header_compiles_and_matches_python_codec(schema, c_output):
    vecs, rows = c_output
    codec = Codec(QF, schema)
    for (m, vals), (name, data) in zip(vecs, rows):
        assert name == m.name
        assert codec.unpack(m.name, data) == vals
        assert codec.pack(m.name, vals) == data
        for a, b in m.reserved:
            assert data[a:b] == bytes(b - a)  # reserved bytes zeroed, not left as 0xAA


def test_law_q_mismatch_stops_the_c_build(schema, tmp_path):
    if shutil.which("gcc") is None:
        pytest.skip("gcc not found")
    proto.render_c_header(schema, QF, tmp_path)
    (tmp_path / "m.c").write_text('#define UPRISE_Q_TAU 23\n#include "uprise_proto.h"\nint main(void){return 0;}\n')
    cc = subprocess.run(["gcc", "-std=c99", "-I", str(tmp_path), "-c", "-o", str(tmp_path / "m.o"),
                         str(tmp_path / "m.c")], capture_output=True, text=True)
    assert cc.returncode != 0 and "UPRISE_Q_TAU differs" in cc.stderr


def test_dbc_decodes_like_the_codec(schema, c_output, tmp_path):
    cantools = pytest.importorskip("cantools")
    path = proto.render_dbc(schema, QF, tmp_path / "uprise.dbc")
    db = cantools.database.load_file(str(path))
    codec = Codec(QF, schema)
    vecs, rows = c_output
    for (m, vals), (name, data) in zip(vecs, rows):
        dm = db.get_message_by_frame_id(m.id)
        assert dm.name == m.name and dm.length == m.length and dm.is_fd == m.fd
        got = dm.decode(data, decode_choices=False)
        want = codec.physical(m.name, vals)
        assert got == pytest.approx(want, rel=0, abs=0), m.name
        # and the other way: cantools encodes the physical values to the same bytes
        assert dm.encode(want, scaling=True, strict=False) == data
    tau = db.get_message_by_name("TORQUE").get_signal_by_name("tau")
    assert tau.scale == 2.0 ** -24 and tau.unit == "N*m" and tau.byte_order == "little_endian"
    fault = db.get_message_by_name("TORQUE").decode(codec.pack("TORQUE", flags=0, fault=4, tau=0, counter=1))["fault"]
    assert str(fault) == "FALL"


def test_quantise_rounds_and_saturates():
    assert quantise(0.5 / 2**20, 20) == 1          # half away from zero
    assert quantise(-0.5 / 2**20, 20) == -1
    assert quantise(0.49 / 2**20, 20) == 0
    assert quantise(1e9, 20) == 2**31 - 1
    assert quantise(-1e9, 20) == -(2**31 - 1)   # INT32_MIN is the law's 'no value', never a number's image
    assert quantise(float('-inf'), 3) == -(2**31 - 1)
    assert quantise(float("inf"), 3) == 2**31 - 1
    with pytest.raises(UserError):
        quantise(float("nan"), 3)


def test_codec_rejects_malformed_frames(schema):
    codec = Codec(QF, schema)
    with pytest.raises(UserError, match="7 bytes"):
        codec.unpack("TORQUE", b"\0" * 7)
    with pytest.raises(UserError, match="unknown message id 0x555"):
        codec.unpack(0x555, b"\0" * 8)
    with pytest.raises(UserError, match="outside uint16_t"):
        codec.pack("COMMIT", seq=70000, cmd=0, parts_crc=0, counter=0)
    with pytest.raises(UserError, match="missing signal cmd"):
        codec.pack("COMMIT", seq=1, parts_crc=0, counter=0)


def test_request_frames_round_trip(schema):
    codec = Codec(QF, schema)
    phys = {"x": 0.1, "xdot": -0.2, "theta": 0.03, "thetadot": -0.4, "x_d": 1.0, "xdot_d": 0.5,
            "xddot_d": 0.0, "phi": 0.1745, "phi_ahead": -0.0873}
    raw = codec.quantise_inputs(phys)
    frames = codec.request_frames(raw, seq=65537, cmd=1)
    assert [f[0] for f in frames] == [0x120, 0x121, 0x122, 0x123, 0x125, 0x124]
    assert frames[4][1] == struct.pack("<i", raw["phi_ahead"]) + bytes(4)   # REF_P, reserved 0
    # COMMIT.parts_crc: CRC-16/CCITT-FALSE over the nine inputs (36 bytes, contract order) + data ID
    from e2e.crc import calculate_crc16
    body = struct.pack("<9i", *(raw[k] for k in ("x", "xdot", "theta", "thetadot", "x_d", "xdot_d", "xddot_d",
                                                 "phi", "phi_ahead")))
    assert codec.unpack("COMMIT", frames[5][1])["parts_crc"] == calculate_crc16(body + b"\x20\x05")
    back, seq, cmd = codec.parse_request(frames)
    assert back == raw and seq == 1 and cmd == 1
    deq = codec.dequantise_inputs(raw)
    for k, v in phys.items():
        assert abs(deq[k] - v) <= 2.0 ** -(QF[k] + 1)


def test_state_fd_is_one_48_byte_fd_frame(schema, tmp_path):
    """STATE_FD (0x128): the whole step in one CAN FD frame, same Q formats as the classic parts."""
    import struct

    codec = Codec(QF, schema)
    m = schema.by_name("STATE_FD")
    assert (m.id, m.length, m.fd, m.reserved) == (0x128, 48, True, ((42, 48),))
    phys = {"x": 0.1, "xdot": -0.2, "theta": 0.03, "thetadot": -0.4, "x_d": 1.0, "xdot_d": 0.5,
            "xddot_d": -0.25, "phi": 0.1745, "phi_ahead": 0.0873}
    raw = codec.quantise_inputs(phys)
    frames = codec.request_frames(raw, seq=65538, cmd=1, fd=True)
    assert len(frames) == 1 and frames[0][0] == 0x128 and len(frames[0][1]) == 48
    data = frames[0][1]
    order = ("x", "xdot", "theta", "thetadot", "x_d", "xdot_d", "xddot_d", "phi")
    assert struct.unpack_from("<8iHBi", data, 3) == (*(raw[k] for k in order), 2, 1, raw["phi_ahead"])
    assert data[42:] == bytes(6)
    assert data[2] == 0      # E2E P05 counter of the first STATE_FD
    # the same bytes as the classic parts carry, in uprise_law_in_t order
    classic = codec.request_frames(raw, seq=2, cmd=1)
    assert data[3:35] == b"".join(d for _, d in classic[:4])
    assert data[35:38] == classic[5][1][2:5]
    assert data[38:42] == classic[4][1][:4]
    back, seq, cmd = codec.parse_request(frames)
    assert back == raw and (seq, cmd) == (2, 1)
    with pytest.raises(UserError, match="40 bytes, expected 48"):
        codec.unpack("STATE_FD", data[:40])
    text = proto.render_c_header(schema, QF, tmp_path).read_text()
    for name in ["UPRISE_ID_STATE_FD 0x128u", "UPRISE_LEN_STATE_FD 48u", "UPRISE_LEN_TORQUE 8u",
                 "uprise_pack_state_fd(uint8_t d[48], int32_t x, int32_t xdot, int32_t theta, int32_t thetadot, "
                 "int32_t x_d, int32_t xdot_d, int32_t xddot_d, int32_t phi, uint16_t seq, uint8_t cmd, "
                 "int32_t phi_ahead)".replace(
                     "d[48], ", "d[48], uint16_t e2e_crc, uint8_t e2e_ctr, "),
                 "uprise_reserved_zero_state_fd(const uint8_t d[48])", "case UPRISE_ID_STATE_FD:"]:
        assert name in text, name


def test_state_fd_in_the_dbc(schema, tmp_path):
    cantools = pytest.importorskip("cantools")
    codec = Codec(QF, schema)
    path = proto.render_dbc(schema, QF, tmp_path / "uprise.dbc")
    assert 'BA_ "VFrameFormat" BO_ 296 14;' in path.read_text()  # StandardCAN_FD
    db = cantools.database.load_file(str(path))
    dm = db.get_message_by_frame_id(0x128)
    assert dm.name == "STATE_FD" and dm.is_fd and dm.length == 48
    assert not any(x.is_fd for x in db.messages if x.frame_id != 0x128)
    raw = {"x": -5, "xdot": 7, "theta": 1 << 27, "thetadot": -(1 << 20), "x_d": 3, "xdot_d": -3,
           "xddot_d": 9, "phi": -(1 << 26), "phi_ahead": 1 << 25}
    (_, data), = codec.request_frames(raw, seq=513, cmd=0, fd=True)
    got = dm.decode(data, decode_choices=False)
    hdr = {"e2e_crc": int.from_bytes(data[:2], "little"), "e2e_ctr": data[2]}
    assert got == pytest.approx(codec.physical("STATE_FD", dict(raw, seq=513, cmd=0, **hdr)), rel=0, abs=0)
    assert got["theta"] == 0.5 and got["seq"] == 513
    assert dm.encode(got, scaling=True, strict=False) == data


@pytest.mark.parametrize("extra, msg", [
    ("len = 12\n", "len 12 > 8 needs fd = true"),
    ("len = 40\nfd = true\n", "len 40 is not a CAN"),
    ("fd = 1\n", "fd must be true or false"),
])
def test_bad_frame_length_in_schema_is_rejected(tmp_path, extra, msg):
    p = tmp_path / "m.toml"
    p.write_text('[[message]]\nid=0x128\nname="A"\nsender="HARNESS"\n' + extra +
                 'signals=[{name="a",offset=0,ctype="int32_t"}]\nreserved=[[4, 8]]\n')
    with pytest.raises(UserError, match=msg):
        proto.load_schema(p)
