"""Offline loops: simulate a preset to particle frames (no renderer is ever built here)."""
import sys
from pathlib import Path

import numpy as np

from ..progress import Progress


def write_ply(path: Path, positions: np.ndarray, velocities: np.ndarray | None = None) -> None:
    """Binary little-endian PLY point cloud (x, y, z [, vx, vy, vz]) for Blender/Houdini."""
    n = len(positions)
    cols = [positions.astype("<f4")]
    props = ["x", "y", "z"]
    if velocities is not None:
        cols.append(velocities.astype("<f4"))
        props += ["vx", "vy", "vz"]
    data = np.ascontiguousarray(np.concatenate(cols, axis=1))
    head = "ply\nformat binary_little_endian 1.0\n" f"element vertex {n}\n" + "".join(f"property float {p}\n" for p in props) + "end_header\n"
    tmp = path.with_suffix(path.suffix + ".part")
    with open(tmp, "wb") as f:
        f.write(head.encode("ascii"))
        f.write(data.tobytes())
    tmp.replace(path)


def write_npz(path: Path, sim) -> None:
    arrays = dict(time=np.float64(sim.time), positions=sim.positions(), velocities=sim.velocities(), densities=sim.densities())
    h = sim.magnetic_field()
    if h is not None:
        arrays["magnetic_field"] = h
    tmp = path.with_name(path.name + ".part.npz")
    np.savez_compressed(tmp, **arrays)
    tmp.replace(path)


def simulate_to_frames(scene, out: Path, seconds: float, fps: float, arch: str = "auto", fmt: str = "npz", progress=True) -> int:
    """Simulate and write frame 0..N (N = seconds * fps) to ``out``; returns the frames written.

    Each frame is written atomically (temp file + rename), so an interrupted run leaves every
    frame so far complete.
    """
    from ..engine.simulation import Simulation

    out.mkdir(parents=True, exist_ok=True)
    sim = Simulation(scene, arch=arch)
    n_frames = int(round(seconds * fps))
    bar = Progress(n_frames + 1, label="simulate") if progress else None
    written = 0
    try:
        for k in range(n_frames + 1):
            if k > 0:
                sim.advance(k / fps - sim.time)
            path = out / f"frame_{k:05d}.{fmt}"
            if fmt == "npz":
                write_npz(path, sim)
            else:
                write_ply(path, sim.positions(), sim.velocities())
            written += 1
            if bar:
                bar.update(written, f"t={sim.time:.2f}s n={sim.n} dt={sim.stats.dt:.1e}")
    finally:
        if bar:
            bar.close()
    return written
