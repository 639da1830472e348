"""The signal contract (host/signals.py) and the manifest (codegen/manifest.py) are the one
source every side reads: the generated C struct, the cffi declarations, the codec, the wire
formats and the schema's checks all follow the table, and a variant schema or a variant law
folder flows through without code changes or is refused with one line."""
from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from codegen import claw, proto
from codegen.generate import generate
from codegen.manifest import read_manifest
from codegen.numeric import wire_formats
from hil.codec import LAW_INPUTS, Codec, quantise
from host import signals
from host.config import load_config
from host.errors import UserError

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def law_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("law")
    generate(load_config(), out)
    return out


def test_c_struct_and_cffi_follow_the_table(law_dir):
    header = (law_dir / "uprise_law.h").read_text()
    body = re.search(r"typedef struct \{(.*?)\} uprise_law_in_t;", header, re.S).group(1)
    fields = re.findall(r"int32_t (\w+);", body)
    assert tuple(fields) == signals.NAMES
    cdef = re.search(r"typedef struct \{(.*?)\} uprise_law_in_t;", claw.CDEF).group(1)
    assert tuple(re.findall(r"int32_t (\w+);", cdef)) == signals.NAMES
    assert LAW_INPUTS == signals.NAMES == claw.ORDER
    # each field's comment carries the unit and Q format of this configuration
    q = wire_formats(load_config())
    for s in signals.INPUTS:
        assert re.search(rf"int32_t {s.name};\s+/\* {re.escape(s.unit)}, Q{q[s.name]}:", body), s.name


def test_wire_formats_and_schema_keys_are_the_contract():
    cfg = load_config()
    assert set(wire_formats(cfg)) == {s.name for s in signals.ALL}
    assert proto.Q_KEYS == tuple(s.name for s in signals.ALL)
    used = {sig.law_key for m in proto.load_schema().messages for sig in m.signals if sig.law_key}
    assert used <= set(proto.Q_KEYS)
    # every bound names a real configuration field
    for s in signals.ALL:
        assert s.limit(cfg) > 0, s.name


def test_one_quantiser_everywhere():
    rng = np.random.default_rng(3)
    vals = np.concatenate([rng.normal(0, 3, 2000), [0.5 / 2**20, -0.5 / 2**20, 1e12, -1e12, np.inf, -np.inf,
                                                     2047.9999995, -2048.0000005, -2048.0]])
    vec = signals.quantize(vals, 20)
    one = [signals.quantize_one(float(v), 20) for v in vals]
    via_codec = [quantise(float(v), 20) for v in vals]
    assert vec.tolist() == one == via_codec
    assert vec.min() == -signals.INT32_MAX          # never INT32_MIN: that is the law's "no value"
    assert claw.quantize is signals.quantize
    with pytest.raises(UserError, match="NaN"):
        signals.quantize([0.0, np.nan], 3)
    with pytest.raises(UserError, match="NaN"):
        signals.quantize_one(float("nan"), 3)


def test_envelope_edges_are_inside(law_dir):
    cfg = load_config()
    man = read_manifest(law_dir, cfg)
    for s in signals.INPUTS:
        edge = s.limit(cfg)
        for v in (edge, -edge):
            assert abs(signals.quantize_one(v, man.qformats[s.name])) <= man.envelope_raw[s.name], (s.name, v)


def test_markdown_table_lists_every_signal():
    t = signals.markdown_table(wire_formats(load_config()))
    for s in signals.ALL:
        assert f"`{s.name}`" in t
    assert len(t.splitlines()) == 2 + len(signals.ALL)


# -- manifest -------------------------------------------------------------------------------
def test_manifest_digest_mismatch_names_both(law_dir, tmp_path):
    cfg = load_config()
    other = tmp_path / "other.toml"
    other.write_text((ROOT / "host" / "config" / "paper.toml").read_text().replace("torque = 12.0", "torque = 11.0"))
    cfg2 = load_config(other)
    assert cfg2.digest() != cfg.digest()
    with pytest.raises(UserError) as e:
        read_manifest(law_dir, cfg2)
    msg = str(e.value)
    assert cfg.digest()[:16] in msg and cfg2.digest()[:16] in msg and "\n" not in msg


