"""Small scenes that every arch must get right, against numpy and physics (the `gpu` subset: CI runs
this file and the other `gpu`-marked tests on lavapipe with ``--arch vulkan``; issue 20).

On Vulkan the neighbour lists once kept ~1/7 of the neighbours while every other array was right,
and a still pool took off at its first step: these tests would each have failed there. The
comparison of two arches side by side (the same scenes, numbers in a table) is
benchmarks/arch_compare.py.
"""
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ferro_art import magnetics
from ferro_art.engine import kernels
from ferro_art.engine.density import compute_density
from ferro_art.engine.simulation import Simulation

pytestmark = pytest.mark.gpu

ROOT = Path(__file__).resolve().parents[1]
G = 9.81
DX = 0.002
POOL = {  # 10 x 10 x 4 = 400 particles at rest on a lattice, no magnet
    "version": 1,
    "container": {"size": [0.02, 0.02, 0.02]},
    "fluid": [{"min": [0, 0, 0], "max": [0.02, 0.02, 0.008]}],
    "particles": {"spacing": DX},
    "solver": {"max_dt": 0.003},
}


@pytest.fixture(scope="module")
def pool():
    return Simulation(POOL, arch="cpu")  # "cpu" is the session's arch under --arch (conftest)


def test_density_matches_a_numpy_sum(pool):
    sim = pool
    sim.reset()
    p = sim.p
    p.neighbours()
    compute_density(p)
    n = sim.n
    x = sim.positions().astype(np.float64)
    rho = p.rho.to_numpy()[:n]
    vol = p.vol.to_numpy()[:n].astype(np.float64)
    h = sim.h
    # particles a support radius from every wall: the walls' density map adds nothing there
    size = np.asarray(POOL["container"]["size"])
    inner = np.all((x >= h) & (x <= size - h), axis=1)
    assert inner.sum() >= 20
    r = np.linalg.norm(x[inner, None, :] - x[None, :, :], axis=-1)
    ref = (vol[None, :] * kernels.cubic_np(r, h)).sum(1)  # self term included (r = 0)
    # float32 sums of ~25 terms: 1e-5 relative
    assert np.allclose(rho[inner], ref, rtol=1e-5)
    # and the lattice's lower inner layer (a whole support below and above it) is at rest density
    # within 1 % (measured 0.99997; the layer under the free surface reads 0.85)
    deep = inner & (np.abs(x[:, 2] - 0.005) < 1e-4)
    assert deep.sum() >= 10 and np.all(np.abs(rho[deep] - 1.0) < 0.01)


def test_still_pool_stays_still_and_contained(pool):
    sim = pool
    sim.reset()
    vmax, iters = 0.0, []
    while sim.time < 0.2 - 1e-9:
        sim.step_toward(0.2)
        vmax = max(vmax, sim.stats.max_speed)
        iters.append(sim.stats.density_iterations)
    # the lattice settles by a fraction of a spacing: nothing moves faster than a fall of one
    # spacing (0.20 m/s; measured 0.066 on the CPU, 0.078 in the 1,600-particle pool on CPU and
    # Vulkan alike); the broken lists gave 0.24 m/s at the first step and 2.7 km/s later
    assert vmax < np.sqrt(2 * G * DX)
    # the density solve converges well inside its cap of 100 (measured: mean 4, max 25)
    assert max(iters) < 60 and np.mean(iters) < 10
    x = sim.positions()
    assert np.isfinite(x).all()
    assert np.all(x >= 0) and np.all(x <= np.asarray(POOL["container"]["size"]))
    # the free surface did not rise: the top layer's centres stay under the pool's initial top
    assert x[:, 2].max() < 0.008


@pytest.mark.parametrize("chi", [1.0, 3.0])
def test_small_sphere_is_demagnetized(chi):
    # 389 particles within 4.5 spacings: mean H_z against 3 H0 / (3 + chi) within 5 % (measured on
    # the CPU: +0.5 % at chi 1, +1.9 % at chi 3, the lattice's surface layer)
    s = 1e-3
    k = np.arange(-5, 6)
    p = np.stack(np.meshgrid(k, k, k, indexing="ij"), -1).reshape(-1, 3).astype(float)
    x = p[np.linalg.norm(p, axis=1) <= 4.5] * s
    assert len(x) == 389
    h0 = 1.0e4
    h, info = magnetics.solve_magnetization(x, s**3, chi, np.array([0.0, 0.0, h0]), return_info=True)
    assert info["converged"]
    assert abs(h[:, 2].mean() / (3 * h0 / (3 + chi)) - 1) < 0.05
    assert np.abs(h[:, :2].mean(0)).max() < 1e-3 * h0


def test_magnet_pool_stays_finite_and_contained():
    # 600 particles over a dipole (the cached-clip scene), all-pairs solve: 0.05 s
    from conftest import clip_scene_dict

    d = clip_scene_dict(None)
    d.pop("inputs", None)
    d["magnetization"] = {"method": "krylov", "every": 2}
    sim = Simulation(d, arch="cpu")
    vmax = 0.0
    while sim.time < 0.05 - 1e-9:
        sim.step_toward(0.05)
        vmax = max(vmax, sim.stats.max_speed)
    x = sim.positions()
    assert np.isfinite(x).all() and np.isfinite(sim.magnetic_field()).all()
    assert np.all(x >= 0) and np.all(x <= 0.03)
    assert sim.stats.magnetization_converged
    # from rest, no particle can be faster than gravity and the Kelvin cap acting alone for the
    # whole 50 ms, nor than the health bound (measured on the CPU: 1.4 m/s; a blow-up is km/s)
    from ferro_art.engine.health import health_bounds

    b = health_bounds(sim.scene)
    assert vmax < min(b.speed, (b.gravity + b.a_cap) * 0.05)


STILL_SCRIPT = """
import sys, numpy as np
sys.path.insert(0, {root!r}); sys.path.insert(0, {root!r} + "/tests")
from ferro_art.engine import backend
backend.init("cpu")
from test_arch_parity import render_still
np.save({out!r}, render_still())
"""


def render_still():
    """The default still (positions and H 1 s after the magnet's closest keyframe), 160 x 90, with
    spikes grown to their steady height."""
    from ferro_art.render.renderer import Renderer
    from ferro_art.run.pipeline import render_settings
    from ferro_art.scene import load_preset
    from ferro_art.spikes import spike_model

    scene = load_preset(ROOT / "presets" / "default.toml")
    d = np.load(ROOT / "tests" / "data" / "default_t9.npz")
    r = Renderer(render_settings(scene, 160, 90), scene.container.size, len(d["x"]),
                 spike_model(scene.material, scene.spikes, G), particle_spacing=scene.particles.spacing)
    return np.asarray(r.render_numpy(d["x"], d["h"], dt=10.0))


def test_rendered_still_matches_a_cpu_process(tmp_path):
    # this session's arch against a CPU process rendering the same still: on Vulkan (lavapipe) the
    # 320 x 180 still differed by at most 1 grey level (benchmarks/arch_compare.py); allowed here:
    # mean < 0.5 levels, <= 0.3 % of pixels off by more than 8 (the still's own error budget)
    got = render_still().astype(float)
    out = tmp_path / "cpu.npy"
    r = subprocess.run([sys.executable, "-c", STILL_SCRIPT.format(root=str(ROOT), out=str(out))],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    ref = np.load(out).astype(float)
    assert got.shape == ref.shape == (90, 160, 3)
    assert ref.std() > 5  # not blank
    diff = np.abs(got - ref)
    assert diff.mean() < 0.5
    assert (diff.max(-1) > 8).mean() <= 0.003
