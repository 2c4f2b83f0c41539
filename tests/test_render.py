"""Surface grid, spike state on the grid, march-time spike geometry and the renderer's output.

One Renderer is shared by the tests (each Renderer instance compiles its own kernels).
"""
import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import pytest
import taichi as ti

from ferro_art import spikes as sp
from ferro_art.render.camera import auto_camera
from ferro_art.render.renderer import Renderer, estimate_spacing
from ferro_art.render.surface import SurfaceGrid, fluid_fraction_numpy

L = 0.03  # container edge (m)
S = 0.0015  # particle spacing
DEPTH = 0.006
RHO, RHO_AIR, SIGMA, CHI, G = 1200.0, 1.2, 0.025, 1.0, 9.81
MC = sp.critical_magnetization(RHO, RHO_AIR, G, SIGMA, CHI)
LAM_C = sp.critical_wavelength(RHO - RHO_AIR, G, SIGMA)


def pool(spacing=S, size=L, depth=DEPTH):
    g = np.arange(spacing / 2, size, spacing)
    gz = np.arange(spacing / 2, depth, spacing)
    return np.stack(np.meshgrid(g, g, gz, indexing="ij"), -1).reshape(-1, 3).astype(np.float32)


def render_cfg(**kw):
    d = dict(width=160, height=90, fps=30.0, grid=48, camera_position=None, camera_target=None,
             fov=40.0, light_direction=(-0.4, -0.6, 1.0), march_step=0.5, exposure=1.0)
    d.update(kw)
    return SimpleNamespace(**d)


def uniform_field(n, ratio, tilt_deg=0.0):
    """H with M = chi |H| = ratio * Mc (the renderer's default: H is the field in the fluid)."""
    t = math.radians(tilt_deg)
    h = np.array([math.sin(t), 0.0, math.cos(t)]) * ratio * MC / CHI
    return np.tile(h, (n, 1)).astype(np.float32)


@pytest.fixture(scope="module")
def scene():
    P = pool()
    spikes_cfg = dict(enabled=True, beta=0.3, pattern="auto", square_above=3.0,
                      wavelength_exponent=0.25, time_constant=0.0, hysteresis=0.1)
    material = dict(rest_density=RHO, outer_density=RHO_AIR, surface_tension=SIGMA, susceptibility=CHI)
    r = Renderer(render_cfg(), (L, L, L), len(P), sp.spike_model(material, spikes_cfg, G), particle_spacing=S)
    return r, P


def surface_height(r, x, y, z_lo=0.0, z_hi=0.02, n=4000):
    """Highest z where F changes sign along the vertical line (x, y) (m), by dense sampling."""
    z = np.linspace(z_lo, z_hi, n)
    pts = np.stack([np.full(n, x), np.full(n, y), z], 1)
    f = r.field_at(pts)
    inside = np.nonzero(f >= 0)[0]
    i = inside.max()
    # linear interpolation of the crossing between samples i and i + 1
    return z[i] + (z[i + 1] - z[i]) * f[i] / (f[i] - f[i + 1])


def test_fluid_fraction_matches_numpy_twin():
    rng = np.random.default_rng(3)
    P = (rng.uniform(0.004, 0.016, (800, 3))).astype(np.float32)
    x = ti.Vector.field(3, ti.f32, shape=len(P))
    x.from_numpy(P)
    g = SurfaceGrid((0.02, 0.02, 0.02), 32, 0.001, smoothing=0.8)
    g.build(x, len(P))
    ref = fluid_fraction_numpy(P, 0.001**3, (0.02, 0.02, 0.02), 32, 0.8 * 0.001)
    phi = g.phi.to_numpy()
    # fixed-point deposit: 1/65536 of a particle per corner, f32 blur: 1e-4 of the peak value
    assert np.max(np.abs(phi - ref)) < 1e-4 * ref.max() + 1e-5
    # volume: the blob is far from the walls, so the deposit + normalised Gaussian keeps it
    cell = np.prod(g.dx)
    assert phi.sum() * cell == pytest.approx(len(P) * 0.001**3, rel=1e-3)
    # rebuilding with fewer particles leaves no stale values behind (buffers are reused)
    g.build(x, 10)
    ref10 = fluid_fraction_numpy(P[:10], 0.001**3, (0.02, 0.02, 0.02), 32, 0.8 * 0.001)
    assert np.max(np.abs(g.phi.to_numpy() - ref10)) < 1e-5


