"""Simulation: owns the particle fields; `step()` reads like the method, on one screen.

The step only orchestrates models, each in its own module:
- a pressure solver (pressure_dfsph.DFSPH, pressure_wcsph.WCSPH), with one interface:
  ``configure(scene)``, ``reset()``, ``before_forces(dt_prev)`` (DFSPH: the divergence solve),
  ``dt_limits(h, v_max)`` (WCSPH: its sound speed), ``advance_velocities(dt, dt_prev)`` (the kick of the
  non-pressure forces and the pressure), ``stats()``, ``pressure_ratio(n)``;
- named force stages (forces.py: viscosity, surface tension, magnetics), each returning its stats;
- the container (walls.py's map inside the pressure terms, boundary.py's clamp behind it).
The engine does no I/O. Magnetics (external field, all-pairs magnetization, Kelvin force) is
imported and compiled only when the scene has magnets.
"""

import math
import os
import time as _time
from dataclasses import dataclass

import numpy as np
import taichi as ti

from ..scene import count_fluid_particles, lattice_counts, load_preset
from ..scene.animation import magnet_states
from . import backend, pool
from .boundary import CLAMP_MARGIN, calibrate_boundary, drift_and_contain
from .density import compute_density
from .forces import force_stages
from .integrate import clear_and_gravity
from .neighbours import MAX_NEIGHBOURS
from .particles import Particles
from .timestep import choose_dt, max_speed_and_acceleration

PERTURB_ENV = "FERRO_ART_PERTURB"  # spacings; see fluid_positions
SUPPORT = 2.0  # support radius h in particle spacings (kernels.py explains why not the paper's 1.3)


class SimulationError(RuntimeError):
    """The simulation can not go on (NaN/Inf, time step below min_dt); the message says why."""


def fluid_positions(scene) -> np.ndarray:
    """Initial fluid particles: a cubic lattice in every block, jittered by the scene's seed."""
    dx = scene.particles.spacing
    blocks = []
    for b in scene.fluid:
        n = lattice_counts(b, dx)
        axes = [b.min[a] + (np.arange(n[a]) + 0.5) * dx for a in range(3)]
        g = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        blocks.append(g)
    x = np.concatenate(blocks)
    if scene.particles.jitter > 0:
        rng = np.random.default_rng(scene.seed)
        x = x + rng.uniform(-1, 1, x.shape) * scene.particles.jitter * dx
    perturb = float(os.environ.get(PERTURB_ENV, "0") or 0)
    if perturb > 0:
        # a robustness study, not physics: nudge every start by `perturb` spacings with a generator of
        # its own, so that a test which pins one machine's trajectory (float32 rounding differs from
        # one CPU to the next) fails here too (issue 20, item 0; tests/README.md)
        x = x + np.random.default_rng(20).uniform(-1, 1, x.shape) * perturb * dx
    size = np.asarray(scene.container.size)
    return np.clip(x, 0.25 * dx, size - 0.25 * dx).astype(np.float32)



STEP_SHARE = 0.8  # step_toward: a frame's last piece above this share of the free step goes in two halves

@dataclass
class StepStats:
    dt: float = 0.0
    dt_limit: str = ""
    dt_limit_free: str = ""  # the limit of the free step, before a frame's end shortened it ("frame")
    max_speed: float = 0.0
    max_acceleration: float = 0.0  # the largest non-pressure acceleration (m/s^2)
    net_acceleration: float = 0.0  # the largest unbalanced one (net over the last step + the force's change; timestep.py)
    density_iterations: int = 0
    divergence_iterations: int = 0
    density_error: float = 0.0
    clamped: int = 0
    magnetization_iterations: int = 0
    magnetization_converged: bool = True
    # this step's neighbour build (neighbours.py): neighbours dropped from full lists, the particles
    # that lost some, and the largest neighbour count among them (0, 0, 0: nothing truncated)
    neighbour_overflow: int = 0
    neighbour_overflow_particles: int = 0
    neighbour_max: int = 0


