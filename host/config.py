"""Load and validate the configuration (plant, gains, rate, limits, envelope).

One TOML file is the single source of truth for the law; see ``host/config/paper.toml``.
Every problem raises :class:`ConfigError` whose message starts with the dotted field name,
so a user sees one line such as ``controller.p1: must be a positive odd integer, got 8``.
"""
from __future__ import annotations

import dataclasses
import hashlib
import math
import tomllib
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Mapping

from host.errors import ConfigError, warn

CONFIG_DIR = Path(__file__).parent / "config"
DEFAULT_CONFIG = CONFIG_DIR / "paper.toml"


@dataclass(frozen=True)
class Plant:
    m_w: float
    m_p: float
    i_w: float
    i_p: float
    r: float
    l: float
    g: float
    c_f: float


@dataclass(frozen=True)
class Gains:
    alpha1: float
    alpha2: float
    beta1: float
    beta2: float
    p1: int
    q1: int
    p2: int
    q2: int
    k1: float
    k2: float
    eta: float
    epsilon: float
    switching: str = "tanh"
    e_floor: float = 1e-4


@dataclass(frozen=True)
class Rate:
    control_hz: float
    plant_dt: float

    @property
    def control_dt(self) -> float:
        return 1.0 / self.control_hz

    @property
    def substeps(self) -> int:
        return int(round(self.control_dt / self.plant_dt))


@dataclass(frozen=True)
class Limits:
    torque: float
    timeout_ms: float = 20.0


@dataclass(frozen=True)
class Envelope:
    x: float
    x_err: float
    xdot: float
    xddot_d: float
    theta: float
    thetadot: float
    phi: float


@dataclass(frozen=True)
class Codegen:
    """Optional [codegen] section: tau_error (N m) makes `codegen generate` synthesise the
    cheapest fixed-point law proven to meet it (codegen/synth.py); absent: the default plan."""
    tau_error: float | None = None


@dataclass(frozen=True)
class Law:
    """Optional [law] section: structure beyond the paper (docs/robust-law.md). Every default
    is "off": a configuration without the section is the paper's law, bit for bit."""
    boundary: float = 1.0            # Phi in tanh(S / Phi); 1 = eq. (33) as printed
    observer_gain: float = 0.0       # L of the torque-channel disturbance observer, N m s/m; 0 = off
    observer_limit: float = 3.0      # N m, |d_hat| is clamped here (the range the C law is sized for)
    theta_d_bandwidth: float = 0.0   # rad/s, critically damped filter of theta_s(phi) -> theta_d, dots; 0 = off
    preview: float = 0.0             # s, theta_d from the slope at x + preview * xdot_d; 0 = off
    tilt_observer_gain: float = 0.0  # L2 of the tilt-channel torque observer, N m s/rad; 0 = off (needs observer_gain)
    tilt_offset_limit: float = 0.1   # N m, |d_hat2 - d_hat1| is clamped here (the equilibrium mismatch is ~0.05)
    tilt_gain: float = 0.0           # kappa, rad/(N m): theta_d += kappa (d_hat2 - d_hat1)

    @property
    def enabled(self) -> bool:
        return self != Law()


@dataclass(frozen=True)
class Config:
    plant: Plant
    controller: Gains
    rate: Rate
    limits: Limits
    envelope: Envelope
    source: str = "<built-in>"
    codegen: Codegen = Codegen()
    law: Law = Law()

    def replace(self, **sections: Any) -> "Config":
        """A copy with whole sections or single fields replaced: replace(controller={"beta1": 0})."""
        new = {}
        for name, value in sections.items():
            old = getattr(self, name)
            if isinstance(value, Mapping):
                value = dataclasses.replace(old, **value)
            new[name] = value
        cfg = dataclasses.replace(self, **new)
        validate(cfg)
        return cfg

    def as_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d.pop("source")
        if self.codegen == Codegen():
            d.pop("codegen")      # the default: digests of configurations without it unchanged
        if not self.law.enabled:
            d.pop("law")          # likewise: the paper configuration's digest stays what it was
        return d

    def digest(self) -> str:
        """SHA-256 of the canonical content (not of the file's bytes): stamps generated code."""
        canon = repr(sorted((k, sorted(v.items())) for k, v in self.as_dict().items()))
        return hashlib.sha256(canon.encode()).hexdigest()


