"""The HIL runner: the simulated plant in closed loop with a device under test over a Link.

Each control period: observe the plant, quantise with the law's Q formats, send the four
request frames and COMMIT(seq) (on a CAN FD link: the one STATE_FD frame), wait for the
TORQUE echoing the request's E2E counter, apply the torque. Every reply is
checked (a) against the float reference fed the same dequantised inputs (tolerance = the
fixed-point error bound) and (b) bit for bit against the cffi build of the same C law. Wrong,
stale, late and missing replies, bad frames and device faults are all counted and reported;
any of them fails the run. Lockstep (as fast as the device answers) or real-time pacing.
"""
from __future__ import annotations

import contextlib
import gc
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil.codec import LAW_INPUTS, Codec, Status, StatusE2E
from hil.links import Link, LinkError
from codegen.manifest import read_manifest
from hil.trace import Trace
from host import signals
from host.errors import UserError

DEFAULT_TOLERANCE = 1e-3   # N*m, when the manifest gives no error bound
MAX_EVENTS = 50            # events kept verbatim in the report (all are counted)
ABORT_AFTER_SILENT = 20    # consecutive steps without a reply: the device is gone, stop


@dataclass
class RunOptions:
    steps: int | None = None          # None: the whole scenario
    realtime: bool = False
    reply_timeout: float = 1.0        # s: no TORQUE(seq) within this -> no_reply
    deadline: float | None = None     # s after sending; None = one control period (late fails only in real time)
    tolerance: float = DEFAULT_TOLERANCE
    tolerance_source: str = "default"
    check_cffi: bool = True
    cffi_reason: str = ""             # why the bit-exact check is off, when it is
    progress: bool | None = None      # None: when stderr is a terminal
    max_missed: int | None = None     # real time: more missed periods than this fail the run (None: report only)
    engine: str = "auto"              # compiled engine: auto (when the link has an fd) | on | off
    rt_priority: int = 50             # real time with the engine: SCHED_FIFO priority (0: none)
    rt_cpu: int | None = None         # real time with the engine: pin the loop to this CPU
    rt_kworkers: bool = False         # raise the kernel's kworkers (pty hand-off) to FIFO for the run
    profile: str = "full"             # "full" (5 parts + COMMIT, or STATE_FD on CAN FD) | "compact" (SENSE, hil/compact.py)


@dataclass
class Law:
    """What the runner needs to know about the generated law."""
    qformats: dict[str, int]
    tolerance: float | None = None
    claw: Any = None                  # codegen.claw object with .step(raw) -> (tau_raw, flags)
    source: str = "default"
    timeout_ms: float | None = None   # the device's TIMEOUT as built (manifest); None = the scenario's
    manifest: Any = None              # codegen.manifest.Manifest of the --law folder, if any


def default_qformats(cfg) -> tuple[dict[str, int], str]:
    """The wire formats codegen picks for ``cfg`` (the law folder's, when there is none)."""
    from codegen.numeric import wire_formats

    return dict(wire_formats(cfg)), "codegen.numeric.wire_formats(config)"


def load_law(law_dir: str | None, want_cffi: str = "auto", cfg=None, also_accept=()) -> tuple[Law, str]:
    """Q formats and error bound from ``law_dir/manifest.json``, and the cffi build if asked.

    Without ``law_dir`` the formats are those codegen derives from ``cfg``. A law generated
    from another configuration than ``cfg`` (or one of the digests in ``also_accept``) is
    refused: its torques would only show up as "wrong". Returns (law, reason the cffi check
    is off or "").
    """
    if law_dir is None:
        if want_cffi == "on":
            raise UserError("--cffi on needs --law DIR (the generated law folder)")
        if cfg is None:
            from host.config import load_config

            cfg = load_config()
        q, src = default_qformats(cfg)
        return Law(q, source=src), "no --law DIR given"
    d = Path(law_dir)
    man = read_manifest(d, cfg, also_accept)
    # codegen's proven worst case of |tau_C - tau_float64| over the envelope (docs/fixed-point.md)
    law = Law(qformats=dict(man.qformats), tolerance=man.error_bound_tau, source=str(man.path),
              timeout_ms=man.timeout_ms, manifest=man)
    reason = ""
    if want_cffi == "off":
        reason = "disabled by --cffi off"
    else:
        try:
            from codegen import claw as claw_mod

            law.claw = claw_mod.load(str(d))
        except (ImportError, AttributeError) as exc:
            reason = f"codegen.claw not available ({exc})"
        except UserError as exc:
            reason = f"cffi build failed: {exc}"
        if law.claw is None and want_cffi == "on":
            raise UserError(f"--cffi on: {reason}")
    return law, reason


# Event kinds, the same codes as hil/engine/engine_api.h (EV_*): both loops record them.
EV_STATUS, EV_BAD_FRAME, EV_STALE_SEQ, EV_NO_REPLY, EV_OVERRUN, EV_BAD_PACKET = 1, 2, 3, 4, 5, 6
FLAG_FRESH = signals.FLAG["FRESH"]   # UPRISE_FLAG_FRESH of a stateful law (host/signals.py)
#: a correct device reports TIMEOUT no earlier than (ticks - 1) periods after the COMMIT it
#: last saw; this much slack covers the difference between its clock and ours
CLOCK_SLACK = 0.01


