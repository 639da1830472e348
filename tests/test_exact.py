"""issue 11: tests that pin exact behaviour, each written for a defect the rest of the suite
let through (tools/planted_defects.py plants them):

* the firmware's C COBS and CRC on their own, against known vectors (the 254-byte block cases
  included) and against the Python framing;
* the generated approximation helpers (recip, pow, tanh) equal their bit-exact Python models
  in codegen/approx.py on dense probes;
* every timing promise of the application, in ticks: TIMEOUT after exactly
  ceil(timeout_ms * hz / 1000) ticks without a COMMIT (upper bound: 0 ticks of margin, not a
  wall-clock guess), STATUS every 100 ticks;
* the harness's reference tolerance IS the manifest's proven bound, and an error between the
  bound and 10x the bound is a violation.
"""
from __future__ import annotations

import ctypes
import json
import math
import random
import subprocess
import warnings

import numpy as np
import pytest

from codegen.firmware import FIRMWARE_DIR
from codegen.generate import design, generate
from hil import framing
from host.config import load_config

CC = ["gcc", "-std=c99", "-O1", "-Wall", "-Wextra", "-Werror", "-shared", "-fPIC"]


@pytest.fixture(scope="module")
def law_dir(tmp_path_factory):
    return generate(load_config(), tmp_path_factory.mktemp("law"))


@pytest.fixture(scope="module")
def common(tmp_path_factory, law_dir):
    so = tmp_path_factory.mktemp("common") / "libcommon.so"
    c = FIRMWARE_DIR / "common"   # crc16.c uses the generated CRC of uprise_proto.h
    subprocess.run([*CC, f"-I{law_dir}", str(c / "cobs.c"), str(c / "crc16.c"), "-o", str(so)], check=True)
    lib = ctypes.CDLL(str(so))
    lib.cobs_encode.restype = ctypes.c_size_t
    lib.cobs_encode.argtypes = [ctypes.c_char_p, ctypes.c_size_t, ctypes.c_char_p, ctypes.c_size_t]
    lib.cobs_decode.restype = ctypes.c_int
    lib.cobs_decode.argtypes = [ctypes.c_char_p, ctypes.c_size_t, ctypes.c_char_p, ctypes.c_size_t]
    lib.crc16_ccitt_false.restype = ctypes.c_uint16
    lib.crc16_ccitt_false.argtypes = [ctypes.c_char_p, ctypes.c_size_t]
    return lib


def c_encode(lib, data: bytes) -> bytes:
    cap = len(data) + len(data) // 254 + 1
    buf = ctypes.create_string_buffer(cap)
    n = lib.cobs_encode(data, len(data), buf, cap)
    assert n > 0
    return buf.raw[:n]


def c_decode(lib, data: bytes, cap: int = 4096):
    buf = ctypes.create_string_buffer(cap)
    n = lib.cobs_decode(data, len(data), buf, cap)
    return None if n < 0 else buf.raw[:n]


# Wikipedia's COBS examples (canonical encodings, without the 0x00 delimiter).
B = bytes
VECTORS = [
    (B([0x00]), B([0x01, 0x01])),
    (B([0x00, 0x00]), B([0x01, 0x01, 0x01])),
    (B([0x00, 0x11, 0x00]), B([0x01, 0x02, 0x11, 0x01])),
    (B([0x11, 0x22, 0x00, 0x33]), B([0x03, 0x11, 0x22, 0x02, 0x33])),
    (B([0x11, 0x22, 0x33, 0x44]), B([0x05, 0x11, 0x22, 0x33, 0x44])),
    (B([0x11, 0x00, 0x00, 0x00]), B([0x02, 0x11, 0x01, 0x01, 0x01])),
    (B(range(1, 255)), B([0xFF]) + B(range(1, 255))),                                  # 254 bytes
    (B(range(0, 255)), B([0x01, 0xFF]) + B(range(1, 255))),
    (B(range(1, 256)), B([0xFF]) + B(range(1, 255)) + B([0x02, 0xFF])),                # a 254-byte block, then more
    (B(range(2, 256)) + B([0x00]), B([0xFF]) + B(range(2, 256)) + B([0x01, 0x01])),
    (B(range(3, 256)) + B([0x00, 0x01]), B([0xFE]) + B(range(3, 256)) + B([0x02, 0x01])),
]


@pytest.mark.parametrize("raw,enc", VECTORS, ids=[f"v{i}" for i in range(len(VECTORS))])
def test_c_cobs_known_vectors(common, raw, enc):
    assert c_encode(common, raw) == enc
    assert c_decode(common, enc) == raw
    assert framing.cobs_encode(raw) == enc          # the harness side agrees byte for byte