def state_shape(scene) -> tuple:
    """What the Taichi fields and compiled kernels of a Simulation depend on.

    Two scenes with the same shape share one Simulation if the fluid fits its capacity
    (:func:`fluid_capacity`): the container (the walls and the grid), the spacing and
    rest density (compile-time constants of the SPH kernels), the pressure solver and the number
    of magnets (the magnetics fields). All other values (the fluid blocks up to the capacity,
    magnets, material constants but rho0, solver tolerances, seed) are set by reset().
    """
    s = scene
    shape = (
        ("container", tuple(float(c) for c in s.container.size)),
        ("spacing", float(s.particles.spacing)),
        ("rest_density", float(s.material.rest_density)),
        ("pressure", s.solver.pressure),
        ("magnets", len(s.magnets)),
    )
    m = int(s.particles.max_neighbours)
    # the neighbour lists' width, named only when not the default: the shapes (and the frame caches'
    # snapshots) of scenes from before the key stay what they were
    return shape + ((("max_neighbours", m),) if m != MAX_NEIGHBOURS else ())


def fluid_capacity(scene) -> int:
    """Fluid particles the fields hold: the scene's own count, or ``particles.capacity`` if larger."""
    return max(count_fluid_particles(scene), int(scene.particles.capacity))


def _shape_diff(a, b) -> str:
    da, db = dict(a), dict(b)
    default = {"max_neighbours": MAX_NEIGHBOURS}  # left out of a shape at its default
    keys = list(da) + [k for k in db if k not in da]
    pairs = [(k, da.get(k, default.get(k)), db.get(k, default.get(k))) for k in keys]
    return ", ".join(f"{k}: {va!r} -> {vb!r}" for k, va, vb in pairs if va != vb) or "same shape"


