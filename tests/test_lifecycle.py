"""State that lives as long as the show: reset in place, reload values into the same fields.

A reset or a same-shape reload must (1) allocate no Taichi field (the SNode tree count stays), so
memory and kernel caches stay flat over a show, and (2) start exactly where a fresh build starts:
the same frames bit for bit (on this machine: the engine is deterministic per CPU and build).
"""
import numpy as np
import pytest
from taichi.lang import impl

from ferro_art.engine import pool
from ferro_art.run.pipeline import Pipeline
from ferro_art.scene import load_preset

PRESET = "presets/live.toml"  # magnets, all-pairs magnetization, spikes: every stage of a frame


def _scene(**magnet):
    raw = load_preset(PRESET).to_dict()
    raw["render"].update(width=96, height=64)
    raw["magnets"][0].update(magnet)
    return load_preset(raw)


def _trees():
    return impl.get_runtime().prog.get_snode_tree_size()


def _run(pipe, frames=4, fps=15.0):
    imgs = []
    for _ in range(frames):
        img, info = pipe.frame({}, 1.0 / fps, 1.0 / fps)
        imgs.append(img)
    return pipe.sim.positions().copy(), pipe.field.to_numpy()[: pipe.sim.n].copy(), imgs


@pytest.fixture(scope="module")
def pipe():
    p = Pipeline(_scene(), arch="cpu")
    p.warm_up(1.0 / 15.0)
    return p


def test_reset_replays_the_same_frames_and_allocates_nothing(pipe):
    pipe.reset()
    x1, h1, im1 = _run(pipe)
    trees = _trees()
    for _ in range(5):
        pipe.reset()
    pipe.reset()
    x2, h2, im2 = _run(pipe)
    assert _trees() == trees, "a reset allocated Taichi fields"
    assert pipe.sim.time == pytest.approx(4 / 15.0)
    assert np.array_equal(x1, x2) and np.array_equal(h1, h2)
    assert all(np.array_equal(a, b) for a, b in zip(im1, im2))
    # and the run moved something: a reset that did nothing would pass the lines above too
    assert not np.array_equal(x1, fluid_start(pipe))


def fresh_pipeline(scene):
    """A Pipeline on fields of its own (not a gone one's from the core pool, engine/pool.py)."""
    was = pool.REUSE
    pool.REUSE = False
    try:
        return Pipeline(scene, arch="cpu")
    finally:
        pool.REUSE = was


def fluid_start(pipe):
    from ferro_art.engine.simulation import fluid_positions

    return fluid_positions(pipe.scene)


def test_reload_of_the_same_shape_matches_a_fresh_build(pipe):
    # a hot reload that changed values only (magnet strength and position, viscosity, seed)
    raw = _scene(strength=0.9, position=[0.018, 0.021, -0.011]).to_dict()
    raw["material"]["viscosity"] = 3e-5
    raw["seed"] = 7
    new = load_preset(raw)
    assert pipe.compatible(new)
    trees = _trees()
    pipe.reset(new)
    assert _trees() == trees, "a same-shape reload allocated Taichi fields"
    x1, h1, im1 = _run(pipe)
    fresh = fresh_pipeline(new)
    x2, h2, im2 = _run(fresh)
    assert np.array_equal(x1, x2) and np.array_equal(h1, h2)
    assert all(np.array_equal(a, b) for a, b in zip(im1, im2))
    # back to the first scene: the reused pipeline forgets the reload completely
    pipe.reset(_scene())
    assert pipe.sim.scene.magnets[0].strength == _scene().magnets[0].strength and pipe.sim.time == 0.0


def test_a_new_shape_is_refused(pipe):
    raw = _scene().to_dict()
    raw["fluid"][0]["max"][2] = 0.030  # 6,000 particles: past live.toml's capacity of 3,200
    bigger = load_preset(raw)
    assert not pipe.compatible(bigger)
    with pytest.raises(ValueError, match="shape"):
        pipe.reset(bigger)


