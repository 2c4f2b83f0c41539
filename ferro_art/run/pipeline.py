"""One frame of ferro-art: controls -> magnets -> SPH + magnetics -> spikes + surface -> render.

Assembled from the scene: the renderer exists only when frames are wanted, spikes only when
the scene has magnets and [spikes] enabled, magnetics only when it has magnets (Simulation).

A Pipeline lives as long as the show: every Taichi field is allocated when it is built, and
``reset()`` (also with another scene of the same :meth:`Pipeline.shape`) starts over in place,
so no kernel is compiled again. ``frame()`` is the one frame loop body of ``live`` and of the
offline frame driver (run/frames.py: ``render``, ``simulate --out``, ``simulate --cache``).
"""
import time
from dataclasses import dataclass

import numpy as np

from ..engine.simulation import Simulation, state_shape
from ..scene import section_defaults, with_changes


def render_settings(scene, width=None, height=None, fps=None):
    cfg = scene.render if scene.render is not None else section_defaults("render")
    changes = {k: v for k, v in (("width", width), ("height", height), ("fps", fps)) if v is not None}
    return with_changes(cfg, **changes) if changes else cfg


def renderer_look(scene, render_cfg) -> dict:
    """The Renderer's look arguments for a scene: its spike model (None without magnets) and AA."""
    from .. import spikes

    # method "external": the H handed over is the applied field, not the field in the fluid
    model = spikes.spike_model(scene.material, scene.spikes, float(np.linalg.norm(scene.solver.gravity)) or 9.81,
                               applied_field=scene.magnetization.method == "external") if scene.magnets else None
    return dict(spike_model=model, aa=bool(render_cfg.aa))


@dataclass
class FrameInfo:
    """What one frame did: simulation steps, whether all of the frame's simulated time ran
    (False: slow motion, the step budget ran out), simulated seconds advanced, wall ms."""
    steps: int = 0
    complete: bool = True
    simulated: float = 0.0
    sim_ms: float = 0.0
    render_ms: float = 0.0


