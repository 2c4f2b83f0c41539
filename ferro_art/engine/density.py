"""SPH density (as the ratio rho/rho0): rho_i = sum_j V_j W_ij + sum_b V_b W_ib (self included)."""
import taichi as ti

from .kernels import cubic


@ti.kernel
def compute_density(p: ti.template()):
    for i in range(p.nf[None]):
        s = p.V0 * cubic(0.0, p.h)
        for k in range(p.grid.nb_count[i]):
            j = p.grid.nb[i, k]
            s += p.vol[j] * cubic((p.x[i] - p.x[j]).norm(), p.h)
        p.rho[i] = s