def test_more_fluid_within_the_capacity_reuses_the_fields(pipe):
    # presets/live.toml reserves particles.capacity = 3200 for 1600 particles: a reload with a deeper
    # pool (2000 particles) runs in the same fields and equals a fresh build with the same capacity
    raw = _scene().to_dict()
    raw["fluid"][0]["max"][2] = 0.010
    deeper = load_preset(raw)
    assert pipe.compatible(deeper)
    trees = _trees()
    pipe.reset(deeper)
    assert _trees() == trees and pipe.sim.n == 2000 and pipe.sim.p.cap == 3200
    x1, h1, im1 = _run(pipe)
    fresh = fresh_pipeline(deeper)
    x2, h2, im2 = _run(fresh)
    assert np.array_equal(x1, x2) and np.array_equal(h1, h2)
    assert all(np.array_equal(a, b) for a, b in zip(im1, im2))
    pipe.reset(_scene())
    assert pipe.sim.n == 1600 and pipe.sim.positions().shape == (1600, 3)


def test_a_new_simulation_of_a_known_shape_takes_a_gone_ones_fields():
    # the core pool (engine/pool.py): a Simulation built after one of the same shape is gone runs in
    # its fields (no Taichi field allocated, so no kernel compiled) and steps exactly as a
    # Simulation on fields of its own
    import gc

    from ferro_art.engine.simulation import Simulation

    def run(sim, steps=6):
        for _ in range(steps):
            sim.step()
        return sim.positions().copy(), sim.magnetic_field().copy()

    old = Simulation(_scene(strength=0.9, position=[0.018, 0.021, -0.011]), arch="cpu")
    run(old, 3)  # leaves its own state in the fields: the next one must not see it
    del old
    gc.collect()
    trees, reused = _trees(), pool.STATS["reused"]
    taken = Simulation(_scene(), arch="cpu")
    assert pool.STATS["reused"] == reused + 1 and _trees() == trees, "the gone Simulation's fields were not reused"
    pool.REUSE = False
    try:
        own = Simulation(_scene(), arch="cpu")
    finally:
        pool.REUSE = True
    assert _trees() > trees and own.p is not taken.p
    x1, h1 = run(taken)
    x2, h2 = run(own)
    assert np.array_equal(x1, x2) and np.array_equal(h1, h2)
    assert not np.array_equal(x1, fluid_start(taken))  # and they moved
    # two live Simulations of one shape never share fields
    other = Simulation(_scene(), arch="cpu")
    assert other.p is not taken.p and other.p is not own.p


def test_capacity_leaves_the_results_unchanged():
    # the same scene with and without spare capacity: the same steps bit for bit (the unused slots
    # are never read; boundary indices only move up, and the grid keeps fluid before boundary)
    from ferro_art.engine.simulation import Simulation

    raw = load_preset("presets/test_small.toml").to_dict()
    a = Simulation(load_preset(raw), arch="cpu")
    raw["particles"]["capacity"] = a.n + 777
    b = Simulation(load_preset(raw), arch="cpu")
    assert b.p.cap == a.n + 777
    for sim in (a, b):
        for _ in range(5):
            sim.step()
    assert np.array_equal(a.positions(), b.positions()) and np.array_equal(a.velocities()[: a.n], b.velocities()[: a.n])


def test_stats_are_plain_json():
    # a float32 from a kernel reduction in the stats once stopped a live show (json.dump raised)
    import json

    from ferro_art.run.live import _plain

    st = _plain({"dt_ms": np.float32(1.5), "n": np.int64(3), "v": (np.float64(0.25), [np.float32(2.0)])})
    assert json.loads(json.dumps(st)) == {"dt_ms": 1.5, "n": 3, "v": [0.25, [2.0]]}
    assert type(st["dt_ms"]) is float and type(st["n"]) is int
