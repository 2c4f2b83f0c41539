"""Measurements of the rendered fluid surface (numpy): the height of the level phi = 1/2.

Used by the tests and ``benchmarks/bench_surface.py`` to check that a resting pool renders
flat (the SPH particle noise smoothed away) while large-scale shapes (the heap over a magnet)
keep their height.
"""
import numpy as np

from .surface import ISO, grid_shape


def surface_height(phi, dx, iso=ISO):
    """Height z(x, y) (m) of the topmost crossing of ``iso`` in each vertical column of phi.

    phi: (nx, ny, nz) node values, node (i, j, k) at (i, j, k) * dx; phi is taken linear between
    nodes along z (as the renderer's trilinear phi is on a column through nodes). A column with no
    node >= iso gets NaN; one whose top node is >= iso gets the top node's height.
    """
    phi = np.asarray(phi, float)
    nz = phi.shape[2]
    inside = phi >= iso
    any_in = inside.any(axis=2)
    # index of the topmost node inside
    k = nz - 1 - np.argmax(inside[:, :, ::-1], axis=2)
    kk = np.minimum(k + 1, nz - 1)
    a = np.take_along_axis(phi, k[..., None], 2)[..., 0]
    b = np.take_along_axis(phi, kk[..., None], 2)[..., 0]
    frac = np.where(kk > k, (a - iso) / np.maximum(a - b, 1e-30), 0.0)
    z = (k + frac) * dx[2]
    return np.where(any_in, z, np.nan)


def node_coords(shape, dx):
    """x and y coordinates (m) of the grid's columns, each (nx, ny)."""
    return np.meshgrid(np.arange(shape[0]) * dx[0], np.arange(shape[1]) * dx[1], indexing="ij")


def interior_mask(shape, dx, size, margin):
    """Columns at least ``margin`` (m) from every side wall."""
    X, Y = node_coords(shape, dx)
    return (X >= margin) & (X <= size[0] - margin) & (Y >= margin) & (Y <= size[1] - margin)


def height_rms(phi, dx, size, margin):
    """(RMS about the mean, mean) of the surface height over the columns >= margin from the walls (m)."""
    z = surface_height(phi, dx)
    m = interior_mask(phi.shape, dx, size, margin) & np.isfinite(z)
    zz = z[m]
    return float(np.sqrt(np.mean((zz - zz.mean()) ** 2))), float(zz.mean())


def slope_rms_deg(phi, dx, size, margin):
    """RMS of the surface's slope angle (degrees) over the columns >= margin (m) from the walls."""
    z = surface_height(phi, dx)
    gx, gy = np.gradient(z, dx[0], dx[1])
    m = interior_mask(phi.shape, dx, size, margin)
    a = np.degrees(np.arctan(np.hypot(gx, gy)))[m]
    a = a[np.isfinite(a)]
    return float(np.sqrt(np.mean(a**2)))


def pool_height_rms(phi, container_size, cells_longest, spacing, margin_spacings=3.0):
    """Surface height RMS about its mean, in particle spacings, >= margin_spacings from the walls."""
    shape, dx = grid_shape(container_size, cells_longest)
    assert tuple(phi.shape) == tuple(shape), (phi.shape, shape)
    rms, _ = height_rms(phi, dx, np.asarray(container_size, float), margin_spacings * spacing)
    return rms / spacing