@dataclass
class Stats:
    steps: int = 0
    replies: int = 0
    no_reply: int = 0
    stale_seq: int = 0
    late: int = 0
    missed_loop: int = 0              # real time: periods the loop itself could not start
    missed_device: int = 0            # real time: periods lost waiting for a late reply
    bad_frames: int = 0
    bad_packets: int = 0
    status_frames: int = 0
    ref_violations: int = 0
    bit_mismatches: int = 0
    bit_checked: int = 0
    fault_steps: int = 0
    faults_seen: dict = field(default_factory=dict)
    harness_stalls: int = 0           # device TIMEOUTs that our own pauses can explain
    max_abs_err: float = 0.0
    mean_abs_err: float | None = None
    n_err: int = 0
    latencies: Any = None             # np.ndarray of the replies' latencies, s
    events: list = field(default_factory=list)
    n_events: int = 0
    aborted: str = ""

    @property
    def missed_deadlines(self) -> int:
        return self.missed_loop + self.missed_device


class Runner:
    """One closed-loop run of a scenario against a device under test behind ``link``.

    The loop (compiled engine when the link has a file descriptor, else Python) only runs
    and records a :class:`hil.trace.Trace`; every check is made afterwards on the whole trace.
    """

    def __init__(self, scenario, link: Link, law: Law, options: RunOptions | None = None,
                 label: str = "run"):
        from host.controller import make_controller

        self.scenario = scenario
        self.cfg = scenario.config
        self.link = link
        self.law = law
        self.opt = options or RunOptions()
        self.codec = Codec(law.qformats)
        self.ctl = make_controller(self.cfg, "tss")
        self.dt = self.cfg.rate.control_dt
        self.deadline = self.opt.deadline if self.opt.deadline is not None else self.dt
        self.stats = Stats()
        self.label = label
        self.trace: Trace | None = None
        self.rt_granted: list[str] = []
        self._fault_names = {v: k for k, v in self.codec.schema.enums["fault"].items()}
        self._timeout_code = self.codec.schema.enums["fault"]["TIMEOUT"]
        self._incomplete_code = self.codec.schema.enums["fault"]["INCOMPLETE"]
        enum = self.codec.schema.enums["fault"]
        self._law_ran_codes = [enum[n] for n in ("FALL", "ENVELOPE", "OVERFLOW", "WATCHDOG", "HARDFAULT")]
        timeout_ms = law.timeout_ms if law.timeout_ms is not None else self.cfg.limits.timeout_ms
        self._device_timeout = timeout_ms / 1e3
        ticks = math.ceil(timeout_ms * 1e-3 * self.cfg.rate.control_hz - 1e-9)
        self._timeout_earliest = max(ticks - 1, 0) * self.dt * (1.0 - CLOCK_SLACK)
        self.fd = bool(getattr(link, "fd", False))  # CAN FD link: one STATE_FD frame per step
        self.compact = self.opt.profile == "compact"
        if self.opt.profile not in ("full", "compact"):
            raise UserError(f"unknown profile {self.opt.profile!r}: full or compact")
        if self.compact and self.fd:
            raise UserError("--profile compact is a classic CAN profile: not with CAN FD (--fd)")
        if self.compact:
            from dataclasses import replace

            from hil.compact import Sender

            self.sender = Sender(self.codec, self.cfg.rate.control_hz, x_origin=scenario.initial[0])
            # the device rounds its torque to TORQUE_C's LSB: half of it on top of the law's bound
            half = 2.0 ** -(self.codec.message("TORQUE_C").signal("tau").fixed_q + 1)
            self.opt = replace(self.opt, tolerance=self.opt.tolerance + half,
                               tolerance_source=f"{self.opt.tolerance_source} + {half:g} (TORQUE_C rounding)")
        self._bad_before_sync: int | None = None     # serial, Python loop: see _analyse

    @property
    def done(self) -> bool:
        """Every step of the scenario ran (the paper's figures of the run make sense)."""
        return self.trace is not None and self.trace.steps == self.scenario.n_steps

    # -- running --------------------------------------------------------------------
    def run(self) -> dict:
        n = self.scenario.n_steps if self.opt.steps is None else min(self.opt.steps, self.scenario.n_steps)
        if n <= 0:
            raise UserError(f"nothing to run: {n} steps")
        self.trace = tr = Trace.prepare(self.scenario, n)
        ep = None
        if self.opt.engine != "off":
            from hil import engine

            ep = engine.endpoint(self.link)
            if ep is None and self.opt.engine == "on":
                raise UserError(f"--engine on: the link {self.link.spec} has no file descriptor for the "
                                f"compiled engine (python-can virtual bus, in-process reference or a wrapper)")
        mod = None
        if ep is not None:
            from hil import engine

            mod = engine.build(self.cfg, self.scenario.friction, self.law.qformats)
        # Python's collector must not run inside the loop: a full collection took 37-95 ms here
        gc.collect()
        gc.freeze()
        t_start = time.perf_counter()
        try:
            if ep is not None:
                self._run_engine(tr, ep, mod)
            else:
                self._run_python(tr)
        finally:
            gc.unfreeze()
        wall = time.perf_counter() - t_start
        if tr.aborted.startswith("link lost") and not tr.got[:tr.steps].any():
            # never a reply: a wrong link or no device there (bad input), not a device that died
            raise LinkError(f"no device answered on {self.link.spec}: {tr.aborted}")
        self._analyse(tr)
        return self.report(wall)

    def _run_engine(self, tr: Trace, ep, mod) -> None:
        from hil import engine

        rt = contextlib.nullcontext()
        if self.opt.realtime and self.opt.rt_priority > 0:
            rt = engine.Realtime(mod.lib, self.opt.rt_priority, self.opt.rt_cpu)
        from hil.engine.kworkers import KworkerBoost

        with KworkerBoost(enabled=self.opt.rt_kworkers) as kw, rt as got:
            self.rt_granted = list(getattr(got, "granted", [])) + ([kw.describe()] if kw.changed else [])
            r = engine.run_engine(mod, tr, self.link, ep, self.scenario, self.law.qformats,
                              realtime=self.opt.realtime, reply_timeout=self.opt.reply_timeout,
                              deadline=self.deadline, abort_after_silent=ABORT_AFTER_SILENT,
                              log_frames=getattr(self.link, "_logger", None) is not None,
                              compact=self.compact)
            run_state = list(r.state)
        tr.engine = "compiled"
        if self.compact:                          # what the engine's copy of the Sender sent
            self.sender.ref_frames, self.sender.steps = tr.counts.get("ref_frames", 0), tr.steps
        if tr.aborted.startswith("plant"):       # say it as host.sim.domain_check does
            from host.sim import domain_check

            k = tr.steps
            state = [float(v) for v in run_state]
            phi = self.scenario.terrain.phi(state[0]) if math.isfinite(state[0]) else 0.0
            why = domain_check(state, phi, k * self.dt)
            if why:
                tr.aborted = f"plant {why}"
        if tr.frames:
            for t, can_id, data, rx in tr.frames:
                self.link._log(can_id, data, t + tr.t0 + (time.time() - time.monotonic()), rx=rx)
        self.link.tx_frames += tr.counts.get("tx_frames", 0)
        self.link.rx_frames += tr.counts.get("rx_frames", 0)
        dec = getattr(self.link, "decoder", None)
        if dec is not None:       # serial: the engine decoded the packets, not the link
            dec.stats.packets += tr.counts.get("rx_packets", 0) - tr.counts.get("bad_packets", 0)
            dec.stats.bad_packets += tr.counts.get("bad_packets", 0)

    def _run_python(self, tr: Trace) -> None:
        """The same loop in Python, for links without a file descriptor (virtual bus,
        in-process reference, wrapped links)."""
        from host.sim import ClosedLoop

        loop = ClosedLoop(self.scenario, torque_limit=self.cfg.limits.torque)
        codec, link, dt = self.codec, self.link, self.dt
        bar = _Progress(tr.n, self.label, self.opt.progress)
        q_tau = 2.0 ** -self.law.qformats["tau"]
        silent, prev_late = 0, False
        t0 = anchor = time.perf_counter()
        tr.t0 = time.monotonic()
        ev = tr.events
        for k in range(tr.n):
            obs = loop.observe()
            tr.state[k] = loop.state
            tr.phys[k] = obs.law_inputs()
            seq = (k + 1) & 0xFFFF
            try:
                if self.compact:       # the sensors and set-points; the inputs the device decodes
                    frames, inputs = self.sender.step(k, obs.x, obs.theta, obs.thetadot, obs.x_d,
                                                      obs.xdot_d, obs.xddot_d, obs.phi,
                                                      getattr(obs, "phi_ahead", None))
                    tr.raw[k] = inputs
                else:
                    raw = codec.quantise_inputs(obs)
                    tr.raw[k] = [raw[key] for key in LAW_INPUTS]
                    frames = codec.request_frames(raw, seq, cmd=1 if k == 0 else 0, fd=self.fd)
            except UserError:
                tr.aborted = f"plant state became non-finite at step {k}"
                break
            sched = time.perf_counter()
            if self.opt.realtime:
                sched = anchor + k * dt
                now = time.perf_counter()
                if now >= sched + dt:            # this step's whole period is gone: count it once
                    lost = int((now - sched) // dt)
                    anchor += lost * dt
                    sched += lost * dt
                    if prev_late:
                        tr.counts["missed_device"] = tr.counts.get("missed_device", 0) + lost
                    else:
                        tr.counts["missed_loop"] = tr.counts.get("missed_loop", 0) + lost
                    ev.append((k, EV_OVERRUN, lost, int(prev_late), now - t0))
                _sleep_until(sched)
            t_send = time.perf_counter()
            tr.t_sched[k], tr.t_send[k] = sched - t0, t_send - t0
            try:
                link.send_frames(frames)
                reply, t_rx = self._wait_torque(k, codec.reply_counter(frames), t_send, t0, ev)
            except LinkError as exc:
                tr.aborted = f"link lost ({exc}) at step {k}"
                tr.steps = k
                break
            tau = 0.0                            # no reply: what a device in TIMEOUT would do
            if reply is None:
                silent += 1
                prev_late = True
                ev.append((k, EV_NO_REPLY, seq, 0, time.perf_counter() - t0))
            else:
                silent = 0
                tr.got[k], tr.t_rx[k] = 1, t_rx - t0
                tr.tau_raw[k], tr.flags[k], tr.fault[k] = reply.tau, reply.flags, reply.fault
                prev_late = (t_rx - t_send) > self.deadline
                tau = reply.tau * q_tau
            loop.advance(tau)
            tr.applied[k] = loop._rows[-1][11]
            tr.steps = k + 1
            if loop.ended is not None:           # host.sim.domain_check: the model ends there
                tr.aborted = f"plant {loop.ended}"
                break
            if silent >= ABORT_AFTER_SILENT:
                tr.aborted = f"device silent for {silent} steps, stopped at step {k}"
                break
            bar.update(k + 1, tr)
        bar.done()
        tr.events_total = len(ev)

    def _wait_torque(self, step: int, seq: int, t_sent: float, t0: float, ev: list):
        """Receive until the TORQUE echoing E2E counter ``seq`` or the reply timeout; everything
        else (and a reply failing its E2E check) becomes an event."""
        until = t_sent + self.opt.reply_timeout
        while True:
            left = until - time.perf_counter()
            if left <= 0:
                return None, math.inf
            got = self.link.recv(timeout=left)
            if got is None:
                return None, math.inf
            t_rx = time.perf_counter()
            if self._bad_before_sync is None and hasattr(self.link, "decoder"):
                self._bad_before_sync = self.link.decoder.stats.bad_packets
            can_id, data = got
            try:
                msg = self.codec.decode_reply(can_id, data)
            except UserError:
                ev.append((step, EV_BAD_FRAME, can_id, len(data), t_rx - t0))
                continue
            if isinstance(msg, Status):
                ev.append((step, EV_STATUS, msg.fault | (msg.mode << 8), msg.last_seq, t_rx - t0))
                continue
            if isinstance(msg, StatusE2E):
                continue
            if msg.ctr != seq:
                ev.append((step, EV_STALE_SEQ, msg.ctr, seq, t_rx - t0))
                continue
            return msg, t_rx

    # -- checks, on the whole trace ----------------------------------------------------
    def _event(self, step: int, kind: str, detail: str) -> None:
        self.stats.n_events += 1
        if len(self.stats.events) < MAX_EVENTS:
            self.stats.events.append({"step": step, "kind": kind, "detail": detail})

    def _fault(self, step: int, code: int, where: str) -> None:
        name = self._fault_names.get(code, f"UNKNOWN_{code}")
        first = name not in self.stats.faults_seen
        self.stats.faults_seen[name] = self.stats.faults_seen.get(name, 0) + 1
        if first:
            self._event(step, "fault", f"{where} reports fault {name}")

    def _analyse(self, tr: Trace) -> None:
        import numpy as np

        st, m = self.stats, tr.steps
        st.steps, st.aborted = m, tr.aborted
        got = tr.got[:m].astype(bool)
        st.replies = int(got.sum())
        st.no_reply = m - st.replies
        lat = tr.latency()[got]
        st.latencies = lat
        st.missed_loop = tr.counts.get("missed_loop", 0)
        st.missed_device = tr.counts.get("missed_device", 0)
        late = np.flatnonzero(got & (tr.latency() > self.deadline)) if math.isfinite(self.deadline) else []
        st.late = len(late)
        if self.opt.realtime:   # in lockstep latency is measured and reported, never a failure
            for k in late[:5]:
                self._event(int(k), "late", f"reply after {(tr.t_rx[k] - tr.t_send[k]) * 1e3:.2f} ms, "
                                            f"deadline {self.deadline * 1e3:.2f} ms")
        self._analyse_events(tr)
        st.bad_packets = tr.counts.get("bad_packets", 0)
        if tr.engine == "python" and hasattr(self.link, "decoder"):
            # bad packets before the first good one: we opened the stream mid-packet
            total = self.link.decoder.stats.bad_packets
            st.bad_packets = total - (self._bad_before_sync if self._bad_before_sync is not None else total)
        idx = np.flatnonzero(got)
        raw, tau_raw = tr.raw[idx], tr.tau_raw[idx]
        flags, fault = tr.flags[idx], tr.fault[idx]
        # (b) the same C through cffi, fed the same raw inputs: bit for bit. A reply with a
        # fault carries tau = 0 whatever the law says; its flags are the law's when the law
        # ran (a latched FALL/ENVELOPE/OVERFLOW), and 0 when it did not (INCOMPLETE ...).
        resets = self._law_resets(tr, idx, fault, flags) if len(idx) else None
        z_c = None
        if self.law.claw is not None and self.opt.check_cffi and len(idx):
            if resets is not None and self.law.claw.stateful:
                exp_tau, exp_flags, zr, zv = self.law.claw.step_batch(raw, resets, state=True)
                z_c = [self.law.claw.state_value(v, ok_) for v, ok_ in zip(zr.tolist(), zv.tolist())]
            else:
                exp_tau, exp_flags = self.law.claw.step_batch(raw)
            exp_flags = (exp_flags & 0xFF).astype(np.uint8)
            if self.compact:           # what TORQUE_C carries: tau rounded to its LSB, flags folded
                exp_tau, exp_flags = self._compact_expected(exp_tau, exp_flags)
            ran = (fault == 0) | np.isin(fault, self._law_ran_codes)
            exp_flags = np.where(ran, exp_flags, 0)
            exp_tau = np.where(fault == 0, exp_tau, tau_raw)      # faults: tau = 0 checked below
            bad = (exp_tau != tau_raw) | (exp_flags != flags)
            st.bit_checked = len(idx)
            st.bit_mismatches += int(bad.sum())
            for j in np.flatnonzero(bad)[:10]:
                self._event(int(idx[j]), "bit_mismatch",
                            f"tau raw {int(tau_raw[j])} flags 0x{int(flags[j]):02x}, cffi law gives "
                            f"{int(exp_tau[j])} flags 0x{int(exp_flags[j]) & 0xFF:02x}")
        # faults in TORQUE: zero torque is the only acceptable answer
        fsteps = np.flatnonzero(fault != 0)
        for j in fsteps:
            k = int(idx[j])
            if self._incomplete_excused(tr, k):
                st.harness_stalls += 1
                self._event(k, "harness_stall", f"INCOMPLETE: this step's frames may have reached the device "
                                                f"over {(tr.t_rx[k] - tr.t_send[k]) * 1e3:.2f} ms (parts "
                                                f"{self._timeout_earliest * 1e3:.1f} ms old are dropped)")
                continue
            st.fault_steps += 1
            self._fault(k, int(fault[j]), "TORQUE")
            if tau_raw[j] != 0:
                st.ref_violations += 1
                self._event(int(idx[j]), "wrong_torque", f"fault {int(fault[j])} with tau raw {int(tau_raw[j])} != 0")
        # (a) the float reference on the dequantised inputs, within the proven bound
        ok = fault == 0
        if ok.any():
            scale = np.array([2.0 ** -self.law.qformats[key] for key in LAW_INPUTS])
            phys = raw[ok].astype(float) * scale
            if self.ctl.stateful:       # the same stateful law, from the C law's state at each step
                tau_ref = self._stateful_reference(raw, resets, z_c)[ok]
            else:
                tau_ref = np.asarray(self.ctl.torque(*phys.T), dtype=float)
            tau_dev = tau_raw[ok].astype(float) * 2.0 ** -self.law.qformats["tau"]
            err = np.abs(tau_dev - tau_ref)
            st.n_err = len(err)
            st.max_abs_err = float(np.nanmax(err)) if np.isfinite(err).any() else math.inf
            st.mean_abs_err = float(np.mean(err))
            viol = np.flatnonzero(~(err <= self.opt.tolerance))
            st.ref_violations += len(viol)
            for j in viol[:10]:
                self._event(int(idx[ok][j]), "wrong_torque",
                            f"tau {tau_dev[j]:.6g} N*m, reference {tau_ref[j]:.6g} N*m "
                            f"(|diff| {err[j]:.3g} > {self.opt.tolerance:.3g})")
        for k, _, _, _, _ in [e for e in tr.events if e[1] == EV_NO_REPLY][:5]:
            self._event(k, "no_reply", f"no TORQUE seq {(k + 1) & 0xFFFF} within {self.opt.reply_timeout * 1e3:.0f} ms")
        if st.aborted:
            self._event(m, "abort", st.aborted)
        st.events.sort(key=lambda e: e["step"])

    def _compact_expected(self, tau, flags):
        """The cffi law's (tau, flags) as TORQUE_C reports them (hil/compact.py tau16, fold_flags)."""
        import numpy as np

        sh = self.codec.tau_c_shift
        t = tau.astype(np.int64)
        r = np.sign(t) * ((np.abs(t) + (1 << (sh - 1))) >> sh) if sh > 0 else t
        r = np.clip(r, -32767, 32767) << sh
        f = signals.FLAG
        keep = f["SATURATED"] | f["OVERFLOW"] | f["FRESH"]
        folded = (flags & keep) | np.where((flags & (f["ENVELOPE"] | f["REJECTED"])) != 0, f["ENVELOPE"], 0)
        return r.astype(tau.dtype), folded.astype(flags.dtype)

    def _law_resets(self, tr: Trace, idx, fault, flags):
        """Where the device reset a stateful law: the steps whose TORQUE carries the law's
        FRESH flag (the observer started afresh there). The firmware resets at boot, after
        every step answered with a fault and at TIMEOUT (firmware/app/app.c); a FRESH step
        none of these explains (first step, previous replied step with a fault or missing,
        a TIMEOUT STATUS read at this step or the one before: where it lands among the
        replies depends on the link's timing) is a device that reset on its own: counted
        as a bit mismatch. One flag per replied step; None for a stateless law."""
        import numpy as np

        if not self.ctl.stateful:
            return None
        fresh = (flags.astype(np.uint32) & FLAG_FRESH) != 0
        ok = np.zeros(len(idx), dtype=bool)
        ok[0] = True
        ok[1:] = (fault[:-1] != 0) | (np.diff(idx) > 1)
        for step, kind, a, _b, _t in tr.events:
            if kind == EV_STATUS and (a & 0xFF) == self._timeout_code:
                for s in (step, step + 1):
                    j = int(np.searchsorted(idx, s, side="left"))
                    if j < len(ok) and idx[j] == s:
                        ok[j] = True
        for j in np.flatnonzero(fresh & ~ok)[:10]:
            self._event(int(idx[j]), "bit_mismatch", "the law's state started afresh (FRESH) with no fault, "
                                                     "missing reply or TIMEOUT before it")
        self.stats.bit_mismatches += int(np.sum(fresh & ~ok))
        fresh[0] = True
        return fresh

    def _stateful_reference(self, raw, resets, z_c=None):
        """The float reference's torques over the replied steps in order. With z_c (the C law's
        observer state before each step, from the cffi replay) each step starts from that
        state: the proven per-step bound then applies. (A replay of recorded inputs does not
        close the observer's loop through the plant: two laws that each round a little
        differently drift apart linearly there, 1.9e-8 N m per step measured; in closed loop
        they stay within 1e-7 m, tests/test_robust_chain.py.) Without it (no cffi check) the
        float law runs on its own state, reset as the device."""
        import numpy as np

        scale = [2.0 ** -self.law.qformats[key] for key in LAW_INPUTS]
        law = self.ctl.scalar
        law.reset()
        out = np.empty(len(raw))
        for j, row in enumerate(raw.tolist()):
            phys = [v * s for v, s in zip(row, scale)]
            if z_c is not None:
                out[j] = law.torque_from(z_c[j], *phys)
                continue
            if resets[j]:
                law.reset()
            out[j] = law(*phys)
        return out

    def _analyse_events(self, tr: Trace) -> None:
        """STATUS, bad frames, stale replies and overruns as the loop recorded them."""
        st = self.stats
        for step, kind, a, b, t in tr.events:
            if kind == EV_STATUS:
                st.status_frames += 1
                fault = a & 0xFF
                if fault == self._timeout_code:
                    excused, detail = self._timeout_excused(tr, step, b, t)
                    if excused:
                        st.harness_stalls += 1
                        self._event(step, "harness_stall", detail)
                        continue
                    self._fault(step, fault, f"STATUS ({detail})")
                elif fault == self._incomplete_code and self._incomplete_excused(
                        tr, step - ((step + 1 - b) & 0xFFFF)):
                    continue                      # announces the INCOMPLETE step excused above
                elif fault:
                    self._fault(step, fault, "STATUS")
            elif kind == EV_BAD_FRAME:
                st.bad_frames += 1
                self._event(step, "bad_frame", f"frame id 0x{a:03x} len {b} is no TORQUE/STATUS "
                                               f"that passes its E2E check")
            elif kind == EV_STALE_SEQ:
                st.stale_seq += 1
                self._event(step, "stale_seq", f"TORQUE E2E counter {a}, expected {b} (the request's)")
            elif kind == EV_OVERRUN:
                self._event(step, "missed", f"{a} period(s) lost before this step "
                                            f"({'waiting for a late reply' if b else 'the loop itself was late'})")
        if tr.events_total > len(tr.events):
            self._event(tr.steps, "events", f"{tr.events_total - len(tr.events)} more loop event(s) not kept")

    def _incomplete_excused(self, tr: Trace, k: int) -> bool:
        """Could a correct device have answered step k INCOMPLETE with all parts sent?

        The firmware drops pending parts as old as its timeout (ticks; the first tick may
        come at once). That needs this step's frames to reach it over at least (ticks - 1)
        periods; t_rx - t_send bounds that spread from above, whatever the load. Only then
        is INCOMPLETE our doing (a pause of ours between two classic CAN frames)."""
        return (0 <= k < tr.steps and bool(tr.got[k]) and int(tr.fault[k]) == self._incomplete_code
                and int(tr.tau_raw[k]) == 0 and tr.t_rx[k] - tr.t_send[k] >= self._timeout_earliest)

    def _timeout_excused(self, tr: Trace, step: int, last_seq: int, t: float) -> tuple[bool, str]:
        """Could a correct device have reported this TIMEOUT? (docs/hil.md, "Lockstep")

        The STATUS names the last COMMIT the device saw (last_seq = step j). A correct
        device reports TIMEOUT no earlier than (ticks - 1) periods after that COMMIT reached
        it, which was after we sent it (t_send[j]); it reported before we read the STATUS
        (t) and before it answered step j + 1 (t_rx[j + 1]). So if min(t, t_rx[j+1]) -
        t_send[j] is shorter than that, the TIMEOUT is the device's error whatever the load;
        otherwise our own pause may have caused it, and it is excused."""
        j = step - ((step + 1 - last_seq) & 0xFFFF)
        if j < 0:
            return True, f"TIMEOUT about seq {last_seq}, before this run"
        bound = t
        if j + 1 < tr.steps and tr.got[j + 1]:
            bound = min(bound, tr.t_rx[j + 1])
        gap = bound - tr.t_send[j]
        detail = (f"device reported TIMEOUT at most {gap * 1e3:.1f} ms after we sent seq {last_seq}; "
                  f"a correct device needs {self._timeout_earliest * 1e3:.1f} ms")
        return bool(gap >= self._timeout_earliest), detail

    # -- report -------------------------------------------------------------------
    def failures(self) -> list[str]:
        st = self.stats
        out = []
        for count, what in [(st.ref_violations, "torque(s) outside the reference tolerance"),
                            (st.bit_mismatches, "bit mismatch(es) against the cffi law"),
                            (st.no_reply, "step(s) without a reply"),
                            (st.stale_seq, "stale/unexpected sequence number(s)"),
                            (st.late if self.opt.realtime else 0, "late reply(ies)"),
                            (st.missed_deadlines if self.opt.realtime and self.opt.max_missed is not None
                             and st.missed_deadlines > self.opt.max_missed else 0,
                             f"missed deadline(s) (more than --max-missed {self.opt.max_missed})"),
                            (st.bad_frames, "malformed frame(s)"),
                            (st.bad_packets, "malformed serial packet(s) from the device"),
                            (st.fault_steps, "step(s) with a device fault")]:
            if count:
                out.append(f"{count} {what}")
        if st.faults_seen and not st.fault_steps:
            out.append("device reported fault(s) in STATUS: " + ", ".join(sorted(st.faults_seen)))
        if st.aborted:
            out.append("aborted: " + st.aborted)
        return out

    def report(self, wall: float) -> dict:
        import numpy as np

        st = self.stats
        lat = np.sort(st.latencies) if st.latencies is not None else np.zeros(0)

        def pct(p):
            if not len(lat):
                return None
            i = min(len(lat) - 1, max(0, int(math.ceil(p / 100.0 * len(lat))) - 1))
            return round(float(lat[i]) * 1e3, 4)

        fails = self.failures()
        cffi_on = self.law.claw is not None and self.opt.check_cffi
        link_stats = self.link.stats() if hasattr(self.link, "stats") else {}
        tr = self.trace
        hist = None
        if len(lat):
            edges = [0, 0.05, 0.1, 0.2, 0.5, 1, 2, 5, 10, 20, 50, 100, 1e9]
            counts, _ = np.histogram(lat * 1e3, bins=edges)
            hist = {"edges_ms": edges[:-1], "counts": [int(c) for c in counts]}
        return {
            "pass": not fails,
            "failures": fails,
            "scenario": self.scenario.name,
            "link": self.link.spec,
            "can_fd": self.fd,
            "profile": self.opt.profile,
            "compact": ({"ref_frames": self.sender.ref_frames, "steps": self.sender.steps}
                        if self.compact else None),
            "mode": "realtime" if self.opt.realtime else "lockstep",
            "engine": tr.engine if tr is not None else None,
            "realtime_setup": self.rt_granted,
            "control_hz": self.cfg.rate.control_hz,
            "steps": st.steps,
            "replies": st.replies,
            "qformats": self.law.qformats,
            "qformats_source": self.law.source,
            "reference_check": {
                "tolerance": self.opt.tolerance, "tolerance_source": self.opt.tolerance_source,
                "max_abs_err": st.max_abs_err, "mean_abs_err": st.mean_abs_err,
                "checked": st.n_err, "violations": st.ref_violations},
            "cffi_check": {"enabled": cffi_on, "reason": "" if cffi_on else (self.opt.cffi_reason or "disabled"),
                           "checked": st.bit_checked, "bit_mismatches": st.bit_mismatches},
            "latency_ms": {"p50": pct(50), "p99": pct(99), "max": pct(100),
                           "mean": round(float(lat.mean()) * 1e3, 4) if len(lat) else None},
            "latency_histogram": hist,
            "deadline_ms": self.deadline * 1e3 if math.isfinite(self.deadline) else None,
            "late_replies": st.late,
            "late_fails": self.opt.realtime,
            "missed_deadlines": st.missed_deadlines,
            "missed_periods": {"loop": st.missed_loop, "device": st.missed_device},
            "no_reply": st.no_reply,
            "stale_seq": st.stale_seq,
            "bad_frames": st.bad_frames,
            "bad_packets": st.bad_packets,
            "status_frames": st.status_frames,
            "fault_steps": st.fault_steps,
            "faults_seen": st.faults_seen,
            "harness_stalls": st.harness_stalls,
            "aborted": st.aborted or None,
            "wall_s": round(wall, 4),
            "steps_per_s": round(st.steps / wall, 1) if wall > 0 else None,
            "link_stats": link_stats,
            "events": st.events,
            "events_total": st.n_events,
        }


def summary_lines(rep: dict) -> list[str]:
    """The human-readable verdict (stdout)."""
    lat = rep["latency_ms"]
    rc, cc = rep["reference_check"], rep["cffi_check"]
    mp = rep["missed_periods"]
    timing = (f"  latency ms p50 {lat['p50']} p99 {lat['p99']} max {lat['max']}"
              + (f"; late {rep['late_replies']} (deadline {rep['deadline_ms'] or float('inf'):.3g} ms), missed periods "
                 f"{mp['loop']} by the loop + {mp['device']} waiting for the device"
                 if rep["mode"] == "realtime" else " (lockstep: measured, not judged)"))
    lines = [
        f"hil run {rep['scenario']} over {rep['link']} ({rep['mode']}, {rep['engine']} loop, {rep['steps']} steps, "
        f"{rep['steps_per_s']} steps/s): {'PASS' if rep['pass'] else 'FAIL'}",
        f"  reference: max |dtau| {rc['max_abs_err']:.3g} N*m, mean "
        f"{(rc['mean_abs_err'] or 0):.3g}, tolerance {rc['tolerance']:.3g} ({rc['tolerance_source']}), "
        f"{rc['violations']} violation(s)",
        (f"  cffi law: {cc['checked']} checked, {cc['bit_mismatches']} bit mismatch(es)" if cc["enabled"]
         else f"  cffi law: NOT CHECKED ({cc['reason']})"),
        timing,
        f"  no reply {rep['no_reply']}, stale seq {rep['stale_seq']}, bad frames {rep['bad_frames']}, "
        f"bad packets {rep['bad_packets']}, faults {rep['faults_seen'] or 'none'}, "
        f"excused TIMEOUTs (our pauses) {rep['harness_stalls']}",
    ]
    for f in rep["failures"]:
        lines.append(f"  FAIL: {f}")
    for e in rep["events"][:10]:
        lines.append(f"  step {e['step']}: {e['kind']}: {e['detail']}")
    if rep["events_total"] > 10:
        lines.append(f"  ... {rep['events_total'] - 10} more event(s) (see --json)")
    return lines


def plot_run(runner: Runner, out_dir: str | Path) -> list[Path]:
    """theta, device vs reference torque, |dtau|, latency per step and its histogram."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    tr = runner.trace
    m = tr.steps
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t = np.arange(m) * runner.dt
    got = tr.got[:m].astype(bool)
    scale = np.array([2.0 ** -runner.law.qformats[k] for k in LAW_INPUTS])
    tau_ref = np.full(m, np.nan)
    if got.any():
        tau_ref[got] = np.asarray(runner.ctl.torque(*(tr.raw[:m][got].astype(float) * scale).T), dtype=float)
    tau_dev = np.where(got, tr.tau_raw[:m] * 2.0 ** -runner.law.qformats["tau"], np.nan)
    lat_ms = tr.latency() * 1e3
    fig = plt.figure(figsize=(8, 11))
    gs = fig.add_gridspec(5, 1)
    ax = [fig.add_subplot(gs[i]) for i in range(4)]
    for a in ax[1:]:
        a.sharex(ax[0])
    ax[0].plot(t, tr.state[:m, 2])
    ax[0].set_ylabel("theta [rad]")
    ax[1].plot(t, tau_dev, label="device")
    ax[1].plot(t, tau_ref, "--", label="float reference")
    ax[1].set_ylabel("tau [N m]")
    ax[1].legend()
    ax[2].semilogy(t, np.maximum(np.abs(tau_dev - tau_ref), 1e-12))
    ax[2].axhline(runner.opt.tolerance, color="r", lw=0.8)
    ax[2].set_ylabel("|dtau| [N m]")
    ax[3].plot(t, lat_ms, ".", ms=2)
    if math.isfinite(runner.deadline) and runner.opt.realtime:
        ax[3].axhline(runner.deadline * 1e3, color="r", lw=0.8)
    ax[3].set_ylabel("latency [ms]")
    ax[3].set_xlabel("t [s]")
    ah = fig.add_subplot(gs[4])
    ok = lat_ms[np.isfinite(lat_ms)]
    if len(ok):
        ah.hist(ok, bins=np.logspace(np.log10(max(ok.min(), 1e-3)), np.log10(max(ok.max(), 2e-3)), 60))
        ah.set_xscale("log")
        ah.set_yscale("log")
    ah.set_xlabel("reply latency [ms]")
    ah.set_ylabel("steps")
    fig.suptitle(f"hil run {runner.scenario.name} over {runner.link.spec} ({'real time' if runner.opt.realtime else 'lockstep'})")
    fig.tight_layout()
    p = out / f"hil-run-{runner.scenario.name}.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return [p]


def _sleep_until(t: float) -> None:
    """Sleep coarse, spin the last half millisecond: time.sleep alone overshoots by ~0.1 ms."""
    while True:
        left = t - time.perf_counter()
        if left <= 0:
            return
        if left > 0.0006:
            time.sleep(left - 0.0005)


class _Progress:
    """One stderr line, rewritten at most 5 times a second (only on a terminal unless asked)."""

    def __init__(self, total: int, label: str, enabled: bool | None):
        self.total, self.label = total, label
        self.enabled = sys.stderr.isatty() if enabled is None else enabled
        self.t0 = time.perf_counter()
        self.next_at = self.t0 + 0.2
        self.shown = False

    def update(self, done: int, tr: Trace) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if now < self.next_at:
            return
        self.next_at = now + 0.2
        rate = done / (now - self.t0)
        sys.stderr.write(f"\r{self.label}: {done}/{self.total} steps ({100.0 * done / self.total:5.1f}%), "
                         f"{rate:,.0f} steps/s, {len(tr.events)} event(s)   ")
        sys.stderr.flush()
        self.shown = True

    def done(self) -> None:
        if self.shown:
            sys.stderr.write("\n")
            sys.stderr.flush()
