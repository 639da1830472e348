"""The message schema (codegen/schema/messages.toml) and what is rendered from it.

One source of truth for the CAN/serial messages of docs/interfaces.md section 3:
``load_schema()`` reads and validates it, ``render_c_header()`` writes ``uprise_proto.h``
(ids, enums, pack/unpack helpers) and ``render_dbc()`` writes ``uprise.dbc`` (scales from
the law's Q formats) through cantools, so that candump/cantools users decode the same
physical values as the harness (hil/codec.py reads the same schema).

``qformats`` is the fixed-point designer's dict ``{signal q key: fraction bits}`` for the
int32 container, e.g. ``{"x": 20, "xdot": 22, "theta": 28, ..., "tau": 24}``.
"""
from __future__ import annotations

import hashlib
import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

from host import signals as law_signals
from host.errors import UserError

SCHEMA_PATH = Path(__file__).with_name("schema") / "messages.toml"
TEMPLATE_DIR = Path(__file__).with_name("templates")

#: The Q-format keys of interfaces.md section 3: every one must be in ``qformats``.
Q_KEYS = tuple(s.name for s in law_signals.ALL)   # a signal with q = K carries law signal K (host/signals.py)

#: C type -> (size in bytes, signed, struct code little-endian)
CTYPES = {
    "uint8_t": (1, False, "B"),
    "uint16_t": (2, False, "H"),
    "int16_t": (2, True, "h"),
    "uint32_t": (4, False, "I"),
    "int32_t": (4, True, "i"),
}

#: The data lengths a CAN FD frame can have (DLC 0-15).
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


@dataclass(frozen=True)
class Signal:
    name: str
    offset: int
    ctype: str
    q: str | int | None = None        # law Q key (int32 in the law's format) or fixed fraction bits
    unit: str = ""
    comment: str = ""
    enum: str | None = None
    law: str | None = None            # with an integer q: the law signal this carries (compact profile)

    @property
    def fixed_q(self) -> int | None:
        """Fraction bits of a fixed-resolution signal (integer q), else None."""
        return self.q if isinstance(self.q, int) and not isinstance(self.q, bool) else None

    @property
    def law_key(self) -> str | None:
        """The law signal whose Q format this signal is in (q key) or converts to (law)."""
        return self.law if self.fixed_q is not None else self.q

    @property
    def size(self) -> int:
        return CTYPES[self.ctype][0]

    @property
    def signed(self) -> bool:
        return CTYPES[self.ctype][1]

    @property
    def struct_code(self) -> str:
        return CTYPES[self.ctype][2]

    @property
    def raw_min(self) -> int:
        return -(1 << (8 * self.size - 1)) if self.signed else 0

    @property
    def raw_max(self) -> int:
        return (1 << (8 * self.size - 1)) - 1 if self.signed else (1 << (8 * self.size)) - 1


@dataclass(frozen=True)
class Message:
    id: int
    name: str
    sender: str
    receivers: tuple[str, ...]
    comment: str
    signals: tuple[Signal, ...]
    reserved: tuple[tuple[int, int], ...] = ()
    length: int = 8                   # bytes on the wire (8 classic; an FD length when fd)
    fd: bool = False                  # CAN FD frame only (no classic encoding exists)
    e2e_profile: str | None = None    # "P11" / "P05" (AUTOSAR E2E), None: unprotected
    e2e_data_id: int = 0

    @property
    def lname(self) -> str:
        return self.name.lower()

    def signal(self, name: str) -> Signal:
        for s in self.signals:
            if s.name == name:
                return s
        raise UserError(f"message {self.name} has no signal {name!r}")


@dataclass(frozen=True)
class Schema:
    version: int
    frame_len: int
    nodes: tuple[str, ...]
    enums: Mapping[str, Mapping[str, int]]
    messages: tuple[Message, ...]
    text_hash: str = field(default="")
    serial_max_payload: int = 64      # [serial] max_payload: bytes of records in one packet
    e2e: Mapping[str, int] = field(default_factory=dict)

    def by_name(self, name: str) -> Message:
        for m in self.messages:
            if m.name == name.upper():
                return m
        raise UserError(f"no message named {name!r} in the schema")

    def by_id(self, can_id: int) -> Message | None:
        for m in self.messages:
            if m.id == can_id:
                return m
        return None

    @property
    def parts(self) -> tuple[Message, ...]:
        """The request parts of a full-precision classic step, in send order: the harness's
        classic messages without an E2E header of their own (COMMIT.parts_crc covers them)."""
        return tuple(m for m in self.messages if m.sender == "HARNESS" and not m.fd and m.e2e_profile is None)

    @property
    def parts_signals(self) -> tuple[Signal, ...]:
        """The parts' signals in send order: the bytes COMMIT.parts_crc covers (reserved bytes,
        checked to be 0, are not in it)."""
        return tuple(s for m in self.parts for s in m.signals)

    @property
    def parts_len(self) -> int:
        return sum(s.size for s in self.parts_signals)


