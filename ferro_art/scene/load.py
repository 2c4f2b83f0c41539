"""TOML preset -> validated, frozen scene.

Every error is a :class:`PresetError` naming the file, the key path
(``magnets[0].strength``) and what is allowed; nothing here imports Taichi.
"""
from __future__ import annotations

import difflib
import math
import os
from pathlib import Path
from typing import Any, Mapping

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - 3.10
    import tomli as tomllib

from .schema import REQUIRED, SCHEMA, SUPPORTED_VERSIONS, Key, List, Section


class PresetError(ValueError):
    """A preset that can not be used. ``key_path`` names the offending key ('' for the file)."""

    def __init__(self, message: str, key_path: str = "", source: str = "<dict>"):
        self.key_path = key_path
        self.source = source
        self.detail = message
        where = f"{source}: " + (f"{key_path}: " if key_path else "")
        super().__init__(where + message)


class Frozen:
    """An immutable record with attribute access (a validated section of a scene)."""

    __slots__ = ("_d",)

    def __init__(self, d: Mapping[str, Any]):
        object.__setattr__(self, "_d", dict(d))

    def __getattr__(self, name):
        try:
            return self._d[name]
        except KeyError:
            raise AttributeError(name) from None

    def __setattr__(self, name, value):
        raise AttributeError("scene sections are frozen; use scene.replace(...)")

    def __getitem__(self, name):
        return self._d[name]

    def __contains__(self, name):
        return name in self._d

    def __eq__(self, other):
        return isinstance(other, Frozen) and self._d == other._d

    def __hash__(self):
        return hash(repr(self))

    def __repr__(self):
        return "Frozen(" + ", ".join(f"{k}={v!r}" for k, v in self._d.items()) + ")"

    def keys(self):
        return self._d.keys()

    def to_dict(self) -> dict:
        def conv(v):
            if isinstance(v, Frozen):
                return v.to_dict()
            if isinstance(v, tuple) and v and isinstance(v[0], Frozen):
                return [conv(x) for x in v]
            if isinstance(v, tuple):
                return list(v)
            return v

        return {k: conv(v) for k, v in self._d.items() if v is not None}


def _allowed(key: Key) -> str:
    if key.choices:
        return "one of " + ", ".join(repr(c) for c in key.choices)
    fmt = (lambda v: str(int(v))) if key.kind == "int" else (lambda v: f"{v:g}")
    lo = "" if key.lo is None else (f"> {fmt(key.lo)}" if key.lo_open else f">= {fmt(key.lo)}")
    hi = "" if key.hi is None else f"<= {fmt(key.hi)}"
    rng = " and ".join(x for x in (lo, hi) if x)
    unit = f" {key.unit}" if key.unit else ""
    kind = {"vec3": "3 numbers", "floats": "a list of numbers", "file": "a file path", "int": "an integer",
            "float": "a number", "str": "a string", "bool": "true or false"}[key.kind]
    return kind + (f" {rng}{unit}" if rng else unit)


def _check_number(v, key: Key, path: str, src: str, integer: bool) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or (integer and not isinstance(v, int)):
        raise PresetError(f"expected {_allowed(key)}, got {v!r}", path, src)
    if not math.isfinite(v):
        raise PresetError(f"expected a finite number ({_allowed(key)}), got {v!r}", path, src)
    if key.lo is not None and (v <= key.lo if key.lo_open else v < key.lo):
        raise PresetError(f"{v!r} out of range: allowed {_allowed(key)}", path, src)
    if key.hi is not None and v > key.hi:
        raise PresetError(f"{v!r} out of range: allowed {_allowed(key)}", path, src)
    return int(v) if integer else float(v)


