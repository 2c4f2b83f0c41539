"""The look: a black dielectric in studio light (issue 11, item 1), measured on the default still.

The default still is the default preset's fluid 1 s after its magnet reached the last keyframe
(tests/data/default_t9.npz, made by tests/data/make_default_t9.py from a real simulation),
rendered at the preset's 640 x 360 from its camera. "Fluid pixels": those whose primary ray hit
the fluid (the marcher's depth buffer).
"""
import numpy as np
import pytest
import taichi as ti

from ferro_art import spikes as sp
from ferro_art.render import studio
from ferro_art.render.renderer import Renderer
from ferro_art.run.pipeline import render_settings
from ferro_art.scene import load_preset, with_changes

DATA = "tests/data/default_t9.npz"


@pytest.mark.gpu
def test_dielectric_closed_forms():
    # n = 1.5: 4 % at normal incidence (((n - 1) / (n + 1))^2), everything at grazing incidence
    assert studio.dielectric_f0(1.5) == pytest.approx(0.04)
    assert studio.fresnel(1.0, studio.FLUID_F0) == pytest.approx(studio.FLUID_F0)
    assert studio.fresnel(0.0, studio.FLUID_F0) == pytest.approx(1.0)
    c = np.linspace(0.0, 1.0, 101)
    assert np.all(np.diff(studio.fresnel(c, studio.FLUID_F0)) <= 0.0)  # less reflection head-on
    # the tone curve: black stays black, monotone, bounded, a toe below linear and a shoulder
    x = np.geomspace(1e-4, 1e3, 200)
    f = studio.filmic(x)
    assert studio.filmic(0.0) == 0.0 and np.all(np.diff(f) >= 0.0) and f.max() <= 1.0
    assert np.all(np.diff(f[f < 1.0]) > 0.0)  # strictly below the clip to white
    assert studio.filmic(0.01) < 0.01 and studio.filmic(1e3) > 0.99
    # sRGB: linear segment below 0.0031308, continuous at the joint, 1 -> 1
    v = np.array([0.0, 0.0031308, 1.0])
    assert studio.srgb_encode(v) == pytest.approx([0.0, 0.04045, 1.0], abs=1e-4)


@pytest.mark.gpu
def test_taichi_twins_match_numpy():
    x = np.concatenate([[0.0], np.geomspace(1e-4, 100.0, 63)]).astype(np.float32)
    c = np.linspace(0.0, 1.0, 64).astype(np.float32)
    out = np.zeros((3, 64), np.float32)

    @ti.kernel
    def run(x: ti.types.ndarray(), c: ti.types.ndarray(), out: ti.types.ndarray()):
        for i in range(64):
            out[0, i] = studio.filmic_ti(x[i])
            out[1, i] = studio.srgb_ti(studio.filmic_ti(x[i]))
            out[2, i] = studio.fresnel_ti(c[i], studio.FLUID_F0)

    run(x, c, out)
    # float32 arithmetic against float64: 1e-5 of a unit (a tenth of an 8-bit level is 4e-4)
    assert out[0] == pytest.approx(studio.filmic(x), abs=1e-5)
    assert out[1] == pytest.approx(studio.srgb_encode(studio.filmic(x)), abs=1e-5)
    assert out[2] == pytest.approx(studio.fresnel(c, studio.FLUID_F0), abs=1e-5)


@pytest.fixture(scope="module")
def default_still():
    scene = load_preset("presets/default.toml")
    d = np.load(DATA)
    model = sp.spike_model(scene.material, scene.spikes, 9.81)
    r = Renderer(render_settings(scene), scene.container.size, len(d["x"]), model,
                 particle_spacing=scene.particles.spacing)
    img = r.render_numpy(d["x"], d["h"], dt=10.0)  # dt >> the spikes' time constant: grown
    fluid = r.marcher.depth.to_numpy() >= 0.0
    return r, img, fluid, d


