"""A smooth pool (issue 11 item 2): a resting pool renders flat, a heap keeps its shape.

The rendered surface is the level phi = 1/2 of SurfaceGrid's fluid fraction; its height z(x, y) is
measured along the grid's columns (surface_metrics). The still pool is a real one: the default
preset without its magnet, simulated for 2 s (tests/data/make_still_pool.py makes
tests/data/still_pool.npz). Measured on it (columns >= 3 spacings from the walls): height RMS
0.0449 spacings with the plain Gaussian, 0.0285 flattened; most of what is left lies at wavelengths
over 12 spacings and is in the particles themselves (the top particles' heights, averaged over 3 mm,
correlate 0.96 with the rendered height), the scale of the heap, which no smoothing should remove.
"""
import math
from pathlib import Path

import numpy as np
import pytest
import taichi as ti

from ferro_art.render.surface import FLATTEN, SurfaceGrid, fluid_fraction_numpy, grid_shape
from ferro_art.render.surface_metrics import height_rms, node_coords, surface_height

DATA = Path(__file__).parent / "data" / "still_pool.npz"
GRID = 96  # the default preset's render.grid
SMOOTHING = 0.8  # Renderer's default
A, W = 0.004, 0.005  # the mound: 4 mm high, Gaussian of sigma 5 mm (about 2 cm across)


def load(path=DATA):
    """(positions (n, 3) float32 m, container size (3,), spacing): uint16 fractions of the size."""
    d = np.load(path)
    return (d["positions"].astype(float) / 65535 * d["size"]).astype(np.float32), d["size"], float(d["spacing"])


@pytest.fixture(scope="module")
def pool():
    return load()


@pytest.fixture(scope="module")
def grids(pool):
    """Plain and flattened grids of the default preset's size (each instance compiles its kernels)."""
    x, size, s = pool
    return {f: SurfaceGrid(size, GRID, s, SMOOTHING, flatten=f) for f in (0.0, FLATTEN)}


def build(g, positions):
    x = ti.Vector.field(3, ti.f32, shape=len(positions))
    x.from_numpy(np.asarray(positions, np.float32))
    g.build(x, len(positions))
    return g.phi.to_numpy()


def lattice(size, s, depth):
    g = np.arange(s / 2, size[0], s)
    gz = np.arange(s / 2, depth, s)
    return np.stack(np.meshgrid(g, g, gz, indexing="ij"), -1).reshape(-1, 3)


def with_mound(x, amplitude=A, width=W, centre=(0.025, 0.025)):
    """Every particle lifted by the mound's height at its (x, y): a shear, so the fluid keeps its
    volume and the top surface becomes exactly pool + mound (no lattice staircase)."""
    y = np.array(x, float)
    y[:, 2] += amplitude * np.exp(-((y[:, 0] - centre[0]) ** 2 + (y[:, 1] - centre[1]) ** 2) / (2 * width**2))
    return y


def mound_height(phi, size, s, far=0.017):
    """(peak height above the far pool, mean far-pool height) of the rendered surface (m)."""
    shape, dx = grid_shape(size, GRID)
    z = surface_height(phi, dx)
    X, Y = node_coords(shape, dx)
    r = np.hypot(X - 0.025, Y - 0.025)
    m = (r > far) & (X >= 3 * s) & (X <= size[0] - 3 * s) & (Y >= 3 * s) & (Y <= size[1] - 3 * s)
    base = np.mean(z[m])
    return np.nanmax(z) - base, base


def test_still_pool_renders_flat(pool, grids):
    x, size, s = pool
    _, dx = grid_shape(size, GRID)
    rms = {}
    for f, g in grids.items():
        rms[f], _ = height_rms(build(g, x), dx, size, 3 * s)
        rms[f] /= s
    # measured: 0.0449 plain, 0.0285 flattened (spacings)
    assert rms[FLATTEN] <= 0.05, rms
    assert rms[FLATTEN] <= 0.75 * rms[0.0], rms


def test_lattice_pool_stays_flat_at_its_depth(pool, grids):
    _, size, s = pool
    depth = 0.009
    _, dx = grid_shape(size, GRID)
    for g in grids.values():
        rms, mean = height_rms(build(g, lattice(size, s, depth)), dx, size, 3 * s)
        # the lattice ripple is gone (measured 0.003 spacings) and the level is the layer's top
        assert rms < 0.01 * s
        assert mean == pytest.approx(depth, abs=0.03 * s)


@pytest.mark.parametrize("base", ["lattice", "still"])
def test_mound_keeps_its_height(pool, grids, base):
    x, size, s = pool
    P = with_mound(lattice(size, s, 0.009) if base == "lattice" else x)
    h = {f: mound_height(build(g, P), size, s)[0] for f, g in grids.items()}
    # the Gaussian (sigma 0.8 spacings) lowers the peak by w^2 / (w^2 + sigma^2): 5.5 %; measured
    # 0.943 A plain and 0.941 A flattened on the lattice, 0.95 / 0.95 on the still pool
    assert h[FLATTEN] == pytest.approx(A, rel=0.08), h
    assert h[FLATTEN] == pytest.approx(h[0.0], abs=0.02 * A), h  # the flattening leaves the mound alone


