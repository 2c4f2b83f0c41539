"""Kelvin force on the magnetised fluid (the paper's eq. 10-12, with the sign fixed).

For a linear fluid (M = chi H) with curl-free H the Kelvin force density is
    f = mu0 (M . grad) H = grad(phi),  phi = mu0 chi |H|^2 / 2,
which points toward the stronger field (the printed minus sign of eq. 10 is wrong;
docs/physics.md §6.1).
The gradient is taken by SPH in the *difference* form
    grad phi_i = sum_j V_j / rho_j (phi_j - phi_i) grad W_ij,
which vanishes for a constant phi even where the neighbourhood is cut by the free surface.
Eq. 12's plain sum (phi_j alone) and its symmetric variant (phi_i + phi_j) do not: at the surface they
leave a spurious force normal to the surface proportional to phi itself, the surface artefact of
dipole SPH (Shao, Huang, Michels 2022; docs/physics.md §6.3); tests/test_kelvin_force.py measures the
symmetric variant against the difference form. Near the magnet the field is steep; the acceleration
is capped at `kelvin_force_max` g so one step can not fling particles through the wall.
"""
import taichi as ti

from .kernels import cubic_grad

MU0 = 4e-7 * 3.141592653589793


@ti.kernel
def add_kelvin_force(p: ti.template(), H: ti.template(), chi: ti.f32, a_max: ti.f32, symmetric: ti.i32):
    for i in range(p.nf[None]):
        phi_i = 0.5 * MU0 * chi * H[i].norm_sqr()
        g = ti.Vector([0.0, 0.0, 0.0])
        for k in range(p.grid.nb_count[i]):
            j = p.grid.nb[i, k]
            if j < p.cap:
                phi_j = 0.5 * MU0 * chi * H[j].norm_sqr()
                w = p.vol[j] / p.rho[j] * cubic_grad(p.x[i] - p.x[j], p.h)
                if symmetric:
                    g += (phi_i + phi_j) * w  # symmetric variant of eq. 12's sum: spurious normal force at the surface
                else:
                    g += (phi_j - phi_i) * w
        acc = g / (p.rho0 * p.rho[i])
        n = acc.norm()
        if n > a_max:
            acc *= a_max / n
        p.a[i] += acc
