"""Off-screen renderer: fluid-fraction surface, procedural spikes, ray marcher (Taichi)."""
from .renderer import Renderer

__all__ = ["Renderer"]
