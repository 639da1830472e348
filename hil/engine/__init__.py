"""The compiled HIL engine: the per-step work of `hil run` in C (engine.c), driven from Python.

``available(link)`` says whether a link can be handed to the engine (it needs the link's
file descriptor: a serial tty/pty/TCP socket or a SocketCAN socket). ``run_engine`` fills
a :class:`hil.trace.Trace` with what happened at every step; the checks run afterwards in
Python on whole arrays (hil/runner.py). The plant is rendered from ``plant.h.j2`` with the
configuration's parameters, so the C and Python plants are the same equations; builds are
cached by a hash of every source and flag.
"""
from __future__ import annotations

import hashlib
import importlib.util
import math
import os
import shutil
import signal
import sys
import threading
from pathlib import Path

import numpy as np

from host.errors import UserError

from codegen.paths import BUILD_DIR, FIRMWARE_DIR

HERE = Path(__file__).resolve().parent
FIRMWARE_COMMON = FIRMWARE_DIR / "common"
CFLAGS = ["-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-ffp-contract=off", "-fno-fast-math"]
SOURCES = [HERE / "engine.c", FIRMWARE_COMMON / "serlink.c", FIRMWARE_COMMON / "cobs.c",
           FIRMWARE_COMMON / "crc16.c"]
#: events the engine keeps verbatim (all are counted)
EVENTS_CAP = 4096
RT_PRIORITY = 50

ABORT_REASONS = {1: "device silent", 2: "link lost", 3: "bad engine arguments (a harness bug)",
                 4: "plant diverged (non-finite state)", 5: "plant fell (|theta + phi| reached pi/2)"}


def _cdef() -> str:
    return (HERE / "engine_api.h").read_text()   # plain declarations: cffi parses it as is


def render_plant(cfg, friction: str) -> str:
    """plant.h for one configuration and friction mode (host.model.Coeffs, repr-exact)."""
    import jinja2

    from host import signals
    from host.model import Coeffs, friction_sign

    k = Coeffs.of(cfg.plant)
    env = jinja2.Environment(loader=jinja2.FileSystemLoader(str(HERE)), undefined=jinja2.StrictUndefined,
                             keep_trailing_newline=True)
    return env.get_template("plant.h.j2").render(
        source=f"[plant] of {getattr(cfg, 'source', 'the configuration')}", friction=friction,
        a=repr(k.a), c=repr(k.c), mpl=repr(k.mpl), mplg=repr(k.mplg), mg=repr(k.mg), r=repr(k.r),
        cfs=repr(friction_sign(friction) * k.c_f), names=signals.NAMES)


def build(cfg, friction: str, qformats):
    """Compile the engine for this plant (cached); returns the imported cffi module."""
    import cffi

    from codegen.proto import load_schema, render_c_header_text

    if shutil.which("gcc") is None and shutil.which("cc") is None:
        raise UserError("the HIL engine needs a C compiler: install the Debian package gcc")
    plant = render_plant(cfg, friction)
    proto = render_c_header_text(load_schema(), qformats)
    cdef = _cdef()
    h = hashlib.sha256()
    for part in [plant, proto, cdef, " ".join(CFLAGS), *(p.read_text() for p in SOURCES),
                 *(p.read_text() for p in FIRMWARE_COMMON.glob("*.h")), (HERE / "engine_api.h").read_text(),
                 (FIRMWARE_COMMON.parent / "app" / "compact.h").read_text()]:
        h.update(part.encode())
    key = h.hexdigest()[:20]
    modname = f"_uprise_engine_{key}"
    out = BUILD_DIR / "engine" / key
    found = sorted(out.glob(modname + "*.so")) if out.exists() else []
    if not found:
        tmp = out.with_name(out.name + f".tmp{os.getpid()}")
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        (tmp / "plant.h").write_text(plant)
        (tmp / "uprise_proto.h").write_text(proto)
        ffi = cffi.FFI()
        ffi.cdef(cdef)
        ffi.set_source(modname, '#include "engine_api.h"\n', sources=[str(p) for p in SOURCES],
                       include_dirs=[str(tmp), str(HERE), str(FIRMWARE_COMMON), str(FIRMWARE_COMMON.parent / "app")],
                       extra_compile_args=CFLAGS, libraries=["m"])
        try:
            import contextlib
            import io

            with contextlib.redirect_stdout(io.StringIO()):
                ffi.compile(tmpdir=str(tmp), verbose=False)
        except Exception as exc:  # noqa: BLE001 -- a compiler error: one line for the user
            raise UserError(f"building the HIL engine failed: {str(exc).splitlines()[0] if str(exc) else exc}") from None
        try:
            tmp.rename(out)
        except OSError:          # another process built it first
            shutil.rmtree(tmp, ignore_errors=True)
        found = sorted(out.glob(modname + "*.so"))
    spec = importlib.util.spec_from_file_location(modname, found[0])
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def endpoint(link):
    """(fd, ENG_LINK_*) of a link the engine can drive, or None (python-can virtual bus,
    in-process reference, wrappers such as fault injection: they run in the Python loop)."""
    from hil.links.can_link import CanLink
    from hil.links.serial_link import SerialLink

    if type(link) is SerialLink and link._fd is not None:
        return link._fd, 0
    if type(link) is CanLink and link.interface == "socketcan":
        sock = getattr(link.bus, "socket", None)
        if sock is not None:
            return sock.fileno(), 2 if link.fd else 1
    return None


