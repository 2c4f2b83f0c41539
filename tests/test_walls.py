"""The container walls (walls.py): the map against brute-force sums, and a resting pool held by it."""
import numpy as np
import taichi as ti

from ferro_art.engine.kernels import cubic_grad_np, cubic_np
from ferro_art.engine.simulation import Simulation
from ferro_art.engine.walls import Walls, edge_tables_np, wall_density_np, wall_tables_np

DX = 0.002
H = 2 * DX


def _image_layers(x, layers=3, extent=4):
    """The fluid's mirror image beyond the floor z = 0 as lattice points (brute force)."""
    g = (np.arange(-extent, extent + 1) + 0.5) * DX
    z = -(np.arange(layers) + 0.5) * DX
    return np.stack(np.meshgrid(g + x[0], g + x[1], z, indexing="ij"), -1).reshape(-1, 3)


def test_plain_image_matches_lattice_layers_below_the_floor():
    # the plain image is lattice layers smeared over their planes: for a particle on a lattice site
    # it equals the sum over the image lattice to within the smearing's aliasing (measured: density
    # 0.2 %, gradient 2.0 %; bounds 1 % and 3 %)
    tab = wall_tables_np(H, DX, steepen=False)
    d = np.linspace(0, H, len(tab))
    for z in (0.5 * DX, 0.3 * DX):
        x = np.array([0.0, 0.0, z])
        img = _image_layers(x - [0.5 * DX, 0.5 * DX, 0])
        r = np.linalg.norm(x - img, axis=1)
        rho = (DX**3 * cubic_np(r, H)).sum()
        grad = (DX**3 * cubic_grad_np(x - img, H)).sum(0)[2]
        assert abs(np.interp(z, d, tab[:, 0]) / rho - 1) < 0.01
        assert abs(np.interp(z, d, tab[:, 1]) / -grad - 1) < 0.03  # table holds |grad|; it points down


def test_steepened_map_keeps_the_density_and_doubles_the_push_at_rest():
    plain, steep = wall_tables_np(H, DX, steepen=False), wall_tables_np(H, DX)
    d = np.linspace(0, H, len(plain))
    at = lambda t, c: np.interp(0.5 * DX, d, t[:, c])  # noqa: E731
    assert abs(at(steep, 0) / at(plain, 0) - 1) < 1e-3
    assert abs(at(steep, 1) / at(plain, 1) - 2) < 1e-2
    # and it is the gradient of its density (a potential): |grad| = -d rho / dd
    assert np.allclose(-np.gradient(steep[:, 0], d)[5:-5], steep[5:-5, 1], rtol=2e-2, atol=1e-3 / DX)


def test_edge_table_is_the_image_outside_both_walls():
    q = edge_tables_np(H, DX)
    d = np.linspace(0, H, q.shape[0])
    i = np.argmin(abs(d - 0.5 * DX))
    g = (np.arange(-6, 7) + 0.5) * DX
    X = np.stack(np.meshgrid(-(np.arange(3) + 0.5) * DX, -(np.arange(3) + 0.5) * DX, g, indexing="ij"), -1).reshape(-1, 3)
    x = np.array([d[i], d[i], 0.0])
    brute = (DX**3 * cubic_np(np.linalg.norm(x - X, axis=1), H)).sum()
    # rows smeared along the edge against lattice points: aliasing, 2.2 % measured
    assert abs(q[i, i, 0] / brute - 1) < 0.03


def test_taichi_walls_match_numpy():
    size = (0.03, 0.02, 0.04)
    w = Walls(size, H, DX)
    rng = np.random.default_rng(1)
    x = rng.uniform(0, 1, (500, 3)) * size
    x[:100, 2] = rng.uniform(0, H, 100)  # many near the floor
    xs = ti.Vector.field(3, ti.f32, len(x))
    out = ti.field(ti.f32, len(x))
    xs.from_numpy(x.astype(np.float32))

    @ti.kernel
    def run():
        for i in range(len(x)):
            out[i] = w.density_and_gradient(xs[i])[0]

    run()
    ref = wall_density_np(x, size, H, DX)
    # numpy twin has no edge correction: compare away from edges (one wall within h)
    near = np.stack([np.minimum(x[:, a], size[a] - x[:, a]) < H for a in range(3)], 1).sum(1)
    one = near <= 1
    assert one.sum() > 100
    assert np.allclose(out.to_numpy()[one], ref[one], atol=2e-4)


def test_resting_pool_sits_on_the_walls_not_on_the_clamp():
    scene = {
        "version": 1,
        "container": {"size": [0.03, 0.03, 0.03]},
        "fluid": [{"min": [0, 0, 0], "max": [0.03, 0.03, 0.01]}],
        "particles": {"spacing": DX},
        "material": {"viscosity": 1e-5},
    }
    sim = Simulation(scene, arch="cpu")
    sim.advance(0.4)
    x = sim.positions()
    bottom = np.median(x[x[:, 2] < DX, 2]) / DX
    # the bottom layer rests where the wall's pressure puts it, half a spacing (measured 0.50);
    # the old one-layer particle wall left it on the clamp (0.25)
    assert 0.4 < bottom < 0.6, bottom
    assert sim.clamped_worst <= 0.01 * sim.n, sim.clamped_worst
    assert abs(sim.boundary_gamma - 1) < 0.02  # the image map needs no correction on a lattice
