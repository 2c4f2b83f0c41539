"""Live loop: sustained fps delivered and OSC input-to-frame latency.

    python benchmarks/bench_live.py [PRESET] [--seconds 15] [--render-scale 1.0] [--fps F]

Runs `ferro-art live` in-process (OSC on an ephemeral loopback port, no sink) while a
python-osc client moves magnet 0 every 0.37 s; latency = message received -> end of the first
frame rendered with it (what a viewer sees one sink hand-off later). Prints the per-second stats
lines of the loop and a summary: median / max fps, median / p90 latency, ms per stage.
"""
import argparse
import statistics
import threading
import time
from pathlib import Path

from pythonosc.udp_client import SimpleUDPClient

from ferro_art.run.live import LiveLoop

ROOT = Path(__file__).resolve().parents[1]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("preset", nargs="?", default=str(ROOT / "presets" / "live.toml"))
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--render-scale", type=float, default=None, help="default: the preset's render.live_scale")
    ap.add_argument("--fps", type=float, default=None)
    ap.add_argument("--arch", default="auto")
    a = ap.parse_args()
    loop = LiveLoop(a.preset, arch=a.arch, fps=a.fps, osc="127.0.0.1:0", render_scale=a.render_scale)
    samples, lat = [], []
    stop = threading.Event()

    def client():
        c = SimpleUDPClient("127.0.0.1", loop.osc.port)
        k = 0
        while not stop.is_set():
            c.send_message("/ferro/magnet/0/position", [0.3 + 0.4 * (k % 2), 0.5, 0.3])
            k += 1
            stop.wait(0.37)

    def watch():
        last = None
        while not stop.is_set():
            st = loop.stats
            if st and st is not last:
                last = st
                samples.append(st["fps"])
                if st["latency_ms"] is not None:
                    lat.append(st["latency_ms"])
            time.sleep(0.05)

    threading.Thread(target=client, daemon=True).start()
    threading.Thread(target=watch, daemon=True).start()
    loop.max_frames = None
    timer = threading.Timer(a.seconds, loop.stop_event.set)
    timer.start()
    t0 = time.monotonic()
    loop.run()
    stop.set()
    wall = time.monotonic() - t0
    loop.close()
    st = loop.stats
    w, h = loop.out_size
    print(f"\npreset={a.preset} out={w}x{h} render_scale={a.render_scale} target_fps={loop.fps:g} arch={loop.pipe.sim.arch}")
    print(f"frames={loop.frame} in {wall:.1f} s -> {loop.frame / wall:.2f} fps overall; per-second fps median "
          f"{statistics.median(samples[1:] or samples):.2f} (first second excluded: compile)")
    if lat:
        lat_sorted = sorted(lat)
        print(f"input-to-frame latency: median {statistics.median(lat):.0f} ms, p90 {lat_sorted[int(0.9 * (len(lat) - 1))]:.0f} ms, "
              f"max {max(lat):.0f} ms over {len(lat)} windows")
    print("ms per stage (last window):", ", ".join(f"{k} {v:.1f}" for k, v in st["ms"].items()))
    print(f"sim steps per frame {st['sim_steps_per_frame']}, slow-motion frames in window {st['slow_motion_frames']}")


if __name__ == "__main__":
    main()
