"""The ray march's shortcuts against the plain way (issue 11, item 6: the frame time).

Each shortcut is checked against what it stands for, on the default still (the default preset's
fluid and field 1 s after the magnet's closest keyframe, tests/data/default_t9.npz, at its 640 x 360
camera): the sparse pass against tracing every pixel, the block reach against the implicit
surface itself, the tone table against the filmic curve and sRGB it tabulates.
"""
import numpy as np
import pytest

from ferro_art import spikes as sp
from ferro_art.render import studio
from ferro_art.render.renderer import Renderer
from ferro_art.render.surface import BLOCK
from ferro_art.run.pipeline import render_settings
from ferro_art.scene import load_preset

DATA = "tests/data/default_t9.npz"


@pytest.fixture(scope="module")
def still():
    scene = load_preset("presets/default.toml")
    d = np.load(DATA)
    model = sp.spike_model(scene.material, scene.spikes, 9.81)
    r = Renderer(render_settings(scene), scene.container.size, len(d["x"]), model,
                 particle_spacing=scene.particles.spacing)
    return r, d


def test_sparse_pass_matches_tracing_every_pixel(still):
    r, d = still
    try:
        r.sparse = False
        full = r.render_numpy(d["x"], d["h"], dt=10.0).astype(int)  # dt >> tau: spikes grown
        assert r.last_traced == full.shape[0] * full.shape[1]
        r.sparse = True
        sparse = r.render_numpy(d["x"], d["h"], dt=10.0).astype(int)
    finally:
        r.sparse = True
    diff = np.abs(sparse - full).max(axis=-1)
    # measured: 179 of 230,400 pixels (0.08 %) differ by more than 8 levels, at spike tips and
    # highlight edges; the full trace itself differs from a 6x finer march step in 463. The
    # bound leaves 4x for other CPUs' rounding.
    assert np.mean(diff > 8) < 0.003
    # a third of the centre rays traced (measured 78,426: the even-even quarter + 21k)
    assert r.last_traced < 0.45 * full.shape[0] * full.shape[1]
    # the thin bright lines of the glass box's edges survive: they are thinner than the sparse
    # pass's spacing, so the pixels near them are traced, not interpolated. Their pixels: the
    # box's 12 edges projected with the renderer's camera (measured: 0 of 2,152 differ by more
    # than 16 levels; 69 without the near-edge test)
    size = np.asarray(r.size)
    s = np.linspace(0.0, 1.0, 4000)
    pts = []
    for a in range(3):
        k = [b for b in range(3) if b != a]
        for c0, c1 in np.ndindex(2, 2):
            q = np.zeros((len(s), 3))
            q[:, a] = s * size[a]
            q[:, k[0]] = c0 * size[k[0]]
            q[:, k[1]] = c1 * size[k[1]]
            pts.append(q)
    px = np.floor([r.camera.project(q) for q in np.concatenate(pts)]).astype(int)
    h, w = diff.shape
    ok = (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
    edge = np.zeros_like(diff, bool)
    edge[px[ok, 1], px[ok, 0]] = True
    assert edge.sum() > 1000
    assert np.sum(diff[edge] > 16) <= 5


def test_block_reach_is_conservative(still):
    # the march skips blocks not marked occupied and bounds the spike height in the others by
    # block_amp: every point inside the displaced surface must lie in an occupied block whose
    # bound is at least the spike height there
    r, d = still
    r.render_numpy(d["x"], d["h"], dt=10.0)
    surf = r.surface
    rng = np.random.default_rng(7)
    size = np.asarray(surf.size)
    # the band where spikes are: 0-25 mm up (the pool is ~8 mm deep, spikes up to ~9 mm)
    p = rng.random((400_000, 3)) * np.array([size[0], size[1], 0.025])
    inside = r.field_at(p) >= 0.0
    assert inside.sum() > 10_000
    b = np.minimum((p[inside] / (surf.dx * BLOCK)).astype(int), np.array(surf.block_shape) - 1)
    occ = surf.occ.to_numpy()[b[:, 0], b[:, 1], b[:, 2]]
    assert occ.min() == 1
    # the spike height at the points (trilinear of the coarse nodes) never exceeds the bound
    from ferro_art.report.look import coarse_at

    a = coarse_at(r, p[inside], r.spike_grid.height_dir.to_numpy()[..., 0])
    amp = surf.block_amp.to_numpy()[b[:, 0], b[:, 1], b[:, 2]]
    assert np.all(amp >= a * (1.0 - 1e-5))
    # and the reach is tight where spikes are low: well under half the box's blocks are marked
    assert surf.occ.to_numpy().mean() < 0.4


def test_tone_table_matches_the_curve(still):
    table = studio.tone_table()
    x = np.concatenate([[0.0], np.geomspace(1e-6, 1e4, 20_000)])
    exact = studio.srgb_encode(studio.filmic(x))
    # the table's linear interpolation: measured 0.0014 of an 8-bit level at most
    assert np.abs(studio.tone_lookup(table, x) - exact).max() * 255.0 < 0.01
    # the march's lookup (RayMarcher.tone through the tone-map pass) against the numpy twin
    r, _ = still
    m = r.marcher
    vals = np.geomspace(1e-4, 50.0, m.height * m.width * 3).astype(np.float32)
    m.img.from_numpy(vals.reshape(m.height, m.width, 3))
    exposure = float(r.cfg.exposure)
    m._tonemap()
    out = m.out.to_numpy().astype(int)
    want = np.minimum(studio.tone_lookup(table, vals.astype(float) * exposure) * 255.0 + 0.5, 255.0)
    assert np.abs(out - np.floor(want).reshape(out.shape)).max() <= 1
