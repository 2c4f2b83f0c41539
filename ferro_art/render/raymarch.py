"""Ray march: the fluid's implicit surface in a glass box on a studio floor (Taichi).

Surface: ``F(p) = phi(p - h(p) d(p)) - 1/2`` where ``phi`` is the fluid fraction grid
(``surface.py``) and ``h d`` the spike displacement along the field (``spike_field.py``).

March: blocks of 4^3 cells are walked with a 3-D DDA and empty ones (``SurfaceGrid.occ``)
skipped (a block counts as occupied only if fluid lies within reach of its own spikes,
``SurfaceGrid.dilate_blocks``); inside occupied blocks the step is the larger of ``march_step``
cells (a fixed fraction of the wavelength where spikes are) and the safe distance from the
Lipschitz bound of ``F`` (a Gaussian-smoothed fraction has |grad phi| <= 1 / (sigma sqrt(2 pi));
spikes multiply it by at most 1 + slope); the first sign change is refined by Illinois regula
falsi (3 evaluations), the normal taken by tetrahedral differences.

Pixels: the even-even pixel centres are traced; every other pixel is the mean of its traced
neighbours where they agree (all hit or all miss the fluid, distances and display luma close,
no glass edge near) and is traced where they do not (``RayMarcher.render``, sparse). On the
default still that is a third of the rays. Pixels on an edge (silhouette, a spike in front of
the surface behind it, or a strong brightness step) get 2 more rotated-grid samples, whose march
starts just before the nearest fluid that the 3 x 3 centre rays around them found.

Shading is the studio's (``studio.py``): the black dielectric reflects the room, the glass
box adds a faint reflection and bright edges, the filmic curve (a table, ``studio.tone_table``)
tones the frame.

Cost on the default still (640 x 360, AA; benchmarks/bench_render.py --still, this project's
2-core CPU): the march is 0.76 and the whole frame 0.70 of the session-11 code's in a one-process
A/B (98 against 141 ms; unloaded bench median 107 ms), after 2.0-2.6x from the shortcuts above
before that; against a 6x finer march step 674 of 230,400 pixels differ by more than 8 levels
(624 then, 905 before the shortcuts).

The live frame (issue 21: presets/live.toml at 320 x 180, grid 64, AA off; benchmarks/bench_render.py
--live --baseline c6e6c31, both renderers in one process, frames interleaved, 2-core CPU at load
1-2.5): 0.63-0.69 of the earlier frame's time (e.g. 18.6 against 27.6 ms, minimum of 40; 14.3 ms
in a quiet moment), the picture the same (1 pixel of 57,600 one level off). The march's share:
the last pass tones into the returned array; what depends on the camera only (each pixel
centre's view of the box and its glass, the glass-edge mask) is cached until the camera or the
light changes; rays skip the empty top of the box (they start where they come down to the
highest occupied block), which was most of the block steps. The rest: fewer kernel launches.

Every frame's parameters are one typed record (``params.FrameParams``).
"""
import numpy as np
import taichi as ti

from . import params, studio
from .params import FrameParams
from .spike_field import SpikeField
from .surface import BLOCK, ISO, on_host

SIMILAR = 0.01  # display-luma spread of the traced neighbours below which a pixel is interpolated
DEPTH_SIMILAR = 0.01  # relative spread of their fluid distances, likewise
REFINE = 3  # root refinement evaluations per hit (Illinois; 6 bisections before: same error)
AA_SAMPLES = 2  # extra samples at high-contrast pixels (4: the full rotated grid; 2: half the cost)


