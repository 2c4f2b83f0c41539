"""The particle state: one place declares every per-particle attribute.

Fields are sized for a *capacity* of fluid particles: fluid particles are indices [0, count) of
the slots [0, cap). The container's walls are a density map (walls.py), not particles. ``cap`` is a
compile-time constant of the kernels; ``count`` is a runtime value
(``nf[None]`` in the kernels), so a scene with fewer fluid particles -- a live reload that
changed the fluid blocks, another preset of the show -- runs in the same fields with the same
compiled kernels. Slots [count, cap) are never read: every loop runs to count and the
neighbour grid holds only the fluid in use (every neighbour index is a fluid particle's).
Densities are stored as the ratio rho / rho0 (O(1) numbers in f32); volumes in m^3.
"""

import taichi as ti

from .neighbours import MAX_NEIGHBOURS, NeighbourGrid
from .walls import Walls


@ti.data_oriented
class Particles:
    def __init__(self, capacity: int, spacing: float, h: float, rest_density: float, size, pad: float, steep_walls: bool = True,
                 max_neighbours: int = MAX_NEIGHBOURS):
        self.cap = int(capacity)
        self.spacing = float(spacing)
        self.h = float(h)
        self.rho0 = float(rest_density)
        self.V0 = float(spacing) ** 3  # fluid particle volume at rest
        cap = self.cap  # every field holds the fluid alone: the walls are no particles
        vec = lambda m: ti.Vector.field(3, ti.f32, m)  # noqa: E731
        self.nf = ti.field(ti.i32, ())  # fluid particles in use (<= cap)
        self.x = vec(cap)  # position [m]
        self.v = vec(cap)  # velocity [m/s]
        self.a = vec(cap)  # non-pressure acceleration [m/s^2]
        self.v_last = vec(cap)  # velocity and non-pressure acceleration at the last step's dt choice:
        self.a_last = vec(cap)  # the acceleration the pressure has not yet balanced (timestep.py)
        self.vol = ti.field(ti.f32, cap)  # volume [m^3]
        self.rho = ti.field(ti.f32, cap)  # density / rho0
        self.factor = ti.field(ti.f32, cap)  # DFSPH factor a_i [m^2]
        self.k = ti.field(ti.f32, cap)  # density-solve pressure / rho0 [m^2/s^2], warm-started
        self.kv = ti.field(ti.f32, cap)  # divergence-solve pressure / rho0, warm-started
        self.s = ti.field(ti.f32, cap)  # solver residual scratch
        self.normal = vec(cap)  # Akinci 2013 surface normal (scaled by h)
        self.walls = Walls(size, h, spacing, steep_walls)  # the box [0, size]
        self.grid = NeighbourGrid([-pad] * 3, [float(c) + pad for c in size], h, cap, cap, max_neighbours)
        self.count = 0

    def set_count(self, n: int) -> None:
        if not 0 <= n <= self.cap:
            raise ValueError(f"{n} fluid particles do not fit the capacity {self.cap}")
        self.count = int(n)
        self.nf[None] = self.count

    @property
    def n_fluid(self) -> int:
        """Fluid particles in use (a Python int: for host code, never read inside a kernel)."""
        return self.count

    def neighbours(self):
        self.grid.build(self.x, self.count)
