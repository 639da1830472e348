"""The generated C law inside Python: a cffi (API mode) build of exactly the generated files.

    from codegen.claw import load
    law = load(cfg)                        # generate (cached) + build (cached) + import
    tau_raw, flags = law.step(law.quantize(dict(x=0.0, xdot=0.0, theta=0.1, ...)))
    tau, flags = law.step_batch(law.quantize(states))   # (N, 9) int32, the loop runs in C

Raw vectors are in the order of ``uprise_law_in_t``, the signal contract's (host/signals.py),
from which the cffi declarations and the batch glue below are derived. ``quantize`` is
``host.signals.quantize``, the one quantiser the harness uses too. Builds are cached in ``build/claw/<hash>`` (hash of the generated C files,
the compiler flags and this module's C glue), so a changed configuration or template
rebuilds and an unchanged one imports at once. ``sanitize=True`` compiles with
-fsanitize=undefined,address -fno-sanitize-recover=all; such a module can only be imported
by a Python started with LD_PRELOAD of libasan (``sanitizer_env()``), see
tests/test_claw_sanitize.py.
"""
from __future__ import annotations

import hashlib
import importlib.util
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from codegen.manifest import read_manifest
from codegen.paths import BUILD_DIR  # checkout build/ or the user's cache
from host import signals
from host.errors import UserError
from host.signals import quantize  # noqa: F401 -- re-exported: the law's quantiser
ORDER = signals.NAMES
N_IN = len(ORDER)
FLAG_SATURATED, FLAG_ENVELOPE, FLAG_REJECTED, FLAG_OVERFLOW = (signals.FLAG[n] for n in (
    "SATURATED", "ENVELOPE", "REJECTED", "OVERFLOW"))
INT32_MAX = signals.INT32_MAX

# -fno-wrapv: Python's own CFLAGS (which distutils passes first) contain -fwrapv, which makes
# signed overflow defined and silently switches UBSan's overflow checks off.
CFLAGS = ["-std=c99", "-O2", "-Wall", "-Wextra", "-Wconversion", "-Werror", "-fno-wrapv"]
SAN_FLAGS = ["-fsanitize=undefined,address", "-fno-sanitize-recover=all", "-fno-omit-frame-pointer", "-g"]

CDEF = """
typedef struct { UPRISE_CLAW_IN_FIELDS } uprise_law_in_t;
typedef struct { int32_t tau; uint32_t flags; } uprise_law_out_t;
void uprise_law_step(const uprise_law_in_t *in, uprise_law_out_t *out);
void uprise_claw_batch(const int32_t *raw, size_t n, int32_t *tau, uint32_t *flags);
void uprise_claw_batch_reset(const int32_t *raw, const uint8_t *reset, size_t n, int32_t *tau, uint32_t *flags,
                             int32_t *z, uint8_t *valid);
int uprise_claw_stateful(void);
void uprise_claw_reset(void);
int uprise_claw_has_probe(void);
int32_t uprise_claw_probe(unsigned fn, int32_t x);
void uprise_claw_probe_batch(unsigned fn, const int32_t *x, size_t n, int32_t *y);
""".replace("UPRISE_CLAW_IN_FIELDS", " ".join(f"int32_t {n};" for n in ORDER))

