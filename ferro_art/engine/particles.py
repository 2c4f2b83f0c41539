"""The particle state: one place declares every per-particle attribute.

Fluid particles are indices [0, n_fluid), static boundary particles [n_fluid, n_total).
Densities are stored as the ratio rho / rho0 (O(1) numbers in f32); volumes in m^3.
"""

import taichi as ti

from .neighbours import NeighbourGrid


@ti.data_oriented
class Particles:
    def __init__(self, n_fluid: int, n_boundary: int, spacing: float, h: float, rest_density: float, grid_lo, grid_hi):
        self.n_fluid = n_fluid
        self.n_total = n_fluid + n_boundary
        self.spacing = float(spacing)
        self.h = float(h)
        self.rho0 = float(rest_density)
        self.V0 = float(spacing) ** 3  # fluid particle volume at rest
        n, nf = self.n_total, n_fluid
        vec = lambda m: ti.Vector.field(3, ti.f32, m)  # noqa: E731
        self.x = vec(n)  # position [m]
        self.v = vec(nf)  # velocity [m/s]
        self.a = vec(nf)  # non-pressure acceleration [m/s^2]
        self.vol = ti.field(ti.f32, n)  # volume [m^3] (boundary: Akinci 2012 psi / rho0)
        self.rho = ti.field(ti.f32, nf)  # density / rho0
        self.factor = ti.field(ti.f32, nf)  # DFSPH factor a_i [m^2]
        self.k = ti.field(ti.f32, nf)  # density-solve pressure / rho0 [m^2/s^2], warm-started
        self.kv = ti.field(ti.f32, nf)  # divergence-solve pressure / rho0, warm-started
        self.s = ti.field(ti.f32, nf)  # solver residual scratch
        self.normal = vec(nf)  # Akinci 2013 surface normal (scaled by h)
        self.grid = NeighbourGrid(grid_lo, grid_hi, h, n, nf)

    def neighbours(self):
        self.grid.build(self.x, self.n_total, self.n_fluid)
