"""A show in a real live process: resets, preset switches and hot reloads at frame boundaries.

A real `ferro-art live` process plays a show of two presets (another shape each) in a temporary
folder, streams raw RGB frames to its stdout (read here, as an independent receiver would), and
takes /ferro/reset and /ferro/preset from a real OSC client and reloads from file edits.
What must hold: every request is applied, no reset, switch or same-shape reload builds anything
(the builds counter stays at the two pipelines prepared at start), and the stream keeps the show's
rate with no gap past the outputs' repeat (io/outputs.py: the last frame again on their own clock),
through the resets and switches and through the build of a new shape alike. The simulation's own
frame rate (80 % in every 3 s window) is a measurement on a quiet machine: benchmarks/bench_live.py.
"""
import json
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import pytest
from pythonosc.udp_client import SimpleUDPClient

ROOT = Path(__file__).resolve().parents[1]
W, H = 160, 96
FPS = 15.0  # presets/live.toml render.fps
# A receiver's longest wait for a frame: the outputs repeat the last one 1.25 periods after it
# (LiveSink.REPEAT_GRACE), plus 250 ms for the scheduling of a loaded 2-core machine. Measured at a
# load of 6 on 2 cores: 137 ms (resets, switches) and 117 ms (a 37 s build), 54 ms past the repeat.
GAP_BOUND = 1.25 / FPS + 0.25
# Frames a receiver counts, as a share of the show's rate: the repeats fill what the show does not
# send (measured 1.00-1.02); a repeat clock 10 % slow, or frames lost, fall below it.
RATE_SHARE = 0.9


def free_port(kind):
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def with_strength(text, value):
    return re.sub(r"^strength = \S+", f"strength = {value:g}", text, count=1, flags=re.M)