class Realtime:
    """SCHED_FIFO, CPU affinity and locked memory for the engine's thread, undone on exit.

    Each that is refused (a user without CAP_SYS_NICE or with a small RLIMIT_MEMLOCK) is a
    one-line warning; the run goes on without it."""

    def __init__(self, lib, priority: int = RT_PRIORITY, cpu: int | None = None):
        self.lib, self.priority, self.cpu = lib, priority, cpu
        self.granted: list[str] = []
        self.refused: list[str] = []
        self._affinity = None

    def __enter__(self):
        self._affinity = os.sched_getaffinity(0)
        cpu = -1 if self.cpu is None else self.cpu
        ok = self.lib.eng_rt_setup(self.priority, cpu, 1)
        for bit, what in ((1, f"SCHED_FIFO {self.priority}"), (2, f"CPU {cpu}"), (4, "mlockall")):
            if (bit == 1 and self.priority <= 0) or (bit == 2 and cpu < 0):
                continue
            (self.granted if ok & bit else self.refused).append(what)
        if self.refused:
            print(f"hil run: warning: real-time set-up refused ({', '.join(self.refused)}): timing will be "
                  f"worse on a busy machine", file=sys.stderr)
        return self

    def __exit__(self, *exc):
        self.lib.eng_rt_release()
        if self._affinity:
            os.sched_setaffinity(0, self._affinity)