GLUE = r"""
#include <stddef.h>
#include "uprise_law.h"

void uprise_claw_batch(const int32_t *raw, size_t n, int32_t *tau, uint32_t *flags)
{
    size_t i;
    for (i = 0; i < n; i++) {
        const int32_t *r = raw + UPRISE_CLAW_N_IN * i;
        uprise_law_in_t in;
        uprise_law_out_t out;
        UPRISE_CLAW_FILL_IN
        uprise_law_step(&in, &out);
        tau[i] = out.tau;
        flags[i] = out.flags;
    }
}

/* Stateful laws (UPRISE_LAW_STATEFUL, law.observer_gain): reset[i] != 0 resets the law's
 * state before step i, as the firmware's safe state does; a stateless law ignores it. */
int uprise_claw_stateful(void)
{
#ifdef UPRISE_LAW_STATEFUL
    return 1;
#else
    return 0;
#endif
}

void uprise_claw_reset(void)
{
#ifdef UPRISE_LAW_STATEFUL
    uprise_law_reset();
#endif
}

/* z[2i], z[2i+1], valid[i]: the state each step started from (the float reference is checked
 * from it): the observer's z and, with the tilt observer, z2 (else 0). */
void uprise_claw_batch_reset(const int32_t *raw, const uint8_t *reset, size_t n, int32_t *tau, uint32_t *flags,
                             int32_t *z, uint8_t *valid)
{
    size_t i;
    for (i = 0; i < n; i++) {
        int32_t zz[2] = {0, 0};
        if (reset[i] != 0u) {
            uprise_claw_reset();
        }
#ifdef UPRISE_LAW_STATEFUL
        valid[i] = (uint8_t)uprise_law_state(zz);
#else
        valid[i] = 0u;
#endif
        z[2u * i] = zz[0];
        z[2u * i + 1u] = zz[1];
        uprise_claw_batch(raw + UPRISE_CLAW_N_IN * i, 1u, tau + i, flags + i);
    }
}

#if defined(UPRISE_LAW_PROBE) && (UPRISE_CLAW_FIXED)
int uprise_claw_has_probe(void) { return 1; }
int32_t uprise_claw_probe(unsigned fn, int32_t x) { return uprise_law_probe(fn, x); }
void uprise_claw_probe_batch(unsigned fn, const int32_t *x, size_t n, int32_t *y)
{
    size_t i;
    for (i = 0; i < n; i++) {
        y[i] = uprise_law_probe(fn, x[i]);
    }
}
#else
int uprise_claw_has_probe(void) { return 0; }
int32_t uprise_claw_probe(unsigned fn, int32_t x) { (void)fn; return x; }
void uprise_claw_probe_batch(unsigned fn, const int32_t *x, size_t n, int32_t *y)
{
    size_t i;
    (void)fn;
    for (i = 0; i < n; i++) {
        y[i] = x[i];
    }
}
#endif
""".replace("UPRISE_CLAW_N_IN", f"{N_IN}u").replace(
    "UPRISE_CLAW_FILL_IN", " ".join(f"in.{n} = r[{i}];" for i, n in enumerate(ORDER)))


def _need_compiler() -> None:
    if shutil.which("gcc") is None and shutil.which("cc") is None:
        raise UserError("no C compiler found: install Debian package gcc (apt-get install gcc)")


def build_key(law_dir: str | Path, sanitize: bool = False) -> str:
    from codegen.generate import law_hash

    h = hashlib.sha256()
    h.update(law_hash(law_dir).encode())
    h.update(" ".join(CFLAGS + (SAN_FLAGS if sanitize else [])).encode())
    h.update(CDEF.encode() + GLUE.encode())
    return h.hexdigest()[:20]


