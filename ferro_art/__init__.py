"""ferro-art: a ferrofluid simulator for live art.

Public face: :func:`load_preset`, :class:`Simulation`, :class:`PresetError`.
Taichi is imported lazily so that ``ferro-art --help`` and preset validation stay fast.
"""
__version__ = "0.1.0"

from .scene import PresetError, load_preset  # noqa: E402

__all__ = ["__version__", "load_preset", "PresetError", "Simulation"]


def __getattr__(name):
    if name == "Simulation":
        from .engine.simulation import Simulation

        return Simulation
    raise AttributeError(name)