class Pipeline:
    """``render``: True (frames are images), False (no renderer) or "state" (the renderer's surface
    and spike state without its ray marcher: :meth:`frame` gives no image)."""

    def __init__(self, scene, arch="auto", render=True, width=None, height=None, fps=None):
        self.sim = Simulation(scene, arch=arch)
        self.step_hooks = []  # called with the Simulation after every step (offline: the health monitor)
        self._size = (width, height, fps)
        self.renderer = None
        self.scene = scene
        self.render_cfg = render_settings(scene, width, height, fps)
        if render:
            from ..render.renderer import Renderer

            # render "state": the surface and the spike state of every frame, no ray marcher (a
            # frame cache stores them: run/cache.py); frame() then gives no image
            self.renderer = Renderer(self.render_cfg, scene.container.size, self.sim.p.cap,
                                     particle_spacing=scene.particles.spacing, march=(render != "state"),
                                     **self._look(scene))
        self.resets = 0

    def _look(self, scene) -> dict:
        return renderer_look(scene, self.render_cfg)

    # ---- life cycle ------------------------------------------------------------------------
    def shape(self, scene=None) -> tuple:
        """What the fields depend on; two scenes of one shape share a Pipeline (see reset)."""
        s = self.scene if scene is None else scene
        w, h, fps = self._size
        cfg = render_settings(s, w, h, fps)
        rshape = None if self.renderer is None else (int(cfg.width), int(cfg.height), int(cfg.grid))
        return state_shape(s) + (("render", rshape),)

    def compatible(self, scene) -> bool:
        """``scene`` fits: the same shape, and its fluid within the capacity."""
        return self.shape(scene) == self.shape() and self.sim.compatible(scene)

    def reset(self, scene=None) -> None:
        """Back to t = 0 in place (fields, compiled kernels and the renderer are kept).

        ``scene``: continue with this scene instead (same shape, or ValueError): a hot reload
        or a preset switch that changed only values."""
        if scene is not None and not self.compatible(scene):
            raise ValueError("scene does not fit this pipeline (new shape): build a new Pipeline")
        self.sim.reset(scene)
        if scene is not None:
            self.scene = scene
            w, h, fps = self._size
            self.render_cfg = render_settings(scene, w, h, fps)
            if self.renderer is not None:
                self.renderer.configure(self.render_cfg, **self._look(scene))
        if self.renderer is not None:
            self.renderer.reset()
        self.resets += 1

    def warm_up(self, dt: float | None = None) -> float:
        """Compile every kernel a frame uses (steps past a magnetization re-solve, the solve and
        refresh paths, a render), then reset. ``dt``: the steps' and the render's time (None: one
        frame of render.fps). Returns the seconds it took."""
        t0 = time.perf_counter()
        if dt is None:
            dt = 1.0 / float(self.render_cfg.fps)
        m = self.sim.scene.magnetization
        for _ in range(max(2, int(m.every) + 1) if self.sim.magnetics is not None else 2):
            self.sim.step(max_dt=dt)
        if self.renderer is not None:
            self.render(dt)
        self.sim.velocities()  # the health check's read-back, once per frame (engine/health.py)
        self.reset()
        self.resets -= 1
        return time.perf_counter() - t0

    # ---- one frame ---------------------------------------------------------------------------
    @property
    def field(self):
        """H at the particles (Taichi field) for the spikes, or None without magnets."""
        m = self.sim.magnetics
        return None if m is None else m.solver.H

    def render(self, dt):
        """The frame's image; None for a renderer without a marcher (the spike state is updated)."""
        r = self.renderer
        if not r.with_marcher:
            r.update_state(self.sim.p.x, self.sim.n, self.field, dt)
            return None
        return r.render(self.sim.p.x, self.sim.n, self.field, t=self.sim.time, dt=dt)

    def advance(self, seconds: float, budget_s: float | None = None) -> tuple[int, bool]:
        """``seconds`` of simulated time, or as much of it as fits in ``budget_s`` of wall time
        (None: all of it). Returns (steps, complete)."""
        sim = self.sim
        target = sim.time + seconds
        t0 = time.perf_counter()
        steps = 0
        while sim.time < target - 1e-12:
            sim.step_toward(target)  # no sliver steps (Simulation.advance)
            for hook in self.step_hooks:  # offline: the health monitor after every step
                hook(sim)
            steps += 1
            el = time.perf_counter() - t0
            # stop before a step that would not fit (the mean step so far predicts the next)
            if budget_s is not None and el + el / steps > budget_s:
                break
        return steps, sim.time >= target - 1e-12

    def frame(self, overrides: dict, seconds: float, dt_render: float | None, budget_s=None, before_render=None):
        """One frame: set the magnets' overrides, advance ``seconds`` (within ``budget_s``),
        let ``before_render(pipeline)`` apply input that arrived meanwhile, render.

        ``dt_render``: the time the spikes grow or decay by in this frame; None: the simulated
        seconds this frame advanced (live.clock "simulation": the spikes keep the fluid's time,
        also when the budget ran out before ``seconds``).

        Returns (image, or None without a renderer or with a "state" one, FrameInfo)."""
        info = FrameInfo()
        t0 = time.perf_counter()
        t_sim0 = self.sim.time
        self.sim.set_overrides(overrides)
        if seconds > 0:
            info.steps, info.complete = self.advance(seconds, budget_s)
        info.simulated = self.sim.time - t_sim0
        if before_render is not None:
            before_render(self)
        t1 = time.perf_counter()
        info.sim_ms = (t1 - t0) * 1e3
        if dt_render is None:
            dt_render = info.simulated
        img = self.render(dt_render) if self.renderer is not None else None
        info.render_ms = (time.perf_counter() - t1) * 1e3
        return img, info

    def timings_ms(self) -> dict:
        out = {f"sim.{k}": v * 1e3 for k, v in self.sim.timings.items()}
        if self.renderer is not None:
            out.update({f"render.{k}": v for k, v in self.renderer.timings.items()})
        return out
