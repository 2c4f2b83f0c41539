"""Container walls as a density map of the box (in the spirit of Koschier & Bender 2017's maps).

The container is the box [0, size]. What a wall adds to a fluid particle at distance d from it is a
function of d alone, so one table over d in [0, h] replaces boundary particles: no grid entries, no
neighbour slots, no bumps between sampled wall particles for a particle to rattle over.

- The solid beyond the wall is first taken as the fluid's mirror image: lattice layers at (k + 1/2)
  spacings beyond the plane, each smeared over its plane. Its density and gradient reproduce a
  lattice layer resting on the floor exactly (rho_img = 0.150, |grad| = 0.50/dx at d = dx/2).
- The wall's pressure term is the particle's own, k_i grad rho_w (k_b = 0), the only form that is the
  gradient of an energy: a wall that borrows pressure (Akinci 2012's mirroring, k_b = k_i) pumps
  energy into the fluid. Measured (benchmarks/bench_walls.py): mirroring with the image map kept
  the bottom layer at 0.47 spacings but a resting pool's velocity noise rose 3.5x, the time-averaged
  hydrostatic pressure read 7 % high and WCSPH gained energy in a dam break; k_b = 0 with the plain
  image lets the bottom layer sink to 0.17 spacings, because the image pushes with k_i where the
  layer above pushes with k_i + k_j.
- So the map is the image steepened: rho_w(d) = rho_img(d) exp(-kappa (d - dx/2)), with kappa the
  image's own log-slope at d = dx/2. At the rest distance the density is the image's and the push
  is twice the image's, what the mirrored pressure would give, from a potential. Measured: the bottom
  layer rests at 0.50 spacings, the clamp catches no particle at rest nor in a dam break.
- Viscosity: the image's continuum sum for the particle form of viscosity.py (no-slip):
  T_n(d) n n^T + T_t(d) (1 - n n^T) applied to the particle's velocity.

Each wall's terms are added per plane; near an edge the image solid outside both planes was counted
twice, and an edge table over (d1, d2) takes it off again (the plain image's; at corners the
octant outside three walls is left, a few 1e-3 of rho0).

A scale ``gamma`` per Simulation (calibrate_boundary) makes a lattice layer resting on the floor
read rest density (it comes out 1.00 for the image map).
"""
import math

import numpy as np
import taichi as ti

from .kernels import cubic_np

TABLE = 256  # samples of d over [0, h]: linear interpolation error < 1e-3 of the values (tests)
VISC_EPS = 0.01  # the 0.01 h^2 of viscosity.py's denominator


def _cubic_dr_np(r, h):
    """dW/dr of the cubic spline (numpy)."""
    q = np.asarray(r, float) / h
    s = 48.0 / (math.pi * h**4)
    return s * np.where(q <= 0.5, 3.0 * q**2 - 2.0 * q, np.where(q < 1.0, -((1.0 - q) ** 2), 0.0))


