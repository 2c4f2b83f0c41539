"""Makes still_pool.npz: the default preset's pool, magnet removed, at rest (tests/test_surface_smooth.py).

presets/default.toml without [[magnets]] and [magnetization]: 6,534 particles of 1.5 mm in a 9 mm deep
pool filling the 5 cm cube's floor, released from the lattice and simulated for 2.0 s (1000 steps of
2 ms, about 25 s on one CPU core), by which time the surface height field no longer changes (its
correlation between 2 s and 3 s is 0.9; the particles keep an SPH jitter of about 7 mm/s RMS).
Positions are stored as uint16 fractions of the container size per axis (0.76 um steps, 5e-4 of a
spacing): 39 kB instead of 78 kB of float32.

    python tests/data/make_still_pool.py   # writes tests/data/still_pool.npz
"""
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
SECONDS = 2.0


def main():
    try:
        import tomllib
    except ImportError:  # Python 3.10
        import tomli as tomllib
    from ferro_art.engine.simulation import Simulation

    scene = tomllib.loads((HERE.parents[1] / "presets" / "default.toml").read_text())
    scene.pop("magnets")
    scene.pop("magnetization", None)
    sim = Simulation(scene, arch="cpu")
    sim.advance(SECONDS)
    x = sim.positions().astype(float)
    size = np.asarray(scene["container"]["size"], float)
    q = np.rint(np.clip(x / size, 0.0, 1.0) * 65535).astype(np.uint16)
    np.savez_compressed(HERE / "still_pool.npz", positions=q, size=size, spacing=scene["particles"]["spacing"],
                        seconds=SECONDS, steps=sim.steps)
    print(f"{len(q)} particles after {sim.steps} steps ({SECONDS} s)")


if __name__ == "__main__":
    main()
