"""Weakly compressible SPH (Becker & Teschner 2007): the simple reference pressure model.

Tait equation in the density-ratio form: k_i = p_i / rho0 = (c^2 / 7) ((rho_i/rho0)^7 - 1), clamped
at 0 so that the free surface does not clump; c is the numerical speed of sound, which also
limits the time step (CFL with c + v_max).
"""
import taichi as ti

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