def build(law_dir: str | Path, sanitize: bool = False) -> Path:
    """Compile the generated files of law_dir into a cffi extension; return its path (cached)."""
    import cffi

    _need_compiler()
    law_dir = Path(law_dir).resolve()
    man = read_manifest(law_dir, what="law folder")
    key = build_key(law_dir, sanitize)
    modname = f"_uprise_claw_{key}" + ("_san" if sanitize else "")
    out = BUILD_DIR / "claw" / (key + ("-san" if sanitize else ""))
    found = sorted(out.glob(modname + "*.so")) if out.exists() else []
    if found:
        return found[0]
    tmp = out.with_name(out.name + f".tmp{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    fixed = man.arith == "fixed"
    ffi = cffi.FFI()
    ffi.cdef(CDEF)
    flags = CFLAGS + (SAN_FLAGS if sanitize else [])
    ffi.set_source(modname, f"#define UPRISE_CLAW_FIXED {1 if fixed else 0}\n" + GLUE,
                   sources=[str(law_dir / "uprise_law.c")], include_dirs=[str(law_dir)],
                   define_macros=[("UPRISE_LAW_PROBE", "1")] if fixed else [],
                   extra_compile_args=flags, extra_link_args=SAN_FLAGS if sanitize else [])
    try:
        import contextlib
        import io

        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            so = ffi.compile(tmpdir=str(tmp), verbose=False)
    except Exception as exc:  # distutils CompileError etc.: one line for the user
        raise UserError(f"cffi build of {law_dir} failed: {str(exc).splitlines()[0] if str(exc) else exc}") from None
    so = Path(so)
    try:
        tmp.rename(out)
    except OSError:              # another process won the race: use its build
        shutil.rmtree(tmp, ignore_errors=True)
    return sorted(out.glob(modname + "*.so"))[0] if out.exists() else so


def sanitizer_env(base: Mapping[str, str] | None = None) -> dict[str, str]:
    """Environment for a Python subprocess that imports a sanitize=True module."""
    env = dict(os.environ if base is None else base)
    lib = subprocess.run(["gcc", "-print-file-name=libasan.so"], capture_output=True, text=True).stdout.strip()
    env["LD_PRELOAD"] = lib
    env["ASAN_OPTIONS"] = "detect_leaks=0:abort_on_error=0:exitcode=23"
    env["UBSAN_OPTIONS"] = "print_stacktrace=1:halt_on_error=1:exitcode=24"
    env["UPRISE_CLAW_SANITIZE"] = "1"
    return env


class Law:
    """One built law: raw ints in, raw ints out (exactly the generated C)."""

    def __init__(self, so_path: Path, law_dir: Path) -> None:
        name = so_path.name.split(".")[0]
        if name in sys.modules:
            mod = sys.modules[name]
        else:
            spec = importlib.util.spec_from_file_location(name, so_path)
            mod = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(mod)
            sys.modules[name] = mod
        self._mod = mod
        self.ffi, self.lib = mod.ffi, mod.lib
        self.law_dir = law_dir
        self.man = read_manifest(law_dir, what="law folder")
        self.manifest = self.man.data
        self.arith = self.man.arith
        self.qformats: dict[str, int] = dict(self.man.qformats)
        self.q = np.array([self.qformats[n] for n in ORDER], dtype=np.int64)
        self.q_tau = self.qformats["tau"]
        self.tau_limit_raw = self.man.tau_limit_raw
        self.envelope_raw = dict(self.man.envelope_raw)
        self.error_bound = self.man.error_bound_tau
        self.has_probe = bool(self.lib.uprise_claw_has_probe())
        self.stateful = bool(self.lib.uprise_claw_stateful())
        obs = self.manifest.get("observer", {}) if self.stateful else {}
        self.q_z = int(obs["q_z"]) if self.stateful else None
        self.tilt = bool(obs.get("tilt", False))         # law.tilt_observer_gain: a second state word z2
        self.q_z2 = int(obs["q_z2"]) if self.tilt else None

    def reset(self) -> None:
        """A stateful law's next step starts its state afresh (the firmware's safe state)."""
        self.lib.uprise_claw_reset()

    # -- raw interface ----------------------------------------------------------------
    def step(self, raw: Mapping[str, int] | Sequence[int]) -> tuple[int, int]:
        if isinstance(raw, Mapping):
            vals = [int(raw[n]) for n in ORDER]
        else:
            vals = [int(v) for v in raw]
            if len(vals) != N_IN:
                raise UserError(f"step: need {N_IN} raw ints ({', '.join(ORDER)}), got {len(vals)}")
        for n, v in zip(ORDER, vals):
            if not -(1 << 31) <= v <= INT32_MAX:
                raise UserError(f"step: {n} = {v} does not fit int32")
        inp = self.ffi.new("uprise_law_in_t *", dict(zip(ORDER, vals)))
        out = self.ffi.new("uprise_law_out_t *")
        self.lib.uprise_law_step(inp, out)
        return int(out.tau), int(out.flags)

    def step_batch(self, raw, reset=None, state: bool = False):
        """Rows in order. A stateful law starts afresh and also resets before every row where
        ``reset`` (N bools) is true; a stateless law's rows are independent. ``state=True``
        (stateful law): also the observer's raw z (with the tilt observer: (N, 2), z and z2)
        and valid flag each row started from (``state_value`` turns a row into the float law's)."""
        a = np.ascontiguousarray(raw, dtype=np.int32)
        if a.ndim != 2 or a.shape[1] != N_IN:
            raise UserError(f"step_batch: need an (N, {N_IN}) int32 array, got shape {a.shape}")
        n = a.shape[0]
        tau = np.empty(n, dtype=np.int32)
        flags = np.empty(n, dtype=np.uint32)
        if self.stateful:
            r = np.zeros(n, dtype=np.uint8) if reset is None else np.ascontiguousarray(reset, dtype=np.uint8)
            if r.shape != (n,):
                raise UserError(f"step_batch: reset must have one entry per row ({n}), got shape {r.shape}")
            self.reset()
            z = np.empty(2 * n, dtype=np.int32)
            valid = np.empty(n, dtype=np.uint8)
            self.lib.uprise_claw_batch_reset(self.ffi.from_buffer("int32_t[]", a), self.ffi.from_buffer("uint8_t[]", r),
                                             n, self.ffi.from_buffer("int32_t[]", tau),
                                             self.ffi.from_buffer("uint32_t[]", flags),
                                             self.ffi.from_buffer("int32_t[]", z), self.ffi.from_buffer("uint8_t[]", valid))
            z = z.reshape(n, 2) if self.tilt else z[0::2].copy()
            return (tau, flags, z, valid.astype(bool)) if state else (tau, flags)
        self.lib.uprise_claw_batch(self.ffi.from_buffer("int32_t[]", a), n,
                                   self.ffi.from_buffer("int32_t[]", tau), self.ffi.from_buffer("uint32_t[]", flags))
        return tau, flags

    def state_value(self, z, valid: bool):
        """One row of step_batch's raw state as host.controller.StatefulLaw.torque_from takes it:
        None (the step starts afresh), z (N m) or, with the tilt observer, (z, z2)."""
        if not valid:
            return None
        if self.tilt:
            return (float(z[0]) * 2.0 ** -self.q_z, float(z[1]) * 2.0 ** -self.q_z2)
        return float(z) * 2.0 ** -self.q_z

    def probe(self, fn: int, x) -> np.ndarray:
        """Evaluate internal approximation number fn (manifest order) on raw inputs x."""
        if not self.has_probe:
            raise UserError("probe: only the fixed-point build has probes")
        a = np.ascontiguousarray(x, dtype=np.int32).ravel()
        y = np.empty_like(a)
        self.lib.uprise_claw_probe_batch(fn, self.ffi.from_buffer("int32_t[]", a), a.size,
                                         self.ffi.from_buffer("int32_t[]", y))
        return y

    # -- physical units -----------------------------------------------------------------
    def quantize(self, phys) -> np.ndarray:
        """Physical values -> raw int32 (round half away from zero, saturating).

        phys: a mapping name -> value (scalars or arrays) or an (..., N_IN) array in ORDER.
        """
        if isinstance(phys, Mapping):
            arr = np.stack([np.asarray(phys[n], dtype=float) for n in ORDER], axis=-1)
        else:
            arr = np.asarray(phys, dtype=float)
        return quantize(arr, self.q)

    def dequantize_tau(self, tau_raw) -> np.ndarray | float:
        v = np.asarray(tau_raw, dtype=float) * 2.0 ** -self.q_tau
        return float(v) if v.ndim == 0 else v

    def dequantize(self, raw) -> np.ndarray:
        return np.asarray(raw, dtype=float) * 2.0 ** -self.q.astype(float)

    def torque(self, *phys: float) -> float:
        """Float convenience with the float controller's signature (quantise, step, dequantise)."""
        raw = self.quantize(np.array(phys, dtype=float))
        tau, _ = self.step([int(v) for v in raw])
        return tau * 2.0 ** -self.q_tau


def generator_hash() -> str:
    """Hash of the generator's code and templates: a changed generator regenerates."""
    h = hashlib.sha256()
    cg = Path(__file__).resolve().parent
    for p in sorted([*cg.glob("*.py"), *(cg / "templates").glob("uprise_law*.j2"), *(cg / "templates").glob("uprise_fix*.j2")]):
        h.update(p.name.encode() + b"\0" + p.read_bytes())
    return h.hexdigest()


def generated_dir(cfg, arith: str = "fixed") -> Path:
    """Generate the law for cfg into build/claw/gen/<digest>-<arith> (cached by content)."""
    from codegen.generate import generate

    d = BUILD_DIR / "claw" / "gen" / f"{cfg.digest()[:16]}-{generator_hash()[:12]}-{arith}"
    if not (d / "manifest.json").exists():
        tmp = d.with_name(d.name + f".tmp{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        generate(cfg, tmp, arith, proto=False)
        try:
            tmp.rename(d)
        except OSError:
            shutil.rmtree(tmp, ignore_errors=True)
    return d


def load(law_dir_or_cfg=None, arith: str = "fixed", sanitize: bool = False) -> Law:
    """A Law from a generated folder, or from a Config / config path (generated on demand).

    ``None`` means the shipped configuration. For a folder, ``arith`` is taken from its manifest.
    """
    from host.config import Config, load_config

    if law_dir_or_cfg is None:
        law_dir = generated_dir(load_config(), arith)
    elif isinstance(law_dir_or_cfg, Config):
        law_dir = generated_dir(law_dir_or_cfg, arith)
    else:
        p = Path(law_dir_or_cfg)
        law_dir = p if p.is_dir() else generated_dir(load_config(p), arith)
    so = build(law_dir, sanitize=sanitize)
    return Law(so, Path(law_dir).resolve())