_SECTIONS = {"plant": Plant, "controller": Gains, "rate": Rate, "limits": Limits, "envelope": Envelope}


def _build(section: str, cls: type, raw: Any) -> Any:
    if not isinstance(raw, Mapping):
        raise ConfigError(f"{section}: must be a table, got {type(raw).__name__}")
    known = {f.name: f for f in fields(cls)}
    for key in raw:
        if key not in known:
            raise ConfigError(f"{section}.{key}: unknown field (known: {', '.join(known)})")
    values = {}
    for name, f in known.items():
        if name not in raw:
            if f.default is not dataclasses.MISSING:
                continue
            raise ConfigError(f"{section}.{name}: missing")
        v = raw[name]
        want = f.type if isinstance(f.type, str) else f.type.__name__
        if want == "str":
            if not isinstance(v, str):
                raise ConfigError(f"{section}.{name}: must be a string, got {v!r}")
        elif want == "int":
            if isinstance(v, bool) or not isinstance(v, int):
                raise ConfigError(f"{section}.{name}: must be an integer, got {v!r}")
        else:
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ConfigError(f"{section}.{name}: must be a number, got {v!r}")
            v = float(v)
            if not math.isfinite(v):
                raise ConfigError(f"{section}.{name}: must be finite, got {v!r}")
        values[name] = v
    return cls(**values)


def _codegen(raw: Any) -> Codegen:
    if not isinstance(raw, Mapping):
        raise ConfigError(f"codegen: must be a table, got {type(raw).__name__}")
    for key in raw:
        if key != "tau_error":
            raise ConfigError(f"codegen.{key}: unknown field (known: tau_error)")
    v = raw.get("tau_error")
    if v is None:
        return Codegen()
    return Codegen(tau_error=check_tau_error(v, "codegen.tau_error"))


def check_tau_error(v: Any, what: str = "--tau-error") -> float:
    """A torque error budget: a finite number in (0, 100] N m."""
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not 0 < v <= 100:
        raise ConfigError(f"{what}: must be a number in (0, 100] N m, got {v!r}")
    return float(v)


def from_mapping(raw: Mapping[str, Any], source: str = "<mapping>") -> Config:
    """Build and validate a Config from a parsed TOML document."""
    for key in raw:
        if key not in _SECTIONS and key not in ("codegen", "law"):
            raise ConfigError(f"{key}: unknown section (known: {', '.join(_SECTIONS)}, codegen, law)")
    parts = {}
    for name, cls in _SECTIONS.items():
        if name not in raw:
            raise ConfigError(f"{name}: missing section")
        parts[name] = _build(name, cls, raw[name])
    law = _build("law", Law, raw.get("law", {}))
    cfg = Config(**parts, source=source, codegen=_codegen(raw.get("codegen", {})), law=law)
    validate(cfg)
    return cfg


def load_config(path: str | Path | None = None, overrides: Mapping[str, Mapping[str, Any]] | None = None) -> Config:
    """Read a TOML configuration (default: the paper's) and validate it."""
    path = Path(path) if path is not None else DEFAULT_CONFIG
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"config file {path}: not found") from None
    except OSError as exc:
        raise ConfigError(f"config file {path}: cannot read ({exc.strerror})") from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {path}: not valid TOML ({exc})") from None
    if overrides:
        raw = {k: dict(v) for k, v in raw.items()}
        for sec, vals in overrides.items():
            raw.setdefault(sec, {}).update(vals)
    return from_mapping(raw, source=str(path))


