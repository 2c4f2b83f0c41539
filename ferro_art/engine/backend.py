"""Taichi start-up: ``ti.init`` exactly once per process, chosen by the caller.

Nothing in ferro_art calls ``ti.init`` at import time; the CLI, the tests and the
public ``Simulation`` call :func:`init` and every later call is a no-op that
returns the arch already in use (Taichi would otherwise reset every field).
"""
from __future__ import annotations

import contextlib
import ctypes.util
import sys

import taichi as ti

_ARCH: str | None = None

ARCHES = ("auto", "cuda", "cpu")


def init(arch: str = "auto", *, debug: bool = False) -> str:
    """Initialise Taichi once and return the arch in use ("cuda" or "cpu").

    ti.init prints to stdout, which may carry raw video: its chatter goes to stderr.
    """
    with contextlib.redirect_stdout(sys.stderr):
        return _init(arch, debug)


def _init(arch, debug):
    global _ARCH
    if arch not in ARCHES:
        raise ValueError(f"arch must be one of {ARCHES}, got {arch!r}")
    if _ARCH is not None:
        return _ARCH
    if arch == "auto" and ctypes.util.find_library("cuda") is None:
        arch = "cpu"  # no driver: skip the CUDA probe and its warnings
    if arch == "cpu":
        ti.init(arch=ti.cpu, default_fp=ti.f32, random_seed=0, debug=debug)
        _ARCH = "cpu"
    else:
        try:
            ti.init(arch=ti.cuda, default_fp=ti.f32, random_seed=0, debug=debug)
            _ARCH = "cuda" if ti.lang.impl.current_cfg().arch == ti.cuda else "cpu"
        except Exception:
            if arch == "cuda":
                raise
            ti.init(arch=ti.cpu, default_fp=ti.f32, random_seed=0, debug=debug)
            _ARCH = "cpu"
        if arch == "cuda" and _ARCH != "cuda":
            raise RuntimeError("arch 'cuda' requested but no CUDA device is available")
    return _ARCH


def current() -> str | None:
    """The arch in use, or None before :func:`init`."""
    return _ARCH
