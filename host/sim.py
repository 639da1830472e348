"""Closed-loop simulation: RK4 plant, controller sampled and held (ZOH) at the control rate.

``ClosedLoop`` is the one loop every user drives: ``simulate`` with the float controller,
the C law through cffi, and the HIL runner with a device's torques. Each control period:
``observe()`` gives what the controller is fed (theta with measurement noise, references,
the slope under the robot), ``advance(tau)`` holds tau + disturbance over the period.

``simulate_batch`` runs many variants at once as numpy arrays (parameter spread, seeds).
"""
from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, replace
from typing import Callable, NamedTuple

import numpy as np

from host.controller import make_controller, make_law
from host.model import ARRAY, Coeffs, make_accel, make_theta_s

TRACE_COLUMNS = ("t", "x", "xdot", "theta", "thetadot", "theta_meas", "x_d", "xdot_d", "xddot_d",
                 "theta_d", "phi", "tau", "tau_dist")


def rk4(accel, phi_of, x, xd, th, thd, u, h):
    """One classic RK4 step (scalars or arrays); the slope is looked up where each stage puts the robot."""
    a1, b1 = accel(xd, th, thd, phi_of(x), u)
    x2, xd2, th2, thd2 = x + 0.5 * h * xd, xd + 0.5 * h * a1, th + 0.5 * h * thd, thd + 0.5 * h * b1
    a2, b2 = accel(xd2, th2, thd2, phi_of(x2), u)
    x3, xd3, th3, thd3 = x + 0.5 * h * xd2, xd + 0.5 * h * a2, th + 0.5 * h * thd2, thd + 0.5 * h * b2
    a3, b3 = accel(xd3, th3, thd3, phi_of(x3), u)
    x4, xd4, th4, thd4 = x + h * xd3, xd + h * a3, th + h * thd3, thd + h * b3
    a4, b4 = accel(xd4, th4, thd4, phi_of(x4), u)
    h6 = h / 6.0
    return (x + h6 * (xd + 2 * xd2 + 2 * xd3 + xd4), xd + h6 * (a1 + 2 * a2 + 2 * a3 + a4),
            th + h6 * (thd + 2 * thd2 + 2 * thd3 + thd4), thd + h6 * (b1 + 2 * b2 + 2 * b3 + b4))


class PlantLeftDomain(Exception):
    """The simulated robot fell (|theta + phi| reached pi/2: it lies on the slope, where the
    model ends) or its state stopped being finite. Not bad input: a result. ``trace`` holds
    the steps up to it."""

    def __init__(self, message: str, t: float, step: int, trace: dict | None = None):
        super().__init__(message)
        self.t, self.step, self.trace = t, step, trace


def domain_check(state, phi: float, t: float) -> str | None:
    """Why the plant left the model's domain at t, or None while it is inside."""
    if not all(math.isfinite(v) for v in state):
        return f"diverged at t = {t:.4f} s (non-finite state x, xdot, theta, thetadot = {', '.join(f'{v:g}' for v in state)})"
    psi = state[2] + phi
    if abs(psi) >= math.pi / 2:
        return f"fell at t = {t:.4f} s (|theta + phi| = {abs(psi):.3g} rad reached pi/2: the robot lies on the slope)"
    return None


class Observation(NamedTuple):
    t: float
    x: float
    xdot: float
    theta: float       # what the controller is fed: the measured tilt
    thetadot: float
    theta_true: float
    x_d: float
    xdot_d: float
    xddot_d: float
    theta_d: float
    phi: float
    phi_ahead: float   # slope at x + law.preview * xdot_d (law.preview > 0), else phi

    def law_inputs(self) -> tuple[float, ...]:
        """Arguments of Controller.torque / the C law, in the signal contract's order (host/signals.py)."""
        return (self.x, self.xdot, self.theta, self.thetadot, self.x_d, self.xdot_d, self.xddot_d, self.phi,
                self.phi_ahead)


