"""Reference trajectories x_d(t), xdot_d(t), xddot_d(t).

``Step``: a constant target (sec. 4.1). ``VelocityProfile``: rest, a quintic ramp up to
v_max, cruise, a quintic ramp down ending at rest exactly at the target distance, rest
(sec. 4.2). The quintic smoothstep s(u) = 10u^3 - 15u^4 + 6u^5 has zero slope and
curvature at both ends, so xddot_d is continuous; x_d is its exact integral.
"""
from __future__ import annotations

from dataclasses import dataclass

from host.errors import UserError


@dataclass(frozen=True)
class Step:
    x: float

    @property
    def duration_hint(self) -> float | None:
        return None

    def __call__(self, t: float) -> tuple[float, float, float]:
        return self.x, 0.0, 0.0


def _smooth(u: float) -> tuple[float, float, float]:
    """Integral, value and derivative of the quintic smoothstep at u in [0, 1]."""
    u2 = u * u
    u3 = u2 * u
    return (u3 * u * (2.5 - 3.0 * u + u2), u3 * (10.0 - 15.0 * u + 6.0 * u2), 30.0 * u2 * (1.0 - 2.0 * u + u2))


@dataclass(frozen=True)
class VelocityProfile:
    v_max: float
    t_start: float
    ramp: float
    distance: float
    rest: float

    def __post_init__(self) -> None:
        for name in ("v_max", "ramp", "distance"):
            if getattr(self, name) <= 0:
                raise UserError(f"reference.{name}: must be positive, got {getattr(self, name)!r}")
        if self.t_start < 0 or self.rest < 0:
            raise UserError("reference.t_start/rest: must be non-negative")
        if self.cruise < 0:
            raise UserError(
                f"reference.distance: {self.distance:g} m is shorter than the two ramps cover ({self.v_max * self.ramp:g} m)"
            )

    @property
    def cruise(self) -> float:
        """Cruise time: each ramp covers v_max * ramp / 2."""
        return (self.distance - self.v_max * self.ramp) / self.v_max

    @property
    def duration_hint(self) -> float:
        return self.t_start + 2 * self.ramp + self.cruise + self.rest

    def __call__(self, t: float) -> tuple[float, float, float]:
        v, T = self.v_max, self.ramp
        t1 = self.t_start + T          # end of ramp up
        t2 = t1 + self.cruise          # start of ramp down
        if t <= self.t_start:
            return 0.0, 0.0, 0.0
        if t < t1:
            i, s, ds = _smooth((t - self.t_start) / T)
            return v * T * i, v * s, v / T * ds
        if t < t2:
            return v * T / 2 + v * (t - t1), v, 0.0
        if t < t2 + T:
            i, s, ds = _smooth((t - t2) / T)
            # ramp down is the mirror image: v (1 - s)
            return v * T / 2 + v * self.cruise + v * T * ((t - t2) / T - i), v * (1.0 - s), -v / T * ds
        return self.distance, 0.0, 0.0