def test_flat_pool_surface_at_fluid_height(scene):
    r, P = scene
    r.reset_spikes()
    r.render_numpy(P, None)
    # a lattice-filled layer of depth DEPTH: the 1/2 level of the fraction lies at the layer top
    # (within 5 % of a spacing: blur truncation and trilinear sampling)
    z = surface_height(r, 0.5 * L, 0.5 * L)
    assert z == pytest.approx(DEPTH, abs=0.05 * S)
    # the wall mirror keeps the fluid against the glass: same level next to the wall
    assert surface_height(r, 0.2 * S, 0.5 * L) == pytest.approx(DEPTH, abs=0.1 * S)


def test_render_deterministic_and_not_blank(scene):
    r, P = scene
    r.reset_spikes()
    H = uniform_field(len(P), 1.6)
    a = r.render_numpy(P, H)
    b = r.render_numpy(P, H)  # tau = 0: the state is already at its target
    assert a.shape == (90, 160, 3) and a.dtype == np.uint8
    assert np.array_equal(a, b)
    assert a.std() > 20.0  # not blank
    # the black fluid at the pool's projected centre is darker than the backdrop above the box
    px, py = r.camera.project((0.5 * L, 0.5 * L, DEPTH))
    fluid = a[int(py), int(px)].astype(float).mean()
    backdrop = a[2, 2].astype(float).mean()
    assert fluid < 0.6 * backdrop


def test_no_spikes_below_onset_spikes_above(scene):
    r, P = scene
    r.reset_spikes()
    flat = r.render_numpy(P, None)
    z_flat = surface_height(r, 0.5 * L, 0.5 * L)
    r.reset_spikes()
    below = r.render_numpy(P, uniform_field(len(P), 0.8))
    assert r.spike_grid.max_height == 0.0
    assert np.array_equal(below, flat)  # nothing at all changes below Mc

    r.reset_spikes()
    above = r.render_numpy(P, uniform_field(len(P), 1.5))
    assert r.spike_grid.max_height > 0.0
    assert np.mean(np.abs(above.astype(float) - flat)) > 1.0
    # on a pattern peak (the lattice origin: eq. 14 = 3 c0 there) the surface rises by
    # height * (1 - <S>), height = beta lambda_c M / Mc
    ox, oy, _ = r.spike_grid.origin
    a = sp.spike_height(1.5 * MC, MC, LAM_C, 0.3)
    rise = surface_height(r, ox, oy) - z_flat
    # 5 %: trilinear sampling of the fraction and of the (uniform) height
    assert rise == pytest.approx(a * (1.0 - sp.profile_mean("hexagonal")), rel=0.05)
    # and the valleys (honeycomb sites) sink by height * <S>
    k = r.spike_grid.k
    vx, vy = ox + 2.0 * math.pi / (math.sqrt(3.0) * k), oy + 2.0 * math.pi / (3.0 * k)
    assert sp.hexagonal_height(vx - ox, vy - oy, k, 1.0) == pytest.approx(-1.5)
    sink = z_flat - surface_height(r, vx, vy)
    assert sink == pytest.approx(a * sp.profile_mean("hexagonal"), rel=0.15, abs=0.02 * S)


def test_hysteresis_on_grid_matches_numpy(scene):
    r, P = scene
    r.reset_spikes()
    ref = sp.SpikeState((1,), MC, LAM_C, beta=0.3, tau=0.0, hysteresis=0.1)
    for ratio in (0.95, 1.5, 0.95, 0.85, 0.95):
        r.render_numpy(P, uniform_field(len(P), ratio))
        expect = ref.step(np.array([ratio * MC]), 1 / 30)[0]
        got = r.spike_grid.state_height.to_numpy()
        valid = r.spike_grid.valid.to_numpy() >= 1
        # every fluid/filled node carries the same state; fixed-point field deposit: 1e-5
        assert np.allclose(got[valid], expect, rtol=1e-4, atol=1e-9), ratio


def test_growth_time_constant_on_grid(scene):
    r, P = scene
    r.reset_spikes()
    model = r.spike_model
    r.configure(r.cfg, dataclasses.replace(model, time_constant=0.15))  # a look change: nothing rebuilt
    try:
        H = uniform_field(len(P), 1.5)
        r.render_numpy(P, H, dt=0.15)
        target = sp.spike_height(1.5 * MC, MC, LAM_C, 0.3)
        got = r.spike_grid.state_height.to_numpy()[r.spike_grid.valid.to_numpy() >= 1]
        assert np.allclose(got, target * (1 - math.exp(-1.0)), rtol=1e-4)
    finally:
        r.configure(r.cfg, model)