class ClosedLoop:
    def __init__(self, scenario, torque_limit: float | None = None, plant=None, friction: str | None = None) -> None:
        """``plant``/``friction``: the simulated robot differs from the configuration's (the
        controller keeps the nominal model): robustness campaigns (host/campaign.py)."""
        self.scenario = scenario
        cfg = scenario.config
        self.k = Coeffs.of(plant if plant is not None else cfg.plant)
        self.accel = make_accel(self.k, friction or scenario.friction)
        self.theta_s = make_theta_s(self.k)
        self.preview = cfg.law.preview
        self.dt_c = cfg.rate.control_dt
        self.sub = cfg.rate.substeps
        self.h = self.dt_c / self.sub
        self.n_steps = scenario.n_steps
        self.limit = torque_limit             # motor saturation applied to what the device commands
        rng = np.random.default_rng(scenario.noise_seed)
        noise = rng.normal(0.0, scenario.noise_std, self.n_steps) if scenario.noise_std > 0 else np.zeros(self.n_steps)
        self.noise = noise.tolist()
        self.state = list(scenario.initial)
        self.step = 0
        self._rows: list[tuple] = []
        self._obs: Observation | None = None
        self.ended: str | None = None         # "fell at t = ..." / "diverged at t = ...": the run stops

    @property
    def done(self) -> bool:
        return self.step >= self.n_steps or self.ended is not None

    def observe(self) -> Observation:
        sc = self.scenario
        t = self.step * self.dt_c
        x, xd, th, thd = self.state
        phi = sc.terrain.phi(x)
        x_d, xd_d, xdd_d = sc.reference(t)
        ahead = sc.terrain.phi(x + self.preview * xd_d) if self.preview > 0 else phi
        self._obs = Observation(t, x, xd, th + self.noise[self.step], thd, th, x_d, xd_d, xdd_d,
                                self.theta_s(phi), phi, ahead)
        return self._obs

    def advance(self, tau: float) -> None:
        """Hold the commanded torque for one control period (RK4 substeps), log the row."""
        obs = self._obs if self._obs is not None and self._obs.t == self.step * self.dt_c else self.observe()
        self._obs = None
        tau = float(tau)
        if self.limit is not None:
            tau = min(max(tau, -self.limit), self.limit)
        accel, phi_of, dist = self.accel, self.scenario.terrain.phi, self.scenario.disturbance
        h = self.h
        x, xd, th, thd = self.state
        t0 = obs.t
        d0 = dist(t0)
        try:
            for j in range(self.sub):
                u = tau + (d0 if j == 0 else dist(t0 + j * h))
                x, xd, th, thd = rk4(accel, phi_of, x, xd, th, thd, u, h)
        except (ValueError, OverflowError, ZeroDivisionError):   # math.cos(inf) and friends
            x = xd = th = thd = math.nan
        self._rows.append((t0, obs.x, obs.xdot, obs.theta_true, obs.thetadot, obs.theta, obs.x_d, obs.xdot_d,
                           obs.xddot_d, obs.theta_d, obs.phi, tau, d0))
        self.state = [x, xd, th, thd]
        self.step += 1
        self.ended = domain_check(self.state, phi_of(x) if math.isfinite(x) else 0.0, self.step * self.dt_c)

    def trace(self) -> dict[str, np.ndarray]:
        """One row per control step: the inputs the controller saw and the torque it commanded."""
        arr = np.array(self._rows, dtype=float).reshape(-1, len(TRACE_COLUMNS))
        return {name: arr[:, i] for i, name in enumerate(TRACE_COLUMNS)}


class Progress:
    """One self-updating stderr line for long runs (silent when stderr is not a terminal)."""

    def __init__(self, total: int, label: str, enabled: bool | None = None) -> None:
        self.total, self.label = total, label
        self.enabled = sys.stderr.isatty() if enabled is None else enabled
        self.next_at = 0.0

    def update(self, done: int) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if now >= self.next_at or done == self.total:
            self.next_at = now + 0.2
            sys.stderr.write(f"\r{self.label}: {100.0 * done / self.total:5.1f}% ({done}/{self.total} steps)")
            if done == self.total:
                sys.stderr.write("\n")
            sys.stderr.flush()


