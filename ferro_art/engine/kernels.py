"""SPH smoothing kernels, each with its numpy twin (tests compare the two).

Cubic spline (Monaghan 1992) with *support radius* h (W = 0 for r >= h), used for density,
pressure, viscosity and Kelvin force; Akinci et al. 2013's cohesion spline for surface tension.
The paper uses poly6 with h = 1.3 particle spacings (eq. 9); with h = 1.3 spacings a particle has
about 8 neighbours, too few for a stable pressure solve, so we use the cubic spline at h = 2 spacings
(~30 neighbours), the usual choice for DFSPH.
"""

import math

import numpy as np
import taichi as ti


def cubic_np(r, h):
    """Cubic spline W(r, h) (numpy), normalised so that its integral over R^3 is 1."""
    q = np.asarray(r, float) / h
    s = 8.0 / (math.pi * h**3)
    return s * np.where(q <= 0.5, 6.0 * (q**3 - q**2) + 1.0, np.where(q < 1.0, 2.0 * (1.0 - q) ** 3, 0.0))


def cubic_grad_np(rvec, h):
    """Gradient of the cubic spline with respect to x_i, for rvec = x_i - x_j (numpy, (...,3))."""
    rvec = np.asarray(rvec, float)
    r = np.linalg.norm(rvec, axis=-1, keepdims=True)
    q = r / h
    s = 48.0 / (math.pi * h**4)
    dw = s * np.where(q <= 0.5, 3.0 * q**2 - 2.0 * q, np.where(q < 1.0, -((1.0 - q) ** 2), 0.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(r > 1e-12, dw * rvec / np.where(r > 1e-12, r, 1.0), 0.0)


def cohesion_np(r, h):
    """Akinci 2013 cohesion spline C(r) (numpy): repulsive-free attraction peaking at r = h/2."""
    r = np.asarray(r, float)
    s = 32.0 / (math.pi * h**9)
    inner = 2.0 * (h - r) ** 3 * r**3 - h**6 / 64.0
    outer = (h - r) ** 3 * r**3
    return s * np.where(r <= 0.5 * h, inner, np.where(r < h, outer, 0.0))


@ti.func
def cubic(r: ti.f32, h: ti.f32) -> ti.f32:
    q = r / h
    s = 8.0 / (math.pi * h * h * h)
    w = 0.0
    if q <= 0.5:
        w = s * (6.0 * (q * q * q - q * q) + 1.0)
    elif q < 1.0:
        w = s * 2.0 * (1.0 - q) ** 3
    return w


@ti.func
def cubic_grad(rvec, h: ti.f32):
    """grad_i W(|x_i - x_j|) for rvec = x_i - x_j."""
    r = rvec.norm()
    q = r / h
    s = 48.0 / (math.pi * h * h * h * h)
    g = ti.Vector([0.0, 0.0, 0.0])
    if r > 1e-9 * h and q < 1.0:
        dw = 0.0
        if q <= 0.5:
            dw = s * (3.0 * q * q - 2.0 * q)
        else:
            dw = -s * (1.0 - q) ** 2
        g = dw * rvec / r
    return g


@ti.func
def cohesion(r: ti.f32, h: ti.f32) -> ti.f32:
    s = 32.0 / (math.pi * h**9)
    c = 0.0
    if r <= 0.5 * h:
        c = s * (2.0 * (h - r) ** 3 * r**3 - h**6 / 64.0)
    elif r < h:
        c = s * (h - r) ** 3 * r**3
    return c