def test_low_spikes_stand_on_the_level(scene):
    # below TROUGH_FULL lambda_c of height the base sinks by only g <S> (spikes.trough_weight):
    # the low spikes at the rim of a spiked region (and growing ones) stand on the level surface
    # instead of in a trough. beta 0.1 at M = 1.5 Mc: height 0.15 lambda_c, g = 1/2
    r, P = scene
    model = r.spike_model
    try:
        low = dataclasses.replace(model, beta=0.1)
        r.configure(r.cfg, low)
        r.reset_spikes()
        r.render_numpy(P, None)
        z_flat = surface_height(r, 0.5 * L, 0.5 * L)
        r.reset_spikes()
        r.render_numpy(P, uniform_field(len(P), 1.5))
        a = sp.spike_height(1.5 * MC, MC, LAM_C, 0.1)
        assert r.spike_grid.height_dir.to_numpy()[..., 0].max() == pytest.approx(a, rel=0.02)
        g = float(sp.trough_weight(a, LAM_C))
        assert g == pytest.approx(0.5)
        mean = sp.profile_mean("hexagonal")
        ox, oy, _ = r.spike_grid.origin
        k = r.spike_grid.k
        vx, vy = ox + 2.0 * math.pi / (math.sqrt(3.0) * k), oy + 2.0 * math.pi / (3.0 * k)
        rise = surface_height(r, ox, oy) - z_flat
        sink = z_flat - surface_height(r, vx, vy)
        assert rise == pytest.approx(a * (1.0 - g * mean), rel=0.05)
        # the zero-mean base would sink by a <S> (twice this): 0.2 of it tells the two apart
        assert sink == pytest.approx(g * a * mean, abs=0.2 * a * mean)
        # the numpy twin gives the same displacement
        u, v = sp.pattern_coordinates(np.array([[ox, oy, z_flat], [vx, vy, z_flat]]), r.spike_grid.origin,
                                      r.spike_grid.mean_dir)
        twin = sp.spike_displacement(u, v, k, a, lambda_c=LAM_C)
        assert twin == pytest.approx([rise, -sink], abs=0.05 * a)
    finally:
        r.configure(r.cfg, model)
        r.reset_spikes()


def test_spikes_tilt_with_inclined_field(scene):
    r, P = scene
    r.reset_spikes()
    tilt = 30.0
    r.render_numpy(P, uniform_field(len(P), 1.5, tilt))
    sg = r.spike_grid
    d = np.array([math.sin(math.radians(tilt)), 0.0, math.cos(math.radians(tilt))])
    assert np.allclose(sg.mean_dir, d, atol=1e-3)
    a = sp.spike_height(1.5 * MC, MC, LAM_C, 0.3)
    # base points on the flat surface, away from the walls
    rng = np.random.default_rng(0)
    b = np.zeros((40, 3))
    b[:, :2] = rng.uniform(0.35 * L, 0.65 * L, (40, 2))
    r.reset_spikes()
    r.render_numpy(P, None)
    b[:, 2] = surface_height(r, 0.5 * L, 0.5 * L)  # flat level
    r.reset_spikes()
    r.render_numpy(P, uniform_field(len(P), 1.5, tilt))
    # root of F along the line b + s d: the displaced point moves along d by h(u, v)
    s = np.linspace(-0.5 * a, 1.2 * a, 1200)
    u, v = sp.pattern_coordinates(b, sg.origin, sg.mean_dir)
    expect = sp.spike_displacement(u, v, sg.k, a)
    got = []
    for i in range(len(b)):
        f = r.field_at(b[i] + s[:, None] * d)
        j = np.nonzero(f >= 0)[0].max()
        got.append(s[j] + (s[j + 1] - s[j]) * f[j] / (f[j] - f[j + 1]))
    got = np.array(got)
    # 5 % of the height: trilinear fraction sampling (the cone tips are the worst)
    assert np.max(np.abs(got - expect)) < 0.05 * a
    # the tip apex leans: highest surface point near a peak is offset along x by tan(tilt) * rise
    ox, oy, oz = sg.origin
    # base of the peak at the origin's pattern coordinates: carry the origin along d onto the plane z = b
    t0 = (b[0, 2] - oz) / d[2]
    base_peak = np.array([ox, oy, oz]) + t0 * d
    xs = base_peak[0] + np.linspace(-0.3, 0.6, 46) * a
    heights = np.array([surface_height(r, x, base_peak[1], n=1500) for x in xs])
    apex_x = xs[np.argmax(heights)]
    lean = (apex_x - base_peak[0]) / (heights.max() - b[0, 2])
    assert lean == pytest.approx(math.tan(math.radians(tilt)), abs=0.1)


