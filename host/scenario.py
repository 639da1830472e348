"""Scenarios as data: TOML files in host/scenarios/, loaded and validated here."""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from host.config import CONFIG_DIR, Config, load_config
from host.errors import UserError, warn
from host.model import FRICTION_MODES, equilibrium
from host.reference import Step, VelocityProfile
from host.terrain import Terrain, from_segments

SCENARIO_DIR = Path(__file__).parent / "scenarios"
#: Memory/duration guard: the trace keeps ~0.5 kB per control step (one row of 13 floats plus the
#: noise sample), so 2,000,000 steps (2,000 s at 1 kHz; paper-terrain is 131,000) is ~1 GB.
MAX_STEPS = 2_000_000


@dataclass(frozen=True)
class Pulse:
    t_start: float
    t_end: float
    torque: float


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    config: Config
    duration: float
    friction: str
    initial: tuple[float, float, float, float]    # x, xdot, theta, thetadot
    terrain: Terrain
    reference: Any                                # Step | VelocityProfile
    disturbances: tuple[Pulse, ...] = ()
    noise_std: float = 0.0
    noise_seed: int = 0
    metrics: str = "stabilize"
    source: str = ""
    extra: dict = field(default_factory=dict)

    @property
    def n_steps(self) -> int:
        return int(round(self.duration * self.config.rate.control_hz))

    def disturbance(self, t: float) -> float:
        return sum(p.torque for p in self.disturbances if p.t_start <= t < p.t_end)


def available() -> list[str]:
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def _table(raw: dict, key: str, where: str) -> dict:
    v = raw.get(key)
    if not isinstance(v, dict):
        raise UserError(f"{where}{key}: missing table")
    return v