class Simulation:
    """SPH ferrofluid. ``Simulation(scene_or_path, arch="auto")``; ``step()``, ``advance(seconds)``."""

    # the acceleration limit reads the net acceleration over the last step where the pressure is
    # implicit (timestep.py); False: the non-pressure forces' alone, as before issue 21 (a comparison)
    net_acceleration_limit = True

    def __init__(self, scene, arch: str = "auto"):
        if not hasattr(scene, "solver"):
            scene = load_preset(scene)
        self.arch = backend.init(arch)
        self.scene = s = scene
        dx = s.particles.spacing
        self.h = SUPPORT * dx
        self.size = np.asarray(s.container.size, np.float32)
        self.shape = state_shape(s)
        xf = fluid_positions(s)
        self.n = len(xf)
        self.capacity = fluid_capacity(s)
        # every Taichi field of the scene is allocated once, in a core: reset() and a reload of a
        # scene of the same shape (state_shape) write into them, and so does the next Simulation of
        # this shape once this one is gone (pool.py), so the kernels compiled for these fields are
        # reused (a new field instance would compile every kernel again: ~2-20 s)
        core = pool.acquire(self, pool.core_key("simulation", self.shape, self.capacity), lambda: self._build_core(s))
        self.p, self.pressure, self.magnetics = core
        if self.magnetics is not None:
            self.magnetics.bind(self)  # weakly: the core must not keep this Simulation alive
        self.size_vec = ti.Vector(list(map(float, self.size)))
        self.profile = False  # benchmarks set True: per-stage times in self.timings (seconds, summed)
        self.resets = 0
        self._configure(s)
        self._initial_state(xf)

    def _build_core(self, s):
        """Allocate the fields: (Particles, pressure solver, magnetics stage or None)."""
        # DFSPH: the steepened wall map (walls.py); WCSPH, explicit, integrates the steep map with an
        # energy error at impacts (measured: +5 % of the potential energy in a dam break) and takes the plain image
        p = Particles(self.capacity, s.particles.spacing, self.h, s.material.rest_density, self.size, self.h,
                      steep_walls=s.solver.pressure == "dfsph", max_neighbours=s.particles.max_neighbours)
        if s.solver.pressure == "dfsph":
            from .pressure_dfsph import DFSPH as Solver
        else:
            from .pressure_wcsph import WCSPH as Solver
        magnetics = None
        if s.magnets:  # only a scene with magnets pays for magnetics (compile and run)
            from .magnetics_stage import MagneticsStage

            magnetics = MagneticsStage(p, s)
        return p, Solver(p, s), magnetics

    def _configure(self, s):
        """The scene's values (no field is allocated): forces, gravity, solver settings."""
        self.scene = s
        self.gravity = ti.Vector(list(s.solver.gravity))
        self.gravity_norm = math.sqrt(sum(float(c) ** 2 for c in s.solver.gravity))
        self.pressure.configure(s)
        if self.magnetics is not None:
            self.magnetics.configure(s)
        self.forces = force_stages(self, s.material)

    def _initial_state(self, xf=None):
        """Particles at their start positions, at rest; every warm start and counter cleared.

        ``xf``: the fluid's start positions of a (new) scene; None: the last ones again, with the
        walls calibrated for them (a plain reset: ~1 ms instead of ~10)."""
        p = self.p
        if xf is not None:
            self.n = len(xf)
            p.set_count(self.n)
            unused = np.zeros((p.cap - self.n, 3), np.float32)  # slots past the count: never read
            self._x0 = np.concatenate([xf, unused])
            p.x.from_numpy(self._x0)
            p.vol.fill(p.V0)
            p.neighbours()
            self.boundary_gamma = calibrate_boundary(p, xf, self.size)
        else:
            p.x.from_numpy(self._x0)
            p.walls.gamma[None] = self.boundary_gamma
        p.v.fill(0.0)
        p.a.fill(0.0)
        p.v_last.fill(0.0)
        p.a_last.fill(0.0)
        self.net_valid = False  # p.v_last holds the velocities of the last step's dt choice (_choose_dt)
        self.pressure.reset()
        if self.magnetics is not None:
            self.magnetics.reset()
        self.overrides: dict = {}
        self.time = 0.0
        self.steps = 0
        self.dt = self.scene.solver.max_dt * 0.1
        self.dt_free = self.scene.solver.max_dt
        self.stats = StepStats()
        self.stage_stats: dict = {}  # each force stage's own stats of the last step, by name
        self.clamped_worst = 0  # most particles the container clamp caught in one step since the reset
        # neighbour truncation since the reset: steps that dropped any, and the largest count a list
        # needed (a monitor looking once a frame sees the steps between its looks through these)
        self.neighbour_overflow_steps = 0
        self.neighbour_overflow_worst = 0  # most neighbours dropped in one step
        self.neighbour_max_worst = 0
        self.wall_seconds = 0.0
        self.timings: dict = {}

    def compatible(self, scene) -> bool:
        """True when ``scene`` fits the fields allocated here (see :func:`state_shape`): the same
        shape and at most ``capacity`` fluid particles."""
        return state_shape(scene) == self.shape and count_fluid_particles(scene) <= self.capacity

    def reset(self, scene=None) -> None:
        """Back to t = 0 in place: no field is allocated, no kernel compiled.

        ``scene``: another scene of the same shape (a hot reload that changed values: magnets,
        viscosity, solver tolerances, seed, ...) to continue with; ValueError when it does not fit.
        """
        if scene is not None:
            if not self.compatible(scene):
                n = count_fluid_particles(scene)
                why = _shape_diff(self.shape, state_shape(scene)) if state_shape(scene) != self.shape else \
                    f"{n} fluid particles > capacity {self.capacity}"
                raise ValueError("scene does not fit this Simulation's fields (shape): " + why)
            self._configure(scene)
        self._initial_state(fluid_positions(scene) if scene is not None else None)
        self.resets += 1

    # ---- one step -------------------------------------------------------------------------
    def _lap(self, stage):
        """Per-stage wall time when profiling (benchmarks): sync so the GPU/CPU work is counted."""
        if self.profile:
            ti.sync()
            now = _time.perf_counter()
            self.timings[stage] = self.timings.get(stage, 0.0) + now - self._t_lap
            self._t_lap = now

    def step(self, max_dt=None) -> float:
        """Advance by one adaptive time step (at most ``max_dt``); return the dt taken."""
        t0 = self._t_lap = _time.perf_counter()
        p = self.p
        p.neighbours()
        self._lap("neighbours")
        compute_density(p)
        self._lap("density")
        self.pressure.before_forces(self.dt)
        self._lap("divergence_solve")
        clear_and_gravity(p, self.gravity)
        for stage in self.forces:
            out = stage.apply()
            if out:
                self.stage_stats[stage.name] = out
        self._lap("forces")
        dt = self._choose_dt(max_dt)
        self.pressure.advance_velocities(dt, self.dt)  # self.dt: the step before
        self._lap("pressure_solve")
        # x += dt v, and the container's clamp behind the walls: the last line, counted
        self.stats.clamped = drift_and_contain(p, dt, self.size_vec, CLAMP_MARGIN * p.spacing)
        self.clamped_worst = max(self.clamped_worst, self.stats.clamped)
        self._lap("integrate")
        self._record(dt)
        self.dt = dt
        self.time += dt
        self.steps += 1
        self.wall_seconds += _time.perf_counter() - t0
        return dt

    def _choose_dt(self, max_dt):
        s, st = self.scene, self.stats
        # the net acceleration over the last step (timestep.py): with an implicit pressure only, and
        # once there is a last step
        net = self.net_acceleration_limit and self.net_valid and self.pressure.name == "dfsph" and self.dt > 0
        vmax, amax, bad, dropped, lost, most, anet = max_speed_and_acceleration(self.p, 1.0 / self.dt if net else 0.0)
        self.net_valid = True
        st.neighbour_overflow, st.neighbour_overflow_particles, st.neighbour_max = int(dropped), int(lost), int(most)
        if dropped > 0:
            self.neighbour_overflow_steps += 1
            self.neighbour_overflow_worst = max(self.neighbour_overflow_worst, st.neighbour_overflow)
            self.neighbour_max_worst = max(self.neighbour_max_worst, st.neighbour_max)
        if bad > 0:
            raise SimulationError(f"t = {self.time:.5f} s, step {self.steps}: {int(bad)} particles have NaN/Inf state; stopping")
        vmax, amax = float(vmax), float(amax)  # Python floats: dt and time stay float64, never float32
        st.max_acceleration, st.net_acceleration = amax, float(anet) if net else amax
        # the limit only relaxes where the pressure balances the forces: never below the non-pressure
        # one's, never beyond gravity's (timestep.py)
        a_lim = max(min(amax, st.net_acceleration), min(amax, self.gravity_norm))
        dt, st.dt_limit = choose_dt(s.solver, s.material, self.h, self.p.spacing, vmax, a_lim,
                                    self.pressure.dt_limits(self.h, vmax))
        self.dt_free = dt  # the step the limits allow, before a frame's end shortens it (step_toward)
        st.dt_limit_free = st.dt_limit
        if max_dt is not None and max_dt < dt:
            dt, st.dt_limit = max_dt, "frame"
        if dt < s.solver.min_dt and st.dt_limit != "frame":
            raise SimulationError(
                f"t = {self.time:.5f} s: time step {dt:.3g} s ({st.dt_limit} limit, v_max {vmax:.3g} m/s, "
                f"a_max {amax:.3g} m/s^2, net {st.net_acceleration:.3g}) fell below solver.min_dt = {s.solver.min_dt:g} s; stopping"
            )
        st.max_speed = vmax
        return dt

    def _record(self, dt):
        """The step stats, from what the models report."""
        st = self.stats
        st.dt = dt
        ps = self.pressure.stats()
        st.density_iterations = int(ps.get("density_iterations", 0))
        st.divergence_iterations = int(ps.get("divergence_iterations", 0))
        st.density_error = float(ps.get("density_error", 0.0))
        mag = self.stage_stats.get("magnetics")
        if mag:
            st.magnetization_iterations = int(mag.get("iterations", 0))
            st.magnetization_converged = bool(mag.get("converged", True))

    def advance(self, seconds: float) -> int:
        """Step until ``seconds`` more of simulated time have passed.

        What is left is spread evenly over the steps it still needs at the last step's size, so no
        step is a sliver: a step cut to a tiny remainder hands the pressure solve's warm start (a
        stiffness per unit of dt^2) to the next full step as a huge correction (measured: a
        0.013 ms step before a 1 ms one took the kinetic energy of a resting pool 100-fold up).
        """
        end = self.time + seconds
        n = 0
        while self.time < end - 1e-12:
            self.step_toward(end)
            n += 1
        return n

    def step_toward(self, end: float):
        """One step towards time ``end``, no longer than what is left spread evenly over the steps
        it needs at the last step's size (see :meth:`advance`). Returns the step's stats."""
        left = end - self.time
        free = max(self.dt_free, 1e-12)
        pieces = max(1, math.ceil(left / free - 1e-6))
        if pieces == 1 and STEP_SHARE * free < left < free * (1.0 - 1e-6):
            # the last piece is nearly (not exactly) a whole free step: the limits may shrink this
            # step a little and leave a sliver, so it goes in two halves (a whole free step, as
            # with a fixed step, is taken whole)
            pieces = 2
        return self.step(max_dt=left / pieces)

    # ---- snapshot (a frame cache resumes from it: run/cache.py) -------------------------------
    # every field a later step reads before writing it: positions, velocities, the volumes, the
    # DFSPH warm starts (k, kv) and, to be safe, what a step recomputes (a, rho, factor, normal),
    # so that a restored run steps exactly as the run it was taken from
    SNAPSHOT_FIELDS = ("x", "v", "a", "vol", "rho", "factor", "k", "kv", "normal")
    _MAG_FIELDS = ("H", "M")  # the magnetization solver's (H is read by the steps between solves)
    _MAG_COUNTERS = ("calls", "unconverged", "solves", "matvecs", "steps")

    def snapshot(self) -> dict:
        """The whole dynamic state as numpy arrays and plain values (restore() takes it back):
        stepping on from a restored snapshot gives the same particles, bit for bit, as stepping
        on from the moment it was taken (tests/test_cache.py)."""
        p = self.p
        snap = {f"p.{f}": getattr(p, f).to_numpy() for f in self.SNAPSHOT_FIELDS}
        snap["walls.gamma"] = np.float64(p.walls.gamma[None])
        snap["p.v_last"] = p.v_last.to_numpy()
        snap["p.a_last"] = p.a_last.to_numpy()
        meta = dict(net_valid=bool(self.net_valid), n=self.n, time=self.time, steps=self.steps, dt=self.dt, dt_free=self.dt_free,
                    clamped_worst=self.clamped_worst, shape=repr(self.shape),
                    neighbour_overflow_steps=self.neighbour_overflow_steps,
                    neighbour_overflow_worst=self.neighbour_overflow_worst, neighbour_max_worst=self.neighbour_max_worst,
                    warm_dt=getattr(self.pressure, "warm_dt", lambda: None)())
        m = self.magnetics
        if m is not None:
            for f in self._MAG_FIELDS:
                snap[f"mag.{f}"] = getattr(m.solver, f).to_numpy()
            snap["mag.h_ext"] = m.h_ext.to_numpy()
            snap["mag.h_ext_solved"] = m.h_ext_solved.to_numpy()
            snap["mag.potential_cap"] = np.float64(m.potential_cap[None])  # the pressure gauge's ceiling
            w = m.solver.warm_state()
            if w is not None:
                snap["mag.warm_h"] = w["h"]
                if w["h_ext"] is not None:
                    snap["mag.warm_h_ext"] = w["h_ext"]
            meta["mag"] = {c: int(getattr(m, c)) for c in self._MAG_COUNTERS}
        snap["meta"] = meta
        return snap

    def restore(self, snap: dict) -> None:
        """Take back a :meth:`snapshot` of a Simulation of the same scene shape (ValueError otherwise)."""
        meta = snap["meta"]
        if meta["shape"] != repr(self.shape):
            raise ValueError(f"snapshot of another scene shape: {meta['shape']} (this one: {self.shape!r})")
        p = self.p
        self.n = int(meta["n"])
        p.set_count(self.n)
        for f in self.SNAPSHOT_FIELDS:
            getattr(p, f).from_numpy(np.asarray(snap[f"p.{f}"]))
        p.walls.gamma[None] = float(snap["walls.gamma"])
        # the net acceleration's reference (timestep.py); a snapshot from before it: the first step
        # after the restore is limited by the non-pressure forces
        ok = "p.v_last" in snap and "p.a_last" in snap
        if ok:
            p.v_last.from_numpy(np.asarray(snap["p.v_last"]))
            p.a_last.from_numpy(np.asarray(snap["p.a_last"]))
        self.net_valid = bool(meta.get("net_valid", False)) and ok
        self.time, self.steps = float(meta["time"]), int(meta["steps"])
        self.dt, self.dt_free = float(meta["dt"]), float(meta["dt_free"])
        self.clamped_worst = int(meta["clamped_worst"])
        self.neighbour_overflow_steps = int(meta.get("neighbour_overflow_steps", 0))
        self.neighbour_overflow_worst = int(meta.get("neighbour_overflow_worst", 0))
        self.neighbour_max_worst = int(meta.get("neighbour_max_worst", 0))
        if meta.get("warm_dt") is not None and hasattr(self.pressure, "set_warm_dt"):
            self.pressure.set_warm_dt(tuple(meta["warm_dt"]))
        m = self.magnetics
        if m is not None:
            for f in self._MAG_FIELDS:
                getattr(m.solver, f).from_numpy(np.asarray(snap[f"mag.{f}"]))
            m.h_ext.from_numpy(np.asarray(snap["mag.h_ext"]))
            m.h_ext_solved.from_numpy(np.asarray(snap["mag.h_ext_solved"]))
            if "mag.potential_cap" in snap:
                m.potential_cap[None] = float(snap["mag.potential_cap"])
            m.solver._warm = None
            if "mag.warm_h" in snap:
                m.solver.set_warm_start(snap["mag.warm_h"], snap.get("mag.warm_h_ext"))
            for c, v in meta["mag"].items():
                setattr(m, c, int(v))

    # ---- read-outs (numpy) ----------------------------------------------------------------
    def positions(self) -> np.ndarray:
        return self.p.x.to_numpy()[: self.n]

    def velocities(self) -> np.ndarray:
        return self.p.v.to_numpy()[: self.n]

    def densities(self) -> np.ndarray:
        """Density in kg/m^3."""
        return self.p.rho.to_numpy()[: self.n] * self.p.rho0

    def pressures(self) -> np.ndarray:
        """Pressure in Pa. DFSPH: rho0 (k + k_v), both solves act as pressure on the velocities
        (Bender & Koschier 2017); WCSPH: the Tait pressure. With magnets, plus the Kelvin potential's
        part that the pressure gauge keeps out of the solve (kelvin_force.py)."""
        p = self.pressure.pressure_ratio(self.n) * self.p.rho0
        if self.magnetics is not None:
            p = p + self.magnetics.gauge_pressure_numpy()
        return p

    def magnetic_field(self):
        """H at the fluid particles (A/m), or None for a scene without magnets."""
        return None if self.magnetics is None else self.magnetics.field_numpy()

    @property
    def particle_mass(self) -> float:
        return self.p.rho0 * self.p.V0

    def kinetic_energy(self) -> float:
        v = self.velocities().astype(np.float64)
        return 0.5 * self.particle_mass * float((v * v).sum())

    def potential_energy(self) -> float:
        """Gravitational potential energy relative to z = 0 (J)."""
        g = np.asarray(self.scene.solver.gravity, float)
        return -self.particle_mass * float((self.positions().astype(np.float64) @ g).sum())

    def set_overrides(self, overrides: dict) -> None:
        """Live control of magnets (OSC, audio): {index: {field: value}} over the keyframed state."""
        self.overrides = dict(overrides)

    def magnet_states(self):
        return magnet_states(self.scene.magnets, self.time, self.overrides)
