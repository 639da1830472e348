"""What happened at every step of a HIL run, as preallocated numpy arrays.

The compiled engine (hil/engine) and the Python loop (hil/runner.py) both fill a Trace;
the checks and the report are computed from it afterwards, on whole arrays, so the loop
itself does nothing but run. The per-step inputs that do not depend on the plant state
(reference, noise, disturbance) are computed here exactly as host.sim.ClosedLoop does.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from host import signals
from host.sim import TRACE_COLUMNS


@dataclass
class Trace:
    n: int                      # steps allocated
    substeps: int
    inputs_ref: np.ndarray      # (n, 3) x_d, xdot_d, xddot_d
    noise: np.ndarray           # (n,) theta measurement noise
    dist: np.ndarray            # (n, substeps) disturbance torque per RK4 substep
    state: np.ndarray = None    # (n, 4) true state at the step's start
    phys: np.ndarray = None     # (n, 9) physical law inputs (theta with noise), host/signals.py order
    raw: np.ndarray = None      # (n, 9) int32 on the wire
    tau_raw: np.ndarray = None  # (n,) int32 of TORQUE(seq)
    flags: np.ndarray = None
    fault: np.ndarray = None
    got: np.ndarray = None      # (n,) 1 = TORQUE(seq) arrived
    applied: np.ndarray = None  # (n,) torque held on the plant (after saturation)
    t_sched: np.ndarray = None  # (n,) s since start: period start (real time) or send time
    t_send: np.ndarray = None
    t_rx: np.ndarray = None     # NaN: no reply
    steps: int = 0              # steps that ran
    events: list = field(default_factory=list)   # (step, kind, a, b, t) as engine_api.h EV_*
    events_total: int = 0
    frames: list | None = None  # (t, id, data, rx) when traffic is logged
    counts: dict = field(default_factory=dict)
    aborted: str = ""
    t0: float = 0.0             # CLOCK_MONOTONIC of t = 0
    engine: str = "python"

    @classmethod
    def prepare(cls, scenario, n: int) -> "Trace":
        cfg = scenario.config
        dt, sub = cfg.rate.control_dt, cfg.rate.substeps
        h = dt / sub
        rng = np.random.default_rng(scenario.noise_seed)
        full = scenario.n_steps
        noise = rng.normal(0.0, scenario.noise_std, full)[:n] if scenario.noise_std > 0 else np.zeros(n)
        ref = np.array([scenario.reference(k * dt) for k in range(n)], dtype=float).reshape(n, 3)
        dist = np.empty((n, sub))
        for k in range(n):
            t0 = k * dt
            for j in range(sub):
                dist[k, j] = scenario.disturbance(t0 if j == 0 else t0 + j * h)
        tr = cls(n=n, substeps=sub, inputs_ref=ref, noise=np.ascontiguousarray(noise, dtype=float), dist=dist)
        tr.state = np.zeros((n, 4))
        tr.phys = np.zeros((n, len(signals.NAMES)))
        tr.raw = np.zeros((n, len(signals.NAMES)), dtype=np.int32)
        tr.tau_raw = np.zeros(n, dtype=np.int32)
        tr.flags = np.zeros(n, dtype=np.uint8)
        tr.fault = np.zeros(n, dtype=np.uint8)
        tr.got = np.zeros(n, dtype=np.uint8)
        tr.applied = np.zeros(n)
        tr.t_sched = np.full(n, np.nan)
        tr.t_send = np.full(n, np.nan)
        tr.t_rx = np.full(n, np.nan)
        return tr

    def latency(self) -> np.ndarray:
        """Reply latency per step (s), NaN without a reply."""
        m = self.steps
        return self.t_rx[:m] - self.t_send[:m]

    def columns(self, scenario) -> dict[str, np.ndarray]:
        """The steps that ran in host.sim.TRACE_COLUMNS form (for host.plots and metrics)."""
        from host.model import Coeffs, make_theta_s

        m = self.steps
        ths = make_theta_s(Coeffs.of(scenario.config.plant))
        phi = self.phys[:m, 7]
        cols = {
            "t": np.arange(m) * scenario.config.rate.control_dt,
            "x": self.state[:m, 0], "xdot": self.state[:m, 1], "theta": self.state[:m, 2],
            "thetadot": self.state[:m, 3], "theta_meas": self.phys[:m, 2],
            "x_d": self.phys[:m, 4], "xdot_d": self.phys[:m, 5], "xddot_d": self.phys[:m, 6],
            "theta_d": np.array([ths(float(p)) for p in phi]), "phi": phi,
            "tau": self.applied[:m], "tau_dist": self.dist[:m, 0],
        }
        return {k: cols[k] for k in TRACE_COLUMNS}