def test_c_cobs_long_blocks_and_round_trip(common):
    rng = random.Random(11)
    cases = [B(range(1, 256)) * 3, B(range(1, 256)) + B([0]) + B(range(1, 256)), B([7]) * 254 + B([0]) * 3,
             B([7]) * 508, B([7]) * 509]
    cases += [B(rng.choice((0, 1, 2, 255)) if rng.random() < 0.3 else rng.randrange(1, 256)
                for _ in range(rng.randrange(0, 800))) for _ in range(300)]
    for raw in cases:
        enc = c_encode(common, raw)
        assert 0 not in enc and enc == framing.cobs_encode(raw)
        assert c_decode(common, enc) == raw
    # malformed: a zero inside, a code running past the end, too long for the buffer
    assert c_decode(common, B([0x03, 0x11, 0x00])) is None
    assert c_decode(common, B([0x05, 0x11, 0x22])) is None
    assert c_decode(common, B([0xFF]) + B(range(1, 255)) + B([0x02, 0xFF]), cap=255) is not None
    assert c_decode(common, B([0xFF]) + B(range(1, 255)) + B([0x02, 0xFF]), cap=254) is None


def test_c_crc16_check_value_and_python(common):
    assert common.crc16_ccitt_false(b"123456789", 9) == 0x29B1     # CRC-16/CCITT-FALSE check value
    assert common.crc16_ccitt_false(b"", 0) == 0xFFFF
    rng = random.Random(5)
    for _ in range(500):
        d = bytes(rng.randrange(256) for _ in range(rng.randrange(0, 70)))
        assert common.crc16_ccitt_false(d, len(d)) == framing.crc16_ccitt_false(d)


# -- the approximation helpers, bit for bit ---------------------------------------------------

def test_c_helpers_equal_their_python_models_bit_for_bit():
    from codegen.claw import load

    cfg = load_config()
    d = design(cfg)
    law = load(cfg, "fixed")
    pows = list(d.pows)
    checked = 0
    for p in law.manifest["probes"]:
        if p["kind"] == "pow":
            spec = next(s for s in pows if s.name == p["name"])
            pows.remove(spec)
            x = np.unique(np.concatenate([np.geomspace(spec.raw_min, spec.raw_max, 200_000).astype(np.int64),
                                          np.arange(spec.raw_min, spec.raw_min + 3000),
                                          np.arange(spec.raw_max - 3000, spec.raw_max + 1),
                                          (np.int64(1) << np.arange(spec.p_min, spec.p_max + 1)),
                                          (np.int64(1) << np.arange(spec.p_min + 1, spec.p_max + 1)) - 1]))
            x = x[(x >= spec.raw_min) & (x <= spec.raw_max)]
            want = spec.eval(x)
        elif p["kind"] == "tanh":
            t = d.tanh
            edges = np.arange(t.nseg + 1, dtype=np.int64) << t.seg_shift
            x = np.unique(np.concatenate([np.linspace(-(1 << 31) + 1, (1 << 31) - 1, 400_001).astype(np.int64),
                                          np.arange(-5000, 5000), edges, edges - 1, edges + 1, -edges,
                                          [t.sat_raw - 1, t.sat_raw, t.sat_raw + 1]]))
            x = x[(x > -(1 << 31)) & (x < (1 << 31))]
            want = t.eval(x)
        elif p["kind"] == "recip":
            r = d.recip
            x = np.unique(np.concatenate([np.linspace(r.raw_min, r.raw_max, 300_001).astype(np.int64),
                                          np.arange(r.raw_min, r.raw_min + 2000), np.arange(r.raw_max - 2000, r.raw_max + 1)]))
            want = r.eval(x)
        else:
            continue
        got = law.probe(p["index"], x).astype(np.int64)
        bad = np.flatnonzero(got != want)
        assert bad.size == 0, (f"{p['name']}: {bad.size} of {x.size} differ from the model, first at raw "
                               f"{x[bad[0]]}: C {got[bad[0]]}, model {want[bad[0]]}")
        checked += 1
    assert checked == len(law.manifest["probes"]) >= 4 and not pows


# -- timing promises, in ticks ----------------------------------------------------------------

APP_STUB = r"""
#include <stdint.h>
#include <string.h>
uint32_t sent_id[4096]; uint8_t sent[4096][8]; unsigned n_sent;
void transport_send(uint32_t id, const uint8_t *data, uint8_t len)
{
    if (n_sent < 4096u) { sent_id[n_sent] = id; memcpy(sent[n_sent], data, len > 8u ? 8u : len); n_sent++; }
}
"""


@pytest.fixture(scope="module")
def app(law_dir, tmp_path_factory):
    d = tmp_path_factory.mktemp("app")
    stub = d / "stub.c"
    stub.write_text(APP_STUB)
    so = d / "libapp.so"
    fw = FIRMWARE_DIR
    subprocess.run([*CC, f"-I{fw / 'app'}", f"-I{law_dir}", str(fw / "app" / "app.c"), str(law_dir / "uprise_law.c"),
                    str(stub), "-o", str(so)], check=True)
    lib = ctypes.CDLL(str(so))
    lib.app_on_frame.argtypes = [ctypes.c_uint32, ctypes.c_char_p, ctypes.c_uint8]
    lib.app_init.argtypes = [ctypes.c_uint8]
    lib.app_fault.restype = ctypes.c_uint8
    lib.app_torque_command.restype = ctypes.c_int32
    return lib