def wall_tables_np(h: float, spacing: float, samples: int = TABLE, fine: int = 20000, steepen: bool = True) -> np.ndarray:
    """(samples + 1, 4): rho_w, |grad rho_w|, T_n, T_t at d = h k / samples (numpy; the Taichi table is this).

    The solid beyond the wall is the fluid's mirror image: lattice layers at (k + 1/2) spacings
    beyond the plane, each smeared over its plane (the lateral average of a layer of particles of
    volume dx^3 is dx times the plane integral). So rho_w(d) = dx sum_k A(d + (k + 1/2) dx), with
    A(s) = 2 pi int_s^h W(r) r dr, and |grad rho_w| = dx sum_k 2 pi s_k W(s_k) (dA/ds = -2 pi s W).
    ``steepen``: the image times exp(-kappa (d - dx/2)) (the module docstring says why); False: the
    plain image (benchmarks compare). Plane integrals are 1-D in r (trapezoid on a fine grid)."""
    r = np.linspace(0.0, h, fine + 1)
    w = cubic_np(r, h)
    f = np.where(r > 0, _cubic_dr_np(r, h) / np.maximum(r, 1e-30) / (r * r + VISC_EPS * h * h), 0.0)

    def tail(y):  # int_x^h y(r) dr for every grid x (trapezoid, cumulative from the top)
        c = np.concatenate([[0.0], np.cumsum(0.5 * (y[1:] + y[:-1]) * np.diff(r))])
        return c[-1] - c

    s = r  # plane integrals as functions of the plane's distance s
    A = 2.0 * math.pi * tail(w * r)  # of W
    I1 = tail(f * r)
    I3 = tail(f * r**3)
    Gn = 2.0 * math.pi * s**2 * I1  # of s^2 f (normal-normal part of the viscosity tensor)
    Gt = math.pi * (I3 - s**2 * I1)  # of (rho^2 / 2) f, rho^2 = r^2 - s^2 (tangential part)
    dA = 2.0 * math.pi * s * w  # -dA/ds
    d = np.linspace(0.0, h, samples + 1)
    out = np.zeros((samples + 1, 4))
    for k in range(int(np.ceil(h / spacing)) + 1):
        sk = d + (k + 0.5) * spacing
        out += spacing * np.stack([np.interp(sk, s, y, right=0.0) for y in (A, dA, Gn, Gt)], 1)
    if steepen:
        d0 = 0.5 * spacing  # where a resting layer sits
        kappa = np.interp(d0, d, out[:, 1]) / np.interp(d0, d, out[:, 0])  # the image's log-slope there
        e = np.exp(-kappa * (d - d0))
        out[:, 1] = (out[:, 1] + kappa * out[:, 0]) * e  # -(rho e)' = (|rho'| + kappa rho) e
        out[:, 0] = out[:, 0] * e
    return out


EDGE_TABLE = 64  # samples per axis of the edge correction over [0, h]^2


def edge_tables_np(h: float, spacing: float, samples: int = EDGE_TABLE, fine: int = 1000) -> np.ndarray:
    """(samples + 1, samples + 1, 3): the image solid outside *two* walls, which the two planes'
    maps both count: Q(d1, d2) and its derivatives dQ/dd1, dQ/dd2 (numpy; subtracted per edge).

    The image there is the lattice rows at ((k + 1/2) dx, (l + 1/2) dx) beyond both walls, each smeared
    along the edge: Q = dx^2 sum_kl L(sqrt(s_k^2 + s_l^2)), L(rho) = int W(sqrt(rho^2 + t^2)) dt.

    ``fine``: trapezoid samples per axis of L's (fine + 1)^2 grid. 1000 is within 3e-6 of the table
    at 4000 (relative to its largest value; measured at h = 2 dx) and costs 0.06 s instead of 1.8 s
    of every start."""
    rho = np.linspace(0.0, h, fine + 1)
    t = np.linspace(0.0, h, fine + 1)
    R, T = np.meshgrid(rho, t, indexing="ij")
    L = 2.0 * np.trapezoid(cubic_np(np.sqrt(R * R + T * T), h), t, axis=1)  # line integral at distance rho
    dL = np.gradient(L, rho)
    d = np.linspace(0.0, h, samples + 1)
    D1, D2 = np.meshgrid(d, d, indexing="ij")
    out = np.zeros((samples + 1, samples + 1, 3))
    n = int(np.ceil(h / spacing)) + 1
    for k in range(n):
        for m in range(n):
            s1, s2 = D1 + (k + 0.5) * spacing, D2 + (m + 0.5) * spacing
            r = np.sqrt(s1 * s1 + s2 * s2)
            lr, dlr = np.interp(r, rho, L, right=0.0), np.interp(r, rho, dL, right=0.0)
            out[..., 0] += spacing**2 * lr
            out[..., 1] += spacing**2 * dlr * s1 / r
            out[..., 2] += spacing**2 * dlr * s2 / r
    return out


def wall_density_np(x, size, h, spacing, gamma=1.0, tables=None):
    """rho_w / rho0 of the six walls at points x (N,3) (numpy twin of Walls.density_and_gradient)."""
    tables = wall_tables_np(h, spacing) if tables is None else tables
    d_grid = np.linspace(0.0, h, len(tables))
    x = np.asarray(x, float)
    out = np.zeros(len(x))
    for a in range(3):
        for d in (x[:, a], size[a] - x[:, a]):
            out += np.where(d < h, np.interp(np.clip(d, 0, h), d_grid, tables[:, 0]), 0.0)
    return gamma * out


