"""SPH density (as the ratio rho/rho0): rho_i = sum_j V_j W_ij (self included) + the walls' map rho_w(x_i)."""
import taichi as ti

from .kernels import cubic


@ti.kernel
def compute_density(p: ti.template()):
    for i in range(p.nf[None]):
        s = p.V0 * cubic(0.0, p.h) + p.walls.density_and_gradient(p.x[i])[0]
        for k in range(p.grid.nb_count[i]):
            j = p.grid.nb[i, k]
            s += p.vol[j] * cubic((p.x[i] - p.x[j]).norm(), p.h)
        p.rho[i] = s