def _leaf(v, key: Key, path: str, src: str, base: Path | None):
    if v is None:
        return None
    k = key.kind
    if k == "float":
        return _check_number(v, key, path, src, False)
    if k == "int":
        return _check_number(v, key, path, src, True)
    if k == "bool":
        if not isinstance(v, bool):
            raise PresetError(f"expected true or false, got {v!r}", path, src)
        return v
    if k == "str":
        if not isinstance(v, str):
            raise PresetError(f"expected {_allowed(key) if key.choices else 'a string'}, got {v!r}", path, src)
        if key.choices and v not in key.choices:
            near = difflib.get_close_matches(v, key.choices, n=1)
            hint = f" (did you mean {near[0]!r}?)" if near else ""
            raise PresetError(f"{v!r} is not allowed: {_allowed(key)}{hint}", path, src)
        return v
    if k == "vec3":
        if not isinstance(v, (list, tuple)) or len(v) != 3:
            raise PresetError(f"expected {_allowed(key)} as [x, y, z], got {v!r}", path, src)
        return tuple(_check_number(c, key, f"{path}[{i}]", src, False) for i, c in enumerate(v))
    if k == "file":
        if not isinstance(v, str) or not v:
            raise PresetError(f"expected a file path, got {v!r}", path, src)
        p = Path(v)
        if not p.is_absolute() and base is not None:
            p = base / p
        if not p.is_file():
            raise PresetError(f"file not found: {str(p)!r}", path, src)
        return str(p)
    raise AssertionError(k)


def _section(d, sec: Section, path: str, src: str, base) -> Frozen:
    if not isinstance(d, Mapping):
        raise PresetError(f"expected a table, got {d!r}", path, src)
    for name in d:
        if name not in sec.keys:
            near = difflib.get_close_matches(name, list(sec.keys), n=1)
            hint = f" (did you mean {near[0]!r}?)" if near else ""
            allowed = ", ".join(sec.keys)
            raise PresetError(f"unknown key {name!r}{hint}; allowed here: {allowed}", _join(path, name), src)
    out = {}
    for name, spec in sec.keys.items():
        p = _join(path, name)
        if isinstance(spec, Key):
            if name not in d:
                if spec.default is REQUIRED:
                    raise PresetError(f"missing required key ({_allowed(spec)}): {spec.doc}", p, src)
                out[name] = spec.default
            else:
                out[name] = _leaf(d[name], spec, p, src, base)
        elif isinstance(spec, Section):
            if name not in d:
                out[name] = None if spec.optional else _section({}, spec, p, src, base)
            else:
                out[name] = _section(d[name], spec, p, src, base)
        elif isinstance(spec, List):
            items = d.get(name, [])
            if not isinstance(items, list):
                raise PresetError(f"expected a list of tables ([[{name}]]), got {items!r}", p, src)
            if len(items) > spec.max_len:
                raise PresetError(f"at most {spec.max_len} entries allowed, got {len(items)}", p, src)
            out[name] = tuple(_section(it, spec.item, f"{p}[{i}]", src, base) for i, it in enumerate(items))
    return Frozen(out)


def _join(path, name):
    return f"{path}.{name}" if path else name


def _check_scene(s: Frozen, src: str) -> None:
    """Cross-key rules that one key's range can not express."""
    size = s.container.size
    if not s.fluid:
        raise PresetError("at least one fluid block is required ([[fluid]] min = ..., max = ...)", "fluid", src)
    for i, b in enumerate(s.fluid):
        for a in range(3):
            if not b.min[a] < b.max[a]:
                raise PresetError(f"min must be below max on every axis (axis {a}: {b.min[a]} >= {b.max[a]})", f"fluid[{i}].max", src)
            if b.min[a] < 0 or b.max[a] > size[a] + 1e-12:
                raise PresetError(
                    f"block must lie inside the container [0, {size[a]:g}] on axis {a}", f"fluid[{i}]", src
                )
    sp = s.particles.spacing
    if sp * 4 > min(size):
        raise PresetError(f"spacing {sp:g} m too coarse: the container needs at least 4 spacings per side (smallest side {min(size):g} m)", "particles.spacing", src)
    if s.solver.min_dt > s.solver.max_dt:
        raise PresetError(f"min_dt {s.solver.min_dt:g} must not exceed max_dt {s.solver.max_dt:g}", "solver.min_dt", src)
    if s.solver.min_iterations > s.solver.max_iterations:
        raise PresetError("min_iterations must not exceed max_iterations", "solver.min_iterations", src)
    n = count_fluid_particles(s)
    if n > s.particles.max_count:
        raise PresetError(f"scene has {n} fluid particles, more than particles.max_count = {s.particles.max_count}", "particles.spacing", src)
    if n < 1:
        raise PresetError("fluid blocks hold no particle at this spacing", "particles.spacing", src)
    for i, m in enumerate(s.magnets):
        if m.strength_min is not None and m.strength_max is not None and m.strength_min == m.strength_max:
            raise PresetError(f"strength_min must differ from strength_max (both {m.strength_min})",
                              f"magnets[{i}].strength_max", src)
        if m.position_min is not None and m.position_max is not None:
            for a in range(3):
                if not m.position_min[a] < m.position_max[a]:
                    raise PresetError(f"position_min must be below position_max on every axis "
                                      f"({m.position_min} / {m.position_max})", f"magnets[{i}].position_max", src)
        if sum(c * c for c in m.direction) == 0:
            raise PresetError("direction must not be the zero vector", f"magnets[{i}].direction", src)
        ts = [k.t for k in m.keyframes]
        if ts != sorted(ts):
            raise PresetError("keyframes must be sorted by t", f"magnets[{i}].keyframes", src)
        for j, k in enumerate(m.keyframes):
            if k.direction is not None and sum(c * c for c in k.direction) == 0:
                raise PresetError("direction must not be the zero vector", f"magnets[{i}].keyframes[{j}].direction", src)
    if s.inputs is not None and s.inputs.audio is not None and s.inputs.audio.magnet >= max(len(s.magnets), 1):
        raise PresetError(f"magnet index {s.inputs.audio.magnet} does not exist ({len(s.magnets)} magnets)", "inputs.audio.magnet", src)
    if s.render is not None and (s.render.width % 2 or s.render.height % 2):
        raise PresetError("width and height must be even (H.264 needs no rescaling then)", "render.width" if s.render.width % 2 else "render.height", src)