@ti.data_oriented
class Walls:
    """The six planes of the box [0, size] and their tables (one small field, allocated once)."""

    def __init__(self, size, h: float, spacing: float, steepen: bool = True):
        self.spacing = float(spacing)
        self.size = [float(c) for c in size]  # compile-time constants of the kernels (state_shape)
        self.h = float(h)
        self.tab = ti.Vector.field(4, ti.f32, TABLE + 1)
        self.tab.from_numpy(wall_tables_np(self.h, float(spacing), steepen=steepen).astype(np.float32))
        self.edge = ti.Vector.field(3, ti.f32, (EDGE_TABLE + 1, EDGE_TABLE + 1))
        self.edge.from_numpy(edge_tables_np(self.h, float(spacing)).astype(np.float32))
        self.gamma = ti.field(ti.f32, ())
        self.gamma[None] = 1.0

    @ti.func
    def lookup(self, d):
        """(Phi, A, T_n, T_t) at distance d (clamped to [0, h]: a particle past the wall reads the wall)."""
        u = ti.min(ti.max(d, 0.0), self.h) / self.h * TABLE
        k = ti.min(ti.cast(u, ti.i32), TABLE - 1)
        t = u - k
        return (1.0 - t) * self.tab[k] + t * self.tab[k + 1]

    @ti.func
    def density_and_gradient(self, x):
        """rho_w / rho0 and its gradient at x: every wall within h, times gamma."""
        rho = 0.0
        grad = ti.Vector([0.0, 0.0, 0.0])
        for a in ti.static(range(3)):
            for side in ti.static(range(2)):
                d = x[a] if side == 0 else self.size[a] - x[a]
                if d < self.h:
                    t = self.lookup(d)
                    rho += t[0]
                    grad[a] += -t[1] if side == 0 else t[1]  # -|grad| n, n = +e_a (low wall) or -e_a
        # edges: the solid outside two walls was counted by both
        for a in ti.static(range(3)):
            for b in ti.static(range(a + 1, 3)):
                for sa in ti.static(range(2)):
                    for sb in ti.static(range(2)):
                        da = x[a] if sa == 0 else self.size[a] - x[a]
                        db = x[b] if sb == 0 else self.size[b] - x[b]
                        if da < self.h and db < self.h:
                            q = self.edge_lookup(da, db)
                            rho -= q[0]
                            grad[a] -= q[1] if sa == 0 else -q[1]  # dQ/dd n, n = +-e
                            grad[b] -= q[2] if sb == 0 else -q[2]
        g = self.gamma[None]
        return g * rho, g * grad

    @ti.func
    def edge_lookup(self, d1, d2):
        """(Q, dQ/dd1, dQ/dd2) at (d1, d2), bilinear."""
        u = ti.min(ti.max(d1, 0.0), self.h) / self.h * EDGE_TABLE
        w = ti.min(ti.max(d2, 0.0), self.h) / self.h * EDGE_TABLE
        i = ti.min(ti.cast(u, ti.i32), EDGE_TABLE - 1)
        j = ti.min(ti.cast(w, ti.i32), EDGE_TABLE - 1)
        fu, fw = u - i, w - j
        return ((1 - fu) * (1 - fw) * self.edge[i, j] + fu * (1 - fw) * self.edge[i + 1, j]
                + (1 - fu) * fw * self.edge[i, j + 1] + fu * fw * self.edge[i + 1, j + 1])

    @ti.func
    def viscosity_term(self, x, v):
        """The no-slip wall's sum for viscosity.py (T v), wall at rest."""
        acc = ti.Vector([0.0, 0.0, 0.0])
        for a in ti.static(range(3)):
            for side in ti.static(range(2)):
                d = x[a] if side == 0 else self.size[a] - x[a]
                if d < self.h:
                    t = self.lookup(d)
                    tang = v
                    tang[a] = 0.0
                    acc += t[3] * tang
                    acc[a] += t[2] * v[a]
        return self.gamma[None] * acc
