"""One frame of ferro-art: controls -> magnets -> SPH + magnetics -> spikes + surface -> render.

Assembled from the scene: the renderer exists only when frames are wanted, spikes only when
the scene has magnets and [spikes] enabled, magnetics only when it has magnets (Simulation).
"""
import numpy as np

from ..engine.simulation import Simulation
from ..scene import section_defaults, with_changes


def render_settings(scene, width=None, height=None, fps=None):
    cfg = scene.render if scene.render is not None else section_defaults("render")
    changes = {k: v for k, v in (("width", width), ("height", height), ("fps", fps)) if v is not None}
    return with_changes(cfg, **changes) if changes else cfg


class Pipeline:
    def __init__(self, scene, arch="auto", render=True, width=None, height=None, fps=None):
        self.scene = scene
        self.sim = Simulation(scene, arch=arch)
        self.render_cfg = render_settings(scene, width, height, fps)
        self.renderer = None
        if render:
            from ..render.renderer import Renderer

            spikes = scene.spikes if (scene.magnets and scene.spikes.enabled) else None
            self.renderer = Renderer(
                self.render_cfg,
                scene.container.size,
                self.sim.n,
                spikes_cfg=spikes,
                material=scene.material,
                particle_spacing=scene.particles.spacing,
                # method "external": the H handed over is the applied field, not the field in the fluid
                applied_field=scene.magnetization.method == "external",
                aa=bool(self.render_cfg.aa),
                gravity=float(np.linalg.norm(scene.solver.gravity)) or 9.81,
            )

    @property
    def field(self):
        """H at the particles (Taichi field) for the spikes, or None without magnets."""
        m = self.sim.magnetics
        return None if m is None else m.solver.H

    def render(self, dt):
        return self.renderer.render(self.sim.p.x, self.sim.n, self.field, t=self.sim.time, dt=dt)

    def timings_ms(self) -> dict:
        out = {f"sim.{k}": v * 1e3 for k, v in self.sim.timings.items()}
        if self.renderer is not None:
            out.update({f"render.{k}": v for k, v in self.renderer.timings.items()})
        return out
