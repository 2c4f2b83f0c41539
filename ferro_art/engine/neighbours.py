"""Uniform-grid neighbour search with a counting sort (never O(N^2)).

Cells have the size of the support radius h, so every neighbour of a particle lies in the 27
cells around it. Steps: count particles per cell, exclusive prefix sum (a serial loop: Taichi's
parallel prefix sum runs only on CUDA/Vulkan), scatter, then sort each cell's short list by
particle index so that every later sum runs in the same order on every run (determinism on a
multi-threaded CPU, where atomic ranks come in any order). Finally each fluid particle stores its
neighbour list once per step; all solver passes reuse it. The walls are not particles (walls.py).

The list has ``max_neighbours`` slots a particle (the preset's ``particles.max_neighbours``, a
compile-time constant: the field shapes and the kernels depend on it). Fluid at rest has ~33
neighbours within h = 2 spacings; a particle with more than the slots (fluid compressed ~2.4x at
the default 80) keeps a truncated list. That is never silent: each build counts the neighbours
dropped, the particles that lost some and the largest count found (``overflow``, ``overflowed``,
``worst``); the step reads them back with its speed reductions (timestep.py) into its stats, and
the health monitor warns with the value that would have held them (engine/health.py).
"""

import numpy as np
import taichi as ti

from ..scene import key_default

MAX_NEIGHBOURS = key_default("particles.max_neighbours")  # a grid built without the scene's value


@ti.data_oriented
class NeighbourGrid:
    def __init__(self, lo, hi, h: float, n_total: int, n_query: int, max_neighbours: int = MAX_NEIGHBOURS):
        self.h = float(h)
        self.max_nb = int(max_neighbours)  # a Python int: a compile-time constant in the kernels
        self.lo = ti.Vector([float(c) for c in lo])
        dims = [max(1, int(np.ceil((hi[a] - lo[a]) / h))) for a in range(3)]
        self.dims = ti.Vector(dims)
        self.n_cells = int(np.prod(dims))
        self.n_total = n_total
        self.cell_count = ti.field(ti.i32, self.n_cells)
        self.cell_start = ti.field(ti.i32, self.n_cells + 1)
        self.cell_of = ti.field(ti.i32, n_total)
        self.rank = ti.field(ti.i32, n_total)
        self.sorted = ti.field(ti.i32, n_total)
        self.x_sorted = ti.Vector.field(3, ti.f32, n_total)  # positions in cell order: the list search reads them in a row
        self.nb_count = ti.field(ti.i32, n_query)
        self.nb = ti.field(ti.i32, (n_query, self.max_nb))
        # the last build's truncation, reset by each build: neighbours dropped, particles that lost
        # some, and the largest neighbour count among them (what max_nb would have had to be)
        self.overflow = ti.field(ti.i32, ())
        self.overflowed = ti.field(ti.i32, ())
        self.worst = ti.field(ti.i32, ())

    @ti.func
    def cell_coord(self, p):
        c = ti.cast(ti.floor((p - self.lo) / self.h), ti.i32)
        return ti.max(0, ti.min(c, self.dims - 1))

    @ti.func
    def cell_index(self, c):
        return (c[0] * self.dims[1] + c[1]) * self.dims[2] + c[2]

    @ti.func
    def _count(self, x: ti.template(), m: ti.i32):
        for c in range(self.n_cells):
            self.cell_count[c] = 0
        self.overflow[None] = 0  # this build's dropped neighbours
        self.overflowed[None] = 0
        self.worst[None] = 0
        for i in range(m):
            c = self.cell_index(self.cell_coord(x[i]))
            self.cell_of[i] = c
            self.rank[i] = ti.atomic_add(self.cell_count[c], 1)

    @ti.func
    def _prefix_sum(self):
        ti.loop_config(serialize=True)
        for c in range(self.n_cells):
            self.cell_start[c + 1] = self.cell_start[c] + self.cell_count[c]

    @ti.func
    def _scatter(self, m: ti.i32):
        for i in range(m):
            self.sorted[self.cell_start[self.cell_of[i]] + self.rank[i]] = i
        # insertion sort inside each cell: the lists are short (~10), and a fixed order makes sums reproducible
        for c in range(self.n_cells):
            a, b = self.cell_start[c], self.cell_start[c + 1]
            for k in range(a + 1, b):
                v = self.sorted[k]
                m2 = k - 1
                while m2 >= a and self.sorted[m2] > v:
                    self.sorted[m2 + 1] = self.sorted[m2]
                    m2 -= 1
                self.sorted[m2 + 1] = v

    @ti.func
    def _gather(self, x: ti.template(), m: ti.i32):
        for k in range(m):
            self.x_sorted[k] = x[self.sorted[k]]

    @ti.func
    def _lists(self, x: ti.template(), n_query: ti.i32):
        h2 = self.h * self.h
        # queries in cell order (i = sorted[q]): the threads walk the grid cell by cell, so the cells a
        # query reads were just read by the one before (each list itself is the same in any order)
        for q in range(n_query):
            i = self.sorted[q]
            xi = x[i]
            ci = self.cell_coord(xi)
            cnt = 0
            # Written for SPIR-V as much as for the CPU (issue 20): on Vulkan (lavapipe) a range-for
            # nested in a grouped ndrange, and an `else: overflow += 1` beside the store, each kept
            # ~1/20-1/7 of the neighbours. So: three plain offset loops (x, y, z: the same order as
            # before), every neighbour counted, stored while there is room, the overflow added
            # once after the loops.
            for d0 in range(-1, 2):
                for d1 in range(-1, 2):
                    for d2 in range(-1, 2):
                        cc = ci + ti.Vector([d0, d1, d2])
                        if 0 <= cc[0] < self.dims[0] and 0 <= cc[1] < self.dims[1] and 0 <= cc[2] < self.dims[2]:
                            c = self.cell_index(cc)
                            for k in range(self.cell_start[c], self.cell_start[c + 1]):
                                j = self.sorted[k]
                                if j != i and (xi - self.x_sorted[k]).norm_sqr() < h2:
                                    self.nb[i, ti.min(cnt, self.max_nb - 1)] = j
                                    cnt += 1
            if cnt > self.max_nb:
                # the last slot was overwritten by the later ones: keep the list's first max_nb - 1 and the
                # last found (a truncated list is already wrong; it is counted and the step reports it).
                # Three atomics, only for a particle that overflowed, after the loops (the rule above)
                self.overflow[None] += cnt - self.max_nb
                self.overflowed[None] += 1
                ti.atomic_max(self.worst[None], cnt)
            self.nb_count[i] = ti.min(cnt, self.max_nb)

    @ti.kernel
    def _build(self, x: ti.template(), n: ti.i32):
        """The whole build in one launch: each pass is a top-level loop of its own, run in order."""
        self._count(x, n)
        self._prefix_sum()
        self._scatter(n)
        self._gather(x, n)
        self._lists(x, n)

    def build(self, x, n_fluid: int):
        """Rebuild the grid over the fluid x[0:n_fluid] and its neighbour lists."""
        self._build(x, n_fluid)
