"""Symplectic Euler, the three pieces every step shares: a = g, v += dt a, x += dt v."""
import taichi as ti


@ti.kernel
def clear_and_gravity(p: ti.template(), g: ti.types.vector(3, ti.f32)):
    for i in range(p.nf[None]):
        p.a[i] = g


@ti.kernel
def kick(p: ti.template(), dt: ti.f32):
    for i in range(p.nf[None]):
        p.v[i] += dt * p.a[i]


@ti.kernel
def drift(p: ti.template(), dt: ti.f32):
    for i in range(p.nf[None]):
        p.x[i] += dt * p.v[i]
