"""The magnetics stage of a step: external field -> all-pairs magnetization -> Kelvin force
(optionally with the free surface's magnetic normal traction, kelvin_force.py).

Built by Simulation only when the scene has magnets (so a scene without them compiles and runs
none of this). Re-solves the magnetization every `magnetization.every` steps, warm-started
from the previous solution plus the change of the applied field. In between, the particles' own
contribution H - H_ext of the last solve is kept and the current H_ext added: that follows a moving
magnet exactly and leaves only the particles' motion as error (docs/magnetization, study 2, measures
both against a fresh solve at every step; study 3 the solver tolerance). Non-convergence is
recorded in `last_info` (and the step stats), never silent.

Cost accounting (always on, no synchronisation): ``solves``, ``matvecs`` (all-pairs products)
and ``steps`` since the last reset. With ``sim.profile = True`` the stage also sums the wall
time of its parts in ``timings`` (seconds; keys ``h_ext``, ``solve``, ``products`` (inside
``solve``), ``refresh``, ``kelvin``), synchronised like Simulation's own per-stage times (its
"forces" stage includes this one), and their CPU time (all threads, ``time.process_time``) in
``cpu_timings``: on a shared machine the CPU time of a stage is steadier than its wall time.
"""
import time
import weakref

import numpy as np
import taichi as ti


@ti.kernel
def _refresh(H: ti.template(), h_ext: ti.template(), h_ext_solved: ti.template(), n: ti.i32):
    for i in range(n):
        H[i] += h_ext[i] - h_ext_solved[i]
        h_ext_solved[i] = h_ext[i]


@ti.kernel
def _copy(src: ti.template(), dst: ti.template(), n: ti.i32):
    for i in range(n):
        dst[i] = src[i]

from .kelvin_force import add_kelvin_force, surface_potential
from .magnetization import MagnetizationSolver
from .magnets import MagnetSet


