"""The HIL runner: the simulated plant in closed loop with a device under test over a Link.

Each control period: observe the plant, quantise with the law's Q formats, send the four
request frames and COMMIT(seq) (on a CAN FD link: the one STATE_FD frame), wait for
TORQUE(seq), apply the torque. Every reply is
checked (a) against the float reference fed the same dequantised inputs (tolerance = the
fixed-point error bound) and (b) bit for bit against the cffi build of the same C law. Wrong,
stale, late and missing replies, bad frames and device faults are all counted and reported;
any of them fails the run. Lockstep (as fast as the device answers) or real-time pacing.
"""
from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil.codec import LAW_INPUTS, Codec, Status, Torque
from hil.links import Link
from host.errors import UserError

#: Fallback when neither a manifest nor codegen.numeric is available; every side must agree on it.
DEFAULT_QFORMATS = {"x": 20, "xdot": 22, "theta": 28, "thetadot": 24, "x_d": 20, "xdot_d": 22,
                    "xddot_d": 22, "phi": 28, "tau": 24}
DEFAULT_TOLERANCE = 1e-3   # N*m, when the manifest gives no error bound
MAX_EVENTS = 50            # events kept verbatim in the report (all are counted)
ABORT_AFTER_SILENT = 20    # consecutive steps without a reply: the device is gone, stop


@dataclass
class RunOptions:
    steps: int | None = None          # None: the whole scenario
    realtime: bool = False
    reply_timeout: float = 0.25       # s: no TORQUE(seq) within this -> no_reply
    deadline: float | None = None     # s after the step's start; None = one control period
    tolerance: float = DEFAULT_TOLERANCE
    tolerance_source: str = "default"
    check_cffi: bool = True
    cffi_reason: str = ""             # why the bit-exact check is off, when it is
    progress: bool | None = None      # None: when stderr is a terminal
    keep_trace: bool = False
    max_missed: int | None = None     # real time: more missed periods than this fail the run (None: report only)


@dataclass
class Law:
    """What the runner needs to know about the generated law."""
    qformats: dict[str, int]
    tolerance: float | None = None
    claw: Any = None                  # host.claw object with .step(raw) -> (tau_raw, flags)
    source: str = "default"
    timeout_ms: float | None = None   # the device's TIMEOUT as built (manifest); None = the scenario's


def default_qformats(cfg) -> tuple[dict[str, int], str]:
    """The wire formats codegen would pick for ``cfg`` (codegen.numeric.wire_formats)."""
    try:
        from codegen.numeric import wire_formats
    except ImportError:
        return dict(DEFAULT_QFORMATS), "hil.runner.DEFAULT_QFORMATS"
    return dict(wire_formats(cfg)), "codegen.numeric.wire_formats(config)"


def load_law(law_dir: str | None, want_cffi: str = "auto", cfg=None) -> tuple[Law, str]:
    """Q formats and error bound from ``law_dir/manifest.json``, and the cffi build if asked.

    Without ``law_dir`` the formats are those codegen derives from ``cfg``. Returns (law,
    reason the cffi check is off or "").
    """
    if law_dir is None:
        if want_cffi == "on":
            raise UserError("--cffi on needs --law DIR (the generated law folder)")
        if cfg is None:
            return Law(dict(DEFAULT_QFORMATS), source="hil.runner.DEFAULT_QFORMATS"), "no --law DIR given"
        q, src = default_qformats(cfg)
        return Law(q, source=src), "no --law DIR given"
    d = Path(law_dir)
    mpath = d / "manifest.json"
    try:
        manifest = json.loads(mpath.read_text())
    except FileNotFoundError:
        raise UserError(f"--law {law_dir}: no manifest.json (run codegen generate first)") from None
    except json.JSONDecodeError as exc:
        raise UserError(f"{mpath}: not valid JSON ({exc})") from None
    q = manifest.get("qformats")
    if not isinstance(q, dict):
        raise UserError(f"{mpath}: no 'qformats' dict")
    # codegen's proven worst case of |tau_C - tau_float64| over the envelope (docs/fixed-point.md)
    bound = manifest.get("error_bound_tau")
    law = Law(qformats={k: int(v) for k, v in q.items()},
              tolerance=float(bound) if bound is not None else None, source=str(mpath),
              timeout_ms=manifest.get("timeout_ms"))
    reason = ""
    if want_cffi == "off":
        reason = "disabled by --cffi off"
    else:
        try:
            from host import claw as claw_mod

            law.claw = claw_mod.load(str(d))
        except (ImportError, AttributeError) as exc:
            reason = f"host.claw not available ({exc})"
        except UserError as exc:
            reason = f"cffi build failed: {exc}"
        if law.claw is None and want_cffi == "on":
            raise UserError(f"--cffi on: {reason}")
    return law, reason


