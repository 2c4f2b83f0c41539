"""Weakly compressible SPH (Becker & Teschner 2007): the simple reference pressure model.

Tait equation in the density-ratio form: k_i = p_i / rho0 = (c^2 / 7) ((rho_i/rho0)^7 - 1), clamped
at 0 so that the free surface does not clump; c is the numerical speed of sound (stiffness times the
shallow-water wave speed of the deepest block), which also limits the time step (CFL with c + v_max).
"""
import numpy as np
import taichi as ti

from .integrate import kick
from .kernels import cubic_grad


@ti.kernel
def add_pressure_acceleration(p: ti.template(), c2: ti.f32):
    for i in range(p.nf[None]):
        p.k[i] = ti.max(c2 / 7.0 * (p.rho[i] ** 7 - 1.0), 0.0)
    for i in range(p.nf[None]):
        ai = p.k[i] / (p.rho[i] * p.rho[i])
        acc = -ai * p.walls.density_and_gradient(p.x[i])[1]  # walls: p_i / rho_i^2 grad rho_w
        for k in range(p.grid.nb_count[i]):
            j = p.grid.nb[i, k]
            aj = p.k[j] / (p.rho[j] * p.rho[j])
            acc -= p.vol[j] * (ai + aj) * cubic_grad(p.x[i] - p.x[j], p.h)
        p.a[i] += acc


class WCSPH:
    """The pressure-solver interface (see Simulation.step) for the Tait equation."""

    name = "wcsph"

    def __init__(self, p, scene):
        self.p = p
        self.configure(scene)

    def configure(self, scene):
        g = float(np.linalg.norm(scene.solver.gravity))
        depth = max(b.max[2] - b.min[2] for b in scene.fluid)
        self.sound_speed = scene.solver.stiffness * np.sqrt(max(g, 1e-3) * max(depth, self.p.spacing))
        self.cfl = scene.solver.cfl

    def reset(self):
        self.p.k.fill(0.0)

    def before_forces(self, dt_prev):
        """Nothing: the pressure is an explicit force, added with the kick."""

    def dt_limits(self, h, vmax):
        return {"sound": self.cfl * h / (self.sound_speed + vmax)}

    def advance_velocities(self, dt, dt_prev=None):  # dt_prev: DFSPH's (no solve here)
        add_pressure_acceleration(self.p, float(self.sound_speed**2))
        kick(self.p, dt)

    def stats(self):
        return {}

    def pressure_ratio(self, n):
        """Pressure / rho0 of the first n fluid particles (m^2/s^2)."""
        return self.p.k.to_numpy()[:n]
