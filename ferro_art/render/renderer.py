"""Off-screen renderer: particles (+ field) -> RGB frame. Pure Taichi kernels, no window.

    model = spikes.spike_model(scene.material, scene.spikes, gravity)   # None: no spikes
    r = Renderer(scene.render, scene.container.size, n_max, model)
    rgb = r.render(x_field, n, h_field=H, dt=1 / scene.render.fps)   # (H, W, 3) uint8

Stages per frame: fluid-fraction grid from the positions (``surface.py``), spike state from
the field at the particles (``spike_grid.py``), ray march (``raymarch.py``: the spike field of
``spike_field.py``, the studio of ``studio.py``). The spike model comes from the scene
(``ferro_art.spikes``): the renderer computes no onset physics. Without a field
(``h_field=None``) or without a spike model there are no spikes.
"""
import math
import time

import numpy as np
import taichi as ti

from .. import spikes as sp
from ..engine import pool
from ..scene import section_defaults, with_changes
from .camera import auto_camera
from .raymarch import RayMarcher
from .spike_grid import SpikeGrid
from .surface import SurfaceGrid

# stands in for the spike model while a scene has none (the spike grid keeps its fields): the
# schema's default fluid and spikes, never drawn (spikes_enabled is False then)
_NO_SPIKES = sp.spike_model(section_defaults("material"), with_changes(section_defaults("spikes"), enabled=True))
FLATTEN = 2.5  # sigma of the wide surface field, in particle spacings (surface.SurfaceGrid)
_PATTERNS = {"auto": 0, "hexagonal": 1, "square": 2}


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
    particles; spike_model: the scene's :class:`ferro_art.spikes.SpikeModel` (None: no spikes).
    particle_spacing: the fluid's spacing (None: estimated from the first frame's positions);
    smoothing: surface Gaussian sigma in spacings; aa: adaptive supersampling; sparse: trace
    every other pixel and interpolate where its traced neighbours agree (RayMarcher.render).
    """

    def __init__(self, render_cfg, container_size, n_max, spike_model=None, *,
                 particle_spacing=None, smoothing=0.8, aa=True, sparse=True, march=True):
        # march=False: surface and spike state only, no ray marcher (a frame cache's simulate
        # pass, run/cache.py, keeps the spike history without paying for the image fields)
        self.with_marcher = bool(march)
        self.size = np.asarray(container_size, float)
        self.n_max = int(n_max)
        self.width, self.height = int(render_cfg.width), int(render_cfg.height)
        self.smoothing = float(smoothing)
        self.aa_threshold = 0.25  # luma step (display space) to a neighbour that triggers AA
        self.aa_depth_jump = 0.02  # relative jump of the fluid's distance that triggers AA
        self.sparse = bool(sparse)  # trace every other pixel where the neighbours agree (raymarch)
        self.last_traced = 0  # rays traced for the last frame's pixel centres
        self.spacing = None if particle_spacing is None else float(particle_spacing)
        self.surface = None
        self.spike_grid = None
        self.timings = {}
        self.profile = False  # True: ti.sync() between stages and fill self.timings (ms)
        self.last_aa_pixels = 0
        self._x = None
        self._h = None
        self.configure(render_cfg, spike_model, aa=aa)
        if self.spacing is not None:
            self._build(self.spacing)

    def shape(self) -> tuple:
        """What this renderer's fields and compiled kernels depend on (everything else: configure)."""
        return (self.width, self.height, int(self.cfg.grid), tuple(float(c) for c in self.size),
                self.spacing, self.smoothing, self.n_max)

    def configure(self, render_cfg, spike_model=None, *, aa=True):
        """Set the scene's look (camera, light, spikes) without allocating anything.

        The frame size and ``render_cfg.grid`` must stay as built (see :meth:`shape`).
        """
        if (int(render_cfg.width), int(render_cfg.height)) != (self.width, self.height):
            raise ValueError("configure can not change the frame size; build a new Renderer")
        if self.surface is not None and int(render_cfg.grid) != int(self.cfg.grid):
            raise ValueError("configure can not change render.grid; build a new Renderer")
        if spike_model is not None and spike_model.sharpness != sp.SHARPNESS:
            raise ValueError(f"the ray marcher draws spike profiles of sharpness {sp.SHARPNESS} only")
        self.cfg = render_cfg
        self.spike_model = spike_model
        self.spikes_enabled = spike_model is not None
        self.aa = bool(aa)
        self.camera = None  # set up again on the next frame (the target may come from the positions)
        self._view = None  # the frame record's camera and look members (_view_params)
        if self.spike_grid is not None:
            self.spike_grid.configure(spike_model or _NO_SPIKES)
            self.spike_grid.reset()

    # ------------------------------------------------------------------ setup
    def _build(self, spacing):
        self.spacing = spacing
        self._view = None
        # flatten: SPH noise on a still pool takes the wide field's level (surface.py); the heap,
        # spikes and droplets keep the fine one (still pool 0.045 -> 0.029 spacings RMS)
        # the fields live in a core that the next Renderer of this shape takes once this one is
        # gone (engine/pool.py): its kernels are then not compiled again
        key = pool.core_key("renderer", tuple(float(c) for c in self.size), int(self.cfg.grid), float(spacing),
                            self.smoothing, FLATTEN, self.width, self.height, self.with_marcher)
        self.surface, self.spike_grid, self.marcher = pool.acquire(self, key, self._build_core)
        self.spike_grid.configure(self.spike_model or _NO_SPIKES)
        self.spike_grid.reset()

    def _build_core(self):
        surface = SurfaceGrid(self.size, int(self.cfg.grid), self.spacing, self.smoothing, flatten=FLATTEN)
        spike_grid = SpikeGrid(surface, self.spike_model or _NO_SPIKES)
        marcher = RayMarcher(surface, spike_grid, self.width, self.height) if self.with_marcher else None
        return surface, spike_grid, marcher

    def _setup_camera(self, target_guess):
        target = self.cfg.camera_target
        target = np.asarray(target_guess if target is None else target, float)
        self.camera = auto_camera(self.size, target, float(self.cfg.fov), self.width, self.height,
                                  position=self.cfg.camera_position)
        self._view = None

    def _view_params(self):
        """The members of the frame record that only the camera and the look set (cached until
        configure(), the camera or the render config changes: a study may swap ``cfg`` directly)."""
        key = (self.cfg, self.camera, self.spike_model, self.surface)  # held, compared by identity
        if self._view is None or any(a is not b for a, b in zip(key, self._view_key)):
            self._view_key = key
            cam = self.camera
            f, r, u = cam.basis()
            L = np.asarray(self.cfg.light_direction, float)
            m = self.spike_model or _NO_SPIKES
            step = float(self.cfg.march_step) * float(self.surface.dx.min())
            self._view = dict(
                cam_pos=tuple(cam.position), cam_fw=tuple(f), cam_rt=tuple(r), cam_up=tuple(u),
                tan_half=float(cam.tan_half()), aspect=self.width / self.height,
                key=tuple(L / max(np.linalg.norm(L), 1e-12)), exposure=float(self.cfg.exposure),
                step=step,
                # safe step per unit of -F: |grad phi| <= 1/(sigma sqrt(2 pi)) (a Gaussian-blurred step;
                # 0.8 margin for compressed regions with phi > 1); spikes steepen F by at most
                # 1 + slope, slope = height * k * max|grad S| (the local height at each step is used,
                # with 20 % margin for its variation)
                lipschitz=0.8 * self.surface.sigma * math.sqrt(2.0 * math.pi),
                edge=0.7 * 2.0 * cam.tan_half() / self.height,  # ~0.7 px half-width
                mean_hex=sp.profile_mean("hexagonal", m.sharpness), mean_sq=sp.profile_mean("square", m.sharpness),
                square_above=float(m.square_above), square_band=float(m.square_band),
            )
            self._max_slope = sp.profile_max_slope(m.sharpness)
        return self._view

    def _params(self) -> dict:
        """This frame's :data:`params.FrameParams` members (plain numbers and 3-tuples)."""
        sg = self.spike_grid
        m = self.spike_model or _NO_SPIKES
        prm = dict(self._view_params())
        spiking = self.spikes_enabled and sg.max_height > 0.0 and sg.origin is not None
        e1, e2 = sp.planform_axes(sg.mean_dir)
        prm.update(
            # where spikes are the geometry's scale is the wavelength: 0.12 of it as the least step
            # (0.08 -> 0.12 changed 211 of 230k pixels of a close-up, at 25 % less march time)
            step_spike=max(prm["step"], 0.12 * 2.0 * math.pi / sg.k),
            slope=1.2 * sg.k * self._max_slope,
            spikes=1 if spiking else 0, k=float(sg.k),
            origin=tuple(sg.origin) if sg.origin is not None else (0.0, 0.0, 0.0),
            ndir=tuple(sg.mean_dir), e1=tuple(e1), e2=tuple(e2),
            trough_full=sp.TROUGH_FULL * float(sg.lambda_c),
            pattern=self._pattern(m),
        )
        return prm

    def _pattern(self, m):
        # "auto" where no node reaches the square band's lower edge is hexagonal: the march then
        # skips the per-sample square weight (a second trilinear read)
        p = _PATTERNS[m.pattern]
        if p == 0 and self.spike_grid.max_ratio < m.square_above * (1.0 - m.square_band):
            p = 1
        return p

    def _tick(self, name, t0):
        if self.profile:
            ti.sync()
            t1 = time.perf_counter()
            self.timings[name] = (t1 - t0) * 1e3
            return t1
        return t0

    # ------------------------------------------------------------------ API
    def render(self, x_field, n, h_field=None, t=0.0, dt=None):
        """Frame of the first n particles of x_field (ti.Vector.field(3, f32), m).

        h_field: ti.Vector.field(3, f32) of the field H (A/m) at the particles, or None (no
        spikes); dt advances the spike growth/decay state (None: one frame of render.fps).
        Returns (height, width, 3) uint8.
        """
        reach = self.update_state(x_field, n, h_field, dt)
        return self.march(reach)

    def update_state(self, x_field, n, h_field=None, dt=None) -> float:
        """The first half of :meth:`render`: the surface grid from the positions and the spike
        state advanced by dt (the camera aimed on the first frame). Returns the spikes' reach (m)."""
        n = int(n)
        if dt is None:
            dt = 1.0 / float(self.cfg.fps)
        if self.surface is None or self.camera is None:
            pos = x_field.to_numpy()[:n] if n > 0 else np.zeros((0, 3))
            if self.surface is None:
                self._build(estimate_spacing(pos) if n > 1 else float(self.size.max()) / 64.0)
            self._setup_camera(pos.mean(axis=0) if n > 0 else 0.5 * self.size)
        t0 = time.perf_counter()
        self.surface.build(x_field, n)
        self._t_stage = self._tick("surface", t0)
        sg = self.spike_grid
        if self.spikes_enabled and h_field is not None:
            reach = sg.update(x_field, h_field, n, dt)
        else:
            reach = sg.update(x_field, None, n, dt)  # no field: spikes decay
            if not self.spikes_enabled:
                reach = 0.0
        return reach

    def march(self, reach: float):
        """The second half of :meth:`render`: blocks dilated by the spikes' reach, ray march, read back."""
        sg = self.spike_grid
        t0 = self._t_stage
        # spikes rise at most their height along the mean direction (the base of low ones does not
        # sink: spikes.trough_weight) and sink <S> of it; 5 % margin
        sharp = (self.spike_model or _NO_SPIKES).sharpness
        means = (sp.profile_mean("hexagonal", sharp), sp.profile_mean("square", sharp))
        self.surface.dilate_blocks(reach, sg.height, direction=sg.mean_dir, up_fraction=1.0,
                                   down_fraction=min(1.0, 1.05 * max(means)))
        self.marcher.set_params(self._params())
        t0 = self._tick("spikes", t0)
        # the last pass tones straight into a new array (the caller keeps it: a sink may hold the
        # previous frame): no tone-map pass, no read-back
        img = np.empty((self.height, self.width, 3), np.uint8)
        self.last_aa_pixels = self.marcher.render(aa=self.aa, aa_threshold=self.aa_threshold,
                                                   depth_jump=self.aa_depth_jump, sparse=self.sparse, dest=img)
        self.last_traced = self.marcher.traced_centres(self.sparse)
        t0 = self._tick("march", t0)
        self._tick("readback", t0)  # folded into the march (kept as a stage: 0)
        return img

    # ---- a frame from a stored state (run/cache.py) -------------------------------------------
    def camera_target(self):
        """Where the camera looks (m), or None before the first frame aimed it."""
        return None if self.camera is None else np.asarray(self.camera.target, float)

    def aim(self, target) -> None:
        """Aim the camera at ``target`` (m), as the first frame did (the preset's camera_target wins)."""
        self._setup_camera(target)

    def render_state(self, x_field, n, spike_state: dict, camera_target) -> np.ndarray:
        """The frame :meth:`render` drew for these positions, from its stored spike state
        (``SpikeGrid.get_state`` after that frame's update) and camera target: the surface is built
        from the positions, the spike state restored (no update, so no dt), then the same march."""
        n = int(n)
        if self.surface is None:
            pos = x_field.to_numpy()[:n] if n > 0 else np.zeros((0, 3))
            self._build(estimate_spacing(pos) if n > 1 else float(self.size.max()) / 64.0)
        self.aim(camera_target)
        t0 = time.perf_counter()
        self.surface.build(x_field, n)
        self._t_stage = self._tick("surface", t0)
        self.spike_grid.set_state(spike_state)
        return self.march(self.spike_grid.max_height if self.spikes_enabled else 0.0)

    def reset_spikes(self):
        """Forget the spike state (as after a long time without field)."""
        if self.spike_grid is not None:
            self.spike_grid.reset()

    reset = reset_spikes  # the renderer's only time-dependent state is the spikes'

    def render_numpy(self, positions, h=None, t=0.0, dt=None):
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