def _num(tab: dict, key: str, where: str, default: float | None = None) -> float:
    if key not in tab:
        if default is None:
            raise UserError(f"{where}{key}: missing")
        return default
    v = tab[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise UserError(f"{where}{key}: must be a finite number, got {v!r}")
    return float(v)


def _check_keys(tab: dict, allowed: set[str], where: str) -> None:
    for k in tab:
        if k not in allowed:
            raise UserError(f"{where}{k}: unknown field (known: {', '.join(sorted(allowed))})")


def load_scenario(name_or_path: str | Path, config: Config | None = None) -> Scenario:
    """By name (a file in host/scenarios/) or by path; ``config`` overrides the file's."""
    p = Path(name_or_path)
    if p.suffix != ".toml":
        p = SCENARIO_DIR / f"{name_or_path}.toml"
        if not p.exists():
            raise UserError(f"scenario {name_or_path!r}: not found (available: {', '.join(available())})")
    try:
        raw = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise UserError(f"scenario file {p}: not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"scenario file {p}: not valid TOML ({exc})") from None
    return from_mapping(raw, name=p.stem, source=str(p), config=config)


def from_mapping(raw: dict, name: str, source: str = "", config: Config | None = None) -> Scenario:
    w = f"{name}: "
    _check_keys(raw, {"description", "config", "duration", "friction", "initial", "terrain", "reference",
                      "disturbance", "noise", "metrics"}, w)
    if config is None:
        cname = raw.get("config", "paper")
        cpath = Path(cname) if str(cname).endswith(".toml") else CONFIG_DIR / f"{cname}.toml"
        config = load_config(cpath)
    friction = raw.get("friction", "dissipative")
    if friction not in FRICTION_MODES:
        raise UserError(f"{w}friction: must be one of {', '.join(FRICTION_MODES)}, got {friction!r}")
    ini = _table(raw, "initial", w)
    _check_keys(ini, {"x", "xdot", "theta", "thetadot"}, f"{w}initial.")
    initial = tuple(_num(ini, k, f"{w}initial.", 0.0) for k in ("x", "xdot", "theta", "thetadot"))
    ter = _table(raw, "terrain", w)
    _check_keys(ter, {"segments"}, f"{w}terrain.")
    terrain = from_segments(ter.get("segments", []), where=f"{w}terrain.segments")
    for phi in terrain.slopes:
        equilibrium(config.plant, phi)          # a clear error for a slope with no equilibrium
        if abs(phi) > config.envelope.phi:
            raise UserError(
                f"{w}terrain.segments: slope {math.degrees(phi):.2f} deg is outside the envelope "
                f"(envelope.phi = {math.degrees(config.envelope.phi):.2f} deg)"
            )
    ref = _table(raw, "reference", w)
    kind = ref.get("kind")
    if kind == "step":
        _check_keys(ref, {"kind", "x"}, f"{w}reference.")
        reference: Any = Step(_num(ref, "x", f"{w}reference."))
    elif kind == "velocity":
        _check_keys(ref, {"kind", "v_max", "t_start", "ramp", "distance", "rest"}, f"{w}reference.")
        reference = VelocityProfile(*(_num(ref, k, f"{w}reference.") for k in ("v_max", "t_start", "ramp", "distance", "rest")))
    else:
        raise UserError(f"{w}reference.kind: must be 'step' or 'velocity', got {kind!r}")
    duration = raw.get("duration", reference.duration_hint)
    if duration is None:
        raise UserError(f"{w}duration: missing (a step reference has no natural end)")
    duration = _num({"duration": duration}, "duration", w)
    if duration <= 0:
        raise UserError(f"{w}duration: must be positive, got {duration:g}")
    pulses = []
    dist = raw.get("disturbance", [])
    if not isinstance(dist, list):
        raise UserError(f"{w}disturbance: must be an array of tables ([[disturbance]])")
    for i, d in enumerate(dist):
        dw = f"{w}disturbance[{i}]."
        _check_keys(d, {"t_start", "t_end", "torque"}, dw)
        pl = Pulse(_num(d, "t_start", dw), _num(d, "t_end", dw), _num(d, "torque", dw))
        if pl.t_end <= pl.t_start:
            raise UserError(f"{dw}t_end: must be after t_start")
        pulses.append(pl)
    noise = raw.get("noise", {})
    _check_keys(noise, {"theta_std", "seed"}, f"{w}noise.")
    std = _num(noise, "theta_std", f"{w}noise.", 0.0)
    if std < 0:
        raise UserError(f"{w}noise.theta_std: must be non-negative, got {std:g}")
    seed = noise.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise UserError(f"{w}noise.seed: must be a non-negative integer, got {seed!r}")
    met = raw.get("metrics", {}).get("kind", "stabilize")
    if met not in ("stabilize", "terrain"):
        raise UserError(f"{w}metrics.kind: must be 'stabilize' or 'terrain', got {met!r}")
    sc = Scenario(name=name, description=str(raw.get("description", "")), config=config, duration=duration,
                  friction=friction, initial=initial, terrain=terrain, reference=reference,
                  disturbances=tuple(pulses), noise_std=std, noise_seed=seed, metrics=met, source=source)
    _semantic(sc, w)
    return sc


def _semantic(sc: Scenario, w: str) -> None:
    """Values that are well-formed but outside what the configuration's envelope allows."""
    cfg = sc.config
    e, hz = cfg.envelope, cfg.rate.control_hz
    duration_steps = sc.duration * hz
    if duration_steps > MAX_STEPS:
        raise UserError(f"{w}duration: {sc.duration:g} s is {duration_steps:,.0f} control steps at {hz:g} Hz; the "
                        f"limit is {MAX_STEPS:,} (about 0.5 kB of trace per step)")
    if round(duration_steps) < 1:
        raise UserError(f"{w}duration: {sc.duration:g} s is shorter than one control period ({1 / hz:g} s)")
    bounds = {"x": e.x, "xdot": e.xdot, "theta": e.theta, "thetadot": e.thetadot}
    for key, v in zip(("x", "xdot", "theta", "thetadot"), sc.initial):
        if abs(v) >= bounds[key]:
            what = " (the fall angle: the robot starts fallen)" if key == "theta" else ""
            raise UserError(f"{w}initial.{key}: |{v:g}| is beyond envelope.{key} = {bounds[key]:g}{what}")
    ref = sc.reference
    if isinstance(ref, Step):
        if abs(ref.x) > e.x:
            raise UserError(f"{w}reference.x: |{ref.x:g}| m is beyond envelope.x = {e.x:g} m")
        if abs(ref.x - sc.initial[0]) > e.x_err:
            warn(f"{w}reference.x: the first |x - x_d| = {abs(ref.x - sc.initial[0]):g} m exceeds envelope.x_err = "
                 f"{e.x_err:g} m: the firmware answers ENVELOPE (zero torque) from the first step")
    else:
        if ref.v_max > e.xdot:
            raise UserError(f"{w}reference.v_max: {ref.v_max:g} m/s is beyond envelope.xdot = {e.xdot:g} m/s")
        if ref.v_max / ref.ramp > e.xddot_d:
            raise UserError(f"{w}reference.ramp: v_max / ramp = {ref.v_max / ref.ramp:g} m/s^2 is beyond "
                            f"envelope.xddot_d = {e.xddot_d:g} m/s^2")
        if abs(sc.initial[0]) + ref.distance > e.x:
            raise UserError(f"{w}reference.distance: {ref.distance:g} m from x = {sc.initial[0]:g} m leaves "
                            f"envelope.x = {e.x:g} m")
    lim = cfg.limits.torque
    for i, p in enumerate(sc.disturbances):
        if p.t_start < 0:
            raise UserError(f"{w}disturbance[{i}].t_start: must be >= 0, got {p.t_start:g}")
        if p.t_start >= sc.duration:
            warn(f"{w}disturbance[{i}].t_start: {p.t_start:g} s is after the end ({sc.duration:g} s): never applied")
        if abs(p.torque) > 10 * lim:
            warn(f"{w}disturbance[{i}].torque: {p.torque:g} N m is more than 10x limits.torque ({lim:g} N m): "
                 f"the robot will most likely fall")
    if sc.noise_std > 0.1 * e.theta:
        warn(f"{w}noise.theta_std: {sc.noise_std:g} rad is more than a tenth of envelope.theta ({e.theta:g} rad)")