def run_engine(lib, trace, link, kind_fd, scenario, qformats, *, realtime: bool, reply_timeout: float,
               deadline: float, abort_after_silent: int, log_frames: bool, spin: float = 50e-6,
               compact: bool = False):
    """Run trace.n steps through the engine; fills ``trace`` and returns the C run struct."""
    from hil.codec import LAW_INPUTS

    ffi = lib.ffi
    C = lib.lib
    fd, kind = kind_fd
    cfg = scenario.config
    r = ffi.new("eng_run_t *")
    n = trace.n
    keep = []                                  # the arrays the struct points into stay alive

    def ptr(ctype, arr):
        keep.append(arr)
        return ffi.cast(ctype, ffi.from_buffer(arr))

    ter = scenario.terrain
    ends = np.ascontiguousarray(ter.ends if ter.ends else [0.0], dtype=float)
    slopes = np.ascontiguousarray(ter.slopes, dtype=float)
    r.fd, r.link, r.realtime = fd, kind, int(realtime)
    r.n_steps, r.substeps = n, cfg.rate.substeps
    r.dt = cfg.rate.control_dt
    r.h = r.dt / cfg.rate.substeps
    r.torque_limit = cfg.limits.torque
    r.reply_timeout, r.deadline, r.spin = reply_timeout, deadline if math.isfinite(deadline) else 1e9, spin
    r.abort_after_silent = abort_after_silent
    for i, key in enumerate((*LAW_INPUTS, "tau")):
        r.q[i] = qformats[key]
    r.preview = cfg.law.preview
    r.first_cmd = 1
    if compact:                                # hil.compact.Sender's policy, its constants
        from hil import compact as cp

        r.compact, r.control_hz, r.keepalive = 1, int(cfg.rate.control_hz), cp.KEEPALIVE
        r.x_origin = float(scenario.initial[0])
        r.thr_x, r.thr_v, r.thr_a = cp.THRESHOLD_X, cp.THRESHOLD_V, cp.THRESHOLD_A
    r.n_seg = len(slopes)
    r.ends, r.slopes = ptr("double *", ends), ptr("double *", slopes)
    r.ref, r.noise, r.dist = (ptr("double *", trace.inputs_ref), ptr("double *", trace.noise),
                              ptr("double *", trace.dist))
    for i, v in enumerate(scenario.initial):
        r.state[i] = v
    r.tr_state, r.tr_in = ptr("double *", trace.state), ptr("double *", trace.phys)
    r.tr_raw, r.tr_tau = ptr("int32_t *", trace.raw), ptr("int32_t *", trace.tau_raw)
    r.tr_flags, r.tr_fault, r.tr_got = (ptr("uint8_t *", trace.flags), ptr("uint8_t *", trace.fault),
                                        ptr("uint8_t *", trace.got))
    r.tr_applied = ptr("double *", trace.applied)
    r.tr_sched, r.tr_send, r.tr_rx = ptr("double *", trace.t_sched), ptr("double *", trace.t_send), ptr("double *", trace.t_rx)
    events = ffi.new("eng_event_t[]", EVENTS_CAP)
    r.events, r.events_cap = events, EVENTS_CAP
    frames = None
    if log_frames:
        cap = n * 8 + 1024
        frames = ffi.new("eng_frame_t[]", cap)
        r.frames, r.frames_cap = frames, cap
    # Python's signal handlers run only between bytecodes: the engine returns ENG_EINTR when
    # a signal interrupts a sleep or a wait, or when Python's wake-up fd says one came while
    # it was computing. The handler runs as the call returns (SIGINT and SIGTERM raise and
    # end the run); after any other signal the engine resumes exactly where it stopped.
    rd = wr = -1
    old_wake = None
    if threading.current_thread() is threading.main_thread():
        rd, wr = os.pipe()
        os.set_blocking(rd, False)
        os.set_blocking(wr, False)
        old_wake = signal.set_wakeup_fd(wr, warn_on_full_buffer=False)
    r.wake_fd = rd
    rc = C.ENG_EINTR
    try:
        while rc == C.ENG_EINTR:
            rc = C.eng_run(r)
            if rd >= 0:
                try:
                    while os.read(rd, 512):
                        pass
                except BlockingIOError:
                    pass
    finally:
        if rd >= 0:
            signal.set_wakeup_fd(old_wake)
            os.close(rd)
            os.close(wr)
    trace.steps = int(r.k)
    trace.events = [(int(e.step), int(e.kind), int(e.a), int(e.b), float(e.t))
                    for e in events[0:min(int(r.events_n), EVENTS_CAP)]]
    trace.events_total = int(r.events_n)
    if frames is not None:
        trace.frames = [(float(f.t), int(f.id), bytes(ffi.buffer(f.data, f.len)), bool(f.rx))
                        for f in frames[0:min(int(r.frames_n), int(r.frames_cap))]]
    trace.t0 = float(r.t0)
    trace.counts = {name: int(getattr(r, name)) for name in (
        "tx_frames", "rx_frames", "status_frames", "bad_frames", "rx_packets", "bad_packets", "resync_packets", "stale", "no_reply",
        "missed_loop", "missed_device", "tx_short", "ref_frames")}
    if rc == C.ENG_ABORT:
        why = ABORT_REASONS.get(int(r.abort_code), f"code {int(r.abort_code)}")
        if int(r.abort_errno) == -1:
            why += " (the other end closed the connection)"
        elif r.abort_errno:
            why += f" ({os.strerror(int(r.abort_errno))})"
        trace.aborted = f"{why} at step {trace.steps}"
    return r
