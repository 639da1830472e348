"""Render the law (uprise_law.h/.c, uprise_fix.h), manifest.json and the message files.

``generate(cfg, out_dir, arith)`` is deterministic: the same configuration and code give
byte-identical files (no time stamps, sorted JSON, fixed number formatting).
"""
from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import jinja2

from codegen import numeric
from codegen.numeric import Design, c_float, c_int
from host import signals
from host.errors import UserError

TEMPLATE_DIR = Path(__file__).with_name("templates")
LAW_FILES = ("uprise_law.h", "uprise_law.c", "uprise_fix.h")
ARITHS = ("fixed", "float32")


def _env() -> jinja2.Environment:
    return jinja2.Environment(loader=jinja2.FileSystemLoader(str(TEMPLATE_DIR)), undefined=jinja2.StrictUndefined,
                              keep_trailing_newline=True, trim_blocks=True, lstrip_blocks=True)


def _g(v: float) -> str:
    return f"{v:.6g}"


ROUNDINGS = ("nearest", "symmetric")


def design(cfg, arith: str = "fixed", rounding: str = "nearest", plan=None) -> Design:
    if arith not in ARITHS:
        raise UserError(f"--arith: must be one of {', '.join(ARITHS)}, got {arith!r}")
    try:
        if rounding not in ROUNDINGS:
            raise UserError(f"--rounding: must be one of {', '.join(ROUNDINGS)}, got {rounding!r}")
        return numeric.build_law(cfg, arith, rounding, plan)
    except ValueError as exc:
        raise UserError(f"numeric design failed for {cfg.source}: {exc}") from None


