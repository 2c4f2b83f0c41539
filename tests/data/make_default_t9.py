"""Makes tests/data/default_t9.npz: presets/default.toml's fluid 1 s after the magnet reached its
last keyframe (t = 8 s -> 9 s; the mound and the field of the default still), positions x and the
field H at the particles. Run from the repository root: python tests/data/make_default_t9.py

(Simulating the whole 9 s takes minutes; the look tests need only the state the still shows.)
"""
import numpy as np

from ferro_art.engine.simulation import Simulation
from ferro_art.report.accuracy import strongest_keyframe
from ferro_art.scene import load_preset

if __name__ == "__main__":
    scene = load_preset("presets/default.toml")
    sim = Simulation(scene, arch="cpu")
    sim.time = t0 = strongest_keyframe(scene)
    while sim.time < t0 + 1.0:
        sim.step()
    np.savez_compressed("tests/data/default_t9.npz", x=sim.positions().astype(np.float32),
                        h=sim.magnetic_field().astype(np.float32), t=sim.time)