def test_default_still_is_black_with_highlights(default_still):
    r, img, fluid, _ = default_still
    assert img.shape == (360, 640, 3)
    y = studio.luminance(img)[fluid]
    assert fluid.mean() > 0.1  # the pool fills a good part of the frame
    # the bars: the fluid body's median luminance <= 30/255 (a black liquid reflects
    # 4-5 % head-on), and 0.3-5 % of the fluid pixels >= 220 (the soft-boxes on the spikes)
    # (measured: median 24, 2.7 % highlights)
    assert np.median(y) <= 30.0
    assert 0.003 <= np.mean(y >= 220.0) <= 0.05
    # black, not grey: a tenth of the fluid darker than 16/255
    assert np.percentile(y, 10) < 16.0


def test_no_diffuse_light(default_still):
    # the key soft-box swung from low on one side to low on the other changes where the
    # highlights are but not the body: a diffuse term would light the faces turned to the key
    r, _, fluid, d = default_still
    old = r.cfg
    y = []
    try:
        for key in ((1.0, 0.0, 0.3), (-1.0, 0.0, 0.3)):
            r.configure(with_changes(old, light_direction=key), r.spike_model)
            y.append(studio.luminance(r.render_numpy(d["x"], d["h"], dt=10.0))[fluid])
    finally:
        r.configure(old, r.spike_model)
    # (measured: medians within 1 level; a 3 % albedo diffuse term moves them 10 levels apart)
    assert abs(np.median(y[0]) - np.median(y[1])) < 3.0


def _lattice(grid):
    """Spike tips of the default still's implicit surface at render.grid = grid (64 x 36 frame:
    the geometry does not depend on the frame size)."""
    from ferro_art.report import look

    scene = load_preset("presets/default.toml")
    d = np.load(DATA)
    model = sp.spike_model(scene.material, scene.spikes, 9.81)
    cfg = with_changes(render_settings(scene, 64, 36), grid=grid)
    r = Renderer(cfg, scene.container.size, len(d["x"]), model, particle_spacing=scene.particles.spacing)
    r.render_numpy(d["x"], d["h"], dt=10.0)
    xs, ys, z = look.height_map(r, (0.001, 0.049), (0.001, 0.049), 0.00025, (0.002, 0.03), 0.0001)
    # tips: maxima standing 1.5 mm out of their 2 mm surroundings (spikes here are 2-7 mm tall;
    # the SPH surface's lumps are < 0.5 mm)
    tips = look.spike_tips(xs, ys, z, prominence=1.5e-3)
    return r, tips, look.ratio_at(r, tips), look.hexatic_order(tips)


@pytest.fixture(scope="module")
def lattices():
    return {g: _lattice(g) for g in (64, 128)}


def test_spike_lattice_regular_and_in_metres(lattices):
    from ferro_art.report import look

    ks = []
    for grid, (r, tips, ratio, psi) in lattices.items():
        strong = ratio > 1.2
        shell = strong & np.isfinite(psi)
        # hexatic order on the tips where M > 1.2 Mc that have a complete first shell
        # (measured 0.998 at grids 64 and 128: one lattice in metres; 0.74 is a lattice
        # jittered by 10 % of its spacing, ~0.3 random points)
        assert shell.sum() >= 7, grid
        assert np.mean(psi[shell]) >= 0.7, grid
        # the lattice's spacing is the wavelength the spike grid asks for, within 2 % (the
        # height map's 0.25 mm columns place each tip to 0.13 mm of a 9.6 mm spacing)
        lam = 2.0 * np.pi / r.spike_grid.k
        assert look.lattice_wavelength(tips[strong]) == pytest.approx(lam, rel=0.02), grid
        ks.append(r.spike_grid.k)
        # heights rise towards the strongest field: tip height ranks follow M / Mc ranks
        rank = lambda a: np.argsort(np.argsort(a))  # noqa: E731
        rho = np.corrcoef(rank(tips[:, 2]), rank(ratio))[0, 1]
        assert rho > 0.8, (grid, rho)
    # spikes in metres, not grid cells: the wavelength and the strongly spiked extent do not
    # depend on render.grid (the field is averaged over a Gaussian of lambda_c / 4 in metres)
    assert ks[0] == pytest.approx(ks[1], rel=0.01)
    n_strong = [int((ratio > 1.2).sum()) for _, _, ratio, _ in lattices.values()]
    assert abs(n_strong[0] - n_strong[1]) <= 1, n_strong
