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


class BackendError(RuntimeError):
    """The arch asked for can not be had: no CUDA device, or Taichi already runs on another arch."""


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
        if arch != "auto" and arch != _ARCH:
            # Taichi runs one arch per process; silently staying on it would hand a CUDA request the CPU
            raise BackendError(f"arch {arch!r} requested, but Taichi already runs on {_ARCH!r} in this process "
                               "(ti.init happens once: ask for the arch before the first Simulation)")
        return _ARCH
    if ctypes.util.find_library("cuda") is None:
        if arch == "cuda":
            raise BackendError("arch 'cuda' requested, but no CUDA driver (libcuda) is installed on this machine; "
                               "use --arch cpu or auto")
        arch = "cpu"  # no driver: skip the CUDA probe and its warnings
    if arch == "cpu":
        ti.init(arch=ti.cpu, default_fp=ti.f32, random_seed=0, debug=debug)
        _ARCH = "cpu"
    else:
        try:
            ti.init(arch=ti.cuda, default_fp=ti.f32, random_seed=0, debug=debug)
            _ARCH = "cuda" if ti.lang.impl.current_cfg().arch == ti.cuda else "cpu"
        except Exception as e:
            if arch == "cuda":
                raise BackendError(f"arch 'cuda' requested, but Taichi could not start CUDA: {e}") from None
            ti.init(arch=ti.cpu, default_fp=ti.f32, random_seed=0, debug=debug)
            _ARCH = "cpu"
        if arch == "cuda" and _ARCH != "cuda":
            raise BackendError("arch 'cuda' requested, but Taichi found no usable CUDA device (it fell back to the CPU)")
    return _ARCH


def current() -> str | None:
    """The arch in use, or None before :func:`init`."""
    return _ARCH