@pytest.mark.parametrize("edit, msg", [
    (None, "no manifest.json"),
    ("{", "not valid JSON"),
    ("[]", "not a JSON object"),
    ({"qformats": None}, "'qformats' missing"),
    ({"qformats": {"x": 20}}, "qformats lacks"),
    ({"arith": 3}, "'arith' missing or not str"),
    ({"timeout_ms": "20"}, "'timeout_ms'"),
])
def test_bad_manifest_is_one_line(law_dir, tmp_path, edit, msg):
    d = tmp_path / "law"
    shutil.copytree(law_dir, d)
    m = d / "manifest.json"
    if edit is None:
        m.unlink()
    elif isinstance(edit, str):
        m.write_text(edit)
    else:
        data = json.loads(m.read_text())
        data.update(edit)
        m.write_text(json.dumps(data))
    with pytest.raises(UserError, match=re.escape(msg)) as e:
        read_manifest(d)
    assert "\n" not in str(e.value)


# -- adding a message is a change in the schema only ---------------------------------------
VARIANT = """
[[message]]
name = "DIAG"
id = 0x13A
sender = "DUT"
comment = "variant: the law's view of the tilt, for a test"
signals = [
  { name = "theta", offset = 0, ctype = "int32_t", q = "theta", unit = "rad", comment = "tilt" },
  { name = "tau", offset = 4, ctype = "int32_t", q = "tau", unit = "N*m", comment = "torque" },
]
"""


def test_variant_schema_flows_to_header_dbc_and_codec(tmp_path):
    src = (ROOT / "codegen" / "schema" / "messages.toml").read_text()
    path = tmp_path / "messages.toml"
    path.write_text(src + VARIANT)
    schema = proto.load_schema(path)
    q = wire_formats(load_config())
    header = proto.render_c_header_text(schema, q)
    assert "UPRISE_ID_DIAG 0x13Au" in header and "uprise_pack_diag(" in header and "uprise_unpack_diag(" in header
    (tmp_path / "uprise_proto.h").write_text(header)
    (tmp_path / "t.c").write_text('#include "uprise_proto.h"\nint main(void) { uint8_t d[8]; '
                                  'uprise_pack_diag(d, 1, -2); return d[0] == 1 ? 0 : 1; }\n')
    cc = subprocess.run(["gcc", "-std=c99", "-Wall", "-Wextra", "-Werror", "-I", str(tmp_path), "-o",
                         str(tmp_path / "t"), str(tmp_path / "t.c")], capture_output=True, text=True)
    assert cc.returncode == 0, cc.stderr
    assert subprocess.run([str(tmp_path / "t")]).returncode == 0
    import cantools

    db = cantools.database.load_string(proto.render_dbc_text(schema, q), database_format="dbc")
    frame = Codec(q, schema).pack("DIAG", theta=quantise(0.25, q["theta"]), tau=quantise(-1.5, q["tau"]))
    dec = db.decode_message("DIAG", frame)
    assert dec["theta"] == pytest.approx(0.25) and dec["tau"] == pytest.approx(-1.5)
    codec = Codec(q, schema)
    raw = {"theta": quantise(0.25, q["theta"]), "tau": quantise(-1.5, q["tau"])}
    assert codec.unpack("DIAG", codec.pack("DIAG", raw)) == raw
    phys = codec.physical("DIAG", raw)
    assert phys["theta"] == pytest.approx(0.25) and phys["tau"] == pytest.approx(-1.5)
    # a signal that is not in the contract is refused by the schema check, in one line
    path.write_text(src + VARIANT.replace('q = "theta"', 'q = "gamma"'))
    with pytest.raises(UserError, match="q must be one of"):
        proto.load_schema(path)


def test_docs_table_is_the_contract():
    """docs/interfaces.md section 2 shows the table as host/signals.py renders it."""
    assert signals.markdown_table() in (ROOT / "docs" / "interfaces.md").read_text()
