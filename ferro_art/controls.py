"""Live controls: the one place where inputs (OSC, audio, keyboard) leave their values.

Inputs write here; the simulation loop reads a :meth:`Controls.snapshot` once per frame and
passes it as ``overrides`` to :func:`ferro_art.scene.animation.magnet_states`. Inputs never
touch simulation fields, so a burst of input can cost at most a lock acquisition per message.

Every change bumps a sequence number and records ``time.monotonic()``; the loop can compare
:meth:`Controls.last_change` with the time a frame leaves the renderer to measure
input-to-frame latency.
"""
from __future__ import annotations

import math
import threading
import time
from typing import Mapping, Sequence

# The MagnetState fields an input may override (see ferro_art/scene/animation.py).
MAGNET_FIELDS = ("position", "strength", "on", "direction")


def _vec3(v, name):
    t = tuple(float(c) for c in v)
    if len(t) != 3 or not all(math.isfinite(c) for c in t):
        raise ValueError(f"{name} must be 3 finite numbers, got {v!r}")
    return t


class Controls:
    """Thread-safe store of live overrides and flags.

    Per magnet ``i``: optional ``position`` (3 floats, m), ``strength`` (SI, see the schema),
    ``on`` (bool), ``direction`` (3 floats). Flags: ``paused``; one-shot requests ``reset`` and
    ``preset`` (each consumed once by the loop).
    """

    def __init__(self):
        self._lock = threading.Lock()
        self._magnets: dict[int, dict] = {}
        self._paused = False
        self._reset = False
        self._preset: str | None = None
        self._seq = 0
        self._t = time.monotonic()

    # -- writers (inputs) ---------------------------------------------------------------
    def _changed(self):
        # called with the lock held
        self._seq += 1
        self._t = time.monotonic()

    def set_magnet(self, i: int, **fields) -> None:
        """Override fields of magnet ``i`` (``position``, ``strength``, ``on``, ``direction``)."""
        if isinstance(i, bool) or not isinstance(i, int) or i < 0:
            raise ValueError(f"magnet index must be an int >= 0, got {i!r}")
        clean = {}
        for k, v in fields.items():
            if k in ("position", "direction"):
                clean[k] = _vec3(v, k)
            elif k == "strength":
                v = float(v)
                if not math.isfinite(v):
                    raise ValueError(f"strength must be finite, got {v!r}")
                clean[k] = v
            elif k == "on":
                clean[k] = bool(v)
            else:
                raise ValueError(f"unknown magnet field {k!r}; allowed: {', '.join(MAGNET_FIELDS)}")
        with self._lock:
            self._magnets.setdefault(i, {}).update(clean)
            self._changed()

    def clear_magnet(self, i: int | None = None) -> None:
        """Drop the overrides of magnet ``i`` (all magnets when ``None``): keyframes rule again."""
        with self._lock:
            if i is None:
                self._magnets.clear()
            else:
                self._magnets.pop(i, None)
            self._changed()

    def set_paused(self, paused: bool) -> None:
        with self._lock:
            self._paused = bool(paused)
            self._changed()

    def request_reset(self) -> None:
        with self._lock:
            self._reset = True
            self._changed()

    def request_preset(self, name: str) -> None:
        if not isinstance(name, str) or not name:
            raise ValueError(f"preset name must be a non-empty string, got {name!r}")
        with self._lock:
            self._preset = name
            self._changed()

    # -- readers (the loop) -------------------------------------------------------------
    @property
    def paused(self) -> bool:
        with self._lock:
            return self._paused

    def consume_reset(self) -> bool:
        """True once after each :meth:`request_reset` (several requests before a read count once)."""
        with self._lock:
            r, self._reset = self._reset, False
            return r

    def consume_preset(self) -> str | None:
        """The last requested preset name, once; ``None`` when none is pending."""
        with self._lock:
            p, self._preset = self._preset, None
            return p

    def snapshot(self) -> dict[int, dict]:
        """``{i: {field: value}}``, a deep-enough copy to pass as ``overrides`` to magnet_states."""
        with self._lock:
            return {i: dict(f) for i, f in self._magnets.items()}

    def last_change(self) -> tuple[int, float]:
        """(sequence number, ``time.monotonic()``) of the most recent change."""
        with self._lock:
            return self._seq, self._t


def resolve_overrides(magnets: Sequence, t: float, *overrides: Mapping[int, Mapping] | None) -> dict[int, dict]:
    """Merge override dicts (later ones win per field) into one that magnet_states accepts.

    Besides the MagnetState fields, an override may carry ``position_z`` (what the audio driver
    sets for target "height"): it replaces only the z of the position, x and y coming from the
    merged ``position`` override if any, else from the magnet's keyframed position at ``t``.
    """
    merged: dict[int, dict] = {}
    for ov in overrides:
        for i, fields in (ov or {}).items():
            merged.setdefault(int(i), {}).update(fields)
    need_base = [i for i, f in merged.items() if "position_z" in f and "position" not in f]
    if need_base:
        from ferro_art.scene.animation import magnet_states  # pure Python; no Taichi

        base = magnet_states(magnets, t)
    for i, f in merged.items():
        if "position_z" in f:
            z = float(f.pop("position_z"))
            if "position" not in f and i >= len(base):
                continue  # no such magnet: magnet_states ignores it anyway
            x, y, _ = f["position"] if "position" in f else base[i].position
            f["position"] = (float(x), float(y), z)
    return merged