def _positive(section: str, obj: Any, *names: str, allow_zero: bool = False) -> None:
    for n in names:
        v = getattr(obj, n)
        if v < 0 or (v == 0 and not allow_zero):
            raise ConfigError(f"{section}.{n}: must be {'non-negative' if allow_zero else 'positive'}, got {v!r}")


def validate(cfg: Config) -> None:
    """Check every field; the switching-denominator check over the envelope is in host.model."""
    p, c, e = cfg.plant, cfg.controller, cfg.envelope
    _positive("plant", p, "m_w", "m_p", "i_w", "i_p", "r", "l", "g")
    _positive("plant", p, "c_f", allow_zero=True)
    _positive("controller", c, "alpha1", "alpha2", "k1", "k2", "eta", "epsilon", "e_floor")
    # beta = 0 turns the terminal surface into the conventional one (HSMC-SS): allowed.
    _positive("controller", c, "beta1", "beta2", allow_zero=True)
    for n in ("p1", "q1", "p2", "q2"):
        v = getattr(c, n)
        if v <= 0 or v % 2 == 0:
            raise ConfigError(f"controller.{n}: must be a positive odd integer, got {v!r}")
        if v > 99:
            raise ConfigError(f"controller.{n}: must be at most 99 (fixed-point exponent tables), got {v!r}")
    if c.switching not in ("tanh", "sign"):
        raise ConfigError(f"controller.switching: must be 'tanh' or 'sign', got {c.switching!r}")
    _positive("rate", cfg.rate, "control_hz", "plant_dt")
    if cfg.rate.control_hz != round(cfg.rate.control_hz):
        # the firmware ticks at UPRISE_CONTROL_HZ, an integer: a fractional rate would differ
        raise ConfigError(f"rate.control_hz: must be a whole number of Hz, got {cfg.rate.control_hz!r}")
    sub = cfg.rate.control_dt / cfg.rate.plant_dt
    if abs(sub - round(sub)) > 1e-9 or round(sub) < 1:
        raise ConfigError(
            f"rate.plant_dt: the control period {cfg.rate.control_dt:g} s must be a whole multiple of it, got {cfg.rate.plant_dt:g} s"
        )
    _positive("limits", cfg.limits, "torque", "timeout_ms")
    ticks = math.ceil(cfg.limits.timeout_ms * 1e-3 * cfg.rate.control_hz - 1e-9)
    if ticks > 0xFFFFFFFF:
        # the firmware counts ticks in a uint32_t: a larger UPRISE_TIMEOUT_TICKS never fires
        raise ConfigError(f"limits.timeout_ms: at most 2^32 - 1 control periods, got {cfg.limits.timeout_ms!r} ms ({ticks} ticks)")
    _positive("envelope", e, "x", "x_err", "xdot", "xddot_d", "theta", "thetadot", "phi")
    _ranges(cfg)
    if e.theta >= math.pi / 2:
        raise ConfigError(f"envelope.theta: must be below pi/2 (the robot lies on the ground), got {e.theta!r}")
    if e.phi >= math.pi / 2:
        raise ConfigError(f"envelope.phi: must be below pi/2, got {e.phi!r}")
    if cfg.codegen.tau_error is not None:
        check_tau_error(cfg.codegen.tau_error, "codegen.tau_error")
    # Deferred import: host.model depends on this module's dataclasses.
    from host.model import check_envelope

    check_envelope(cfg)
    _law(cfg)


#: largest T * omega of the discrete observer and theta_d filter (stable below 2, monotone below 1)
MAX_STEP_GAIN = 0.5
MAX_TILT_SHIFT = 0.25     # rad: the largest theta_d correction of the tilt observer (a fall is at 1 rad)
MAX_PREVIEW = 2.0          # s: a longer look-ahead plans for slope the robot is nowhere near


