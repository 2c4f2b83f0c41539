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
    assert grid.overflowed[None] == n and grid.worst[None] == n - 1


def _column(dx, seed):
    """A compressed column: three 6 x 6 x 10 lattices of spacing dx, each shifted by a fraction of a
    spacing along the diagonal (~3x the rest density), jittered so that no pair sits at exactly h.
    Inside it particles have ~100 neighbours within h = 2 dx, at its edges ~20: some lists overflow."""
    blocks = []
    for off in (0.0, 0.35, 0.65):
        ax = [0.01 + (np.arange(k) + 0.5 + off) * dx for k in (6, 6, 10)]
        blocks.append(np.stack(np.meshgrid(*ax, indexing="ij"), -1).reshape(-1, 3))
    x = np.concatenate(blocks)
    x += np.random.default_rng(seed).uniform(-0.1, 0.1, x.shape) * dx
    return x.astype(np.float32)


def _brute_counts(x, h):
    """Neighbours within h of each particle: (surely within, maybe within): a pair within 1e-5 h of
    the radius may round either way in float32."""
    d = np.sqrt(((x[:, None, :].astype(np.float64) - x[None, :, :]) ** 2).sum(-1))
    np.fill_diagonal(d, np.inf)
    return (d < h * (1 - 1e-5)).sum(1), (d < h * (1 + 1e-5)).sum(1)


@pytest.mark.parametrize("width", [MAX_NEIGHBOURS, 128])
def test_a_compressed_column_counts_exactly_what_its_lists_drop(width):
    """The dropped neighbours are sum(max(0, count - width)) of a brute force, the particles that lost
    some and the largest count too; each truncated list holds only true neighbours. A wider list
    (particles.max_neighbours = 128, what the health warning suggests for this column) holds them all."""
    import taichi as ti

    dx = 0.002
    h = 2 * dx
    x = _column(dx, seed=5)
    n = len(x)
    sure, maybe = _brute_counts(x, h)
    assert sure.max() > MAX_NEIGHBOURS and sure.min() < 40  # the case is what it claims: full lists and sparse ones
    grid = NeighbourGrid([-h] * 3, [0.07 + h] * 3, h, n, n, max_neighbours=width)  # room for the spread below
    assert grid.nb.shape == (n, width)
    xf = ti.Vector.field(3, ti.f32, n)
    xf.from_numpy(x)
    grid.build(xf, n)
    dropped, lost, worst = int(grid.overflow[None]), int(grid.overflowed[None]), int(grid.worst[None])
    lo, hi = np.maximum(sure - width, 0).sum(), np.maximum(maybe - width, 0).sum()
    assert lo <= dropped <= hi and hi - lo <= 4, (dropped, lo, hi)
    assert (sure > width).sum() <= lost <= (maybe > width).sum()
    assert (worst == 0) if hi == 0 else (sure.max() <= worst <= maybe.max())
    if width == MAX_NEIGHBOURS:
        assert dropped > 1000 and lost > 100  # this column overflows the default lists
    else:
        assert dropped == lost == worst == 0  # 102 neighbours at most: 128 slots hold them
    counts, lists = grid.nb_count.to_numpy(), grid.nb.to_numpy()
    assert np.array_equal(counts, np.minimum(counts, width)) and (counts >= np.minimum(sure, width)).all()
    d = np.sqrt(((x[:, None, :].astype(np.float64) - x[None, :, :]) ** 2).sum(-1))
    for i in np.nonzero(maybe > width)[0][:50]:
        js = lists[i, : counts[i]]
        assert len(set(js.tolist())) == counts[i] and (d[i, js] < h * (1 + 1e-5)).all() and i not in js
    # the next build starts its counts over
    xf.from_numpy(x * np.float32(2.0))  # spread 2x: ~1/8 of the neighbours, no list is full
    grid.build(xf, n)
    assert grid.overflow[None] == grid.overflowed[None] == grid.worst[None] == 0
