"""The time step on a preset (issue 21.1): dt mean/median, the limit that set each free step, density
iterations, the fastest particle, the mound centre's top over the first magnet (a preset with one); one JSON line.

    PYTHONPATH=. python benchmarks/bench_time_step.py [SECONDS=1.5] [PRESET=presets/live.toml]

For a before/after in one run, point PYTHONPATH at a checkout of the old commit for the first call
(git archive <commit> ferro_art presets | tar -x -C /tmp/base). Simulation.net_acceleration_limit =
False gives the old limit in the same code."""
import sys, time, collections, json
import numpy as np
import ferro_art
from ferro_art.engine.simulation import Simulation
from ferro_art.scene import load_preset
T = float(sys.argv[1]) if len(sys.argv) > 1 else 1.5
preset = sys.argv[2] if len(sys.argv) > 2 else "presets/live.toml"
sim = Simulation(load_preset(preset), arch="cpu")
rows = []; tops = []
cxy = np.asarray(sim.scene.magnets[0].position[:2])
w0 = time.perf_counter()
while sim.time < T:
    sim.step()
    st = sim.stats
    if sim.time > 1.0 and sim.steps % 5 == 0:
        xx = sim.positions(); cc = np.linalg.norm(xx[:, :2] - cxy, axis=1) < 0.004
        tops.append((float(xx[cc, 2].max()), float(np.percentile(xx[cc, 2], 90))))
    rows.append((sim.time, st.dt, st.dt_limit_free, st.density_iterations, st.max_speed, st.clamped))
wall = time.perf_counter() - w0
x = sim.positions(); c = np.linalg.norm(x[:, :2] - np.asarray(sim.scene.magnets[0].position[:2]), axis=1) < 0.004
def summ(t0):
    R = [r for r in rows if r[0] >= t0]
    if not R:
        return None
    dt = np.array([r[1] for r in R]); it = np.array([r[3] for r in R])
    return dict(window=f"{t0}-{T}", steps=len(R), dt_mean_ms=round(dt.mean()*1e3, 3), dt_median_ms=round(float(np.median(dt))*1e3, 3),
                dt_min_ms=round(dt.min()*1e3, 3), limits=dict(collections.Counter(r[2] for r in R)),
                it_mean=round(it.mean(), 2), it_median=float(np.median(it)), it_p90=float(np.percentile(it, 90)),
                it_last10=it[-10:].tolist(), iters_per_sim_s=round(it.sum()/dt.sum()), vmax=round(max(r[4] for r in R), 4),
                clamped_max=max(r[5] for r in R))
out = dict(code=ferro_art.__file__, steps=sim.steps, wall_s=round(wall, 1), centre_top_mm=round(float(x[c, 2].max())*1e3, 3),
           centre_mean_mm=round(float(x[c, 2].mean())*1e3, 3), top_mm=round(float(x[:, 2].max())*1e3, 3),
           unconverged=sim.magnetics.unconverged if sim.magnetics else 0, centre_top_avg_1s_mm=round(1e3*np.mean([t[0] for t in tops]), 3) if tops else None,
           centre_p90_avg_mm=round(1e3*np.mean([t[1] for t in tops]), 3) if tops else None, all=summ(0.0), settled=summ(0.3))
print(json.dumps(out))