def _step(lib, codec, seq, cmd=0):
    raw = {k: 0 for k in ("x", "xdot", "theta", "thetadot", "x_d", "xdot_d", "xddot_d", "phi", "phi_ahead")}
    raw["theta"] = codec.quantise("theta", 0.05)
    for can_id, data in codec.request_frames(raw, seq, cmd=cmd):
        lib.app_on_frame(can_id, data, len(data))


def test_timeout_fires_after_exactly_the_configured_ticks(app, law_dir):
    from hil.codec import Codec

    cfg = load_config()
    m = json.loads((law_dir / "manifest.json").read_text())
    codec = Codec(m["qformats"])
    fault = codec.schema.enums["fault"]
    ticks = math.ceil(cfg.limits.timeout_ms * cfg.rate.control_hz / 1000 - 1e-9)   # 20 for paper.toml
    assert ticks == 20
    app.app_init(0)
    _step(app, codec, 1, cmd=1)
    assert app.app_fault() == fault["NONE"] and app.app_torque_command() != 0
    for _ in range(ticks - 1):
        app.app_on_tick()
    assert app.app_fault() == fault["NONE"] and app.app_torque_command() != 0     # not a tick early
    app.app_on_tick()
    assert app.app_fault() == fault["TIMEOUT"] and app.app_torque_command() == 0  # and not a tick late
    _step(app, codec, 2)
    assert app.app_fault() == fault["NONE"]                                        # clears itself
    # the count restarts at each COMMIT: a step every ticks-1 ticks never times out
    for k in range(3, 50):
        for _ in range(ticks - 1):
            app.app_on_tick()
        _step(app, codec, k)
        assert app.app_fault() == fault["NONE"]


def test_status_every_100_ticks(app, law_dir):
    from hil.codec import Codec

    m = json.loads((law_dir / "manifest.json").read_text())
    codec = Codec(m["qformats"])
    status_id = codec.ids["STATUS"]
    n_sent = ctypes.c_uint.in_dll(app, "n_sent")
    sent_id = (ctypes.c_uint32 * 4096).in_dll(app, "sent_id")
    app.app_init(0)
    at = []
    for t in range(1, 501):
        before = n_sent.value
        app.app_on_tick()
        if any(sent_id[i] == status_id for i in range(before, n_sent.value)):
            at.append(t)
    assert at == [100, 200, 300, 400, 500]


def test_generated_timeout_ticks_follow_the_configuration(law_dir, tmp_path):
    import re

    for ms, want in ((20, 20), (2.5, 3), (250, 250)):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")      # 2.5 ms: "not a whole number of periods", on purpose
            cfg = load_config(overrides={"limits": {"timeout_ms": ms}})
        out = generate(cfg, tmp_path / f"t{ms}")
        got = int(re.search(r"#define UPRISE_TIMEOUT_TICKS (\d+)u", (out / "uprise_law.h").read_text()).group(1))
        assert got == want == math.ceil(ms * cfg.rate.control_hz / 1000 - 1e-9)


# -- the reference tolerance ------------------------------------------------------------------

def test_harness_tolerance_is_the_manifest_bound(law_dir, tmp_path):
    import sys

    bound = json.loads((law_dir / "manifest.json").read_text())["error_bound_tau"]
    js = tmp_path / "r.json"
    r = subprocess.run([sys.executable, "-m", "hil.cli", "run", "paper-stabilize", "--dut", "host", "--law",
                        str(law_dir), "--steps", "50", "--json", str(js)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    rc = json.loads(js.read_text())["reference_check"]
    assert rc["tolerance"] == bound and rc["tolerance_source"].endswith("manifest.json")
    assert 1e-5 < bound < 1e-3


@pytest.mark.parametrize("factor,violations", [(0.5, 0), (2.0, 20), (9.0, 20)])
def test_error_between_bound_and_ten_times_bound_is_a_violation(law_dir, factor, violations):
    """A device off by factor x bound on every step: within the bound passes, 2x and 9x fail."""
    from hil.codec import Codec
    from hil.links.reference import ReferenceLink
    from hil.runner import RunOptions, Runner, load_law
    from host.controller import make_controller
    from host.scenario import load_scenario

    sc = load_scenario("paper-stabilize")
    law, _ = load_law(str(law_dir), "off", sc.config)
    codec = Codec(law.qformats)
    off = round(factor * law.tolerance * 2 ** law.qformats["tau"])

    class OffBy(ReferenceLink):
        def _recv(self, timeout):
            got = super()._recv(timeout)
            if got is not None and got[0] == codec.ids["TORQUE"]:
                v = codec.unpack(got[0], got[1])
                v["tau"] += off
                got = (got[0], codec.protect(got[0], codec.pack(got[0], v)))
            return got

    opts = RunOptions(steps=20, tolerance=law.tolerance, tolerance_source=law.source, check_cffi=False,
                      progress=False, deadline=float("inf"))
    with OffBy(codec, make_controller(sc.config, "tss")) as link:
        rep = Runner(sc, link, law, opts).run()
    assert rep["reference_check"]["violations"] == violations
    assert rep["pass"] is (violations == 0)