def test_mound_profile_follows_the_shape(pool, grids):
    _, size, s = pool
    P = with_mound(lattice(size, s, 0.009))
    phi = build(grids[FLATTEN], P)
    shape, dx = grid_shape(size, GRID)
    z = surface_height(phi, dx)
    X, Y = node_coords(shape, dx)
    truth = 0.009 + A * np.exp(-((X - 0.025) ** 2 + (Y - 0.025) ** 2) / (2 * W**2))
    m = (X >= 3 * s) & (X <= size[0] - 3 * s) & (Y >= 3 * s) & (Y <= size[1] - 3 * s)
    # measured 0.059 A at most (at the peak, the Gaussian's 5.5 %), 0.017 A RMS
    err = (z - truth)[m]
    assert np.abs(err).max() < 0.08 * A
    assert np.sqrt(np.mean(err**2)) < 0.03 * A


def test_droplet_survives_the_flattening(pool, grids):
    # large detail (|phi_S - phi_L| >> tau) is kept: a 27-particle droplet 2 cm above the pool
    x, size, s = pool
    g = (np.arange(3) - 1.0) * s
    drop = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3) + [0.025, 0.025, 0.03]
    _, dx = grid_shape(size, GRID)
    k0 = int(0.022 / dx[2])
    vol = {f: (build(gr, np.concatenate([x, drop]))[:, :, k0:] >= 0.5).sum() for f, gr in grids.items()}
    assert vol[FLATTEN] == pytest.approx(vol[0.0], rel=0.1), vol  # measured -7.6 % (radius -2.6 %)


def test_flattened_gradient_within_the_bound(pool, grids):
    # the marcher's step assumes |grad phi| <= 1 / (sigma sqrt(2 pi)) (0.8 margin for compression);
    # flattened, ``sigma`` is the Gaussian's / lipschitz_factor (1.21), measured 0.88 of that bound
    x, size, s = pool
    g = grids[FLATTEN]
    assert g.sigma == pytest.approx(g.sigma_fine / g.lipschitz_factor)
    assert 1.0 < g.lipschitz_factor < 1.3
    phi = build(g, with_mound(x))
    grad = np.sqrt(sum(d**2 for d in np.gradient(phi, *g.dx))).max()
    assert grad * g.sigma * math.sqrt(2 * math.pi) < 1.0


def test_flattened_fraction_matches_numpy_twin():
    size, s = (0.02, 0.02, 0.02), 0.001
    rng = np.random.default_rng(4)
    gg = np.arange(s / 2, size[0], s)
    P = np.stack(np.meshgrid(gg, gg, gg[:6], indexing="ij"), -1).reshape(-1, 3)  # a pool on the walls
    P = np.clip(P + rng.normal(0, 0.1 * s, P.shape), 0, size[0])
    P = np.concatenate([P, rng.uniform(0.004, 0.016, (300, 3))]).astype(np.float32)  # and spray
    g = SurfaceGrid(size, 32, s, SMOOTHING, flatten=FLATTEN)
    phi = build(g, P)
    ref = fluid_fraction_numpy(P, s**3, size, 32, SMOOTHING * s, FLATTEN * s)
    assert np.max(np.abs(phi - ref)) < 1e-4 * ref.max()
    assert np.max(np.abs(phi - fluid_fraction_numpy(P, s**3, size, 32, SMOOTHING * s))) > 0.01  # it does flatten
    # deterministic (integer deposit, fixed summation order) and no stale values on a rebuild
    x = ti.Vector.field(3, ti.f32, shape=len(P))
    x.from_numpy(P)
    g.build(x, len(P))
    assert np.array_equal(g.phi.to_numpy(), phi)
    g.build(x, 50)
    ref50 = fluid_fraction_numpy(P[:50], s**3, size, 32, SMOOTHING * s, FLATTEN * s)
    assert np.max(np.abs(g.phi.to_numpy() - ref50)) < 1e-5


def test_blur_in_three_parts_gives_the_one_kernel_field():
    # where SPIR-V cannot compile the three box passes in one kernel the blur runs as three
    # kernels (surface.fuses_array_passes): the same passes in the same order, so the field, the
    # wide field and the block grids equal the one kernel's to the bit, frame after frame
    # (a shrinking and a moving set: what the last frame wrote is cleared the same way)
    from ferro_art.render.surface import fuses_array_passes

    if not fuses_array_passes():
        pytest.skip("this backend compiles the blur in three parts only")
    size, s = (0.02, 0.02, 0.02), 0.001
    rng = np.random.default_rng(7)
    P = np.concatenate([rng.uniform(0, 0.02, (600, 3)) * [1, 1, 0.3],
                        rng.uniform(0.004, 0.016, (100, 3))]).astype(np.float32)
    one, three = (SurfaceGrid(size, 32, s, SMOOTHING, flatten=FLATTEN, fused=f) for f in (True, False))
    assert one.fused and not three.fused
    for frame in (P, P[:80], np.clip(P + [0.003, -0.002, 0.001], 0, 0.02).astype(np.float32)):
        for g in (one, three):
            build(g, frame)
        for name in ("phi", "wide", "block_max", "occ"):
            assert np.array_equal(getattr(one, name).to_numpy(), getattr(three, name).to_numpy()), name
