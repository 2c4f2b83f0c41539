"""The same small scenes on two arches, side by side: is a GPU backend correct? (issue 20)

    python benchmarks/arch_compare.py [--arches cpu,vulkan] [--seconds 1.0] [--out DIR]

Each arch runs in a process of its own (Taichi runs one arch per process), writes its numbers and
arrays to DIR/ARCH/, and this script prints one table of what the first arch (the reference) and
each other one gave:

- **neighbours**: presets/live.toml without its magnet (1,600 particles): the neighbour count of
  every particle after the first grid build, from identical positions, so the counts must be equal
  (a pair at exactly h may round either way: a handful at most);
- **density**: rho / rho0 after the first step (mean, max), and the DFSPH iterations;
- **still pool**: the same pool for ``--seconds`` of simulated time: the fastest particle over the
  run (the pool starts at rest on a lattice: it settles by a few cm/s), the last step's max speed;
- **live, with its magnet**: 0.1 s of presets/live.toml as it is (all-pairs Krylov solve): finite,
  max speed, mean dt;
- **sphere**: the demagnetized lattice sphere (1,791 particles, chi = 1, all-pairs GMRES) against
  the exact 3 H0 / (3 + chi);
- **still**: the default still (tests/data/default_t9.npz: positions and H 1 s after the magnet's
  closest keyframe) rendered at 320x180 with spikes; grey-level difference per pixel.

lavapipe (software Vulkan) proves correctness, not speed: a step there costs ~10x the CPU's.
"""
import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def worker(arch, out: Path, seconds: float):
    os.chdir(ROOT)
    sys.path.insert(0, str(ROOT))
    from ferro_art.engine import backend

    got = backend.init(arch)
    assert got == arch, (got, arch)
    from ferro_art.engine.simulation import Simulation
    from ferro_art.scene import load_preset, replace

    res = {"arch": got, "device": backend.device()}
    out.mkdir(parents=True, exist_ok=True)
    live = load_preset(ROOT / "presets" / "live.toml")

    # still pool: neighbours and density of the first step, then `seconds` of rest
    t0 = time.perf_counter()
    sim = Simulation(replace(live, magnets=[]), arch=arch)
    sim.step()
    st = sim.stats
    grid = sim.p.grid
    nb = grid.nb_count.to_numpy()[: sim.n]
    np.save(out / "nb_count.npy", nb)
    rho = sim.densities() / live.material.rest_density
    res.update(nb_mean=float(nb.mean()), nb_min=int(nb.min()), nb_max=int(nb.max()),
               overflow=int(grid.overflow[None]), rho_mean=float(rho.mean()), rho_max=float(rho.max()),
               density_iterations_first=int(st.density_iterations))
    vmax, steps, iters = st.max_speed, 1, [st.density_iterations]
    while sim.time < seconds - 1e-9:
        sim.step_toward(seconds)
        st = sim.stats
        vmax = max(vmax, st.max_speed)
        steps += 1
        iters.append(st.density_iterations)
    res.update(still_vmax=float(vmax), still_v_end=float(st.max_speed), still_steps=steps,
               still_iter_mean=float(np.mean(iters)), still_iter_max=int(np.max(iters)),
               still_wall_s=time.perf_counter() - t0,
               still_ke=float(sim.kinetic_energy()))

    # the live preset as it is (magnet under the pool, all-pairs solve) for 0.1 s
    t0 = time.perf_counter()
    sim2 = Simulation(live, arch=arch)
    vm, dts, n2 = 0.0, [], 0
    try:
        while sim2.time < 0.1 - 1e-9:
            sim2.step_toward(0.1)
            st = sim2.stats
            vm = max(vm, st.max_speed)
            dts.append(st.dt)
            n2 += 1
        x2 = sim2.positions()
        res.update(live_ok=bool(np.isfinite(x2).all()), live_vmax=float(vm), live_dt_ms=float(np.mean(dts) * 1e3),
                   live_steps=n2, live_converged=bool(st.magnetization_converged))
    except Exception as e:  # a blow-up is a result here
        res.update(live_ok=False, live_error=str(e)[:200], live_vmax=float(vm), live_steps=n2)
    res["live_wall_s"] = time.perf_counter() - t0

    # the demagnetized sphere (all-pairs GMRES)
    from ferro_art import magnetics

    s = 1e-3
    k = np.arange(-9, 10)
    p = np.stack(np.meshgrid(k, k, k, indexing="ij"), -1).reshape(-1, 3).astype(float)
    xs = p[np.linalg.norm(p, axis=1) <= 7.5] * s
    h0, chi = 1.0e4, 1.0
    h, info = magnetics.solve_magnetization(xs, s**3, chi, np.array([0.0, 0.0, h0]), return_info=True)
    res.update(sphere_n=len(xs), sphere_err=float(h[:, 2].mean() / (3 * h0 / (3 + chi)) - 1),
               sphere_converged=bool(info["converged"]), sphere_iterations=int(info["iterations"]))

    # the default still, rendered
    from ferro_art.render.renderer import Renderer
    from ferro_art.run.pipeline import render_settings
    from ferro_art.spikes import spike_model

    scene = load_preset(ROOT / "presets" / "default.toml")
    d = np.load(ROOT / "tests" / "data" / "default_t9.npz")
    r = Renderer(render_settings(scene, 320, 180), scene.container.size, len(d["x"]),
                 spike_model(scene.material, scene.spikes, 9.81), particle_spacing=scene.particles.spacing)
    img = r.render_numpy(d["x"], d["h"], dt=10.0)  # spikes grown to their steady height
    np.save(out / "still.npy", np.asarray(img))
    res.update(still_traced=int(r.last_traced), still_aa=int(r.last_aa_pixels))  # the sparse pass's and AA's counters
    (out / "result.json").write_text(json.dumps(res, indent=1))


