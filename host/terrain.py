"""Terrain: slope angle phi as a piecewise-constant function of the path coordinate x.

x is measured along the path (the model's x runs along the slope). A segment is given by
its end and either its slope or the height it ends at ("back to the start height"): the
slope is then derived from the rise over the segment's length, sin(phi) = dh / dx.
"""
from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np

from host.errors import UserError


@dataclass(frozen=True)
class Terrain:
    ends: tuple[float, ...]     # segment i covers [ends[i-1], ends[i]); the last runs to +inf
    slopes: tuple[float, ...]   # rad, one per segment

    def __post_init__(self) -> None:
        # (lo, hi, phi) of the last segment hit: nearly every lookup stays in it
        object.__setattr__(self, "_hit", [math.inf, -math.inf, 0.0])

    def phi(self, x: float) -> float:
        hit = self._hit
        if hit[0] <= x < hit[1]:
            return hit[2]
        i = bisect.bisect_right(self.ends, x)
        hit[0] = self.ends[i - 1] if i > 0 else -math.inf
        hit[1] = self.ends[i] if i < len(self.ends) else math.inf
        hit[2] = self.slopes[i]
        return hit[2]

    def phi_array(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(self.slopes)[np.searchsorted(self.ends, x, side="right")]

    def height(self, x) -> np.ndarray:
        """Height of the path above its start (x = 0), for the cross-section plot."""
        x = np.asarray(x, dtype=float)
        starts = np.array((0.0,) + self.ends)
        sins = np.sin(np.asarray(self.slopes))
        base = np.concatenate(([0.0], np.cumsum(sins[:-1] * np.diff(starts)))) if self.ends else np.zeros(1)
        i = np.searchsorted(self.ends, x, side="right")
        return base[i] + sins[i] * (x - starts[i])

    @property
    def max_abs_slope(self) -> float:
        return max(abs(s) for s in self.slopes)


def uniform(phi: float) -> Terrain:
    return Terrain(ends=(), slopes=(phi,))


def _finite(v: Any, name: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise UserError(f"{name}: must be a finite number, got {v!r}")
    return float(v)


def from_segments(segments: Sequence[dict[str, Any]], where: str = "terrain.segments") -> Terrain:
    """[{until = 20, slope_deg = 0}, {until = 50, slope_deg = 10}, {until = 100, height = 0}, {slope_deg = 0}]."""
    if not segments:
        raise UserError(f"{where}: needs at least one segment")
    ends, slopes = [], []
    start, h = 0.0, 0.0
    for i, seg in enumerate(segments):
        name = f"{where}[{i}]"
        if not isinstance(seg, dict):
            raise UserError(f"{name}: must be a table")
        unknown = set(seg) - {"until", "slope_deg", "height"}
        if unknown:
            raise UserError(f"{name}: unknown field {sorted(unknown)[0]!r} (known: until, slope_deg, height)")
        last = i == len(segments) - 1
        if "until" in seg:
            if last:
                raise UserError(f"{name}.until: the last segment runs to the end of the path; remove 'until'")
            end = _finite(seg["until"], f"{name}.until")
            if end <= start:
                raise UserError(f"{name}.until: must be beyond the previous end {start:g} m, got {end:g}")
        elif not last:
            raise UserError(f"{name}.until: missing (only the last segment may omit it)")
        else:
            end = math.inf
        if ("slope_deg" in seg) == ("height" in seg):
            raise UserError(f"{name}: give exactly one of slope_deg or height")
        if "slope_deg" in seg:
            phi = math.radians(_finite(seg["slope_deg"], f"{name}.slope_deg"))
        else:
            if last:
                raise UserError(f"{name}.height: the last segment has no end; give slope_deg")
            rise = _finite(seg["height"], f"{name}.height") - h
            if abs(rise) > end - start:
                raise UserError(f"{name}.height: rise {rise:g} m over {end - start:g} m is steeper than vertical")
            phi = math.asin(rise / (end - start))
        if abs(phi) >= math.pi / 2:
            raise UserError(f"{name}.slope_deg: must be within (-90, 90) deg")
        if not last:
            ends.append(end)
            h += math.sin(phi) * (end - start)
            start = end
        slopes.append(phi)
    return Terrain(ends=tuple(ends), slopes=tuple(slopes))