@dataclass
class Stats:
    steps: int = 0
    replies: int = 0
    no_reply: int = 0
    stale_seq: int = 0
    late: int = 0
    missed_deadlines: int = 0
    bad_frames: int = 0
    status_frames: int = 0
    ref_violations: int = 0
    bit_mismatches: int = 0
    bit_checked: int = 0
    fault_steps: int = 0
    faults_seen: dict = field(default_factory=dict)
    harness_stalls: int = 0           # device TIMEOUTs explained by a gap on our side
    max_abs_err: float = 0.0
    sum_abs_err: float = 0.0
    n_err: int = 0
    latencies: list = field(default_factory=list)
    events: list = field(default_factory=list)
    n_events: int = 0
    aborted: str = ""


class Runner:
    """One closed-loop run of a scenario against a device behind ``link``."""

    def __init__(self, scenario, link: Link, law: Law, options: RunOptions | None = None,
                 label: str = "run"):
        from host.controller import make_controller
        from host.sim import ClosedLoop

        self.scenario = scenario
        self.cfg = scenario.config
        self.link = link
        self.law = law
        self.opt = options or RunOptions()
        self.codec = Codec(law.qformats)
        self.ctl = make_controller(self.cfg, "tss")
        self.loop = ClosedLoop(scenario, torque_limit=self.cfg.limits.torque)
        self.dt = self.cfg.rate.control_dt
        self.deadline = self.opt.deadline if self.opt.deadline is not None else self.dt
        self.stats = Stats()
        self.label = label
        self.trace_rows: list[tuple] = []
        self._fault_names = {v: k for k, v in self.codec.schema.enums["fault"].items()}
        self._torque_id = self.codec.ids["TORQUE"]
        self._status_id = self.codec.ids["STATUS"]
        self._q_tau = 2.0 ** -law.qformats["tau"]
        self._timeout_code = self.codec.schema.enums["fault"]["TIMEOUT"]
        self._device_timeout = (law.timeout_ms if law.timeout_ms is not None else self.cfg.limits.timeout_ms) / 1e3
        self._prev_sent: float | None = None   # when the previous step's frames started to go out
        self.fd = bool(getattr(link, "fd", False))  # CAN FD link: one STATE_FD frame per step

    # -- events -------------------------------------------------------------------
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

    # -- one step -----------------------------------------------------------------
    def _wait_torque(self, step: int, seq: int, t_sent: float) -> tuple[Torque | None, float]:
        """Receive until TORQUE(seq) or the reply timeout; everything else is accounted for."""
        until = t_sent + self.opt.reply_timeout
        while True:
            left = until - time.perf_counter()
            if left <= 0:
                return None, math.inf
            got = self.link.recv(timeout=left)
            if got is None:
                return None, math.inf
            t_rx = time.perf_counter()
            can_id, data = got
            try:
                msg = self.codec.decode_reply(can_id, data)
            except UserError as exc:
                self.stats.bad_frames += 1
                self._event(step, "bad_frame", f"{exc} (data {data.hex()})")
                continue
            if isinstance(msg, Status):
                self.stats.status_frames += 1
                # The device cannot have seen the step we are waiting for before we sent it, so
                # it may rightly time out if the previous step was sent a timeout ago or more:
                # our own pause, or a delay on the link or the host (judged by the deadline).
                quiet = t_rx - self._prev_sent if self._prev_sent is not None else 0.0
                if msg.fault == self._timeout_code and quiet >= 0.9 * self._device_timeout:
                    self.stats.harness_stalls += 1
                    self._event(step, "harness_stall", f"device reported TIMEOUT {quiet * 1e3:.1f} ms after our "
                                                       f"previous step (its timeout: {self._device_timeout * 1e3:.0f} ms)")
                elif msg.fault:
                    self._fault(step, msg.fault, f"STATUS ({quiet * 1e3:.1f} ms after our previous step)")
                continue
            if msg.seq != seq:
                self.stats.stale_seq += 1
                self._event(step, "stale_seq", f"TORQUE seq {msg.seq}, expected {seq}")
                continue
            return msg, t_rx

    def _check(self, step: int, raw: dict, reply: Torque) -> tuple[float, float]:
        """Check (a) float reference and (b) cffi; returns (tau_ref, tau_device) in N*m."""
        st = self.stats
        phys = self.codec.dequantise_inputs(raw)
        tau_ref = float(self.ctl.torque(*(phys[k] for k in LAW_INPUTS)))
        tau_dev = reply.tau * self._q_tau
        if self.law.claw is not None and self.opt.check_cffi:
            exp_tau, exp_flags = self.law.claw.step(raw)
            st.bit_checked += 1
            if int(exp_tau) != reply.tau or (int(exp_flags) & 0xFF) != reply.flags:
                st.bit_mismatches += 1
                self._event(step, "bit_mismatch",
                            f"tau raw {reply.tau} flags 0x{reply.flags:02x}, cffi law gives "
                            f"{int(exp_tau)} flags 0x{int(exp_flags) & 0xFF:02x}")
        if reply.fault:
            st.fault_steps += 1
            self._fault(step, reply.fault, "TORQUE")
            if reply.tau != 0:
                st.ref_violations += 1
                self._event(step, "wrong_torque", f"fault {reply.fault} with tau raw {reply.tau} != 0")
            return tau_ref, tau_dev
        err = abs(tau_dev - tau_ref)
        st.n_err += 1
        st.sum_abs_err += err
        if err > st.max_abs_err:
            st.max_abs_err = err
        if not err <= self.opt.tolerance:
            st.ref_violations += 1
            self._event(step, "wrong_torque", f"tau {tau_dev:.6g} N*m, reference {tau_ref:.6g} N*m "
                                              f"(|diff| {err:.3g} > {self.opt.tolerance:.3g})")
        return tau_ref, tau_dev

    def run(self) -> dict:
        st, loop, codec, link = self.stats, self.loop, self.codec, self.link
        n = loop.n_steps if self.opt.steps is None else min(self.opt.steps, loop.n_steps)
        if n <= 0:
            raise UserError(f"nothing to run: {n} steps")
        bar = _Progress(n, self.label, self.opt.progress)
        silent = 0
        t_start = time.perf_counter()
        for k in range(n):
            if self._plant_ended(k):
                break
            obs = loop.observe()
            raw = codec.quantise_inputs(obs)
            seq = (k + 1) & 0xFFFF
            frames = codec.request_frames(raw, seq, cmd=1 if k == 0 else 0,  # first step clears old faults
                                          fd=self.fd)
            if self.opt.realtime:
                sched = t_start + k * self.dt
                _sleep_until(sched)
                t0 = time.perf_counter()
                deadline_at = sched + self.deadline
            else:
                t0 = time.perf_counter()
                deadline_at = t0 + self.deadline
            link.send_frames(frames)
            reply, t_rx = self._wait_torque(k, seq, t0)
            self._prev_sent = t0
            st.steps += 1
            if reply is None:
                st.no_reply += 1
                silent += 1
                self._event(k, "no_reply", f"no TORQUE seq {seq} within {self.opt.reply_timeout * 1e3:.0f} ms")
                if self.opt.realtime:
                    st.missed_deadlines += 1
                tau_ref, tau_dev = math.nan, 0.0
                loop.advance(0.0)   # what a device in TIMEOUT would do
                if silent >= ABORT_AFTER_SILENT:
                    st.aborted = f"device silent for {silent} steps, stopped at step {k}"
                    self._event(k, "abort", st.aborted)
                    break
            else:
                silent = 0
                st.replies += 1
                lat = t_rx - t0
                st.latencies.append(lat)
                # late: the device took longer than the deadline (its fault);
                # missed: the loop as a whole overran the period it was scheduled in, which
                # also counts our own late wake-ups on a busy machine (reported, see max_missed)
                if lat > self.deadline:
                    st.late += 1
                    self._event(k, "late", f"reply after {lat * 1e3:.2f} ms, deadline {self.deadline * 1e3:.2f} ms")
                if self.opt.realtime and t_rx > deadline_at:
                    st.missed_deadlines += 1
                tau_ref, tau_dev = self._check(k, raw, reply)
                loop.advance(tau_dev)
            if self.opt.keep_trace:
                self.trace_rows.append((obs.t, obs.x, obs.theta, tau_dev, tau_ref,
                                        st.latencies[-1] if reply is not None else math.nan))
            bar.update(k + 1, st)
        wall = time.perf_counter() - t_start
        bar.done()
        return self.report(wall)

    def _plant_ended(self, step: int) -> bool:
        """issue 11: the simulated robot fell or diverged (host.sim.domain_check): stop, a failed run."""
        if self.loop.ended is None:
            return False
        self.stats.aborted = f"plant {self.loop.ended}"
        self._event(step, "plant", self.stats.aborted)
        return True

    def abort_report(self, why: str, wall: float = 0.0) -> dict:
        """issue 11: the report of a run the link ended (the device died): a failed check, not bad input."""
        self.stats.aborted = why
        self._event(self.stats.steps, "abort", why)
        return self.report(wall)

    # -- report -------------------------------------------------------------------
    def failures(self) -> list[str]:
        st = self.stats
        out = []
        for count, what in [(st.ref_violations, "torque(s) outside the reference tolerance"),
                            (st.bit_mismatches, "bit mismatch(es) against the cffi law"),
                            (st.no_reply, "step(s) without a reply"),
                            (st.stale_seq, "stale/unexpected sequence number(s)"),
                            (st.late, "late reply(ies)"),
                            (st.missed_deadlines if self.opt.realtime and self.opt.max_missed is not None
                             and st.missed_deadlines > self.opt.max_missed else 0,
                             f"missed deadline(s) (more than --max-missed {self.opt.max_missed})"),
                            (st.bad_frames, "malformed frame(s)"),
                            (st.fault_steps, "step(s) with a device fault")]:
            if count:
                out.append(f"{count} {what}")
        if st.faults_seen and not st.fault_steps:
            out.append("device reported fault(s) in STATUS: " + ", ".join(sorted(st.faults_seen)))
        if st.aborted:
            out.append("aborted: " + st.aborted)
        return out

    def report(self, wall: float) -> dict:
        st = self.stats
        lat = sorted(st.latencies)

        def pct(p):
            if not lat:
                return None
            i = min(len(lat) - 1, max(0, int(math.ceil(p / 100.0 * len(lat))) - 1))
            return round(lat[i] * 1e3, 4)

        fails = self.failures()
        cffi_on = self.law.claw is not None and self.opt.check_cffi
        link_stats = self.link.stats() if hasattr(self.link, "stats") else {}
        return {
            "pass": not fails,
            "failures": fails,
            "scenario": self.scenario.name,
            "link": self.link.spec,
            "can_fd": self.fd,
            "mode": "realtime" if self.opt.realtime else "lockstep",
            "control_hz": self.cfg.rate.control_hz,
            "steps": st.steps,
            "replies": st.replies,
            "qformats": self.law.qformats,
            "qformats_source": self.law.source,
            "reference_check": {
                "tolerance": self.opt.tolerance, "tolerance_source": self.opt.tolerance_source,
                "max_abs_err": st.max_abs_err, "mean_abs_err": (st.sum_abs_err / st.n_err) if st.n_err else None,
                "checked": st.n_err, "violations": st.ref_violations},
            "cffi_check": {"enabled": cffi_on, "reason": "" if cffi_on else (self.opt.cffi_reason or "disabled"),
                           "checked": st.bit_checked, "bit_mismatches": st.bit_mismatches},
            "latency_ms": {"p50": pct(50), "p99": pct(99), "max": pct(100),
                           "mean": round(sum(lat) / len(lat) * 1e3, 4) if lat else None},
            "deadline_ms": self.deadline * 1e3 if math.isfinite(self.deadline) else None,
            "late_replies": st.late,
            "missed_deadlines": st.missed_deadlines,
            "no_reply": st.no_reply,
            "stale_seq": st.stale_seq,
            "bad_frames": st.bad_frames,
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
    lines = [
        f"hil run {rep['scenario']} over {rep['link']} ({rep['mode']}, {rep['steps']} steps, "
        f"{rep['steps_per_s']} steps/s): {'PASS' if rep['pass'] else 'FAIL'}",
        f"  reference: max |dtau| {rc['max_abs_err']:.3g} N*m, mean "
        f"{(rc['mean_abs_err'] or 0):.3g}, tolerance {rc['tolerance']:.3g} ({rc['tolerance_source']}), "
        f"{rc['violations']} violation(s)",
        (f"  cffi law: {cc['checked']} checked, {cc['bit_mismatches']} bit mismatch(es)" if cc["enabled"]
         else f"  cffi law: NOT CHECKED ({cc['reason']})"),
        f"  latency ms p50 {lat['p50']} p99 {lat['p99']} max {lat['max']}; late {rep['late_replies']}, "
        f"missed deadlines {rep['missed_deadlines']}, no reply {rep['no_reply']}, stale seq {rep['stale_seq']}, "
        f"bad frames {rep['bad_frames']}, faults {rep['faults_seen'] or 'none'}",
    ]
    for f in rep["failures"]:
        lines.append(f"  FAIL: {f}")
    for e in rep["events"][:10]:
        lines.append(f"  step {e['step']}: {e['kind']}: {e['detail']}")
    if rep["events_total"] > 10:
        lines.append(f"  ... {rep['events_total'] - 10} more event(s) (see --json)")
    return lines


def plot_run(runner: Runner, out_dir: str | Path) -> list[Path]:
    """theta, device vs reference torque, |dtau| and latency per step (needs keep_trace)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    rows = np.array(runner.trace_rows, dtype=float).reshape(-1, 6)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t = rows[:, 0]
    fig, ax = plt.subplots(4, 1, figsize=(8, 9), sharex=True)
    ax[0].plot(t, rows[:, 2])
    ax[0].set_ylabel("theta [rad]")
    ax[1].plot(t, rows[:, 3], label="device")
    ax[1].plot(t, rows[:, 4], "--", label="float reference")
    ax[1].set_ylabel("tau [N m]")
    ax[1].legend()
    ax[2].semilogy(t, np.maximum(np.abs(rows[:, 3] - rows[:, 4]), 1e-12))
    ax[2].axhline(runner.opt.tolerance, color="r", lw=0.8)
    ax[2].set_ylabel("|dtau| [N m]")
    ax[3].plot(t, rows[:, 5] * 1e3, ".", ms=2)
    if math.isfinite(runner.deadline):
        ax[3].axhline(runner.deadline * 1e3, color="r", lw=0.8)
    ax[3].set_ylabel("latency [ms]")
    ax[3].set_xlabel("t [s]")
    fig.suptitle(f"hil run {runner.scenario.name} over {runner.link.spec}")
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

    def update(self, done: int, st: Stats) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if now < self.next_at:
            return
        self.next_at = now + 0.2
        rate = done / (now - self.t0)
        bad = st.ref_violations + st.bit_mismatches + st.no_reply + st.stale_seq + st.late + st.fault_steps
        sys.stderr.write(f"\r{self.label}: {done}/{self.total} steps ({100.0 * done / self.total:5.1f}%), "
                         f"{rate:,.0f} steps/s, {bad} problem(s)   ")
        sys.stderr.flush()
        self.shown = True

    def done(self) -> None:
        if self.shown:
            sys.stderr.write("\n")
            sys.stderr.flush()