def _context(cfg, d: Design) -> dict:
    fixed = d.arith == "fixed"
    e = cfg.envelope
    wire_rows = [{"name": s.name, "q": d.qin[s.name], "unit": s.unit, "env": _g(s.limit(cfg)), "doc": s.doc,
                  "raw": str(d.env_raw[s.name]), "lsb": f"{2.0 ** -d.qin[s.name]:.3g}"} for s in signals.INPUTS]
    ctype = "int32_t" if fixed else "float"
    pows = []
    for p in d.pows:
        tname = p.name.upper()
        if fixed:
            pows.append({"name": p.name, "tname": tname, "gamma_text": p.gamma_text, "q_in": p.q_in,
                         "q_out": p.q_out, "nseg": 1 << p.seg_bits, "degree": p.degree, "q_c": p.q_c,
                         "seg_bits": p.seg_bits, "coef": [[c_int(v) for v in row] for row in p.coef],
                         "ntab": len(p.tmant), "tab": [c_int(v) for v in p.tmant],
                         "p_min": p.p_min, "p_max": p.p_max,
                         "raw_min": p.raw_min, "zero_is_zero": p.zero_is_zero, "z_shift": p.z_shift,
                         "hmul": ("uq_mul_hi(z, y)" if p.z_shift + 30 == 32 else f"uq_mul(z, y, {30 + p.z_shift}u)"),
                         "horner": list(range(p.degree - 1, -1, -1))})
        else:
            pows.append({"name": p.name, "tname": tname, "gamma_text": p.gamma_text, "q_in": "float",
                         "nseg": 1 << p.seg_bits, "degree": p.degree, "seg_bits": p.seg_bits,
                         "coef": [[c_float(v) for v in row] for row in p.coef], "ntab": len(p.texp),
                         "tab": [c_float(v) for v in p.texp], "e_min": p.e_min, "e_max": p.e_max,
                         "zero_is_zero": p.zero_is_zero, "inv_n": c_float(1.0 / (1 << p.seg_bits)),
                         "horner": list(range(p.degree - 1, -1, -1))})
    tanh = None
    if d.tanh is not None:
        t = d.tanh
        if fixed:
            tanh = {"nseg": t.nseg, "w": t.w, "degree": t.degree, "coef": [[c_int(v) for v in r] for r in t.coef],
                    "sat_raw": c_int(t.sat_raw), "sat_text": _g(t.sat_raw / 2.0 ** t.q_in), "one": c_int(1 << t.q_out),
                    "shift": t.seg_shift, "q_in": t.q_in, "horner": list(range(t.degree - 1, -1, -1)),
                    "z_shift": t.z_shift,
                    "hmul": ("uq_mul_hi(z, y)" if t.q_in + t.z_shift == 32 else f"uq_mul(z, y, {t.q_in + t.z_shift}u)")}
        else:
            tanh = {"nseg": t.nseg, "w": t.w, "degree": t.degree, "coef": [[c_float(v) for v in r] for r in t.coef],
                    "sat": c_float(t.sat), "sat_text": _g(t.sat), "inv_h": c_float(2.0 ** t.w),
                    "h": c_float(2.0 ** -t.w), "horner": list(range(t.degree - 1, -1, -1))}
    recip = None
    if d.recip is not None:
        r = d.recip
        recip = {"q_in": r.q_in, "q_out": r.q_out, "raw_min": r.raw_min, "raw_max": r.raw_max, "t": r.t,
                 "num_shift": r.num_shift, "q_two": r.q_two, "e_shift": r.q_in + r.q_out - r.q_two,
                 "newton": r.newton, "num": "0x80000000u" if r.newton else "0xFFFFFFFFu"}
    approx_rows = []
    for p in d.polys:
        approx_rows.append(f"{p.what}: odd/even polynomial degree {p.degree} on [{_g(p.lo)}, {_g(p.hi)}], "
                           f"max error {p.approx_err:.2e}")
    for p in d.pows:
        if fixed:
            approx_rows.append(f"|u|^({p.gamma_text}) ({p.name}): {1 << p.seg_bits} segments, degree {p.degree}, "
                               f"u in [{_g(p.raw_min / 2.0 ** p.q_in)}, {_g(p.raw_max / 2.0 ** p.q_in)}], "
                               f"max abs error {p.approx_err:.2e} (relative {p.rel_err:.1e})")
        else:
            approx_rows.append(f"|u|^({p.gamma_text}) ({p.name}): {1 << p.seg_bits} segments, degree {p.degree}")
    if d.tanh is not None and fixed:
        approx_rows.append(f"tanh: {d.tanh.nseg} segments of 2^-{d.tanh.w}, degree {d.tanh.degree}, "
                           f"max error {d.tanh.approx_err:.2e}")
    if d.recip is not None:
        approx_rows.append(f"1/|D|: 32-bit udiv{' + one Newton step' if d.recip.newton else ''}, "
                           f"relative error {d.recip.approx_err:.2e}")
    if fixed:
        signal_rows = [f"{n.name:<8} Q{n.q:<3} [{n.lo:+.6g}, {n.hi:+.6g}]  +-{n.err:.2g}" for n in d.nodes]
        probes = [{"name": name, "doc": f"{kind}, Q{qi} -> Q{qo}", "call": f"{fn}(x)"}
                  for name, fn, kind, qi, qo in d.probes]
    else:
        signal_rows = [f"{n.name:<8} [{n.lo:+.6g}, {n.hi:+.6g}]" for n in d.nodes]
        probes = []
    sat_list = ", ".join(d.saturating)
    return dict(
        arith=d.arith, fixed=fixed, source=Path(cfg.source).name if cfg.source else "<built-in>",
        flags=[{"name": n, "bit": b.bit_length() - 1, "doc": doc} for n, (b, doc) in signals.FLAGS.items()],
        stateful_flags=[{"name": n, "bit": b.bit_length() - 1, "doc": doc}
                        for n, (b, doc) in signals.STATEFUL_FLAGS.items()],
        digest=cfg.digest(), wire_rows=wire_rows, x_err=_g(e.x_err), x_err_raw=d.x_err_raw, q_tau=d.q_tau,
        limit=_g(cfg.limits.torque), limit_raw=d.tau_limit_raw, n_sat=len(d.saturating), sat_list=sat_list,
        err_bound=(f"{d.proof_bound:.2e}" if fixed else "(float32: measured, see manifest.json)"),
        err_bound_interval=(f"{d.err_bound:.2e}" if fixed else ""),
        control_hz=int(round(cfg.rate.control_hz)),
        timeout_ticks=int(math.ceil(cfg.limits.timeout_ms * 1e-3 * cfg.rate.control_hz - 1e-9)),
        timeout_ms=_g(cfg.limits.timeout_ms), theta_fall_raw=d.theta_fall_raw, theta_fall=_g(e.theta),
        q_theta=d.qin["theta"], probes=probes, ctype=ctype, pows=pows, tanh=tanh, recip=recip,
        approx_rows=approx_rows, signal_rows=signal_rows,
        env_checks=[{"name": n, "raw": d.env_raw[n]} for n in numeric.law_reads(cfg)],
        stmts=d.stmts, n_name=d.n_name, r_name=d.r_name, q_n=d.q_n, q_r=d.q_r, tau_shift=d.tau_shift,
        tau_negate=d.tau_negate, d_name=d.float_d, tau_scale=c_float(2.0 ** d.q_tau), rounding=d.rounding,
        observer=d.observer, preview=(_g(cfg.law.preview) if cfg.law.preview > 0 else None),
    )


