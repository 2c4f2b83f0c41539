"""Symplectic Euler: a = g, v += dt a (WCSPH; DFSPH kicks inside its density solve's first launch);
x += dt v is fused with the container's clamp (boundary.drift_and_contain)."""
import taichi as ti


@ti.kernel
def clear_and_gravity(p: ti.template(), g: ti.types.vector(3, ti.f32)):
    for i in range(p.nf[None]):
        p.a[i] = g


@ti.kernel
def kick(p: ti.template(), dt: ti.f32):
    for i in range(p.nf[None]):
        p.v[i] += dt * p.a[i]
