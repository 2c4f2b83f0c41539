"""Explicit viscosity from the SPH Laplacian of velocity (Monaghan 2005 / Bender's form).

a_i = 2 (d+2) nu sum_j V_j/rho_j (v_ij . x_ij) / (|x_ij|^2 + 0.01 h^2) grad W_ij, d = 3;
the walls are at rest (no-slip): their continuum sum comes from walls.py's table. It is stable for dt <= 0.125 (h/2)^2 / nu, h/2 the smoothing length
(the time-step limit in timestep.py).
"""
import taichi as ti

from .kernels import cubic_grad


@ti.kernel
def add_viscosity(p: ti.template(), nu: ti.f32):
    for i in range(p.nf[None]):
        acc = p.walls.viscosity_term(p.x[i], p.v[i])
        for k in range(p.grid.nb_count[i]):
            j = p.grid.nb[i, k]
            xij = p.x[i] - p.x[j]
            vij = p.v[i] - p.v[j]
            acc += p.vol[j] / p.rho[j] * vij.dot(xij) / (xij.norm_sqr() + 0.01 * p.h * p.h) * cubic_grad(xij, p.h)
        p.a[i] += 10.0 * nu * acc
