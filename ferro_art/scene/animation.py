"""Magnet state at a time t: keyframes interpolated, then live overrides (OSC, audio) applied.

Pure Python/numpy; the engine reads a list of :class:`MagnetState` each step.
"""
from __future__ import annotations

import bisect
from dataclasses import dataclass, replace
from typing import Mapping, Sequence

import numpy as np


@dataclass(frozen=True)
class MagnetState:
    """One magnet, SI units. ``direction`` is a unit vector (south -> north pole)."""

    type: str  # "bar" | "dipole" | "coil"
    position: tuple
    direction: tuple
    strength: float  # bar: q_m [A m]; dipole: |m| [A m^2]; coil: current [A] (per turn)
    length: float = 0.02  # bar: pole distance [m]
    radius: float = 0.01  # coil radius [m]
    turns: int = 1
    on: bool = True

    @property
    def moment(self) -> np.ndarray:
        """Dipole moment vector [A m^2] (far-field equivalent for every type)."""
        d = np.asarray(self.direction, float)
        if self.type == "bar":
            mag = self.strength * self.length  # eq. 4: m = q_m d
        elif self.type == "coil":
            mag = self.strength * self.turns * np.pi * self.radius**2
        else:
            mag = self.strength
        return mag * d if self.on else 0.0 * d


def _unit(v):
    v = np.asarray(v, float)
    n = np.linalg.norm(v)
    return tuple(v / n) if n > 0 else (0.0, 0.0, 1.0)


def _interp(keys, t, attr, base):
    """Linear interpolation of ``attr`` over the keyframes that set it; ``base`` before the first."""
    pts = [(k.t, getattr(k, attr)) for k in keys if getattr(k, attr) is not None]
    if not pts:
        return base
    ts = [p[0] for p in pts]
    i = bisect.bisect_right(ts, t)
    if i == 0:
        # before the first keyframe: the magnet's own value holds, blending toward the first key
        t1, v1 = pts[0]
        if attr == "on" or t1 <= 0:
            return base if t < t1 else v1
        w = t / t1
        return _lerp(base, v1, w)
    if i == len(pts):
        return pts[-1][1]
    (t0, v0), (t1, v1) = pts[i - 1], pts[i]
    if attr == "on":
        return v0
    w = (t - t0) / (t1 - t0) if t1 > t0 else 1.0
    return _lerp(v0, v1, w)


def _lerp(a, b, w):
    if isinstance(a, tuple):
        return tuple(float(x + (y - x) * w) for x, y in zip(a, b))
    return float(a + (b - a) * w)


def magnet_states(magnets: Sequence, t: float, overrides: Mapping[int, Mapping] | None = None) -> list[MagnetState]:
    """States of the scene's magnets at time ``t``; ``overrides[i]`` replaces fields of magnet i."""
    out = []
    for i, m in enumerate(magnets):
        st = MagnetState(
            type=m.type,
            position=_interp(m.keyframes, t, "position", tuple(m.position)),
            direction=_unit(_interp(m.keyframes, t, "direction", tuple(m.direction))),
            strength=_interp(m.keyframes, t, "strength", float(m.strength)),
            length=float(m.length),
            radius=float(m.radius),
            turns=int(m.turns),
            on=bool(_interp(m.keyframes, t, "on", bool(m.on))),
        )
        if overrides and i in overrides:
            ov = dict(overrides[i])
            if "direction" in ov:
                ov["direction"] = _unit(ov["direction"])
            st = replace(st, **ov)
        out.append(st)
    return out