def load_schema(path: str | Path | None = None) -> Schema:
    """Read and validate the schema; a bad entry raises UserError naming it."""
    p = Path(path) if path is not None else SCHEMA_PATH
    try:
        raw_text = p.read_bytes()
        doc = tomllib.loads(raw_text.decode("utf-8"))
    except FileNotFoundError:
        raise UserError(f"message schema not found: {p}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise UserError(f"{p}: not valid TOML: {exc}") from None
    frame_len = int(doc.get("frame_len", 8))
    serial = doc.get("serial", {})
    max_payload = serial.get("max_payload", 64) if isinstance(serial, dict) else None
    if not isinstance(max_payload, int) or isinstance(max_payload, bool) or not 11 <= max_payload <= 250:
        raise UserError(f"{p.name}: serial.max_payload must be an integer in 11..250 (one record of a "
                        f"classic frame .. one COBS block), got {max_payload!r}")
    nodes = tuple(doc.get("nodes", ("HARNESS", "DUT")))
    enums = {k: dict(v) for k, v in doc.get("enum", {}).items()}
    messages: list[Message] = []
    seen_ids: set[int] = set()
    for i, m in enumerate(doc.get("message", [])):
        where = f"{p.name}: message[{i}]"
        try:
            mid, name, sender = int(m["id"]), str(m["name"]), str(m["sender"])
        except KeyError as exc:
            raise UserError(f"{where}: missing field {exc.args[0]}") from None
        if mid in seen_ids:
            raise UserError(f"{where}: duplicate id 0x{mid:03x}")
        if not 0 <= mid <= 0x7FF:
            raise UserError(f"{where}: id 0x{mid:x} is not a standard 11-bit id")
        if sender not in nodes:
            raise UserError(f"{where}: sender {sender!r} is not one of {nodes}")
        seen_ids.add(mid)
        fd = m.get("fd", False)
        if not isinstance(fd, bool):
            raise UserError(f"{where}: fd must be true or false, got {fd!r}")
        mlen = m.get("len", frame_len)
        if isinstance(mlen, bool) or not isinstance(mlen, int) or mlen not in FD_LENGTHS:
            raise UserError(f"{where}: len {mlen!r} is not a CAN (FD) data length {FD_LENGTHS}")
        if mlen > 8 and not fd:
            raise UserError(f"{where}: len {mlen} > 8 needs fd = true (classic CAN carries 0-8 bytes)")
        used = [None] * mlen
        sigs = []
        for s in m.get("signals", []):
            unknown = set(s) - {"name", "offset", "ctype", "q", "unit", "comment", "enum", "law"}
            if unknown:
                raise UserError(f"{where}.{s.get('name')}: unknown field(s) {sorted(unknown)}")
            sig = Signal(**s)
            if sig.ctype not in CTYPES:
                raise UserError(f"{where}.{sig.name}: C type {sig.ctype!r} not one of {sorted(CTYPES)}")
            if sig.fixed_q is not None:
                if not 0 <= sig.fixed_q <= 31 or sig.law not in Q_KEYS or sig.ctype == "uint8_t":
                    raise UserError(f"{where}.{sig.name}: an integer q (0..31) needs law = one of {Q_KEYS} "
                                    f"and a 16- or 32-bit C type")
            elif sig.law is not None:
                raise UserError(f"{where}.{sig.name}: law = ... only goes with an integer q")
            elif sig.q is not None and (sig.q not in Q_KEYS or sig.ctype != "int32_t"):
                raise UserError(f"{where}.{sig.name}: q must be one of {Q_KEYS} on an int32_t")
            if sig.enum is not None and sig.enum not in enums:
                raise UserError(f"{where}.{sig.name}: unknown enum {sig.enum!r}")
            for b in range(sig.offset, sig.offset + sig.size):
                if not 0 <= b < mlen:
                    raise UserError(f"{where}.{sig.name}: byte {b} outside the {mlen}-byte frame")
                if used[b] is not None:
                    raise UserError(f"{where}.{sig.name}: byte {b} already used by {used[b]}")
                used[b] = sig.name
            sigs.append(sig)
        reserved = tuple((int(a), int(b)) for a, b in m.get("reserved", []))
        for a, b in reserved:
            for byte in range(a, b):
                if not 0 <= byte < mlen or used[byte] is not None:
                    raise UserError(f"{where}: reserved byte {byte} overlaps or is outside the frame")
                used[byte] = "reserved"
        if None in used:
            raise UserError(f"{where}: byte {used.index(None)} is neither a signal nor reserved")
        prof, did = _e2e_of(m.get("e2e"), sigs, where)
        messages.append(Message(
            id=mid, name=name, sender=sender,
            receivers=tuple(n for n in nodes if n != sender),
            comment=str(m.get("comment", "")), signals=tuple(sigs), reserved=reserved,
            length=mlen, fd=fd, e2e_profile=prof, e2e_data_id=did))
    parts_q = [s.q for m in messages if m.sender == "HARNESS" and not m.fd and m.e2e_profile is None
               for s in m.signals]
    if parts_q and parts_q != list(law_signals.NAMES):
        raise UserError(f"{p.name}: the request parts (harness classic messages without e2e) must carry the law "
                        f"inputs once each in contract order {law_signals.NAMES}, got {tuple(parts_q)}")
    e2e = {k: int(v) for k, v in doc.get("e2e", {}).items()}
    for k in ("max_delta_p11", "max_delta_p05", "parts_data_id"):
        if k not in e2e:
            raise UserError(f"{p.name}: [e2e] needs {k}")
    if not 1 <= e2e["max_delta_p11"] <= 7 or not 1 <= e2e["max_delta_p05"] <= 127:
        raise UserError(f"{p.name}: [e2e] max_delta must be under half the counter range")
    return Schema(version=int(doc.get("schema_version", 1)), frame_len=frame_len, nodes=nodes,
                  serial_max_payload=max_payload,
                  enums=enums, messages=tuple(messages),
                  text_hash=hashlib.sha256(raw_text).hexdigest(), e2e=e2e)


#: AUTOSAR E2E profile -> the (name, C type, offset) of its header signals.
E2E_HEADERS = {"P11": (("e2e_crc", "uint8_t", 0), ("e2e_ctr", "uint8_t", 1)),
               "P05": (("e2e_crc", "uint16_t", 0), ("e2e_ctr", "uint8_t", 2))}


def _e2e_of(spec, sigs: list[Signal], where: str) -> tuple[str | None, int]:
    """Validate a message's e2e table: known profile, data ID range, header signals in place."""
    if spec is None:
        if any(s.name.startswith("e2e_") for s in sigs):
            raise UserError(f"{where}: e2e_* signals without an e2e table")
        return None, 0
    prof, did = spec.get("profile"), spec.get("data_id")
    if prof not in E2E_HEADERS:
        raise UserError(f"{where}: e2e profile {prof!r} not one of {sorted(E2E_HEADERS)}")
    limit = 0xFFF if prof == "P11" else 0xFFFF   # P11 NIBBLE mode carries a 12-bit data ID
    if isinstance(did, bool) or not isinstance(did, int) or not 0 <= did <= limit:
        raise UserError(f"{where}: e2e data_id {did!r} outside 0..0x{limit:X} for {prof}")
    have = {s.name: (s.ctype, s.offset) for s in sigs}
    for name, ctype, off in E2E_HEADERS[prof]:
        if have.get(name) != (ctype, off):
            raise UserError(f"{where}: {prof} needs signal {name} ({ctype}) at byte {off}")
    return prof, did


def check_qformats(schema: Schema, qformats: Mapping[str, int]) -> dict[str, int]:
    """Validate the designer's Q formats against the schema (fraction bits 0..31 per key)."""
    needed = {s.law_key for m in schema.messages for s in m.signals if s.law_key}
    missing = sorted(needed - set(qformats))
    if missing:
        raise UserError(f"qformats: missing fraction bits for {', '.join(missing)}")
    out = {}
    for k in sorted(needed):
        v = qformats[k]
        if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 31:
            raise UserError(f"qformats.{k}: fraction bits must be an int in 0..31, got {v!r}")
        out[k] = v
    return out


def schema_hash(schema: Schema, qformats: Mapping[str, int]) -> str:
    """Hash of the schema text and the Q formats: equal hashes mean equal wire formats."""
    q = check_qformats(schema, qformats)
    h = hashlib.sha256(schema.text_hash.encode() + json.dumps(q, sort_keys=True).encode())
    return h.hexdigest()[:16]


def _fmt(v: float) -> str:
    return f"{v:.10g}"


def describe_signal(sig: Signal, qformats: Mapping[str, int], schema: Schema) -> str:
    """One-line scaling/range text (cantools style) used in the header and docs."""
    last = sig.offset + sig.size - 1
    where = f"bytes {sig.offset}-{last}" if last != sig.offset else f"byte {sig.offset}"
    if sig.q is not None:
        q = sig.fixed_q if sig.fixed_q is not None else qformats[sig.q]
        lsb = 2.0 ** -q
        return (f"{where}, {sig.ctype} LE, Q{q}: phys = raw * 2^-{q} [{sig.unit}], "
                f"range [{_fmt(sig.raw_min * lsb)}, {_fmt(sig.raw_max * lsb)}] {sig.unit}, "
                f"resolution {lsb:.3g} {sig.unit}")
    text = f"{where}, {sig.ctype} LE, raw {sig.raw_min}..{sig.raw_max}"
    if sig.enum:
        text += " (UPRISE_" + sig.enum.upper() + "_*)"
    return text


def _template_env():
    import jinja2

    return jinja2.Environment(loader=jinja2.FileSystemLoader(str(TEMPLATE_DIR)),
                              undefined=jinja2.StrictUndefined, keep_trailing_newline=True,
                              trim_blocks=True, lstrip_blocks=True)


def crc_nibble_table(poly: int, width: int) -> list[int]:
    """t[n]: an MSB-first CRC register of ``width`` bits holding n in its top nibble, after
    four shift steps of ``poly``; a byte is then two lookups (uprise_proto.h)."""
    top, mask = 1 << (width - 1), (1 << width) - 1
    out = []
    for n in range(16):
        c = n << (width - 4)
        for _ in range(4):
            c = ((c << 1) ^ poly) & mask if c & top else (c << 1) & mask
        out.append(c)
    return out


def render_c_header_text(schema: Schema, qformats: Mapping[str, int]) -> str:
    q = check_qformats(schema, qformats)
    msgs = []
    for m in schema.messages:
        sigs = [{
            "name": s.name, "offset": s.offset, "ctype": s.ctype, "size": s.size,
            "signed": s.signed, "doc": describe_signal(s, q, schema), "comment": s.comment,
            "fixed_q": s.fixed_q, "law": s.law,
        } for s in m.signals]
        reserved = [b for a, e in m.reserved for b in range(a, e)]
        msgs.append({"id": m.id, "name": m.name, "lname": m.lname, "sender": m.sender,
                     "comment": m.comment, "signals": sigs, "reserved": reserved,
                     "reserved_ranges": list(m.reserved), "length": m.length, "fd": m.fd,
                     "e2e": m.e2e_profile, "data_id": m.e2e_data_id})
    return _template_env().get_template("uprise_proto.h.j2").render(
        schema=schema, messages=msgs, enums=schema.enums, qformats=q, e2e=schema.e2e,
        crc8_nibble=[f"0x{v:02X}u" for v in crc_nibble_table(0x1D, 8)],
        crc16_nibble=[f"0x{v:04X}u" for v in crc_nibble_table(0x1021, 16)],
        q_keys=[k for k in Q_KEYS if k in q], hash=schema_hash(schema, q),
        compact_problem=compact_problem(schema, q), lawflags=law_signals.FLAG,
        parts=[m.name for m in schema.parts], parts_len=schema.parts_len,
        parts_signals=[{"name": s.name, "ctype": s.ctype, "offset": off} for s, off in
                       zip(schema.parts_signals, _offsets(schema.parts_signals))])


def _offsets(sigs) -> list[int]:
    out, off = [], 0
    for s in sigs:
        out.append(off)
        off += s.size
    return out


def compact_problem(schema: Schema, qformats: Mapping[str, int]) -> str:
    """Why the compact profile cannot run with these law formats ("" when it can): every
    fixed-resolution signal must convert to its law format by an exact left shift."""
    for m in schema.messages:
        for s in m.signals:
            if s.fixed_q is not None and qformats[s.law] < s.fixed_q:
                return (f"{m.name}.{s.name} has Q{s.fixed_q}, finer than the law's Q{qformats[s.law]} "
                        f"for {s.law}")
    return ""


def render_c_header(schema: Schema, qformats: Mapping[str, int], out_dir: str | Path) -> Path:
    """Write ``out_dir/uprise_proto.h`` and return its path (byte-identical for equal inputs)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "uprise_proto.h"
    path.write_text(render_c_header_text(schema, qformats), encoding="utf-8", newline="\n")
    return path


def build_database(schema: Schema, qformats: Mapping[str, int]):
    """The schema as a cantools Database (factor 2^-q, little-endian, enums as choices)."""
    from cantools.database.can import Database, Message as CMessage, Node, Signal as CSignal
    from cantools.database.conversion import BaseConversion

    q = check_qformats(schema, qformats)
    messages = []
    for m in schema.messages:
        sigs = []
        for s in m.signals:
            choices = None
            if s.enum:
                choices = {v: k for k, v in sorted(schema.enums[s.enum].items(), key=lambda kv: kv[1])}
            fq = s.fixed_q if s.fixed_q is not None else (q[s.q] if s.q else None)
            scale = 2.0 ** -fq if fq is not None else 1
            conv = BaseConversion.factory(scale=scale, offset=0, choices=choices)
            comment = s.comment + ("; " + describe_signal(s, q, schema) if fq is not None else "")
            sigs.append(CSignal(
                name=s.name, start=8 * s.offset, length=8 * s.size, byte_order="little_endian",
                is_signed=s.signed, conversion=conv,
                minimum=s.raw_min * scale, maximum=s.raw_max * scale,
                unit=s.unit or None, comment=comment, receivers=list(m.receivers)))
        messages.append(CMessage(
            frame_id=m.id, name=m.name, length=m.length, signals=sigs, is_fd=m.fd,
            comment=m.comment, senders=[m.sender]))
    nodes = [Node(n, comment={"HARNESS": "HIL harness (plant simulation)",
                              "DUT": "device under test running the HSMC-TSS law"}.get(n))
             for n in schema.nodes]
    dbc = None
    if any(m.fd for m in schema.messages):
        # VFrameFormat = StandardCAN_FD on the FD messages (the attribute CANdb++ and cantools
        # read to tell an FD frame); without the definition the writer drops is_fd.
        from collections import OrderedDict

        from cantools.database.can.formats.dbc import DbcSpecifics
        from cantools.database.can.formats.dbc.dbc_loader import ATTRIBUTE_DEFINITION_VFRAMEFORMAT

        dbc = DbcSpecifics(attribute_definitions=OrderedDict(VFrameFormat=ATTRIBUTE_DEFINITION_VFRAMEFORMAT))
    return Database(messages=messages, nodes=nodes, version=f"uprise-{schema_hash(schema, q)}",
                    dbc_specifics=dbc)


def render_dbc_text(schema: Schema, qformats: Mapping[str, int]) -> str:
    return build_database(schema, qformats).as_dbc_string()


def render_dbc(schema: Schema, qformats: Mapping[str, int], path: str | Path) -> Path:
    """Write the DBC (loads in cantools, CANdb++, SavvyCAN) and return its path."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(render_dbc_text(schema, qformats), encoding="utf-8", newline="\n")
    return p


def _main(argv: list[str] | None = None) -> int:
    """Render both files with Q formats from a JSON dict (for trying the schema by hand)."""
    import argparse

    ap = argparse.ArgumentParser(prog="python3 -m codegen.proto", description=_main.__doc__)
    ap.add_argument("out_dir")
    ap.add_argument("--qformats", required=True, help='JSON dict, e.g. \'{"x": 20, ...}\' or @file.json')
    a = ap.parse_args(argv)
    text = Path(a.qformats[1:]).read_text() if a.qformats.startswith("@") else a.qformats
    q = json.loads(text)
    if "qformats" in q:  # accept a manifest.json too
        q = q["qformats"]
    s = load_schema()
    print(render_c_header(s, q, a.out_dir))
    print(render_dbc(s, q, Path(a.out_dir) / "uprise.dbc"))
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