def _law(cfg: Config) -> None:
    """The [law] options: ranges, and the discrete stability of the observer and filter."""
    w, T = cfg.law, cfg.rate.control_dt
    _positive("law", w, "boundary", "observer_limit")
    _positive("law", w, "observer_gain", "theta_d_bandwidth", "preview", allow_zero=True)
    if w.observer_gain > 0 and w.observer_limit > cfg.limits.torque:
        raise ConfigError(f"law.observer_limit: must not exceed limits.torque = {cfg.limits.torque!r} N m, "
                          f"got {w.observer_limit!r}")
    if w.observer_gain > 0:
        from host.model import observer_rate_range

        lo, hi = observer_rate_range(cfg)
        if T * hi > MAX_STEP_GAIN:
            raise ConfigError(f"law.observer_gain: T L g1 reaches {T * hi:.3g} over the envelope (observer pole "
                              f"1 - T L g1); at most {MAX_STEP_GAIN:g}: lower it below "
                              f"{MAX_STEP_GAIN / (T * hi) * w.observer_gain:.4g}, got {w.observer_gain!r}")
    _positive("law", w, "tilt_offset_limit")
    _positive("law", w, "tilt_observer_gain", "tilt_gain", allow_zero=True)
    if w.tilt_observer_gain > 0:
        from host.model import tilt_observer_rate_range

        if w.observer_gain <= 0:
            raise ConfigError("law.tilt_observer_gain: needs the torque-channel observer (law.observer_gain > 0): "
                              "the tilt offset is the difference of the two observers' estimates")
        lo, hi = tilt_observer_rate_range(cfg)
        if T * hi > MAX_STEP_GAIN:
            raise ConfigError(f"law.tilt_observer_gain: T L2 |g2| reaches {T * hi:.3g} over the envelope (observer "
                              f"pole 1 - T L2 |g2|); at most {MAX_STEP_GAIN:g}: lower it below "
                              f"{MAX_STEP_GAIN / (T * hi) * w.tilt_observer_gain:.4g}, got {w.tilt_observer_gain!r}")
        if w.tilt_offset_limit > w.observer_limit:
            raise ConfigError(f"law.tilt_offset_limit: must not exceed law.observer_limit = {w.observer_limit!r} N m, "
                              f"got {w.tilt_offset_limit!r}")
        if w.tilt_gain * w.tilt_offset_limit > MAX_TILT_SHIFT:
            raise ConfigError(f"law.tilt_gain: kappa * tilt_offset_limit = {w.tilt_gain * w.tilt_offset_limit:.3g} rad "
                              f"(the largest theta_d shift); at most {MAX_TILT_SHIFT:g} rad, got {w.tilt_gain!r}")
    elif w.tilt_gain > 0:
        raise ConfigError("law.tilt_gain: needs the tilt-channel observer (law.tilt_observer_gain > 0)")
    if T * w.theta_d_bandwidth > MAX_STEP_GAIN:
        raise ConfigError(f"law.theta_d_bandwidth: T omega = {T * w.theta_d_bandwidth:.3g} (filter pole 1 - T omega); "
                          f"at most {MAX_STEP_GAIN:g}, got {w.theta_d_bandwidth!r}")
    if w.preview > MAX_PREVIEW:
        raise ConfigError(f"law.preview: at most {MAX_PREVIEW:g} s, got {w.preview!r}")


# -- semantic ranges ------------------------------------------------------------------------
# Hard limits (ConfigError) are where a value stops meaning anything for this robot or for the
# 32-bit wire formats; soft ranges (one-line warning) are where it is legal but almost surely
# a typo. Both are stated in docs/faults.md.
MAX_TIMEOUT_MS = 10_000.0      # a fail-safe that waits 10 s or more protects nothing
WARN_TIMEOUT_MS = 1_000.0
MAX_TORQUE = 1.0e4             # N m: no motor of a two-wheeled robot; a typo for 10.0?
MAX_ENVELOPE = {"x": 1.0e5, "x_err": 1.0e5, "xdot": 100.0, "xddot_d": 1000.0, "thetadot": 1000.0}
# Smallest envelope bound: 2^16 LSB at the finest wire format (Q31), else the bound itself is
# a handful of LSB (envelope.xdot = 1e-12 gave UPRISE_ENV_XDOT 0: any motion tripped ENVELOPE).
MIN_ENVELOPE = 2.0 ** 16 / 2.0 ** 31
WARN_ENVELOPE_BELOW = {"x": 0.1, "x_err": 0.01, "xdot": 0.05, "xddot_d": 0.01, "theta": 0.05,
                       "thetadot": 0.1, "phi": 0.0}