def test_volume_change_of_rendered_geometry(scene):
    # spikes over a dipole below the centre: the fluid volume inside F >= 0 changes < 1 %
    r, P = scene
    m = np.array([0.0, 0.0, 0.25])
    pos = np.array([0.5 * L, 0.5 * L, -0.012])
    rel = P.astype(float) - pos
    dist = np.linalg.norm(rel, axis=1, keepdims=True)
    rh = rel / dist
    H = ((3 * (rh @ m)[:, None] * rh - m) / (4 * math.pi * dist**3)).astype(np.float32)
    n = 121
    x = (np.arange(n) + 0.5) * L / n
    z = (np.arange(64) + 0.5) * 0.016 / 64
    X, Y, Z = np.meshgrid(x, x, z, indexing="ij")
    pts = np.stack([X, Y, Z], -1).reshape(-1, 3)
    dv = (L / n) ** 2 * (0.016 / 64)
    r.reset_spikes()
    r.render_numpy(P, None)
    v_flat = (r.field_at(pts) >= 0).sum() * dv
    r.reset_spikes()
    r.render_numpy(P, H)
    assert r.spike_grid.max_height > 0.3 * LAM_C * 1.0  # tall spikes present
    v_spiked = (r.field_at(pts) >= 0).sum() * dv
    assert v_flat == pytest.approx(L * L * DEPTH, rel=0.02)
    assert abs(v_spiked - v_flat) / v_flat < 0.01


def test_camera_projection_roundtrip():
    cam = auto_camera((0.05, 0.05, 0.05), (0.025, 0.025, 0.005), 40.0, 640, 360)
    o, d = cam.ray(123.5, 77.25)
    px, py = cam.project(o + 0.07 * d)
    assert px == pytest.approx(123.5, abs=1e-6) and py == pytest.approx(77.25, abs=1e-6)
    # the 3/4 view frames the lower half of the box: its corners are in view
    for c in np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 0.5)]) * 0.05:
        px, py = cam.project(c)
        assert 0 <= px <= 640 and 0 <= py <= 360


def test_estimate_spacing():
    assert estimate_spacing(pool()) == pytest.approx(S, rel=1e-3)


def dipole_field(P, pos, m):
    """H of a point dipole m (A m^2) at pos, at the points P (A/m)."""
    r = P.astype(float) - pos
    d = np.linalg.norm(r, axis=1, keepdims=True)
    rh = r / d
    return ((3.0 * (rh @ m)[:, None] * rh - m) / (4.0 * math.pi * d**3)).astype(np.float32)


def test_lattice_flows_with_a_moving_magnet(scene):
    # issue 11.3: the lattice follows a gliding magnet instead of popping. A dipole 10 mm below the
    # floor (M = 2.5 Mc over it) moves 0.8 mm along x per frame for 8 frames; the tips (maxima of
    # the rendered height map) of consecutive frames are matched to their nearest neighbours.
    from ferro_art.report import look

    r, P = scene
    r.reset_spikes()
    zd = -0.010
    m = np.array([0.0, 0.0, 2.5 * MC / CHI * 2.0 * math.pi * (DEPTH - zd) ** 3])  # on axis: H = 2m / (4 pi d^3)
    step = 0.0008
    frames = []
    for k in range(8):
        r.render_numpy(P, dipole_field(P, np.array([0.012 + step * k, 0.5 * L, zd]), m), dt=1.0 / 30.0)
        xs, ys, z = look.height_map(r, (0.002, L - 0.002), (0.002, L - 0.002), 0.0003,
                                    (DEPTH - 0.001, DEPTH + 0.012), 0.0001)
        frames.append(look.spike_tips(xs, ys, z, prominence=1.0e-3))
    lam = 2.0 * math.pi / r.spike_grid.k
    births, shifts = 0, []
    for a, b in zip(frames, frames[1:]):
        assert len(a) >= 5 and len(b) >= 5  # a field of spikes (measured 6-7 tips)
        d = np.linalg.norm(b[:, None, :2] - a[None, :, :2], axis=-1)
        near = d.min(axis=1)
        # every tip was a tip a frame before, within a quarter wavelength (measured: <= 0.15
        # lambda), but for spikes born at the rim of the moving region (measured: 1 in 7 frames)
        births += int(np.sum(near > 0.25 * lam))
        kept = near <= 0.25 * lam
        shifts.extend((b[kept, 0] - a[d.argmin(axis=1)[kept], 0]).tolist())
    assert births <= 2
    # and the tips move with the magnet (measured: median 0.9 mm a frame for its 0.8)
    assert 0.5 * step < np.median(shifts) < 2.0 * step


