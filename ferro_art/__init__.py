"""ferro-art: a ferrofluid simulator for live art.

Public face: :func:`load_preset`, :class:`Simulation`, :class:`PresetError`.
Taichi is imported lazily so that ``ferro-art --help`` and preset validation stay fast.
"""
import os as _os

__version__ = "0.2.0"  # bumped when trajectories change: frame caches of another version are not resumed (run/cache.py)

# Taichi prints a banner to stdout at import: stdout may carry raw video (`live --stream -`).
_os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")
_os.environ.setdefault("TI_LOG_LEVEL", "warn")

from .scene import PresetError, load_preset  # noqa: E402

__all__ = ["__version__", "load_preset", "PresetError", "Simulation"]


def __getattr__(name):
    if name == "Simulation":
        from .engine.simulation import Simulation

        return Simulation
    raise AttributeError(name)