def choose(cfg, arith: str = "fixed", rounding: str = "nearest", plan=None, tau_error: float | None = None):
    """(plan, proven bound or None): the given plan, or the one synthesised for tau_error
    (argument, else the configuration's codegen.tau_error), or the default."""
    if tau_error is None:
        tau_error = getattr(getattr(cfg, "codegen", None), "tau_error", None)
    if plan is not None or tau_error is None or arith != "fixed":
        return plan, None
    from codegen.synth import synthesize

    try:
        c = synthesize(cfg, float(tau_error), rounding)
    except ValueError as exc:
        raise UserError(f"--tau-error {tau_error:g}: {exc}") from None
    return c.plan, c.bound


def render(cfg, arith: str = "fixed", rounding: str = "nearest", plan=None,
           tau_error: float | None = None) -> tuple[Design, dict[str, str]]:
    """The design and the law's file texts (name -> text), without writing anything."""
    plan, _b = choose(cfg, arith, rounding, plan, tau_error)
    d = design(cfg, arith, rounding, plan)
    if d.arith == "fixed":
        from codegen.proof import FINAL_BOXES, prove

        pr = prove(d, FINAL_BOXES)
        d.proof_bound = pr.bound + (d.observer["d_err"] if d.observer else 0.0)   # tau = clip(u - d_hat)
        d.proof_box = {k: list(pr.worst_box[k]) for k in ("th", "ph")}
    ctx = _context(cfg, d)
    env = _env()
    files = {"uprise_law.h": env.get_template("uprise_law.h.j2").render(**ctx),
             "uprise_law.c": env.get_template("uprise_law.c.j2").render(**ctx)}
    if arith == "fixed":
        files["uprise_fix.h"] = env.get_template("uprise_fix.h.j2").render(**ctx)
    files.update(build_files(cfg, [n for n in files if n.endswith(".h")]))
    return d, files


def build_files(cfg, headers: list[str]) -> dict[str, str]:
    """CMakeLists.txt, a CMake toolchain file for arm-none-eabi and a plain Makefile, so the
    generated folder builds on its own (docs/integration.md)."""
    from codegen.firmware import M3, M4F, WARN

    ctx = {"config_digest": cfg.digest(), "sources": ["uprise_law.c"], "headers": headers,
           "warnings": [w for w in WARN if not w.startswith("-std")],
           "cpus": {"cortex-m3": M3, "cortex-m4": M4F}}
    env = _env()
    return {name: env.get_template(name + ".j2").render(**ctx)
            for name in ("CMakeLists.txt", "arm-none-eabi.cmake", "Makefile")}


def manifest(cfg, d: Design, files: dict[str, str], extra: dict[str, str]) -> dict:
    e = {
        "generator": "uprise codegen",
        "arith": d.arith,
        "config_sha256": cfg.digest(),
        "config_source": Path(cfg.source).name if cfg.source else "<built-in>",
        "qformats": d.qformats,
        "envelope_raw": dict(d.env_raw, x_err=d.x_err_raw),
        "inputs_checked": list(numeric.law_reads(cfg)),   # phi_ahead only with law.preview > 0
        "tau_limit_raw": d.tau_limit_raw,
        "theta_fall_raw": d.theta_fall_raw,
        "control_hz": cfg.rate.control_hz,
        "timeout_ms": cfg.limits.timeout_ms,      # the firmware's TIMEOUT: the harness must know it
        "rounding": {"inputs": "half away from zero, saturated to +-INT32_MAX (host.signals.quantize)",
                     "internal": ("to nearest, ties away from zero (exactly odd)" if d.rounding == "symmetric"
                                  else "to nearest, ties up"),
                     "tau": "to nearest, ties away from zero"},
        "error_bound_tau": (d.proof_bound if d.arith == "fixed" else None),
        "error_bound_interval": (d.err_bound if d.arith == "fixed" else None),
        "proof_worst_box": (d.proof_box if d.arith == "fixed" else None),   # (theta, phi) of the largest bound
        "plan": (d.plan.as_dict() if d.arith == "fixed" and d.plan else None),
        "saturating_ops": list(d.saturating),
        **({"stateful": True, "observer": {k: v for k, v in d.observer.items() if k not in ("head", "tail_post")}}
           if d.observer else {}),
        "probes": [{"index": i, "name": name, "kind": kind, "q_in": qi, "q_out": qo}
                   for i, (name, _fn, kind, qi, qo) in enumerate(d.probes)],
        "approximations": {
            **{p.name: {"degree": p.degree, "domain": [p.lo, p.hi], "max_error": p.approx_err} for p in d.polys},
            **({p.name: {"gamma": p.gamma_text, "segments": 1 << p.seg_bits, "degree": p.degree,
                         "max_abs_error": p.approx_err, "q_in": p.q_in, "q_out": p.q_out,
                         "raw_min": p.raw_min, "raw_max": p.raw_max, "gamma_value": p.gamma}
                for p in d.pows} if d.arith == "fixed" else {}),
            **({"tanh": {"segments": d.tanh.nseg, "degree": d.tanh.degree, "max_error": d.tanh.approx_err}}
               if d.tanh is not None and d.arith == "fixed" else {}),
            **({"recip": {"relative_error": d.recip.approx_err, "raw_min": d.recip.raw_min,
                          "raw_max": d.recip.raw_max, "newton": d.recip.newton}} if d.recip is not None else {}),
        },
        "signals": ({n.name: {"q": n.q, "range": [n.lo, n.hi], "err": n.err} for n in d.nodes}
                    if d.arith == "fixed" else {}),
        "files": {name: hashlib.sha256(text.encode()).hexdigest() for name, text in sorted({**files, **extra}.items())},
    }
    return e