@ti.data_oriented
class RayMarcher:
    def __init__(self, surface, spike_grid, width: int, height: int):
        self.surf = surface
        self.sg = spike_grid
        self.serial = on_host()
        self.width, self.height = int(width), int(height)
        self.prm = FrameParams.field(shape=())
        self.spikes = SpikeField(spike_grid, self.prm)
        self.img = ti.Vector.field(3, ti.f32, shape=(self.height, self.width))
        self.luma = ti.field(ti.f32, shape=(self.height, self.width))
        self.depth = ti.field(ti.f32, shape=(self.height, self.width))
        self.flag = ti.field(ti.i32, shape=(self.height, self.width))
        self.out = ti.field(ti.u8, shape=(self.height, self.width, 3))
        self.size_v = ti.Vector(list(np.asarray(surface.size, np.float32)))
        self.n_aa = ti.field(ti.i32, shape=())
        self.tone_lut = ti.field(ti.f32, shape=studio.TONE_LUT + 1)  # studio.tone_table
        self.tone_lut.from_numpy(studio.tone_table())
        self.n_traced = ti.field(ti.i32, shape=())  # pixels the sparse pass traced, not interpolated
        self.edge_mask = ti.field(ti.i32, shape=(self.height, self.width))  # near_glass_edge per pixel
        self.occ_top = ti.field(ti.i32, shape=())  # the highest layer of occupied blocks (-1: none)
        # view() of each pixel centre's ray (colour without fluid, box span, front glass, flags)
        self.vc_c = ti.Vector.field(3, ti.f32, shape=(self.height, self.width))
        self.vc_t = ti.Vector.field(2, ti.f32, shape=(self.height, self.width))
        self.vc_g = ti.Vector.field(4, ti.f32, shape=(self.height, self.width))
        self.vc_f = ti.field(ti.i32, shape=(self.height, self.width))
        self._edge_view = None  # the camera and light members of the record the caches were made for
        self._no_dest = np.zeros((1, 1, 3), np.uint8)  # dest of the passes that do not tone

    # ------------------------------------------------------------------ sampling
    @ti.func
    def phi_at(self, p):
        g = p / self.surf.dx_v
        for a in ti.static(range(3)):
            g[a] = ti.min(ti.max(g[a], 0.0), self.surf.n_v[a] - 1 - 1e-4)
        i = ti.cast(ti.floor(g), ti.i32)
        f = g - i
        c00 = self.surf.phi[i] * (1 - f[0]) + self.surf.phi[i + ti.Vector([1, 0, 0])] * f[0]
        c10 = self.surf.phi[i + ti.Vector([0, 1, 0])] * (1 - f[0]) + self.surf.phi[i + ti.Vector([1, 1, 0])] * f[0]
        c01 = self.surf.phi[i + ti.Vector([0, 0, 1])] * (1 - f[0]) + self.surf.phi[i + ti.Vector([1, 0, 1])] * f[0]
        c11 = self.surf.phi[i + ti.Vector([0, 1, 1])] * (1 - f[0]) + self.surf.phi[i + ti.Vector([1, 1, 1])] * f[0]
        return (c00 * (1 - f[1]) + c10 * f[1]) * (1 - f[2]) + (c01 * (1 - f[1]) + c11 * f[1]) * f[2]

    @ti.func
    def field(self, p):
        """F(p) > 0 inside the fluid; the surface is F = 0."""
        disp, d, S, a = self.spikes.displacement(p)
        return self.phi_at(p - disp * d) - ISO, a

    # ------------------------------------------------------------------ tracing
    @ti.func
    def box_hit(self, o, d, lo, hi):
        t0 = -1e30
        t1 = 1e30
        for a in ti.static(range(3)):
            inv = 1.0 / d[a] if ti.abs(d[a]) > 1e-12 else 1e12 * (1.0 if d[a] >= 0 else -1.0)
            ta = (lo[a] - o[a]) * inv
            tb = (hi[a] - o[a]) * inv
            t0 = ti.max(t0, ti.min(ta, tb))
            t1 = ti.min(t1, ti.max(ta, tb))
        return t0, t1

    @ti.func
    def march(self, o, d, t0, t1, late):
        """First t in [t0, t1] with F >= 0 (-1 if none; late == 1, a start inside the box: -2
        where the first sample is already inside the fluid, so the caller starts again; late == 2:
        a start inside the box after known-empty space, t0 counts as a sample outside).

        Blocks are walked with a 3-D DDA (Amanatides & Woo): empty ones cost a compare and an
        add. In occupied blocks the step is bounded by the fluid fraction's Lipschitz bound
        (cheap, no pattern) and then by that of F. One loop does search and bisection so
        field() is inlined once (compile time grows with every inlined copy).
        """
        hit = -1.0
        step_min = self.prm[None].step
        lip = self.prm[None].lipschitz
        bsz = self.surf.dx_v * BLOCK
        nb = ti.Vector([self.surf.block_shape[0], self.surf.block_shape[1], self.surf.block_shape[2]])
        p0 = o + t0 * d
        b = ti.min(ti.max(ti.cast(ti.floor(p0 / bsz), ti.i32), 0), nb - 1)
        sgn = ti.Vector([0, 0, 0])
        tmax = ti.Vector([1e30, 1e30, 1e30])
        tdel = ti.Vector([1e30, 1e30, 1e30])
        for a in ti.static(range(3)):
            if d[a] > 1e-12:
                sgn[a] = 1
                tmax[a] = ((b[a] + 1) * bsz[a] - o[a]) / d[a]
                tdel[a] = bsz[a] / d[a]
            elif d[a] < -1e-12:
                sgn[a] = -1
                tmax[a] = (b[a] * bsz[a] - o[a]) / d[a]
                tdel[a] = -bsz[a] / d[a]
        t = t0
        t_prev = t0
        first = 0 if late == 2 else 1  # late 2: the ray comes from known-empty space
        mode = 0  # 0: search, 1: bisection between ta (outside) and tb (inside)
        ta = 0.0
        tb = 0.0
        fa = 0.0  # F at t_prev (0: not sampled there, e.g. the face of a skipped block)
        fb = 0.0
        side = 0
        nbis = 0
        slope = 1.0
        at_exit = 0
        while True:
            tq = t
            if mode == 0:
                if t > t1 or (t == t1 and at_exit == 0):
                    # a long step may jump past the exit: the exit point itself is sampled once
                    # (else grazing rays miss the fluid's rounded edge against the glass)
                    if at_exit == 1 or t_prev >= t1:
                        break
                    at_exit = 1
                    t = t1
                tq = t
                te = ti.min(tmax[0], ti.min(tmax[1], tmax[2]))
                empty = self.surf.occ[b] == 0
                if at_exit == 1:
                    pass  # the exit sample: no block bookkeeping (the DDA may be past the box)
                elif empty or t >= te:
                    # leave this block: step the DDA to the neighbour across the nearest face
                    if empty:
                        t = ti.max(t, te)
                        t_prev = t
                        fa = 0.0
                        first = 0
                    ax = 0
                    if tmax[1] < tmax[ax]:
                        ax = 1
                    if tmax[2] < tmax[ax]:
                        ax = 2
                    b[ax] += sgn[ax]
                    tmax[ax] += tdel[ax]
                    if b[ax] < 0 or b[ax] >= nb[ax]:
                        if empty or t_prev >= t1:
                            break
                        # left the box from an occupied block: sample the exit point once
                        at_exit = 1
                        t = t1
                    continue
                amax = self.surf.block_amp[b]  # no spike reaching this block is taller
                slope = 1.0 + amax * self.prm[None].slope
            else:
                # Illinois regula falsi (bisection where F at ta is unknown): 3 evaluations
                # reach what 6 bisections did (step / 64) on these smooth brackets
                tq = 0.5 * (ta + tb)
                if fa < 0.0:
                    tq = tb - fb * (tb - ta) / (fb - fa)
            f = 0.0
            if mode == 0 and slope == 1.0:
                f = self.phi_at(o + tq * d) - ISO  # no spikes reach this block: F = phi - 1/2
            else:
                f, _ = self.field(o + tq * d)
            if mode == 0:
                if f >= 0.0:
                    if first == 1:
                        # ray enters the box inside the fluid (fluid against the glass)
                        hit = -2.0 if late == 1 else t
                        break
                    mode = 1
                    ta = t_prev
                    tb = t
                    fb = f
                else:
                    first = 0
                    t_prev = t
                    fa = f
                    # slope bound of F: spikes reaching this block are <= amax tall and their
                    # flanks rise at most amax k max|grad S| (FrameParams.slope = 1.2 k max|grad S|)
                    # (where spikes are, the smallest step is a fixed fraction of the wavelength)
                    smin = step_min if slope == 1.0 else self.prm[None].step_spike
                    t += ti.max(smin, -f * lip / slope)
            else:
                if f >= 0.0:
                    tb = tq
                    fb = f
                    if side == 1:
                        fa *= 0.5
                    side = 1
                else:
                    ta = tq
                    fa = f
                    if side == -1:
                        fb *= 0.5
                    side = -1
                nbis += 1
                if nbis == REFINE or tb - ta < 1e-7:
                    hit = tb
                    if fa < 0.0:
                        hit = tb - fb * (tb - ta) / (fb - fa)  # the root of the last bracket's chord
                    break
        return hit

    @ti.func
    def normal_at(self, p, h):
        # tetrahedral differences: 4 evaluations of F instead of 6 central differences (the
        # gradient up to O(h^2) all the same), looped so field() is inlined once
        g = ti.Vector([0.0, 0.0, 0.0])
        for q in range(4):
            e = ti.Vector([1.0 if (q == 0 or q == 3) else -1.0,
                           1.0 if (q == 2 or q == 3) else -1.0,
                           1.0 if (q == 1 or q == 3) else -1.0])
            v, _ = self.field(p + h * e)
            g += v * e
        return (-g).normalized(1e-12)

    @ti.func
    def glass_terms(self, p, d, nrm, dist):
        # faint Fresnel reflection on a side wall plus a bright line along the box edges:
        # (1 - fr, fr times what it reflects, 1 near an edge), applied by glass_apply
        cosv = ti.abs(d.dot(nrm))
        fr = studio.fresnel_ti(cosv, studio.GLASS_F0)
        refl = d - 2.0 * d.dot(nrm) * nrm
        gv = fr * studio.environment(refl, self.prm[None].key)
        w = self.prm[None].edge * dist
        near = 0
        for a in ti.static(range(3)):
            if ti.min(ti.abs(p[a]), ti.abs(p[a] - self.size_v[a])) < w:
                near += 1
        return 1.0 - fr, gv, 1 if near >= 2 else 0

    @ti.func
    def glass_apply(self, c, gw, gv, near):
        c = c * gw + gv
        if near == 1:
            c = c * 0.55 + ti.Vector([0.95, 0.96, 1.0]) * 0.45
        return c

    @ti.func
    def glass(self, c, p, d, nrm, dist):
        gw, gv, near = self.glass_terms(p, d, nrm, dist)
        return self.glass_apply(c, gw, gv, near)

    @ti.func
    def face_normal(self, p):
        # side face of the box nearest to p (x or y walls)
        n = ti.Vector([-1.0, 0.0, 0.0])
        dmin = ti.abs(p[0])
        if ti.abs(p[0] - self.size_v[0]) < dmin:
            dmin = ti.abs(p[0] - self.size_v[0])
            n = ti.Vector([1.0, 0.0, 0.0])
        if ti.abs(p[1]) < dmin:
            dmin = ti.abs(p[1])
            n = ti.Vector([0.0, -1.0, 0.0])
        if ti.abs(p[1] - self.size_v[1]) < dmin:
            dmin = ti.abs(p[1] - self.size_v[1])
            n = ti.Vector([0.0, 1.0, 0.0])
        return n, dmin

    @ti.func
    def view(self, o, d):
        """What a ray sees whatever the fluid does: (its colour where it meets no fluid, t0, t1
        and 1 if it crosses the box, then the front glass: 1 if there, 1 - fr, fr env, 1 near an
        edge). A function of the camera only: cached per pixel centre (_view_cache)."""
        zero = ti.Vector([0.0, 0.0, 0.0])
        c = studio.backdrop(d)
        if d[2] < 0.0:
            tf = -o[2] / d[2]
            c = studio.stage_floor(o + tf * d, self.size_v)
        t0, t1 = self.box_hit(o, d, zero, self.size_v)
        inbox = 0
        front = 0
        gw = 1.0
        gv = zero
        near = 0
        if t1 > ti.max(t0, 0.0):
            inbox = 1
            t0 = ti.max(t0, 0.0)
            # no fluid: floor inside the box (already in c unless looking through the back wall)
            pe = o + t1 * d
            if pe[2] > 1e-6 * self.size_v[2] and t1 > 0.0:
                nb, dwb = self.face_normal(pe)
                if dwb < 1e-6 * self.size_v.max() + 1e-9:
                    c = self.glass(c, pe, d, nb, t1)
            pf = o + t0 * d
            nf0, dw0 = self.face_normal(pf)
            if dw0 < 1e-6 * self.size_v.max() + 1e-9 and pf[2] > 0.0:
                front = 1
                gw, gv, near = self.glass_terms(pf, d, nf0, t0)
                c = self.glass_apply(c, gw, gv, near)
        return c, t0, t1, inbox, front, gw, gv, near

    @ti.func
    def trace(self, o, d, t_from, y, x, cached):
        """(colour, distance to the fluid or -1); the march starts at t_from where that is inside
        the box (a bound from neighbouring rays; started again at the box if it lands inside).
        cached == 1: the ray is pixel (y, x)'s centre ray, whose view() is in the cache."""
        key = self.prm[None].key
        c = ti.Vector([0.0, 0.0, 0.0])
        gv = ti.Vector([0.0, 0.0, 0.0])
        t0 = 0.0
        t1 = 0.0
        inbox = 0
        front = 0
        gw = 1.0
        near = 0
        if cached == 1:
            c = self.vc_c[y, x]
            tt = self.vc_t[y, x]
            t0 = tt[0]
            t1 = tt[1]
            g = self.vc_g[y, x]
            gw = g[0]
            gv = ti.Vector([g[1], g[2], g[3]])
            fl = self.vc_f[y, x]
            inbox = fl & 1
            front = (fl >> 1) & 1
            near = (fl >> 2) & 1
        else:
            c, t0, t1, inbox, front, gw, gv, near = self.view(o, d)
        hit = -1.0
        if inbox == 1:
            # nothing lies above the highest occupied block (the march samples occupied blocks
            # only): a ray that enters the box above it starts where it comes down to it, after
            # known-empty space (late 2), or is not marched at all; most of a frame's block steps
            # were the walk down through the empty top of the box (issue 21)
            t_in = t0
            ztop = (self.occ_top[None] + 1) * self.surf.dx_v[2] * BLOCK
            march_it = 1
            if o[2] + t0 * d[2] > ztop:
                if d[2] < 0.0:
                    t_in = ti.max(t0, (ztop - o[2]) / d[2])
                else:
                    march_it = 0
            if t_in >= t1:
                march_it = 0
            if march_it == 1:
                below = 2 if t_in > t0 else 0
                ts = ti.max(t_in, ti.min(t_from, t1))
                late = 1 if ts > t_in else below
                for _ in range(2):  # a loop, not a second call: march() is inlined once
                    hit = self.march(o, d, ts, t1, late)
                    if hit > -1.5:
                        break
                    ts = t_in
                    late = below
            if hit >= 0.0:
                p = o + hit * d
                n = self.normal_at(p, 0.5 * self.surf.dx_v.min())
                nf, dwall = self.face_normal(p)
                if hit <= t0 + 1e-9 or dwall < 1e-6:
                    n = nf  # flat fluid face against the glass
                disp, dd, S, amp = self.spikes.displacement(p)
                # valleys between spikes see the neighbouring (black) spikes, not the room
                # (faded in with the height so the edge of the spiked region leaves no seam)
                valley = 0.45 * (1.0 - ti.sqrt(S)) * ti.min(amp * self.prm[None].k * 0.125, 1.0)
                c = studio.black_dielectric(d, n, key, valley)
                if front == 1:
                    c = self.glass_apply(c, gw, gv, near)
        return c, hit

    @ti.func
    def camera_ray(self, px, py):
        cam = self.prm[None]
        sx = (2.0 * px / self.width - 1.0) * cam.tan_half * cam.aspect
        sy = (1.0 - 2.0 * py / self.height) * cam.tan_half
        return cam.cam_pos, (cam.cam_fw + sx * cam.cam_rt + sy * cam.cam_up).normalized()

    # ------------------------------------------------------------------ kernels
    @ti.func
    def near_glass_edge(self, o, d):
        # does the ray pass within ~2 px of a box edge (the bright lines glass() draws, about a
        # pixel wide: thinner than the sparse pass's sample spacing)?
        t0, t1 = self.box_hit(o, d, ti.Vector([0.0, 0.0, 0.0]), self.size_v)
        near = 0
        if t1 > ti.max(t0, 0.0):
            for e in ti.static(range(2)):
                t = ti.max(t0, 0.0) if e == 0 else t1
                p = o + t * d
                w = 3.0 * self.prm[None].edge * t
                k = 0
                for a in ti.static(range(3)):
                    if ti.min(ti.abs(p[a]), ti.abs(p[a] - self.size_v[a])) < w:
                        k += 1
                if k >= 2:
                    near = 1
        return near

    @ti.func
    def shade_pixel(self, x, y, ox, oy, t_from, cached):
        o, d = self.camera_ray(x + 0.5 + ox, y + 0.5 + oy)
        return self.trace(o, d, t_from, y, x, cached)

    @ti.func
    def display_luma(self, c):
        # display-space luma of a linear sample (what the edge and similarity tests compare)
        return self.tone((0.2126 * c[0] + 0.7152 * c[1] + 0.0722 * c[2]) * self.prm[None].exposure)

    @ti.func
    def tone(self, x):
        # studio.srgb_ti(studio.filmic_ti(x)) from the table (studio.tone_lookup is the twin)
        f = ti.max(x, 0.0) / (1.0 + ti.max(x, 0.0)) * studio.TONE_LUT
        i = ti.min(ti.cast(f, ti.i32), studio.TONE_LUT - 1)
        w = f - i
        return self.tone_lut[i] * (1.0 - w) + self.tone_lut[i + 1] * w

    @ti.kernel
    def _shade(self, mode: ti.i32, similar: ti.f32, depth_similar: ti.f32, tone: ti.i32,
               dest: ti.types.ndarray(dtype=ti.u8, ndim=3)):
        # mode 0: the pixel centres (all of them; sparse, similar >= 0: the even-even ones only);
        # 1: flagged pixels get AA_SAMPLES more on a rotated grid, averaged with the centre;
        # 2 (sparse): every other pixel is the mean of its traced neighbours (the two along the
        # row or column, or the four diagonal ones) where those agree: all hit the fluid or all
        # miss it, distances within depth_similar, display luma within similar, no glass edge
        # near; elsewhere it is traced. One kernel so trace() is compiled once. tone = 1: this is
        # the frame's last pass, and each pixel, final at the end of its iteration, is toned into
        # dest (the tone-map pass and the read-back of `out` folded in; _tonemap is the twin).
        # the highest occupied layer, as of this pass (a 4k-block scan; serial on the CPU). One
        # 3-D loop: the atomic in an inner loop of a parallel one came out wrong on Vulkan
        # (lavapipe, Taichi 1.7.4: the inner loop stopped after a few iterations, the top was 1
        # instead of 4 and rays skipped the fluid); at a loop's top level it is right
        self.occ_top[None] = -1
        nb = ti.static(self.surf.block_shape)
        ti.loop_config(serialize=self.serial)
        for i, j, k in ti.ndrange(nb[0], nb[1], nb[2]):
            if self.surf.occ[i, j, k] == 1:
                ti.atomic_max(self.occ_top[None], k)
        for y, x in self.img:
            even = x % 2 == 0 and y % 2 == 0
            nq = 0
            if mode == 0:
                nq = 1 if (similar < 0.0 or even) else 0
            elif mode == 1:
                nq = AA_SAMPLES if self.flag[y, x] == 1 else 0
            elif not even:
                # neighbours along the row (y even), the column (x even) or the diagonals
                nn = 2 if (x % 2 == 0 or y % 2 == 0) else 4
                ok = 1
                lo_l = 1e30
                hi_l = -1e30
                lo_t = 1e30
                hi_t = -1e30
                acc = ti.Vector([0.0, 0.0, 0.0])
                tsum = 0.0
                lsum = 0.0
                for q in range(nn):
                    yy = y
                    xx = x
                    if nn == 4:
                        yy = y + (1 if q >= 2 else -1)
                        xx = x + (1 if q % 2 == 1 else -1)
                    elif y % 2 == 0:
                        xx = x + (1 if q == 1 else -1)
                    else:
                        yy = y + (1 if q == 1 else -1)
                    if yy < 0 or yy >= self.height or xx < 0 or xx >= self.width:
                        ok = 0
                    else:
                        tq = self.depth[yy, xx]
                        lq = self.luma[yy, xx]
                        lo_l = ti.min(lo_l, lq)
                        hi_l = ti.max(hi_l, lq)
                        lo_t = ti.min(lo_t, tq)
                        hi_t = ti.max(hi_t, tq)
                        acc += self.img[yy, xx]
                        tsum += tq
                        lsum += lq
                if ok == 1:
                    if hi_l - lo_l > similar:
                        ok = 0
                    elif lo_t < 0.0 and hi_t >= 0.0:
                        ok = 0  # the fluid's silhouette
                    elif lo_t >= 0.0 and hi_t - lo_t > depth_similar * lo_t:
                        ok = 0
                if ok == 1:
                    ok = 1 - self.edge_mask[y, x]  # near_glass_edge, per camera (_view_cache)
                if ok == 1:
                    c = acc / nn
                    self.img[y, x] = c
                    self.depth[y, x] = tsum / nn
                    self.luma[y, x] = lsum / nn  # within `similar` of display_luma(c)
                else:
                    nq = 1
                    ti.atomic_add(self.n_traced[None], 1)
            t_from = 0.0
            if mode >= 1 and nq > 0:
                # the march of a supersample (mode 1) or of a pixel the sparse pass could not
                # interpolate (mode 2) starts a few steps before the nearest fluid that the centre
                # rays of its 3 x 3 neighbourhood found (in mode 2 the traced, even-even ones; at
                # the box where none did). A feature that none of them sees can only be smaller
                # than their spacing; the rays at spike silhouettes and highlights graze the band
                # above the pool, and this saves most of their samples (mode 1: two thirds; mode 2:
                # the pass takes 0.84 of its time, and 56 more of 230,400 pixels differ from the
                # fine-step reference by more than 8 levels: single-pixel tip highlights).
                tmin = 1e30
                for q in range(9):
                    yy = ti.min(ti.max(y + q // 3 - 1, 0), self.height - 1)
                    xx = ti.min(ti.max(x + q % 3 - 1, 0), self.width - 1)
                    if mode == 1 or (yy % 2 == 0 and xx % 2 == 0):
                        tq = self.depth[yy, xx]
                        if tq >= 0.0:
                            tmin = ti.min(tmin, tq)
                if tmin < 1e29:
                    t_from = tmin - 2.0 * self.prm[None].step_spike
            c = ti.Vector([0.0, 0.0, 0.0])
            t = -1.0
            for q in range(nq):
                ox = 0.0
                oy = 0.0
                if mode == 1:
                    # 2 samples: the diagonal pair (+-1/4, -+1/4)... of the 4-sample rotated grid
                    ox = 0.375 if q == 0 else (-0.375 if q == 1 else (-0.125 if q == 2 else 0.125))
                    oy = 0.125 if q == 0 else (-0.125 if q == 1 else (0.375 if q == 2 else -0.375))
                cq, tq = self.shade_pixel(x, y, ox, oy, t_from, 0 if mode == 1 else 1)
                c += cq
                t = tq
            if nq > 0:
                if mode == 1:
                    self.img[y, x] = (self.img[y, x] + c) / (1.0 + nq)
                else:
                    self.img[y, x] = c
                    self.depth[y, x] = t
                    self.luma[y, x] = self.display_luma(c)
            if tone == 1:
                self._tone_pixel(y, x, dest)

    @ti.func
    def _tone_pixel(self, y, x, dest: ti.template()):
        # exposure, the filmic curve per channel, sRGB (studio.filmic, studio.srgb_encode)
        c = self.img[y, x] * self.prm[None].exposure
        for a in ti.static(range(3)):
            v = self.tone(c[a])
            dest[y, x, a] = ti.cast(ti.min(v * 255.0 + 0.5, 255.0), ti.u8)

    @ti.kernel
    def _view_cache(self):
        # what depends on the camera only, per pixel centre: near_glass_edge and view()
        for y, x in self.edge_mask:
            o, d = self.camera_ray(x + 0.5, y + 0.5)
            self.edge_mask[y, x] = self.near_glass_edge(o, d)
            c, t0, t1, inbox, front, gw, gv, near = self.view(o, d)
            self.vc_c[y, x] = c
            self.vc_t[y, x] = ti.Vector([t0, t1])
            self.vc_g[y, x] = ti.Vector([gw, gv[0], gv[1], gv[2]])
            self.vc_f[y, x] = inbox | (front << 1) | (near << 2)

    @ti.kernel
    def _flag(self, threshold: ti.f32, depth_jump: ti.f32):
        # supersample where the image has an edge: the fluid's silhouette or a spike in front
        # of the surface behind it (depth jump, or fluid next to no fluid), or a strong
        # brightness step (glass edges). Smooth highlights on a continuous surface are left
        # alone: they are not aliased and would cost the most expensive rays twice.
        self.n_aa[None] = 0
        for y, x in self.luma:
            m = self.luma[y, x]
            t = self.depth[y, x]
            diff = 0.0
            edge = 0
            for q in range(4):
                yy = ti.min(ti.max(y + (q == 0) - (q == 1), 0), self.height - 1)
                xx = ti.min(ti.max(x + (q == 2) - (q == 3), 0), self.width - 1)
                diff = ti.max(diff, ti.abs(self.luma[yy, xx] - m))
                tn = self.depth[yy, xx]
                if (tn < 0.0) != (t < 0.0):
                    edge = 1
                elif t > 0.0 and ti.abs(tn - t) > depth_jump * t:
                    edge = 1
            f = 1 if (diff > threshold or edge == 1) else 0
            self.flag[y, x] = f
            if f == 1:
                ti.atomic_add(self.n_aa[None], 1)

    @ti.kernel
    def _tonemap(self):
        # exposure, the filmic curve per channel, sRGB (studio.filmic, studio.srgb_encode)
        for y, x in self.img:
            self._tone_pixel(y, x, self.out)

    @ti.kernel
    def _field_at(self, pts: ti.types.ndarray(dtype=ti.math.vec3, ndim=1), out: ti.types.ndarray(dtype=ti.f32, ndim=1)):
        for i in range(pts.shape[0]):
            f, _ = self.field(pts[i])
            out[i] = f

    def field_at(self, points) -> np.ndarray:
        """F at points (n, 3) (m): > 0 inside the fluid, including the spikes (for tests/tools)."""
        pts = np.ascontiguousarray(np.asarray(points, np.float32).reshape(-1, 3))
        out = np.zeros(len(pts), np.float32)
        self._field_at(pts, out)
        return out

    # ------------------------------------------------------------------ python API
    @ti.kernel
    def _set_params(self, buf: ti.types.ndarray(dtype=ti.f32, ndim=1)):
        params.unpack(self.prm, buf)

    def set_params(self, prm):
        """This frame's :data:`FrameParams`: a dict of its members (plain numbers and 3-sequences)
        or the flat array of :func:`params.pack` (one kernel call)."""
        buf = prm if isinstance(prm, np.ndarray) else params.pack(prm)
        self._set_params(buf)
        # camera position, basis, tan(fov / 2), aspect, key light; the glass edges' width
        view = np.append(buf[:params.OFFSETS["exposure"]], buf[params.OFFSETS["edge"]])
        if self._edge_view is None or not np.array_equal(view, self._edge_view):
            self._view_cache()
            self._edge_view = view

    def render(self, aa: bool = True, aa_threshold: float = 0.25, depth_jump: float = 0.02,
               sparse: bool = True, similar: float = SIMILAR, depth_similar: float = DEPTH_SIMILAR, dest=None):
        """Trace the frame into ``dest`` (a C-contiguous (height, width, 3) uint8 numpy array) or,
        without one, into the field ``out``; returns the number of supersampled pixels.

        sparse: trace the even-even pixels, then interpolate each other pixel from its traced
        neighbours where they agree (``_shade`` mode 2) and trace it where they do not: on the
        default still a third of the rays, and fewer differences from a fine-step reference
        than the full trace's own sampling noise (benchmarks/bench_render.py --still).
        With ``dest`` the last pass tones each pixel into it (no tone-map pass, no read-back).
        """
        if self._edge_view is None:
            raise RuntimeError("set_params before render")
        self.n_traced[None] = 0
        nd = self._no_dest
        fold = dest is not None
        last = 1 if aa else (2 if sparse else 0)  # the pass after which a pixel is final
        self._shade(0, similar if sparse else -1.0, depth_similar, int(fold and last == 0), dest if fold and last == 0 else nd)
        if sparse:
            self._shade(2, similar, depth_similar, int(fold and last == 2), dest if fold and last == 2 else nd)
        n_aa = 0
        if aa:
            self._flag(aa_threshold, depth_jump)
            n_aa = int(self.n_aa[None])
            # (the AA pass runs without flagged pixels too when it tones)
            if n_aa > 0 or fold:
                self._shade(1, similar, depth_similar, int(fold), dest if fold else nd)
        if not fold:
            self._tonemap()
        return n_aa

    def traced_centres(self, sparse: bool = True) -> int:
        """Rays traced for the last frame's pixel centres (all pixels without sparse)."""
        if not sparse:
            return self.width * self.height
        return ((self.width + 1) // 2) * ((self.height + 1) // 2) + int(self.n_traced[None])
