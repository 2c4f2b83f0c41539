"""The magnetics stage of a step: external field -> all-pairs magnetization -> Kelvin force.

Built by Simulation only when the scene has magnets (so a scene without them compiles and runs
none of this). Re-solves the magnetization every `magnetization.every` steps, warm-started
from the previous solution plus the change of the applied field. In between, the particles' own
contribution H - H_ext of the last solve is kept and the current H_ext added: that follows a moving
magnet exactly and leaves only the particles' motion as error (docs/magnetization: worst error
5.6 % instead of 8.0 % at k = 8). Non-convergence is recorded in `last_info` (and the step
stats), never silent.
"""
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

from .kelvin_force import add_kelvin_force
from .magnetization import MagnetizationSolver
from .magnets import MagnetSet


class MagneticsStage:
    def __init__(self, sim):
        s = sim.scene
        self.sim = sim
        self.magnets = MagnetSet(max(1, len(s.magnets)))
        cap = sim.p.cap  # sized for the capacity: a scene with fewer particles reuses them
        self.h_ext = ti.Vector.field(3, ti.f32, cap)
        self.h_ext_solved = ti.Vector.field(3, ti.f32, cap)  # H_ext that the current H was solved with
        self.solver = MagnetizationSolver(cap)
        self.configure(s)
        self.reset()

    def configure(self, s):
        """The scene's magnetics values (no field allocated)."""
        self.cfg = s.magnetization
        self.chi = float(s.material.susceptibility)
        self.a_max = float(self.cfg.kelvin_force_max) * 9.81

    def reset(self):
        """Forget the last solution (warm start) and the counters, as at t = 0."""
        self.solver.reset()
        self.h_ext_solved.fill(0.0)
        self.calls = 0
        self.last_info: dict = {}
        self.unconverged = 0  # solves that did not reach tol

    def update_field(self, states):
        """External field and magnetization at the current particle positions."""
        p = self.sim.p
        self.magnets.update(states)
        self.magnets.fill_external(p.x, p.n_fluid, self.h_ext)
        if self.calls % self.cfg.every == 0:
            info = self.solver.solve(
                p.x, p.n_fluid, self.h_ext, p.V0, self.chi, p.spacing,
                method=self.cfg.method, tol=self.cfg.tol, max_iter=self.cfg.max_iter, warm_start=True,
            )
            self.last_info = info
            if not info.get("converged", True):
                self.unconverged += 1
            st = self.sim.stats
            st.magnetization_iterations = int(info.get("iterations", 0))
            st.magnetization_converged = bool(info.get("converged", True))
            _copy(self.h_ext, self.h_ext_solved, p.n_fluid)
        else:
            _refresh(self.solver.H, self.h_ext, self.h_ext_solved, p.n_fluid)
        self.calls += 1

    def add_forces(self, states):
        self.update_field(states)
        if self.chi > 0:
            add_kelvin_force(self.sim.p, self.solver.H, self.chi, self.a_max, 0)

    def field_numpy(self):
        return self.solver.H.to_numpy()[: self.sim.n]