def run_loop(loop: ClosedLoop, torque: Callable[[Observation], float], progress: bool | None = False) -> dict[str, np.ndarray]:
    """Drive a ClosedLoop with any torque source (float law, C law, device)."""
    bar = Progress(loop.n_steps, loop.scenario.name, progress)
    every = max(1, loop.n_steps // 200)
    while not loop.done:
        loop.advance(torque(loop.observe()))
        if loop.step % every == 0:
            bar.update(loop.step)
    if loop.ended:
        raise PlantLeftDomain(loop.ended, loop.step * loop.dt_c, loop.step, loop.trace())
    return loop.trace()


def simulate(scenario, controller: str = "tss", progress: bool | None = False) -> dict[str, np.ndarray]:
    """The scenario with the float64 reference controller in the loop."""
    law = make_controller(scenario.config, controller).scalar
    return run_loop(ClosedLoop(scenario), lambda o: law(*o.law_inputs()), progress)


def paper_law_beside(scenario) -> dict[str, dict]:
    """{"paper gains": trace} of the scenario with the paper's configuration, for plots of a
    scenario whose configuration has [law] options (the variant beside the paper law); {}
    otherwise or when the paper law lets the robot fall."""
    if not scenario.config.law.enabled:
        return {}
    from host.config import load_config

    try:
        return {"paper gains": simulate(replace(scenario, config=load_config()))}
    except PlantLeftDomain:
        return {}


# ---------------------------------------------------------------------------------------
# Batch engine: N variants as numpy arrays, same equations (lib = ARRAY).

@dataclass(frozen=True)
class BatchResult:
    t: np.ndarray          # (n_steps,)
    x: np.ndarray          # (n_steps, N)
    theta: np.ndarray
    tau: np.ndarray


def simulate_batch(scenario, n: int, controller: str = "tss", spread: float = 0.0, seed: int = 0,
                   noise_seeds: np.ndarray | None = None) -> BatchResult:
    """Run ``n`` variants at once: plant parameters scaled by 1 + U(-spread, spread) each
    (the controller keeps the nominal model), and per-variant noise seeds."""
    cfg = scenario.config
    rng = np.random.default_rng(seed)
    plant = cfg.plant
    if spread > 0:
        scale = {f: 1.0 + rng.uniform(-spread, spread, n) for f in ("m_w", "m_p", "i_w", "i_p", "l", "c_f")}
        plant = replace(plant, **{f: getattr(plant, f) * s for f, s in scale.items()})
    k = Coeffs.of(plant)
    accel = make_accel(k, scenario.friction, ARRAY)
    law = make_law(cfg, controller, ARRAY)
    n_steps, sub = scenario.n_steps, cfg.rate.substeps
    dt_c = cfg.rate.control_dt
    h = dt_c / sub
    if scenario.noise_std > 0:
        seeds = noise_seeds if noise_seeds is not None else np.arange(n) + scenario.noise_seed
        noise = np.stack([np.random.default_rng(int(s)).normal(0.0, scenario.noise_std, n_steps) for s in seeds], axis=1)
    else:
        noise = np.zeros((n_steps, n))
    x, xd, th, thd = (np.full(n, v, dtype=float) for v in scenario.initial)
    out_x, out_th, out_tau = (np.empty((n_steps, n)) for _ in range(3))
    phi_of = scenario.terrain.phi_array
    for i in range(n_steps):
        t = i * dt_c
        phi = phi_of(x)
        x_d, xd_d, xdd_d = scenario.reference(t)
        ahead = phi_of(x + cfg.law.preview * xd_d) if cfg.law.preview > 0 else phi
        tau = law(x, xd, th + noise[i], thd, x_d, xd_d, xdd_d, phi, ahead)
        out_x[i], out_th[i], out_tau[i] = x, th, tau
        for j in range(sub):
            u = tau + scenario.disturbance(t + j * h)
            x, xd, th, thd = rk4(accel, phi_of, x, xd, th, thd, u, h)
    return BatchResult(t=np.arange(n_steps) * dt_c, x=out_x, theta=out_th, tau=out_tau)
