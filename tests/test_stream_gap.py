"""The stream never stops (issue 22): a real `ferro-art live` process, a reload past the
capacity (a new shape: a build of tens of seconds on the loop's thread), and independent
receivers: a separate ffmpeg decoding the udp:// stream to raw frames, and an HTTP reader of
the MJPEG preview, each stamping frames as they arrive.

What must hold: neither receiver sees a gap longer than two frame periods while the new shape is
built (the outputs live in their own process, io/outputs.py, and repeat the last frame on their
own clock), and /stats.json answers during the build with "state": "building" and what is built.
The preset plays at 5 fps: two periods are 400 ms, which leaves room for the scheduling jitter of
a loaded 2-core CI machine (the repeat is due 1.25 periods after the last frame: 250 ms) while a
stall of the old kind (the stream silent for the whole build, 30-120 s) fails by far.
"""
import importlib.util
import json
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("bench_stream_gap", ROOT / "benchmarks" / "bench_stream_gap.py")
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)

FPS, W, H = 5.0, 96, 64


def test_stream_keeps_its_rate_through_a_build(tmp_path):
    period = 1.0 / FPS
    base = bench.small_preset(FPS, W, H)
    (tmp_path / "a.toml").write_text(base)
    udp_port, http_port = bench.free_port(socket.SOCK_DGRAM), bench.free_port()
    rx = bench.Receivers(udp_port, W, H, http_port)
    proc = subprocess.Popen([sys.executable, "-m", "ferro_art.cli", "live", str(tmp_path / "a.toml"), "--arch", "cpu",
                             "--stream", f"udp://127.0.0.1:{udp_port}", "--preview", f"127.0.0.1:{http_port}"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=tmp_path)
    err = []
    threading.Thread(target=lambda: err.extend(proc.stderr), daemon=True).start()
    seen = []  # (t, state, building) of every /stats.json answer after the reload

    def stats():
        with urllib.request.urlopen(f"http://127.0.0.1:{http_port}/stats.json", timeout=5) as r:
            return json.loads(r.read())

    def wait(pred, timeout, what):
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            assert proc.poll() is None, f"live exited ({proc.returncode}): " + b"".join(err).decode()[-3000:]
            try:
                v = pred()
                if v:
                    return v
            except OSError:
                pass
            time.sleep(0.1)
        raise AssertionError(f"timed out waiting for {what}: " + b"".join(err).decode()[-2000:])

    try:
        wait(lambda: (s := stats())["state"] == "running" and s["frame"] > 5, 400, "the show")
        rx.start_mjpeg()
        wait(lambda: len(rx.udp) > 5 and len(rx.mjpeg) > 5, 60, "both receivers")
        builds0 = stats()["events"]["builds"]
        time.sleep(1.0)
        t_req = time.monotonic()
        (tmp_path / "a.toml").write_text(bench.past_capacity(base))

        def built():
            st = stats()
            seen.append((time.monotonic(), st["state"], st.get("building")))
            return st["events"]["builds"] > builds0 and st["state"] == "running"

        wait(built, 400, "the new shape's build")
        t_built = time.monotonic()
        time.sleep(2.0)
        t_end = time.monotonic()
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
        rx.close()
    log = b"".join(err).decode()
    assert proc.returncode == 0, log[-2000:]
    assert "Traceback" not in log, log[-3000:]
    building = [b for _, s, b in seen if s == "building"]
    assert building, f"/stats.json never said building: {seen}"
    assert building[0]["preset"] == "a" and building[0]["why"].startswith("new shape: "), building[0]
    assert t_built - t_req > 4 * period  # a real build, long enough to have starved a stream that waits on it
    for name, stamps in (("udp (an independent ffmpeg)", rx.udp), ("mjpeg", rx.mjpeg)):
        gap, n = bench.max_gap(stamps, t_req, t_end)
        assert n >= 0.5 * FPS * (t_end - t_req), f"{name}: {n} frames in {t_end - t_req:.1f} s"
        assert gap < 2 * period, f"{name}: a gap of {gap * 1e3:.0f} ms (period {period * 1e3:.0f} ms) during the build"
