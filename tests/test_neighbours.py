"""The neighbour grid against a numpy brute force: every pair closer than h, no other, on any arch.

On Vulkan the lists once held ~1/7 of the neighbours (a range-for nested in a grouped ndrange,
issue 20) while every other array of the grid was right: this compares the lists themselves.
"""
import numpy as np
import pytest

from ferro_art.engine.neighbours import MAX_NEIGHBOURS, NeighbourGrid

pytestmark = pytest.mark.gpu  # in the --arch vulkan CI subset


def _cloud(n, side, seed):
    rng = np.random.default_rng(seed)
    return (rng.random((n, 3)) * side).astype(np.float32)


def test_lists_are_exactly_the_pairs_within_h():
    import taichi as ti

    h, side, n = 0.004, 0.02, 700  # ~25 neighbours each: every one of the 27 cells is visited
    x = _cloud(n, side, seed=3)
    nq = n  # every built particle gets a list (build(x, m) needs m <= n_query)
    grid = NeighbourGrid([-h] * 3, [side + h] * 3, h, n, nq)
    xf = ti.Vector.field(3, ti.f32, n)
    xf.from_numpy(x)
    grid.build(xf, n)
    counts = grid.nb_count.to_numpy()
    lists = grid.nb.to_numpy()
    d2 = ((x[:, None, :].astype(np.float64) - x[None, :, :]) ** 2).sum(-1)
    # a pair within 1e-5 h of the radius may round either way in float32: left out of the comparison
    near = np.abs(np.sqrt(d2) - h) < 1e-5 * h
    assert grid.overflow[None] == 0
    assert counts[:nq].mean() > 15
    for i in range(nq):
        got = set(lists[i, : counts[i]].tolist())
        want = set(np.nonzero((d2[i] < h * h) & (np.arange(n) != i))[0].tolist())
        ambiguous = set(np.nonzero(near[i])[0].tolist())
        assert got - ambiguous == want - ambiguous, f"particle {i}: {len(got)} found, {len(want)} expected"
        assert len(got) == counts[i]  # no duplicates
    # the cell order is sorted by index inside each cell: the same lists on every run
    grid.build(xf, n)
    assert np.array_equal(grid.nb.to_numpy()[:nq], lists[:nq])


def test_crowded_cells_count_their_overflow():
    import taichi as ti

    h, n = 0.004, MAX_NEIGHBOURS + 20  # all within one support radius of each other
    x = (np.random.default_rng(1).random((n, 3)) * 0.5 * h + 0.01).astype(np.float32)
    grid = NeighbourGrid([-h] * 3, [0.02 + h] * 3, h, n, n)
    xf = ti.Vector.field(3, ti.f32, n)
    xf.from_numpy(x)
    grid.build(xf, n)
    counts = grid.nb_count.to_numpy()
    assert counts.max() == MAX_NEIGHBOURS
    assert grid.overflow[None] == n * (n - 1 - MAX_NEIGHBOURS)