def lattice_counts(block, spacing):
    """Particles per axis of a fluid block: cells of size ``spacing`` that fit in it."""
    return tuple(max(0, int(math.floor((block.max[a] - block.min[a]) / spacing + 1e-6))) for a in range(3))


def count_fluid_particles(s: Frozen) -> int:
    total = 0
    for b in s.fluid:
        nx, ny, nz = lattice_counts(b, s.particles.spacing)
        total += nx * ny * nz
    return total


def load_preset(source: str | os.PathLike | Mapping[str, Any]) -> Frozen:
    """Load and validate a preset from a TOML path or a dict; raise :class:`PresetError`."""
    base = None
    if isinstance(source, Mapping):
        data, src = dict(source), "<dict>"
    else:
        path = Path(source)
        src = str(path)
        if not path.is_file():
            raise PresetError("preset file not found", "", src)
        try:
            data = tomllib.loads(path.read_text(encoding="utf-8"))
        except UnicodeDecodeError as e:
            raise PresetError(f"not UTF-8 text: {e}", "", src) from None
        except tomllib.TOMLDecodeError as e:
            raise PresetError(f"TOML syntax error: {e}", "", src) from None
        base = path.parent
    if "version" not in data:
        raise PresetError(f"missing required key: preset format version (supported: {SUPPORTED_VERSIONS})", "version", src)
    v = data["version"]
    if isinstance(v, bool) or not isinstance(v, int) or v not in SUPPORTED_VERSIONS:
        raise PresetError(f"unsupported version {v!r}; supported: {', '.join(map(str, SUPPORTED_VERSIONS))}", "version", src)
    scene = _section(data, SCHEMA, "", src, base)
    _check_scene(scene, src)
    return scene


def section_defaults(name: str) -> Frozen:
    """The schema's defaults of a section as a record: a top-level one ('render') or a nested one
    ('inputs.osc'). The one place code outside the schema takes a preset value it was not given."""
    sec = SCHEMA
    for part in name.split("."):
        sec = sec.keys[part]
    return _section({}, sec, name, "<defaults>", None)


def key_default(path: str):
    """The schema's default of one key, e.g. 'particles.max_neighbours' (a section with required
    keys has no section_defaults; its optional keys still have a default)."""
    *sections, name = path.split(".")
    sec = SCHEMA
    for part in sections:
        sec = sec.keys[part]
    default = sec.keys[name].default
    if default is REQUIRED:
        raise KeyError(f"{path} is required: it has no default")
    return default


def with_changes(record: Frozen, **changes) -> Frozen:
    """A copy of one record with some values replaced (callers validate what they pass)."""
    d = dict(record._d)
    d.update(changes)
    return Frozen(d)


def replace(scene: Frozen, **changes) -> Frozen:
    """A copy of a scene with top-level sections replaced, validated again."""
    d = scene.to_dict()
    d.update(changes)
    return load_preset(d)