WARN_RANGES = {("plant", "m_w"): (0.01, 1000.0), ("plant", "m_p"): (0.01, 1000.0),
               ("plant", "r"): (0.005, 5.0), ("plant", "l"): (0.005, 5.0), ("plant", "g"): (1.0, 30.0),
               ("plant", "i_w"): (1e-7, 100.0), ("plant", "i_p"): (1e-6, 1000.0),
               ("rate", "control_hz"): (50.0, 20_000.0)}


def _ranges(cfg: Config) -> None:
    r, lim, e = cfg.rate, cfg.limits, cfg.envelope
    if r.control_hz > 100_000:
        raise ConfigError(f"rate.control_hz: at most 100000 Hz (the firmware's tick), got {r.control_hz!r}")
    if r.substeps > 1000:
        raise ConfigError(f"rate.plant_dt: at most 1000 plant steps per control period, got {r.substeps} "
                          f"({r.plant_dt!r} s)")
    period_ms = 1e3 / r.control_hz
    if lim.timeout_ms < period_ms * (1 - 1e-9):
        raise ConfigError(f"limits.timeout_ms: at least one control period ({period_ms:g} ms): the firmware counts "
                          f"whole ticks, got {lim.timeout_ms!r} ms")
    if lim.timeout_ms > MAX_TIMEOUT_MS:
        raise ConfigError(f"limits.timeout_ms: at most {MAX_TIMEOUT_MS:g} ms (the drive would keep its last torque "
                          f"that long after the link died), got {lim.timeout_ms!r} ms")
    ticks = lim.timeout_ms / period_ms
    if abs(ticks - round(ticks)) > 1e-6:
        warn(f"limits.timeout_ms: {lim.timeout_ms!r} ms is not a whole number of control periods; the firmware "
             f"times out after {math.ceil(ticks - 1e-9)} ticks ({math.ceil(ticks - 1e-9) * period_ms:g} ms)")
    if lim.timeout_ms > WARN_TIMEOUT_MS:
        warn(f"limits.timeout_ms: {lim.timeout_ms!r} ms: the drive keeps its last torque that long after the link dies")
    if lim.torque > MAX_TORQUE:
        raise ConfigError(f"limits.torque: at most {MAX_TORQUE:g} N m, got {lim.torque!r}")
    for name, top in MAX_ENVELOPE.items():
        v = getattr(e, name)
        if v > top:
            raise ConfigError(f"envelope.{name}: at most {top:g}, got {v!r}")
    for name in ("x", "x_err", "xdot", "xddot_d", "theta", "thetadot", "phi"):
        v = getattr(e, name)
        if v < MIN_ENVELOPE:
            raise ConfigError(f"envelope.{name}: at least {MIN_ENVELOPE:.3g} (2^16 LSB of the finest wire format), "
                              f"got {v!r}")
        if v < WARN_ENVELOPE_BELOW[name]:
            warn(f"envelope.{name}: {v!r} is very small: any state beyond it gives zero torque and ENVELOPE")
    if e.x_err > e.x:
        raise ConfigError(f"envelope.x_err: must not exceed envelope.x = {e.x!r} (a tracking-error bound "
                          f"wider than the track is surely a mistake), got {e.x_err!r}")
    for (sec, name), (lo, hi) in WARN_RANGES.items():
        v = getattr(getattr(cfg, sec), name)
        if not lo <= v <= hi:
            warn(f"{sec}.{name}: {v!r} is outside the plausible range [{lo:g}, {hi:g}]")
