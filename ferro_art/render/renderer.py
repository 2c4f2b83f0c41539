"""Off-screen renderer: particles (+ field) -> RGB frame. Pure Taichi kernels, no window.

    r = Renderer(scene.render, scene.container.size, n_max, scene.spikes, scene.material)
    rgb = r.render(x_field, n, h_field=H, dt=1 / scene.render.fps)   # (H, W, 3) uint8

Stages per frame: fluid-fraction grid from the positions (``surface.py``), spike state from
the field at the particles (``spike_grid.py``), ray march + shading (``raymarch.py``).
Without a field (``h_field=None``) or with spikes disabled there are no spikes.
"""
import math
import time
from types import SimpleNamespace

import numpy as np
import taichi as ti

from .. import spikes as sp
from .camera import auto_camera
from .raymarch import (
    N_PRM, P_AA, P_CAM, P_EDGE, P_EXPOSURE, P_K, P_LIGHT, P_LIPSCHITZ, P_MEAN_HEX, P_MEAN_SQ,
    P_E1, P_E2, P_LIP0, P_NDIR, P_STEP_SPIKE, P_ORIGIN, P_PATTERN, P_SLOPE, P_SHARP, P_SPIKES, P_SQ_ABOVE, P_SQ_BAND, P_STEP, RayMarcher,
)
from .spike_grid import SpikeGrid
from .surface import SurfaceGrid

# defaults of the [spikes] and [material] sections (ferro_art/scene/schema.py), used when the
# caller passes None
_SPIKE_DEFAULTS = dict(enabled=True, beta=1.0, pattern="auto", square_above=3.0,
                       wavelength_exponent=0.25, time_constant=0.15, hysteresis=0.1)
_MATERIAL_DEFAULTS = dict(rest_density=1200.0, outer_density=1.2, surface_tension=0.025, susceptibility=1.0)

SHARPNESS = 1.5  # spikes.spike_profile exponent (raymarch.shaped hard-codes t sqrt t)
SQUARE_BAND = 0.15  # relative width of the hexagon -> square blend


def _get(cfg, key, default):
    if cfg is None:
        return default
    return getattr(cfg, key, default) if not isinstance(cfg, dict) else cfg.get(key, default)


def estimate_spacing(positions) -> float:
    """Particle spacing from the bounding box of the centres (lattice-filled box: V = n s^3).

    Solves s^3 n = (Lx + s)(Ly + s)(Lz + s) by fixed-point iteration (centres lie s/2 inside).
    """
    p = np.asarray(positions, float)
    n = max(len(p), 1)
    ext = p.max(axis=0) - p.min(axis=0) if len(p) else np.zeros(3)
    s = (max(np.prod(ext), 1e-30) / n) ** (1.0 / 3.0)
    for _ in range(50):
        s = (np.prod(ext + s) / n) ** (1.0 / 3.0)
    return float(s)