def test_march_starts_at_the_highest_occupied_block(scene):
    # rays start where they come down to the highest occupied block layer (issue 21); that layer
    # is found by a scan in the march kernel, which once came out low on Vulkan (an atomic in an
    # inner loop) and rays then skipped the fluid
    r, P = scene
    r.reset_spikes()
    r.render_numpy(P, uniform_field(len(P), 1.6))
    occ = r.surface.occ.to_numpy()
    assert occ.any()
    assert r.marcher.occ_top[None] == int(np.nonzero(occ.any(axis=(0, 1)))[0].max())


def test_frame_record_packs_every_member_exactly(scene):
    # issue 21: the frame record goes to the march as one flat float32 array (params.pack), not
    # a struct argument; every member arrives as float32 rounds it (integers exactly)
    from ferro_art.render import params

    r, P = scene
    r.reset_spikes()
    r.render_numpy(P, uniform_field(len(P), 1.5))
    prm = r._params()
    assert set(prm) == {name for name, _, _ in params.LAYOUT}
    r.marcher.set_params(prm)
    for name, n, integer in params.LAYOUT:
        got = np.asarray(getattr(r.marcher.prm, name).to_numpy())
        want = np.asarray(prm[name], np.int32 if integer else np.float32)
        assert np.array_equal(got, want), name


def test_camera_change_remakes_the_per_camera_caches(scene):
    # the march keeps what depends on the camera only (each pixel centre's view of the box, its
    # glass and the glass-edge mask) and remakes it when the camera or the light changes: after
    # aiming elsewhere, the frame equals one drawn with the caches made anew
    r, P = scene
    H = uniform_field(len(P), 1.5)
    target = r.camera_target()
    try:
        r.reset_spikes()
        a = r.render_numpy(P, H)
        r.aim(target + np.array([0.004, -0.003, 0.001]))
        b = r.render_numpy(P, H)
        r.marcher._edge_view = None  # force the caches to be made again
        c = r.render_numpy(P, H)
        assert np.array_equal(b, c)
        assert np.mean(np.abs(a.astype(float) - b)) > 1.0  # the camera did move
    finally:
        r.aim(target)


def test_swapped_config_reaches_the_frame_record(scene):
    # the accuracy and budget studies swap ``renderer.cfg`` for one with another march step: the
    # cached camera/look members must follow it (a stale cache once gave every march step the
    # same image, and the study an error of 0)
    import types

    r, P = scene
    base = r.cfg
    try:
        r.render_numpy(P, uniform_field(len(P), 1.5))
        step0 = r._params()["step"]
        r.cfg = types.SimpleNamespace(**{**vars(base), "march_step": 2.0 * float(base.march_step)})
        assert math.isclose(r._params()["step"], 2.0 * step0, rel_tol=1e-9)
    finally:
        r.cfg = base


def test_a_new_renderer_of_a_known_shape_takes_a_gone_ones_fields(scene):
    # the core pool (engine/pool.py): a Renderer built after one of the same shape is gone draws in
    # its fields (no kernel compiled again) and gives the frames of a Renderer on fields of its own
    import gc

    from taichi.lang import impl

    from ferro_art.engine import pool as core_pool

    _, P = scene
    material = dict(rest_density=RHO, outer_density=RHO_AIR, surface_tension=SIGMA, susceptibility=CHI)
    spikes_cfg = dict(enabled=True, beta=0.3, pattern="auto", square_above=3.0,
                      wavelength_exponent=0.25, time_constant=0.05, hysteresis=0.1)

    def make():
        return Renderer(render_cfg(width=96, height=64), (L, L, L), len(P), sp.spike_model(material, spikes_cfg, G),
                        particle_spacing=S)

    def frames(r, ratios=(1.5, 2.0, 1.2)):
        return [r.render_numpy(P, uniform_field(len(P), q), dt=0.02) for q in ratios]

    old = make()
    frames(old, (2.5, 2.5))  # leaves its spikes and camera in the fields
    del old
    gc.collect()
    trees, reused = impl.get_runtime().prog.get_snode_tree_size(), core_pool.STATS["reused"]
    taken = make()
    assert core_pool.STATS["reused"] == reused + 1 and impl.get_runtime().prog.get_snode_tree_size() == trees
    core_pool.REUSE = False
    try:
        own = make()
    finally:
        core_pool.REUSE = True
    assert own.surface is not taken.surface
    a, b = frames(taken), frames(own)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert np.mean(np.abs(a[0].astype(float) - a[1])) > 0.1  # the spikes grew: the frames differ