class MagneticsStage:
    def __init__(self, p, s):
        self._owner = None  # the Simulation stepping it (bind)
        self.magnets = MagnetSet(max(1, len(s.magnets)))
        cap = p.cap  # sized for the capacity: a scene with fewer particles reuses them
        self.h_ext = ti.Vector.field(3, ti.f32, cap)
        self.h_ext_solved = ti.Vector.field(3, ti.f32, cap)  # H_ext that the current H was solved with
        self.solver = MagnetizationSolver(cap)
        self.potential_cap = ti.field(ti.f32, ())  # the pressure gauge's ceiling (kelvin_force.py)
        self.timings: dict = {}
        self.cpu_timings: dict = {}
        self.configure(s)
        self.reset()

    def bind(self, sim):
        """Step for ``sim`` (held weakly: the stage outlives it in the core pool, simulation.py)."""
        self._owner = weakref.ref(sim)

    @property
    def sim(self):
        return self._owner()

    def configure(self, s):
        """The scene's magnetics values (no field allocated)."""
        self.cfg = s.magnetization
        self.chi = float(s.material.susceptibility)
        self.a_max = float(self.cfg.kelvin_force_max) * 9.81
        # the free surface's magnetic normal traction (kelvin_force.py): the mound over a magnet follows
        # the full ferrohydrodynamic Bernoulli balance with it (tests/test_mound.py), half of it at chi = 1
        # without; with it the surface turns Rosensweig-unstable above Mc. magnetization.normal_traction
        self.normal_traction = bool(self.cfg.normal_traction)
        # the Kelvin potential above its free-surface level goes to the pressure (kelvin_force.py)
        self.pressure_gauge = bool(self.cfg.pressure_gauge)
        # the free surface's magnetic normal traction mu0 M_n^2 / 2, as the gauge term of kelvin_force.py
        # with the normal taken as "up" (against gravity; +z without gravity)
        g = [float(c) for c in s.solver.gravity]
        gn = sum(c * c for c in g) ** 0.5
        self.up = tuple(-c / gn for c in g) if gn > 0 else (0.0, 0.0, 1.0)

    def reset(self):
        """Forget the last solution (warm start) and the counters, as at t = 0."""
        self.solver.reset()
        self.h_ext_solved.fill(0.0)
        self.potential_cap[None] = float("inf")  # no ceiling before the first step's (kelvin_force.py)
        self.calls = 0
        self.last_info: dict = {}
        self.unconverged = 0  # solves that did not reach tol
        self.solves = 0
        self.matvecs = 0
        self.steps = 0
        self.timings = {}
        self.cpu_timings = {}

    @staticmethod
    def _now():
        return time.perf_counter(), time.process_time()

    def _lap(self, key, t0):
        """Add the wall and CPU time since t0 (synchronised) to timings[key] and
        cpu_timings[key]; return now. Profiling only."""
        ti.sync()
        now = self._now()
        self.timings[key] = self.timings.get(key, 0.0) + now[0] - t0[0]
        self.cpu_timings[key] = self.cpu_timings.get(key, 0.0) + now[1] - t0[1]
        return now

    def update_field(self, states):
        """External field and magnetization at the current particle positions."""
        p = self.sim.p
        prof = bool(getattr(self.sim, "profile", False))
        if prof:
            ti.sync()
            t = self._now()
        self.magnets.update(states)
        self.magnets.fill_external(p.x, p.n_fluid, self.h_ext)
        if prof:
            t = self._lap("h_ext", t)
        if self.calls % self.cfg.every == 0:
            self.solver.profile = prof
            s0 = self.solver.product_seconds
            info = self.solver.solve(
                p.x, p.n_fluid, self.h_ext, p.V0, self.chi, p.spacing,
                method=self.cfg.method, tol=self.cfg.tol, max_iter=self.cfg.max_iter, warm_start=True,
            )
            self.last_info = info
            self.solves += 1
            self.matvecs += int(info.get("matvecs", 0))
            if not info.get("converged", True):
                self.unconverged += 1
            _copy(self.h_ext, self.h_ext_solved, p.n_fluid)
            if prof:
                self.timings["products"] = self.timings.get("products", 0.0) + self.solver.product_seconds - s0
                t = self._lap("solve", t)
        else:
            _refresh(self.solver.H, self.h_ext, self.h_ext_solved, p.n_fluid)
            if prof:
                t = self._lap("refresh", t)
        self.calls += 1

    def add_forces(self, states) -> dict:
        """The Kelvin force into p.a; returns the stage's stats (the last solve's iterations and
        convergence, the unconverged count) for the step stats."""
        self.update_field(states)
        if self.chi > 0:
            prof = bool(getattr(self.sim, "profile", False))
            if prof:
                t = self._now()
            tr = float(self.normal_traction)
            cap = None
            if self.pressure_gauge:
                surface_potential(self.sim.p, self.solver.H, self.chi, self.potential_cap, tr, self.up)
                cap = self.potential_cap
            add_kelvin_force(self.sim.p, self.solver.H, self.chi, self.a_max, 0, tr, self.up, cap)
            if prof:
                self._lap("kelvin", t)
        self.steps += 1
        info = self.last_info
        return {"iterations": int(info.get("iterations", 0)), "converged": bool(info.get("converged", True)),
                "unconverged": self.unconverged, "solves": self.solves}

    def cost(self) -> dict:
        """Counters since the last reset: steps, solves, matvecs, matvecs per solve and per step."""
        return dict(steps=self.steps, solves=self.solves, matvecs=self.matvecs,
                    matvecs_per_solve=self.matvecs / self.solves if self.solves else 0.0,
                    matvecs_per_step=self.matvecs / self.steps if self.steps else 0.0)

    def potential_numpy(self):
        """The Kelvin potential phi (+ the traction term) at the fluid particles, J/m^3 (kelvin_force.py)."""
        H = self.field_numpy().astype(np.float64)
        mu0 = 4e-7 * np.pi
        pot = 0.5 * mu0 * self.chi * (H * H).sum(1)
        if self.normal_traction:
            pot += 0.5 * mu0 * (self.chi * (H @ np.asarray(self.up))) ** 2
        return pot

    def gauge_pressure_numpy(self):
        """(phi - C)+, in Pa: the part of the pressure the gauge leaves out of the solver's k (zero
        without the gauge); Simulation.pressures() adds it back."""
        if not (self.pressure_gauge and self.chi > 0) or self.steps == 0:
            return np.zeros(self.sim.n)
        return np.maximum(self.potential_numpy() - float(self.potential_cap[None]), 0.0)

    def field_numpy(self):
        return self.solver.H.to_numpy()[: self.sim.n]
