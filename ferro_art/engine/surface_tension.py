"""Surface tension: the paper's pairwise model (eq. 3) and Akinci et al. 2013.

SI mapping (one documented place): both models are scaled so that one neighbour pair at one
spacing dx carries a line tension sigma * dx, i.e. an acceleration of order sigma / (rho0 dx^2).
- paper (eq. 3): F_i = k sum_j x_ij/|x_ij|^2 with x_ij = x_j - x_i; k = sigma dx^2, |x_ij| clamped
  from below at 0.5 dx because the 1/r form is singular (docs/physics.md §3). Purely attractive:
  it clumps particles, and only the pressure solver stops it.
- akinci2013: cohesion with the spline C(r) (repulsive at short range, attractive out to h) plus a
  curvature term -(n_i - n_j) that minimises the area; K_ij = 2 rho0 / (rho_i + rho_j) corrects for
  particle deficiency at the surface. Better behaved: no clumping, no clamp needed.
On top of that scale, each model carries one calibration constant fitted so that a resting droplet
(24 mm cube of 2 mm particles, zero gravity) has the Laplace pressure 2 sigma / R inside: measured
with the bare scale, the inner pressure was 13.6x (akinci2013) and 21x (paper) too high.
tests/test_surface_tension.py re-measures it (within 35 %, the pressure noise of a small droplet).
"""
import math

import taichi as ti

from .kernels import cohesion, cubic_grad

CALIBRATION_AKINCI = 1.0 / 13.6
CALIBRATION_PAPER = 1.0 / 21.0


@ti.kernel
def add_paper_surface_tension(p: ti.template(), sigma: ti.f32):
    dx = p.spacing
    coef = CALIBRATION_PAPER * sigma * dx * dx / (p.rho0 * p.V0)  # k / m_i
    for i in range(p.nf[None]):
        acc = ti.Vector([0.0, 0.0, 0.0])
        for k in range(p.grid.nb_count[i]):
            j = p.grid.nb[i, k]
            xji = p.x[j] - p.x[i]
            r = ti.max(xji.norm(), 0.5 * dx)
            acc += xji / (r * r)
        p.a[i] += coef * acc


@ti.kernel
def compute_normals(p: ti.template()):
    for i in range(p.nf[None]):
        n = ti.Vector([0.0, 0.0, 0.0])
        for k in range(p.grid.nb_count[i]):
            j = p.grid.nb[i, k]
            n += p.vol[j] / p.rho[j] * cubic_grad(p.x[i] - p.x[j], p.h)
        p.normal[i] = p.h * n


@ti.kernel
def add_akinci_surface_tension(p: ti.template(), sigma: ti.f32):
    dx = p.spacing
    coef = CALIBRATION_AKINCI * sigma / (p.rho0 * dx * dx)
    # 16 pi V0 C(r) peaks at 1 for h = 2 dx: one pair at the optimum carries sigma * dx
    cscale = 16.0 * math.pi * p.V0 * (p.h / (2.0 * dx)) ** 3
    for i in range(p.nf[None]):
        acc = ti.Vector([0.0, 0.0, 0.0])
        for k in range(p.grid.nb_count[i]):
            j = p.grid.nb[i, k]
            xij = p.x[i] - p.x[j]
            r = xij.norm()
            kij = 2.0 / (p.rho[i] + p.rho[j])
            f = ti.Vector([0.0, 0.0, 0.0])
            if r > 1e-6 * dx:
                f -= cscale * cohesion(r, p.h) * xij / r
            f -= p.normal[i] - p.normal[j]
            acc += kij * f
        p.a[i] += coef * acc