def table(ref, other, dref: Path, doth: Path):
    nb_r, nb_o = np.load(dref / "nb_count.npy"), np.load(doth / "nb_count.npy")
    img_r, img_o = (np.load(d / "still.npy").astype(float) for d in (dref, doth))
    diff = np.abs(img_r - img_o)
    a, b = ref["arch"], other["arch"]
    rows = [
        ("device", ref["device"], other["device"]),
        ("neighbours per particle (mean)", f"{ref['nb_mean']:.2f}", f"{other['nb_mean']:.2f}"),
        ("neighbours min / max", f"{ref['nb_min']} / {ref['nb_max']}", f"{other['nb_min']} / {other['nb_max']}"),
        ("particles whose count differs", "-", f"{int((nb_r != nb_o).sum())} of {len(nb_r)}"),
        ("density rho/rho0 mean / max (step 1)", f"{ref['rho_mean']:.4f} / {ref['rho_max']:.4f}",
         f"{other['rho_mean']:.4f} / {other['rho_max']:.4f}"),
        ("density iterations step 1", ref["density_iterations_first"], other["density_iterations_first"]),
        ("still pool: steps", ref["still_steps"], other["still_steps"]),
        ("still pool: max speed over the run [m/s]", f"{ref['still_vmax']:.4f}", f"{other['still_vmax']:.4f}"),
        ("still pool: max speed at the end [m/s]", f"{ref['still_v_end']:.4f}", f"{other['still_v_end']:.4f}"),
        ("still pool: density iterations mean / max", f"{ref['still_iter_mean']:.1f} / {ref['still_iter_max']}",
         f"{other['still_iter_mean']:.1f} / {other['still_iter_max']}"),
        ("still pool: wall s", f"{ref['still_wall_s']:.1f}", f"{other['still_wall_s']:.1f}"),
        ("live 0.1 s with magnet: finite", ref["live_ok"], other["live_ok"]),
        ("live: max speed [m/s]", f"{ref['live_vmax']:.3f}", f"{other['live_vmax']:.3f}"),
        ("live: steps / mean dt [ms]", f"{ref['live_steps']} / {ref.get('live_dt_ms', float('nan')):.2f}",
         f"{other['live_steps']} / {other.get('live_dt_ms', float('nan')):.2f}"),
        ("sphere chi=1: mean H_z / exact - 1", f"{ref['sphere_err']:+.4f}", f"{other['sphere_err']:+.4f}"),
        ("sphere: GMRES iterations", ref["sphere_iterations"], other["sphere_iterations"]),
        ("still: centre rays traced; AA pixels", f"{ref['still_traced']}; {ref['still_aa']}",
         f"{other['still_traced']}; {other['still_aa']}"),
        ("still 320x180: mean |diff| [grey levels]", "-", f"{diff.mean():.3f}"),
        ("still: max |diff|; pixels > 8 levels", "-", f"{diff.max():.0f}; {int((diff.max(-1) > 8).sum())} of {diff.shape[0] * diff.shape[1]}"),
    ]
    w = max(len(r[0]) for r in rows)
    print(f"{'':<{w}}  {a:<28} {b}")
    for name, x, y in rows:
        print(f"{name:<{w}}  {str(x):<28} {y}")
    if "live_error" in other:
        print(f"{b} live error: {other['live_error']}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--arches", default="cpu,vulkan", help="reference first (default cpu,vulkan)")
    ap.add_argument("--seconds", type=float, default=1.0, help="simulated seconds of the still pool (default 1)")
    ap.add_argument("--out", default=None, help="folder for the per-arch results (default out/arch_compare)")
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args()
    out = Path(a.out or ROOT / "out" / "arch_compare")
    if a.worker:
        worker(a.worker, out / a.worker, a.seconds)
        return
    arches = a.arches.split(",")
    for arch in arches:
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, __file__, "--worker", arch, "--seconds", str(a.seconds), "--out", str(out)])
        print(f"{arch}: {'ok' if r.returncode == 0 else f'FAILED (rc {r.returncode})'} in {time.perf_counter() - t0:.0f} s",
              file=sys.stderr)
        if r.returncode != 0:
            sys.exit(1)
    res = {arch: json.loads((out / arch / "result.json").read_text()) for arch in arches}
    for arch in arches[1:]:
        table(res[arches[0]], res[arch], out / arches[0], out / arch)


if __name__ == "__main__":
    main()
