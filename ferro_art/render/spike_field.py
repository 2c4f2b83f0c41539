"""The spike field at march time: the displacement of the flat surface along the field (Taichi).

The spike grid (``spike_grid.py``) holds per coarse node the spike height and the outward field
direction; here they are read trilinearly and the procedural planform is evaluated at the point:
eq. 14 hexagons or the eq.-13 square pattern (``ferro_art.spikes`` has the numpy twins), shaped
to cones with rounded bases (``spikes.spike_profile``, q = 1.5) and made zero-mean where the
spikes are tall (``spikes.trough_weight``).

The pattern coordinates (u, v) are those of p on the plane normal to the mean spike direction n
(the lattice is regular in metres over the whole region, however high the mound), and the
surface is displaced along the local, leaning field direction d: spikes lean with the field
(paper section 3.3) with their tips on the lattice.
"""
import math

import taichi as ti

SQRT3 = math.sqrt(3.0)


@ti.data_oriented
class SpikeField:
    def __init__(self, spike_grid, prm):
        self.sg = spike_grid
        self.prm = prm  # FrameParams field of shape ()

    @ti.func
    def coarse_coords(self, p):
        g = p / self.sg.dxc_v
        for a in ti.static(range(3)):
            g[a] = ti.min(ti.max(g[a], 0.0), self.sg.n_v[a] - 1 - 1e-4)
        i = ti.cast(ti.floor(g), ti.i32)
        return i, g - i

    @ti.func
    def coarse_lerp(self, fld: ti.template(), i, f):
        r = fld[i] * 0.0
        for c in ti.static(ti.ndrange(2, 2, 2)):
            w = 1.0
            for a in ti.static(range(3)):
                w *= f[a] if c[a] == 1 else 1.0 - f[a]
            r += w * fld[i + ti.Vector(c)]
        return r

    @ti.func
    def shaped(self, s):
        # spikes.spike_profile with q = 1.5 (t sqrt t is cheaper than pow)
        t = 1.0 - ti.sqrt(ti.max(1.0 - ti.min(ti.max(s, 0.0), 1.0), 0.0))
        return t * ti.sqrt(t)

    @ti.func
    def displacement(self, p):
        """(displacement along d, d, shaped profile S in [0, 1], height a) at p; 0 where no spikes."""
        prm = self.prm[None]
        disp = 0.0
        d = ti.Vector([0.0, 0.0, 1.0])
        S = 0.5
        a = 0.0
        if prm.spikes == 1:
            i, f = self.coarse_coords(p)
            hd = self.coarse_lerp(self.sg.height_dir, i, f)
            a = hd[0]
            if a > 1e-7:
                # the node directions already lean (SpikeGrid._lean); their trilinear mean is
                # normalised (neighbour nodes can differ by tens of degrees near the surface)
                d = ti.Vector([hd[1], hd[2], hd[3]]).normalized(1e-12)
                rel = p - prm.origin
                # pattern coordinates: p projected along n (e1, e2 are normal to n), so the tips
                # stand on one regular lattice however high the surface (the mound) and however
                # far the field leans; a spike displaced along the leaning d is then a cone
                # sheared along d whose tip lies on the lattice point. (Projecting along d onto a
                # plane instead shrinks the lattice wherever the surface is off that plane.)
                u = rel.dot(prm.e1)
                v = rel.dot(prm.e2)
                k = prm.k
                w = 0.0
                if prm.pattern == 2:
                    w = 1.0
                elif prm.pattern == 0:  # spikes.square_weight (smoothstep across square_above)
                    ratio = self.coarse_lerp(self.sg.ratio, i, f)
                    above = prm.square_above
                    band = prm.square_band
                    t = ti.min(ti.max((ratio - above * (1.0 - band)) / (2.0 * band * above), 0.0), 1.0)
                    w = t * t * (3.0 - 2.0 * t)
                s_hex = 0.0
                s_sq = 0.0
                if w < 1.0:
                    # eq. 14 normalised to [0, 1] (spikes.normalised_hexagonal), with
                    # cos(A + B) + cos(A - B) = 2 cos A cos B and cos 2B = 2 cos^2 B - 1
                    cb = ti.cos(0.5 * k * v)
                    fh = 2.0 * ti.cos(0.5 * SQRT3 * k * u) * cb + 2.0 * cb * cb - 1.0
                    s_hex = self.shaped((fh + 1.5) / 4.5)
                if w > 0.0:
                    s_sq = self.shaped((ti.cos(k * u) + ti.cos(k * v) + 2.0) * 0.25)
                S = (1.0 - w) * s_hex + w * s_sq
                # the base sinks by g <S>: fully under tall spikes (zero mean), not under the low
                # ones at the rim of the spiked region (spikes.trough_weight)
                tg = ti.min(a / prm.trough_full, 1.0)
                g = tg * tg * (3.0 - 2.0 * tg)
                disp = a * ((1.0 - w) * (s_hex - g * prm.mean_hex) + w * (s_sq - g * prm.mean_sq))
        return disp, d, S, a