def _write(path: Path, text: str) -> None:
    path.write_text(text, encoding="utf-8", newline="\n")


def generate(cfg, out_dir: str | Path, arith: str = "fixed", proto: bool = True, rounding: str = "nearest",
             plan=None, tau_error: float | None = None) -> Path:
    """Write the law, manifest.json and (proto=True) uprise_proto.h / uprise.dbc.

    All or nothing: every file is rendered and written into a temporary folder next to
    ``out_dir`` first; only when all of them succeeded do they replace the old ones (a new
    folder is renamed into place whole; into an existing one each file is os.replace()d,
    manifest.json last). A failed run leaves the previous output untouched and no partial
    files, so a folder never mixes files of two configurations.
    """
    import os
    import shutil
    import tempfile

    out = Path(out_dir)
    d, files = render(cfg, arith, rounding, plan, tau_error)   # design errors: nothing written yet
    parent = out.parent if str(out.parent) else Path(".")
    try:
        if out.exists() and not out.is_dir():
            raise UserError(f"output folder {out}: cannot write (exists and is not a folder)")
        parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=parent))
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o777 & ~umask)      # mkdtemp's 0700 would become the output's mode
    except OSError as exc:
        raise UserError(f"output folder {out}: cannot write ({exc.strerror or exc})") from None
    try:
        for name, text in files.items():
            _write(tmp / name, text)
        extra: dict[str, str] = {}
        if proto:
            from codegen import proto as proto_mod

            schema = proto_mod.load_schema()
            q = d.qformats
            extra = {"uprise_proto.h": proto_mod.render_c_header_text(schema, q),
                     "uprise.dbc": proto_mod.render_dbc_text(schema, q)}
            for name, text in extra.items():
                _write(tmp / name, text)
        m = manifest(cfg, d, files, extra)
        _write(tmp / "manifest.json", json.dumps(m, indent=2, sort_keys=True) + "\n")
        _commit(tmp, out, [*files, *extra, "manifest.json"], stale=[f for f in LAW_FILES if f not in files])
    except OSError as exc:
        raise UserError(f"output folder {out}: cannot write ({exc.strerror or exc})") from None
    except ValueError as exc:
        if isinstance(exc, UserError):
            raise
        raise UserError(f"generation failed for {cfg.source}: {exc} (nothing written to {out})") from None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return out


def _commit(tmp: Path, out: Path, names: list[str], stale: list[str]) -> None:
    """Move the finished files from ``tmp`` into ``out`` (see generate)."""
    import os

    if not out.exists():
        os.rename(tmp, out)              # atomic: the folder appears complete or not at all
        tmp.mkdir()                      # (so the caller's clean-up has something to remove)
        return
    names = sorted(n for n in names if n != "manifest.json") + ["manifest.json"]
    for name in names:
        os.replace(tmp / name, out / name)
    for name in stale:
        (out / name).unlink(missing_ok=True)


def law_hash(law_dir: str | Path) -> str:
    """Hash of the generated C files of a law folder (the cffi cache key)."""
    h = hashlib.sha256()
    law_dir = Path(law_dir)
    for name in LAW_FILES:
        p = law_dir / name
        if p.exists():
            h.update(name.encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()