class Renderer:
    """Off-screen ferrofluid renderer.

    render_cfg: the [render] section (width, height, fps, grid, camera_position, camera_target,
    fov, light_direction, march_step, exposure); container_size: (Lx, Ly, Lz) m; n_max: most
    particles; spikes_cfg: the [spikes] section (None: no spikes); material: the [material]
    section (densities, surface tension, susceptibility; None: schema defaults).
    particle_spacing: the fluid's spacing (None: estimated from the first frame's positions);
    smoothing: surface Gaussian sigma in spacings; applied_field: the h given is the applied
    (external) field, not the field inside the fluid; aa: adaptive supersampling; gravity: |g|.
    """

    def __init__(self, render_cfg, container_size, n_max, spikes_cfg=None, material=None, *,
                 particle_spacing=None, smoothing=0.8, applied_field=False, aa=True, gravity=9.81):
        self.size = np.asarray(container_size, float)
        self.n_max = int(n_max)
        self.width, self.height = int(render_cfg.width), int(render_cfg.height)
        self.smoothing = float(smoothing)
        self.aa_threshold = 0.25  # luma step (display space) to a neighbour that triggers AA
        self.aa_depth_jump = 0.02  # relative jump of the fluid's distance that triggers AA
        self.spacing = None if particle_spacing is None else float(particle_spacing)
        self.surface = None
        self.spike_grid = None
        self.timings = {}
        self.profile = False  # True: ti.sync() between stages and fill self.timings (ms)
        self.last_aa_pixels = 0
        self._x = None
        self._h = None
        self.configure(render_cfg, spikes_cfg, material, applied_field=applied_field, aa=aa, gravity=gravity)
        if self.spacing is not None:
            self._build(self.spacing)

    def shape(self) -> tuple:
        """What this renderer's fields and compiled kernels depend on (everything else: configure)."""
        return (self.width, self.height, int(self.cfg.grid), tuple(float(c) for c in self.size),
                self.spacing, self.smoothing, self.n_max)

    def configure(self, render_cfg, spikes_cfg=None, material=None, *, applied_field=False, aa=True, gravity=9.81):
        """Set the scene's look (camera, light, material, spikes) without allocating anything.

        The frame size and ``render_cfg.grid`` must stay as built (see :meth:`shape`).
        """
        if (int(render_cfg.width), int(render_cfg.height)) != (self.width, self.height):
            raise ValueError("configure can not change the frame size; build a new Renderer")
        if self.surface is not None and int(render_cfg.grid) != int(self.cfg.grid):
            raise ValueError("configure can not change render.grid; build a new Renderer")
        self.cfg = render_cfg
        self.spikes_enabled = spikes_cfg is not None and bool(_get(spikes_cfg, "enabled", True))
        self.spikes_cfg = SimpleNamespace(**{k: _get(spikes_cfg, k, v) for k, v in _SPIKE_DEFAULTS.items()})
        mat = {k: float(_get(material, k, v)) for k, v in _MATERIAL_DEFAULTS.items()}
        self.material = SimpleNamespace(**mat)
        self.g = float(gravity)
        d_rho = mat["rest_density"] - mat["outer_density"]
        self.Mc = sp.critical_magnetization(mat["rest_density"], mat["outer_density"], self.g,
                                            mat["surface_tension"], mat["susceptibility"])
        self.lambda_c = sp.critical_wavelength(d_rho, self.g, mat["surface_tension"])
        self.applied_field = bool(applied_field)
        self.aa = bool(aa)
        self.camera = None  # set up again on the next frame (the target may come from the positions)
        if self.spike_grid is not None:
            self.spike_grid.configure(self.Mc, self.lambda_c, self.material.susceptibility, self.spikes_cfg,
                                      applied_field=self.applied_field)
            self.spike_grid.reset()

    # ------------------------------------------------------------------ setup
    def _build(self, spacing):
        self.spacing = spacing
        self.surface = SurfaceGrid(self.size, int(self.cfg.grid), spacing, self.smoothing)
        self.spike_grid = SpikeGrid(self.surface, self.Mc, self.lambda_c, self.material.susceptibility,
                                    self.spikes_cfg, applied_field=self.applied_field)
        self.marcher = RayMarcher(self.surface, self.spike_grid, self.width, self.height)

    def _setup_camera(self, target_guess):
        target = self.cfg.camera_target
        target = np.asarray(target_guess if target is None else target, float)
        self.camera = auto_camera(self.size, target, float(self.cfg.fov), self.width, self.height,
                                  position=self.cfg.camera_position)

    def _params(self):
        p = np.zeros(N_PRM, np.float64)
        cam = self.camera
        f, r, u = cam.basis()
        p[P_CAM:P_CAM + 3] = cam.position
        p[P_CAM + 3:P_CAM + 6] = f
        p[P_CAM + 6:P_CAM + 9] = r
        p[P_CAM + 9:P_CAM + 12] = u
        p[P_CAM + 12] = cam.tan_half()
        p[P_CAM + 13] = self.width / self.height
        L = np.asarray(self.cfg.light_direction, float)
        p[P_LIGHT:P_LIGHT + 3] = L / max(np.linalg.norm(L), 1e-12)
        p[P_EXPOSURE] = float(self.cfg.exposure)
        dxmin = float(self.surface.dx.min())
        p[P_STEP] = float(self.cfg.march_step) * dxmin
        sg = self.spike_grid
        spiking = self.spikes_enabled and sg.max_height > 0.0 and sg.origin is not None
        # safe step per unit of -F: |grad phi| <= 1/(sigma sqrt(2 pi)) (a Gaussian-blurred step;
        # 0.8 margin for compressed regions with phi > 1); spikes steepen F by at most 1 + slope,
        # slope = height * k * max|grad S| (max|grad S| = 0.87 k for q = 1.5, measured in tests)
        # (the local height at each step is used, with 20 % margin for its variation)
        lip0 = 0.8 * self.surface.sigma * math.sqrt(2.0 * math.pi)
        p[P_LIPSCHITZ] = lip0
        p[P_LIP0] = lip0
        p[P_SLOPE] = 1.2 * sg.k * sp.profile_max_slope(SHARPNESS)
        p[P_SPIKES] = 1.0 if spiking else 0.0
        p[P_K] = sg.k
        if sg.origin is not None:
            p[P_ORIGIN:P_ORIGIN + 3] = sg.origin
        e1, e2 = sp.planform_axes(sg.mean_dir)
        p[P_E1:P_E1 + 3] = e1
        p[P_E2:P_E2 + 3] = e2
        p[P_NDIR:P_NDIR + 3] = sg.mean_dir
        # where spikes are the geometry's scale is the wavelength: 0.12 of it as the least step
        # (0.08 -> 0.12 changed 211 of 230k pixels of a close-up, at 25 % less march time)
        p[P_STEP_SPIKE] = max(p[P_STEP], 0.12 * 2.0 * math.pi / sg.k)
        p[P_MEAN_HEX] = sp.profile_mean("hexagonal", SHARPNESS)
        p[P_MEAN_SQ] = sp.profile_mean("square", SHARPNESS)
        p[P_SHARP] = SHARPNESS
        p[P_SQ_ABOVE] = float(self.spikes_cfg.square_above)
        p[P_SQ_BAND] = SQUARE_BAND
        p[P_PATTERN] = {"auto": 0, "hexagonal": 1, "square": 2}[self.spikes_cfg.pattern]
        p[P_EDGE] = 0.7 * 2.0 * cam.tan_half() / self.height  # ~0.7 px half-width
        p[P_AA] = 1.0 if self.aa else 0.0
        return p

    def _tick(self, name, t0):
        if self.profile:
            ti.sync()
            t1 = time.perf_counter()
            self.timings[name] = (t1 - t0) * 1e3
            return t1
        return t0

    # ------------------------------------------------------------------ API
    def render(self, x_field, n, h_field=None, t=0.0, dt=1.0 / 30.0):
        """Frame of the first n particles of x_field (ti.Vector.field(3, f32), m).

        h_field: ti.Vector.field(3, f32) of the field H (A/m) at the particles, or None (no
        spikes); dt advances the spike growth/decay state. Returns (height, width, 3) uint8.
        """
        n = int(n)
        if self.surface is None or self.camera is None:
            pos = x_field.to_numpy()[:n] if n > 0 else np.zeros((0, 3))
            if self.surface is None:
                self._build(estimate_spacing(pos) if n > 1 else float(self.size.max()) / 64.0)
            self._setup_camera(pos.mean(axis=0) if n > 0 else 0.5 * self.size)
        t0 = time.perf_counter()
        self.surface.build(x_field, n)
        t0 = self._tick("surface", t0)
        sg = self.spike_grid
        if self.spikes_enabled and h_field is not None:
            reach = sg.update(x_field, h_field, n, dt)
        else:
            reach = sg.update(x_field, None, n, dt)  # no field: spikes decay
            if not self.spikes_enabled:
                reach = 0.0
        # spikes rise (1 - <S>) of their height along the mean direction and sink <S>; 5 % margin
        means = (sp.profile_mean("hexagonal", SHARPNESS), sp.profile_mean("square", SHARPNESS))
        self.surface.dilate_blocks(reach, sg.height, direction=sg.mean_dir,
                                   up_fraction=min(1.0, 1.05 * (1.0 - min(means))),
                                   down_fraction=min(1.0, 1.05 * max(means)))
        self.marcher.set_params(self._params())
        t0 = self._tick("spikes", t0)
        self.last_aa_pixels = self.marcher.render(aa=self.aa, aa_threshold=self.aa_threshold,
                                                   depth_jump=self.aa_depth_jump)
        t0 = self._tick("march", t0)
        img = self.marcher.out.to_numpy()
        self._tick("readback", t0)
        return img

    def reset_spikes(self):
        """Forget the spike state (as after a long time without field)."""
        if self.spike_grid is not None:
            self.spike_grid.reset()

    reset = reset_spikes  # the renderer's only time-dependent state is the spikes'

    def render_numpy(self, positions, h=None, t=0.0, dt=1.0 / 30.0):
        """Convenience: positions (n, 3) and optional field h (n, 3) as numpy arrays."""
        positions = np.asarray(positions, np.float32)
        n = len(positions)
        if n > self.n_max:
            raise ValueError(f"{n} particles > n_max {self.n_max}")
        if self._x is None:
            self._x = ti.Vector.field(3, ti.f32, shape=max(self.n_max, 1))
            self._h = ti.Vector.field(3, ti.f32, shape=max(self.n_max, 1))
        buf = np.zeros((max(self.n_max, 1), 3), np.float32)
        buf[:n] = positions
        self._x.from_numpy(buf)
        hf = None
        if h is not None:
            buf[:n] = np.asarray(h, np.float32)
            self._h.from_numpy(buf)
            hf = self._h
        return self.render(self._x, n, hf, t=t, dt=dt)

    def field_at(self, points) -> np.ndarray:
        """Implicit surface function F (> 0 inside) at points (n, 3), spikes included, as of the
        last rendered frame."""
        return self.marcher.field_at(points)