def test_show_resets_switches_and_reloads_without_a_build(tmp_path):
    base = (ROOT / "presets" / "live.toml").read_text()
    base = re.sub(r"^width = \d+", f"width = {W}", base, flags=re.M)
    base = re.sub(r"^height = \d+", f"height = {H}", base, flags=re.M)
    (tmp_path / "a.toml").write_text(base)
    # b: more fluid (within live.toml's particles.capacity: shares a's fields) and another magnet
    b = re.sub(r"^max = \[0.04, 0.04, 0.008\]", "max = [0.04, 0.04, 0.010]", base, count=1, flags=re.M)
    assert b != base
    (tmp_path / "b.toml").write_text(with_strength(b, 0.8))
    # c: another container (another shape): its own fields
    c_text = re.sub(r"^size = \[0.04, 0.04, 0.04\]", "size = [0.04, 0.04, 0.03]", base, count=1, flags=re.M)
    assert c_text != base
    (tmp_path / "c.toml").write_text(c_text)
    osc_port, http_port = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_STREAM)
    proc = subprocess.Popen(
        [sys.executable, "-m", "ferro_art.cli", "live", str(tmp_path / "a.toml"), "--arch", "cpu",
         "--osc", f"127.0.0.1:{osc_port}", "--preview", f"127.0.0.1:{http_port}", "--stream", "-",
         "--render-scale", "1"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=tmp_path, bufsize=0,
    )
    stamps, err = [], []
    threading.Thread(target=lambda: err.extend(proc.stderr), daemon=True).start()

    def reader():
        n = W * H * 3
        while True:
            got = b""
            while len(got) < n:
                c = proc.stdout.read(n - len(got))
                if not c:
                    return
                got += c
            stamps.append(time.monotonic())

    threading.Thread(target=reader, daemon=True).start()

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
        # the first answer of /stats.json already has every key (here: while the show compiles)
        first = wait(stats, 120, "the preview")
        for key in ("state", "frame", "fps", "magnets", "realtime", "events", "osc", "ms", "latency_ms"):
            assert key in first, key
        assert first["state"] in ("compiling", "running") and first["magnets"][0]["type"] == "dipole"
        st = wait(lambda: (s := stats())["state"] == "running" and s["frame"] > 5 and s, 300, "frames")
        assert st["show"] == ["a", "b", "c"] and st["events"]["builds"] == 2  # a and b share one
        assert st["magnetization"]["method"] == "krylov"
        c = SimpleUDPClient("127.0.0.1", osc_port)
        t_stress = time.monotonic()
        for _ in range(20):
            c.send_message("/ferro/reset", [])
            time.sleep(0.1)
        # requests that arrive within one frame coalesce (the last one wins, as for a fader), so
        # each switch is sent once the one before it shows in the stats
        for k, name in enumerate(["b", "c", "b", "a"], start=1):
            c.send_message("/ferro/preset", name)
            wait(lambda k=k: stats()["events"]["switches"] == k, 30, f"switch {k} ({name})")
            assert stats()["preset"].endswith(f"{name}.toml")
        for v in (0.3, 0.7):
            time.sleep(1.1)  # the watcher compares mtime_ns and size; a new second and a new value
            (tmp_path / "a.toml").write_text(with_strength(base, v))
            wait(lambda v=v: abs(stats()["magnets"][0]["strength"] - v) < 1e-9, 30, f"reload to {v}")
        st = stats()
        ev = st["events"]
        assert ev["switches"] == 4 and ev["reloads"] == 2 and 1 <= ev["resets"] <= 20
        assert ev["builds"] == 2, "a reset, switch or same-shape reload built a new pipeline"
        # a reload with more fluid, within the capacity: the same fields, no build
        time.sleep(1.1)
        (tmp_path / "a.toml").write_text(re.sub(r"^max = \[0.04, 0.04, 0.008\]", "max = [0.04, 0.04, 0.012]",
                                                 base, count=1, flags=re.M))
        wait(lambda: stats()["events"]["reloads"] == 3, 30, "the reload with more fluid")
        assert stats()["events"]["builds"] == 2
        # a reload beyond the capacity is a new shape: it builds, once, and the show goes on
        time.sleep(1.1)
        (tmp_path / "a.toml").write_text(re.sub(r"^max = \[0.04, 0.04, 0.008\]", "max = [0.04, 0.04, 0.024]",
                                                 base, count=1, flags=re.M))
        t_req = time.monotonic()
        wait(lambda: stats()["events"]["builds"] == 3, 120, "the new shape's build")
        t_built = time.monotonic()
        n = len(stamps)
        wait(lambda: len(stamps) > n + 5, 60, "frames after the build")
        t_end = time.monotonic()
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
    log = b"".join(err).decode()
    assert proc.returncode == 0, log[-2000:]
    assert "Traceback" not in log, log[-3000:]
    # the build is real: it would have silenced a stream that waits on it for many times the bound
    # (measured 37 s here)
    assert t_built - t_req > 4 * GAP_BOUND, t_built - t_req
    seen = []
    for what, t0, t1 in (("resets, switches, reloads", t_stress, t_req), ("a new shape's build", t_req, t_end)):
        frames = [s for s in stamps if t0 <= s <= t1]
        gap = max((b - a for a, b in zip(frames, frames[1:])), default=t1 - t0)
        seen.append((what, len(frames), t1 - t0, gap))
        print(f"{what}: {len(frames)} frames in {t1 - t0:.2f} s, longest gap {gap * 1e3:.0f} ms")
    for what, n, span, gap in seen:
        assert n >= RATE_SHARE * FPS * span, f"{what}: {n} frames in {span:.1f} s, {n / span:.1f} fps"
        assert gap < GAP_BOUND, f"{what}: a gap of {gap * 1e3:.0f} ms (bound {GAP_BOUND * 1e3:.0f} ms)"


def test_switching_between_audio_and_silent_presets_decodes_once(tmp_path):
    # in-process: a show of an audio-reactive preset and a silent one of the same shape. The track
    # is decoded once when the show is prepared; a switch neither decodes again nor builds, and a
    # switch to a preset whose track is gone is refused while the show plays on.
    import wave

    import numpy as np

    from ferro_art.run.live import LiveLoop

    rate = 16000
    t = np.arange(int(rate * 2.0)) / rate
    pcm = (0.5 * np.sin(2 * np.pi * 220 * t) * 32767).astype("<i2")
    with wave.open(str(tmp_path / "tone.wav"), "wb") as w:
        w.setnchannels(1), w.setsampwidth(2), w.setframerate(rate), w.writeframes(pcm.tobytes())
    text = (ROOT / "tests" / "data" / "audio_live.toml").read_text()
    text = re.sub(r"^# no `file`.*$", 'file = "tone.wav"', text, count=1, flags=re.M)
    assert 'file = "tone.wav"' in text
    text += "\n[render]\nwidth = 96\nheight = 64\n"
    (tmp_path / "loud.toml").write_text(text)
    silent = text[: text.index("\n[inputs.audio]\n")] + "\n[render]\nwidth = 96\nheight = 64\n"
    (tmp_path / "silent.toml").write_text(silent)
    (tmp_path / "gone.toml").write_text(text.replace('file = "tone.wav"', 'file = "gone.wav"'))
    loop = LiveLoop(tmp_path / "loud.toml", arch="cpu", frames=2,
                    show=[tmp_path / "silent.toml"])
    try:
        loop.run()
        driver = loop.audio
        assert driver is not None and loop.show.builds == 1
        loop.controls.request_preset("silent")
        loop.max_frames += 2
        loop.run()
        assert loop.audio is None and loop.preset_path.name == "silent.toml"
        loop.controls.request_preset("loud")
        loop.max_frames += 2
        loop.run()
        assert loop.audio is driver and loop.show.builds == 1  # the same decoded track, no build
        (tmp_path / "tone.wav").rename(tmp_path / "moved.wav")
        loop.controls.request_preset("gone")  # not in the show: loaded now, its file is missing
        loop.max_frames += 2
        loop.run()
        assert loop.preset_path.name == "loud.toml" and loop.frame == loop.max_frames
        assert loop.watcher.path.name == "loud.toml"  # a refused switch leaves the reloads on the playing file
    finally:
        loop.close()


MAGNET_A = """
[[magnets]]
type = "dipole"
position = [0.02, 0.02, -0.012]
strength = 0.3
strength_min = 0.1
strength_max = 0.5
"""
MAGNET_B = """
[[magnets]]
type = "dipole"
position = [0.015, 0.02, -0.012]
strength = 2.0
strength_min = 1.0
strength_max = 3.0

[[magnets]]
type = "dipole"
position = [0.025, 0.02, -0.012]
strength = 0.4
strength_min = 0.2
strength_max = 0.6
"""


def test_a_switch_brings_its_own_controls(tmp_path):
    # issue 22.5, in-process with real sockets: a show of a one-magnet preset (strength 0.1..0.5)
    # and a two-magnet one (1..3 and 0.2..0.6). The same normalised fader from a real OSC client
    # gives each preset's own SI value; magnet 1 exists (OSC, OSCQuery's tree, the control page)
    # only while the two-magnet preset plays; elsewhere its messages are counted and ignored.
    # Where Chromium is installed, a control page opened before the switch reloads itself with the
    # new preset's faders, and its magnet 1 slider maps into that magnet's range.
    import shutil
    import urllib.error

    from ferro_art.run.live import LiveLoop

    text = (ROOT / "tests" / "data" / "audio_live.toml").read_text()
    text = text[: text.index("\n[[magnets]]\n")] + '\n[magnetization]\nmethod = "external"\n'
    text += "\n[render]\nwidth = 96\nheight = 64\n"
    (tmp_path / "one.toml").write_text(text + MAGNET_A)
    (tmp_path / "two.toml").write_text(text + MAGNET_B)
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    pw = browser = None
    loop = LiveLoop(tmp_path / "one.toml", arch="cpu", frames=1, osc="127.0.0.1:0", preview="127.0.0.1:0",
                    oscquery="127.0.0.1:0", show=[tmp_path / "two.toml"])
    try:
        loop.run()
        http, oq = loop.preview.url, loop.oscquery.url
        client = SimpleUDPClient("127.0.0.1", loop.osc.port)

        def get(url):
            with urllib.request.urlopen(url, timeout=5) as r:
                return r.read()

        def send(*messages):  # over UDP, and wait until the server has them all (page posts count too)
            n = loop.osc.counters()["received"] + len(messages)
            for address, value in messages:
                client.send_message(address, value)
            t0 = time.monotonic()
            while loop.osc.counters()["received"] < n:
                assert time.monotonic() - t0 < 10, loop.osc.counters()
                time.sleep(0.01)

        def frame():  # one frame of the loop: a pending switch applies at its start
            loop.max_frames += 1
            loop.run()

        def controls_of(name, n):
            """What each of OSC, OSCQuery and the control page offers while ``name`` plays."""
            assert loop.preset_path.stem == name and len(loop._magnets()) == n
            assert len(loop.osc.ranges) == n
            tree = json.loads(get(oq))["CONTENTS"]["ferro"]["CONTENTS"]["magnet"]["CONTENTS"]
            assert sorted(tree) == [str(i) for i in range(n)]
            info = json.loads(get(oq + "?HOST_INFO"))
            assert info["PRESET"] == name and info["NAMESPACE_VERSION"] == loop.controls_info["version"]
            names = set(re.findall(r'name="(/ferro/magnet/[^"]*)"', get(http + "control").decode()))
            assert names == {f"/ferro/magnet/{i}/{k}" for i in range(n) for k in ("strength", "position", "on")}
            st = json.loads(get(http + "stats.json"))
            assert st["controls"] == loop.controls_info and st["controls"]["magnets"] == n
            return tree

        tree = controls_of("one", 1)
        assert tree["0"]["CONTENTS"]["strength_si"]["RANGE"] == [{"MIN": 0.1, "MAX": 0.5}]
        # the same normalised fader for both magnets; "one" has no magnet 1: counted, ignored
        send(("/ferro/magnet/0/strength", 0.25), ("/ferro/magnet/1/strength", 0.25))
        frame()
        assert loop._magnets()[0]["strength"] == pytest.approx(0.2)  # 0.1 + 0.25 (0.5 - 0.1)
        c = loop.osc.counters()
        assert c["absent_magnet"] == 1 and c["rejected_by_reason"] == {"bad_index": 1}
        assert set(loop.controls.snapshot()) == {0}
        with pytest.raises(urllib.error.HTTPError):
            get(oq + "ferro/magnet/1/strength")
        if chromium is not None:
            from playwright.sync_api import sync_playwright

            pw = sync_playwright().start()
            browser = pw.chromium.launch(executable_path=chromium, args=["--no-sandbox"])
            page = browser.new_page()
            page.goto(http + "control")
            page.wait_for_selector('#preset:has-text("one")')
            assert page.locator('input[name^="/ferro/magnet/1/"]').count() == 0

        send(("/ferro/preset", "two"))
        frame()
        assert loop.event_counts["switch"] == 1 and loop.preset_path.stem == "two"
        # the old preset's value (0.2) did not follow: "two" plays its own keyframes until a fader moves
        assert [m["strength"] for m in loop._magnets()] == pytest.approx([2.0, 0.4])
        send(("/ferro/magnet/0/strength", 0.25), ("/ferro/magnet/1/strength", 0.25))
        frame()
        assert [m["strength"] for m in loop._magnets()] == pytest.approx([1.5, 0.3])  # 1 + 0.25 * 2; 0.2 + 0.25 * 0.4
        assert loop.osc.counters()["absent_magnet"] == 1
        tree = controls_of("two", 2)
        assert tree["0"]["CONTENTS"]["strength_si"]["RANGE"] == [{"MIN": 1.0, "MAX": 3.0}]
        assert tree["1"]["CONTENTS"]["strength_si"]["RANGE"] == [{"MIN": 0.2, "MAX": 0.6}]
        assert tree["1"]["CONTENTS"]["strength_si"]["VALUE"] == pytest.approx([0.3])
        if browser is not None:  # the page opened while "one" played has reloaded itself
            page.wait_for_selector('#preset:has-text("two")', timeout=20000)
            page.fill('input[name="/ferro/magnet/1/strength"]', "0.75")
            t0 = time.monotonic()
            while loop.controls.snapshot()[1]["strength"] != pytest.approx(0.5):  # 0.2 + 0.75 * 0.4
                assert time.monotonic() - t0 < 10, ("the page's magnet 1 slider", loop.controls.snapshot())
                time.sleep(0.02)

        send(("/ferro/preset", "one"))
        frame()
        send(("/ferro/magnet/0/strength", 0.25), ("/ferro/magnet/1/strength", 0.25))
        frame()
        assert [m["strength"] for m in loop._magnets()] == pytest.approx([0.2])
        assert loop.osc.counters()["absent_magnet"] == 2 and set(loop.controls.snapshot()) == {0}
        controls_of("one", 1)
        if browser is not None:
            page.wait_for_selector('#preset:has-text("one")', timeout=20000)
            assert page.locator('input[name^="/ferro/magnet/1/"]').count() == 0
            assert page.locator('input[name="/ferro/magnet/0/strength"]').count() == 1
        assert loop.show.builds == 2 and loop.event_counts["switch"] == 2  # one per magnet count, at start
    finally:
        if browser is not None:
            browser.close()
        if pw is not None:
            pw.stop()
        loop.close()
