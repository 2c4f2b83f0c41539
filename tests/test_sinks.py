"""Sinks with the real ffmpeg of imageio-ffmpeg, a real HTTP preview and real UDP."""
import io
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
import wave

import cv2
import imageio_ffmpeg
import numpy as np
import pytest

from ferro_art.io.sinks import (FfmpegSink, LiveSink, MjpegPreview, RawStdoutSink, SinkError, container_for,
                                ffmpeg_exe, probe)

W, H, FPS = 160, 96, 30.0


def frame(i, w=W, h=H):
    """Frame i: left half grey level 8 i mod 256 (identifies the frame after lossy coding), right half green."""
    a = np.zeros((h, w, 3), np.uint8)
    a[:, : w // 2] = (8 * i) % 256
    a[:, w // 2 :, 1] = 200
    return a


def decoded(path):
    gen = imageio_ffmpeg.read_frames(str(path))
    meta = next(gen)
    frames = [np.frombuffer(f, np.uint8).reshape(meta["size"][1], meta["size"][0], 3) for f in gen]
    return meta, frames


def grey_index(f):
    """Which frame(s) a decoded frame can be: its left-half grey level / 8 (mod 32)."""
    return int(round(float(f[:, : f.shape[1] // 4].mean()) / 8.0)) % 32


def audio_seconds(path):
    """Duration of the first audio stream, by decoding it to PCM and counting samples."""
    r = subprocess.run([ffmpeg_exe(), "-v", "error", "-i", str(path), "-map", "0:a:0", "-ac", "1", "-ar", "8000",
                        "-f", "s16le", "pipe:1"], capture_output=True, check=True, timeout=60)
    return len(r.stdout) / 2 / 8000


def write_tone_wav(path, seconds, rate=22050):
    t = np.arange(int(seconds * rate)) / rate
    pcm = (0.3 * np.sin(2 * np.pi * 440 * t) * 32767).astype("<i2")
    with wave.open(str(path), "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(rate)
        w.writeframes(pcm.tobytes())


def test_mp4_has_right_frames_size_and_content(tmp_path):
    p = tmp_path / "out.mp4"
    n = 45
    t = time.perf_counter()
    with FfmpegSink(str(p), W, H, FPS) as s:
        for i in range(n):
            s.write(frame(i))
    dt = time.perf_counter() - t
    print(f"FfmpegSink {W}x{H}: {n} frames in {dt:.2f} s incl. start and close")
    assert imageio_ffmpeg.count_frames_and_secs(str(p))[0] == n
    meta, frames = decoded(p)
    assert tuple(meta["size"]) == (W, H) and meta["fps"] == pytest.approx(FPS)
    assert len(frames) == n
    assert [grey_index(f) for f in frames] == [i % 32 for i in range(n)]  # order kept, none lost
    assert abs(int(frames[0][:, -1, 1].mean()) - 200) < 6  # yuv420p round trip of pure green: a few levels
    info = probe(p)
    assert info["video"] == [{"codec": "h264", "width": W, "height": H}] and info["audio"] == []
    # floats in 0..1 are accepted; wrong sizes are refused before reaching ffmpeg
    with FfmpegSink(str(tmp_path / "f.ts"), W, H, FPS) as s:
        s.write(frame(3).astype(np.float32) / 255.0)
        with pytest.raises(ValueError, match="expects 160x96"):
            s.write(np.zeros((H + 2, W, 3), np.uint8))
    assert imageio_ffmpeg.count_frames_and_secs(str(tmp_path / "f.ts"))[0] == 1


WRITER = """
import os, signal, sys, numpy as np
sys.path.insert(0, {root!r})
from ferro_art.io.sinks import FfmpegSink
sys.path.insert(0, {tests!r})
from test_sinks import frame, W, H, FPS
s = FfmpegSink({path!r}, W, H, FPS)
for i in range({n}):
    s.write(frame(i))
print(s.pid, flush=True)
if {kill_self}:
    os.kill(os.getpid(), signal.SIGKILL)  # no close(): ffmpeg sees EOF on its stdin
sys.stdin.readline()  # wait to be killed
"""


def _writer(tmp_path, n, kill_self):
    p = tmp_path / ("self.mp4" if kill_self else "ffmpeg.mp4")
    tests = os.path.dirname(os.path.abspath(__file__))
    code = WRITER.format(root=os.path.dirname(tests), tests=tests, path=str(p), n=n, kill_self=kill_self)
    proc = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    ffmpeg_pid = int(proc.stdout.readline())
    return proc, ffmpeg_pid, p


def _wait_gone(pid, timeout=20):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.05)
    raise AssertionError(f"process {pid} still running")


def test_killed_writer_leaves_a_playable_file_with_every_frame(tmp_path):
    n = 40
    proc, ffmpeg_pid, p = _writer(tmp_path, n, kill_self=True)
    assert proc.wait(timeout=30) == -signal.SIGKILL
    _wait_gone(ffmpeg_pid)  # ffmpeg finished the file by itself
    assert imageio_ffmpeg.count_frames_and_secs(str(p))[0] == n


def test_killed_ffmpeg_leaves_a_playable_prefix(tmp_path):
    n = 60
    proc, ffmpeg_pid, p = _writer(tmp_path, n, kill_self=False)
    last, t0 = -1, time.monotonic()
    while time.monotonic() - t0 < 10:  # let ffmpeg encode what it has, then kill it mid-stream
        time.sleep(0.3)
        size = os.path.getsize(p)
        if size == last:
            break
        last = size
    os.kill(ffmpeg_pid, signal.SIGKILL)
    proc.kill()
    proc.wait(timeout=10)
    _, frames = decoded(p)
    # x264 keeps up to lookahead + threads frames (15 at veryfast without B-frames, measured); allow 30
    assert n - 30 <= len(frames) < n, len(frames)
    assert [grey_index(f) for f in frames] == [i % 32 for i in range(len(frames))]


def test_mp4_with_audio_track_has_both_streams(tmp_path):
    wav = tmp_path / "a.wav"
    write_tone_wav(wav, 3.0)  # longer than the video: -shortest cuts it
    p = tmp_path / "av.mp4"
    n = 60  # 2.0 s at 30 fps
    with FfmpegSink(str(p), W, H, FPS, audio=str(wav), duration=n / FPS) as s:
        for i in range(n):
            s.write(frame(i))
    info = probe(p)
    assert len(info["video"]) == 1 and len(info["audio"]) == 1 and info["audio"][0]["codec"] == "aac"
    assert imageio_ffmpeg.count_frames_and_secs(str(p))[0] == n
    # decoded, the AAC blocks (1024 samples, 46 ms at 22.05 kHz) end within 2 blocks (0.1 s) of 2 s;
    # the stream's timestamps end at 2 s exactly (tests/test_av_sync.py)
    assert audio_seconds(p) == pytest.approx(n / FPS, abs=0.1)
    # without a duration, -shortest ends the file; ffmpeg may drop the last 1-2 video frames there
    p2 = tmp_path / "short.mp4"
    with FfmpegSink(str(p2), W, H, FPS, audio=str(wav)) as s:
        for i in range(n):
            s.write(frame(i))
    assert n - 3 <= imageio_ffmpeg.count_frames_and_secs(str(p2))[0] <= n
    assert audio_seconds(p2) == pytest.approx(n / FPS, abs=0.1)
    with pytest.raises(SinkError, match="nope.wav"):
        FfmpegSink(str(tmp_path / "x.mp4"), W, H, FPS, audio=str(tmp_path / "nope.wav"))


def test_udp_stream_is_mpegts():
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(5.0)
    port = rx.getsockname()[1]
    try:
        s = FfmpegSink(f"udp://127.0.0.1:{port}?pkt_size=1316", W, H, FPS)
        for i in range(15):
            s.write(frame(i))
        s.close()
        data = b""
        while len(data) < 20 * 188:
            data += rx.recv(65536)
    finally:
        rx.close()
    # MPEG-TS: 188-byte packets, each starting with the sync byte 0x47
    assert len(data) % 188 == 0 and all(data[k] == 0x47 for k in range(0, len(data), 188))


def test_bad_targets_are_clear_errors(tmp_path):
    assert container_for("srt://10.0.0.2:9000?mode=caller") == ("mpegts", True)
    assert container_for("udp://239.0.0.1:1234") == ("mpegts", True)
    assert container_for("rtmp://host/live/key") == ("flv", True)
    assert container_for("out/a.TS") == ("mpegts", False) and container_for("a.mp4") == ("mp4", False)
    with pytest.raises(ValueError, match="unsupported stream URL scheme 'http'"):
        container_for("http://example.org/x")
    with pytest.raises(ValueError, match="unsupported output file type '.gif'"):
        FfmpegSink(str(tmp_path / "x.gif"), W, H, FPS)
    with pytest.raises(ValueError, match="even"):
        FfmpegSink(str(tmp_path / "x.mp4"), 161, H, FPS)
    with pytest.raises(SinkError, match="does not exist"):
        FfmpegSink(str(tmp_path / "no" / "x.mp4"), W, H, FPS)
    s = FfmpegSink("rtmp://127.0.0.1:1/live/none", W, H, FPS)  # nobody listens: ffmpeg exits
    with pytest.raises(SinkError, match="ffmpeg"):
        for i in range(200):
            s.write(frame(i))
            time.sleep(0.01)
        s.close()


def _read_mjpeg(url, n, out, errors):
    try:
        with urllib.request.urlopen(url, timeout=10) as r:
            assert r.headers["Content-Type"].startswith("multipart/x-mixed-replace")
            frames = []
            while len(frames) < n:
                line = r.readline()
                if line.lower().startswith(b"content-length:"):
                    size = int(line.split(b":")[1])
                    r.readline()
                    frames.append(r.read(size))
            out.extend(frames)
    except Exception as e:  # reported by the test thread
        errors.append(e)


def test_mjpeg_preview_two_viewers_and_stats():
    w, h = 320, 240
    noise = np.random.default_rng(0).integers(0, 256, (40, w, 3), np.uint8)  # ~100 KB JPEGs: fills buffers

    def big(i):
        f = frame(i, w, h)
        f[-40:] = noise
        return f

    with MjpegPreview(port=0) as pv:
        stop = threading.Event()
        write_times = []

        def produce():
            i = 0
            while not stop.is_set():
                f = big(i)
                t = time.perf_counter()
                pv.write(f)
                write_times.append(time.perf_counter() - t)
                i += 1
                time.sleep(0.01)

        # a viewer that connects and never reads: its socket fills up and its handler thread
        # blocks; that must slow neither the producer nor the other viewers
        lazy = socket.create_connection(pv.address)
        lazy.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        lazy.sendall(b"GET /stream.mjpg HTTP/1.0\r\n\r\n")
        prod = threading.Thread(target=produce)
        prod.start()
        time.sleep(1.0)
        outs, errors = [[], []], []
        readers = [threading.Thread(target=_read_mjpeg, args=(pv.url + "stream.mjpg", 3, o, errors)) for o in outs]
        for r in readers:
            r.start()
        for r in readers:
            r.join(timeout=20)
        pv.set_stats({"fps": 29.97, "frame": 12, "drops": 0})
        stats = urllib.request.urlopen(pv.url + "stats.json", timeout=5).read()
        page = urllib.request.urlopen(pv.url, timeout=5).read()
        viewers = pv.viewers
        stop.set()
        prod.join()
        lazy.close()
        encoded = pv.frames_encoded
    assert not errors, errors
    assert viewers >= 1  # the lazy one is still connected (blocked)
    for o in outs:
        assert len(o) == 3
        imgs = [cv2.imdecode(np.frombuffer(j, np.uint8), cv2.IMREAD_COLOR) for j in o]
        assert all(im.shape == (h, w, 3) for im in imgs)
        assert abs(int(imgs[0][:100, -1, 1].mean()) - 200) < 8  # green right half survives JPEG (BGR order)
        assert len({grey_index(im[:100, :, ::-1]) for im in imgs}) >= 2  # live: frames change
    assert b'"fps": 29.97' in stats and b"/stream.mjpg" in page
    print(f"MjpegPreview.write {w}x{h}: max {max(write_times) * 1e3:.2f} ms over {len(write_times)} frames, "
          f"{encoded} JPEGs encoded")
    assert len(write_times) > 50 and max(write_times) < 0.05  # a copy and a notify; blocked would be seconds


class SlowSink:
    def __init__(self, delay):
        self.delay, self.frames = delay, []

    def write(self, f):
        time.sleep(self.delay)
        self.frames.append(int(f[0, 0, 0]))  # the tests send np.full((2, 2, 3), i)

    def close(self):
        pass


def test_live_sink_latest_frame_wins_and_never_blocks():
    slow = SlowSink(0.05)
    live = LiveSink(lambda: slow, name="slow")
    times = []
    for i in range(60):
        t = time.perf_counter()
        live.write(np.full((2, 2, 3), i, np.uint8))
        times.append(time.perf_counter() - t)
        time.sleep(0.005)
    time.sleep(0.2)
    live.close()
    st = live.stats()
    assert st["frames_in"] == 60 and st["drops"] > 20  # the sink takes 1 in ~10
    assert st["frames_written"] == len(slow.frames) and st["frames_written"] + st["drops"] == 60
    assert slow.frames == sorted(slow.frames) and slow.frames[-1] == 59  # newest frame wins
    assert max(times) < 0.02


def test_live_sink_retries_a_failing_endpoint_with_backoff():
    attempts = []
    sink = SlowSink(0.0)

    def flaky():
        attempts.append(time.monotonic())
        if len(attempts) <= 3:
            raise ConnectionRefusedError("endpoint down")
        return sink

    live = LiveSink(flaky, name="flaky", backoff=0.1, max_backoff=0.4)
    t_end = time.monotonic() + 1.5
    i = 0
    while time.monotonic() < t_end:
        live.write(np.full((2, 2, 3), i % 256, np.uint8))
        i += 1
        time.sleep(0.01)
    live.close()
    st = live.stats()
    gaps = np.diff(attempts[:4])
    assert st["failures"] == 3 and st["opens"] == 1 and "endpoint down" in st["last_error"]
    assert np.all(gaps >= [0.1, 0.2, 0.4]) and np.all(gaps < [0.3, 0.4, 0.6])  # doubling, capped
    assert st["frames_written"] > 20 and st["frames_written"] + st["drops"] == st["frames_in"] == i


def test_live_sink_survives_a_real_dead_rtmp_endpoint():
    live = LiveSink(lambda: FfmpegSink("rtmp://127.0.0.1:1/live/x", W, H, FPS), name="rtmp", backoff=0.1,
                    max_backoff=0.2)
    times = []
    t_end = time.monotonic() + 2.0
    while time.monotonic() < t_end:
        t = time.perf_counter()
        live.write(frame(0))
        times.append(time.perf_counter() - t)
        time.sleep(0.01)
    live.close()
    st = live.stats()
    assert st["failures"] >= 2 and not st["connected"], st
    assert max(times) < 0.02


def test_raw_sink_writes_bytes_in_order():
    buf = io.BytesIO()
    s = RawStdoutSink(W, H, stream=buf)
    for i in range(3):
        s.write(frame(i))
    s.close()
    assert buf.getvalue() == b"".join(frame(i).tobytes() for i in range(3))


PREVIEW_SERVER = """
import logging, sys, time, threading
import numpy as np
sys.path.insert(0, {root!r})
logging.basicConfig(level=logging.DEBUG, stream=sys.stderr, format="%(levelname)s %(name)s %(message)s")
from ferro_art.io.sinks import MjpegPreview
pv = MjpegPreview(port=0)
pv.set_stats({{"fps": 30.0, "ms": {{"frame": 3.0}}}})
stop = threading.Event()
def produce():
    rng = np.random.default_rng(0)
    while not stop.is_set():
        pv.write(rng.integers(0, 256, (240, 320, 3), np.uint8))  # noise: big JPEGs, sends fill buffers
        time.sleep(0.01)
threading.Thread(target=produce, daemon=True).start()
print(pv.address[1], flush=True)
sys.stdin.readline()
stop.set()
pv.close()
print("closed", file=sys.stderr, flush=True)
"""


def _reset(sock):
    """Close with an RST instead of a FIN (SO_LINGER 0): the abrupt end of a killed browser tab."""
    import struct

    sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    sock.close()


def test_preview_viewers_that_disconnect_leave_no_traceback():
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    proc = subprocess.Popen([sys.executable, "-c", PREVIEW_SERVER.format(root=root)], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        port = int(proc.stdout.readline())
        addr = ("127.0.0.1", port)
        for path in ("/stream.mjpg", "/", "/stats.json", "/nope"):
            for how in ("read then reset", "read then close", "reset before reading"):
                s = socket.create_connection(addr, timeout=5)
                s.sendall(f"GET {path} HTTP/1.0\r\n\r\n".encode())
                if how != "reset before reading":
                    assert s.recv(64).startswith(b"HTTP/1.0 ")
                (s.close if how == "read then close" else lambda: _reset(s))()
                time.sleep(0.15)  # let the server side hit the dead socket
        s = socket.create_connection(addr, timeout=5)
        s.sendall(b"GET /stats.js")  # half a request, then gone
        time.sleep(0.1)
        _reset(s)
        time.sleep(0.3)
        # the server still serves, and /stats.json is exactly what set_stats got
        assert json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/stats.json", timeout=5).read()) == \
            {"fps": 30.0, "ms": {"frame": 3.0}}
        _, err = proc.communicate("\n", timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert "Traceback" not in err and "Exception occurred" not in err, err
    assert "WARNING" not in err and "ERROR" not in err, err
    assert "closed" in err
    # the disconnects were seen, as debug lines (a stream viewer that left, a reply that failed)
    assert "DEBUG ferro_art.io.sinks preview: stream viewer 127.0.0.1 left" in err, err
    assert err.count("DEBUG ferro_art.io.sinks preview:") >= 12, err


def _page_script():
    from ferro_art.io.sinks import _PAGE

    page = _PAGE.decode()
    return page[page.index("<script>") + len("<script>"): page.index("</script>")]


STATS = {
    "frame": 12, "fps": 29.9712, "paused": False, "latency_ms": None, "preset": "presets/live.toml",
    "ms": {"sim.neighbours": 3.1, "sim.pressure": 11.25, "render.march": 20.0},
    "osc": {"received": 5, "accepted": 4, "rejected": 1, "rejected_by_reason": {"range": 1}},
    "magnets": [{"position": [0.02, 0.02, -0.012], "strength": 0.5, "on": True, "type": "dipole"},
                {"position": [0.0, 0.0, -0.02], "strength": 0.0, "on": False, "type": "coil"}],
    "magnetization": {"iterations": 7, "converged": True, "unconverged_solves": 0, "reason": ""},
    "sinks": [{"frames_in": 10, "drops": 2, "connected": True, "last_error": ""}],
    "empty": [], "tags": ["a", "b"], "deep": {"a": {"b": [{"c": [1, 2]}, {"d": {"e": 0.5}}]}},
}


@pytest.mark.skipif(not shutil.which("node"), reason="node not installed")
def test_preview_page_shows_nested_stats_readably():
    """The page's own JavaScript (run by node) turns the stats into text lines: nothing prints as
    [object Object], nested values are spelled out."""
    code = _page_script() + "\nconsole.log(JSON.stringify(statsLines(JSON.parse(process.argv[1]))));"
    r = subprocess.run(["node", "-e", code, json.dumps(STATS)], capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    lines = [" ".join(f"{k} {t}" for k, t in line) for line in json.loads(r.stdout)]
    print("\n".join(lines))
    text = "\n".join(lines)
    assert "[object Object]" not in text and "undefined" not in text
    assert lines[0] == "frame 12 fps 29.971 paused false latency_ms - preset presets/live.toml"
    assert "ms: sim.neighbours 3.1 \u00b7 sim.pressure 11.25 \u00b7 render.march 20" in lines
    assert "osc: received 5 \u00b7 accepted 4 \u00b7 rejected 1 \u00b7 rejected_by_reason {range 1}" in lines
    assert "magnets #0: position (0.02, 0.02, -0.012) \u00b7 strength 0.5 \u00b7 on true \u00b7 type dipole" in lines
    assert "magnets #1: position (0, 0, -0.02) \u00b7 strength 0 \u00b7 on false \u00b7 type coil" in lines
    assert "sinks #0: frames_in 10 \u00b7 drops 2 \u00b7 connected true \u00b7 last_error " in lines
    assert "empty: ()" in lines and "tags: (a, b)" in lines
    assert "deep: a {b [#0 c (1, 2)  |  #1 d {e 0.5}]}" in lines


def _chromium():
    return shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")


@pytest.mark.skipif(not _chromium(), reason="no chromium")
def test_preview_page_in_headless_chromium(tmp_path):
    """The page as a browser shows it (DOM after its first poll of /stats.json)."""
    with MjpegPreview(port=0) as pv:
        pv.write(frame(3, 320, 192))
        pv.set_stats(STATS)
        # --timeout stops the (endless) MJPEG load after 3 s, then the DOM is dumped
        r = subprocess.run([_chromium(), "--headless", "--no-sandbox", "--disable-gpu", f"--user-data-dir={tmp_path}",
                            "--timeout=3000", "--dump-dom", pv.url], capture_output=True, text=True, timeout=60)
    dom = r.stdout
    stats = dom[dom.index('<div id="s">'): dom.index("<script>")]
    assert "<b>magnets #0: </b>position (0.02, 0.02, -0.012) \u00b7 strength 0.5" in stats, (stats, r.stderr[-2000:])
    assert "[object Object]" not in stats and "<b>ms: </b>sim.neighbours 3.1" in stats


@pytest.mark.parametrize("mode", ["listener", "caller"])
def test_srt_stream_reaches_an_independent_receiver(mode):
    # issue 12.3: --stream srt://... as TouchDesigner, OBS or VLC receive it, here an independent
    # ffmpeg (the receiving command of docs/streaming.md) in the other SRT mode; 45 frames of
    # a moving bar, decoded back: they arrive in order from the first (measured 42 of 45 in both
    # modes: the last 3 are still in the MPEG-TS muxer when the sender closes)
    from ferro_art.io import ffmpeg_exe

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    w, h, n, fps = 160, 90, 45, 30.0
    other = "caller" if mode == "listener" else "listener"
    recv = [ffmpeg_exe(), "-hide_banner", "-loglevel", "error", "-i", f"srt://127.0.0.1:{port}?mode={other}",
            "-f", "rawvideo", "-pix_fmt", "rgb24", "-"]
    got = {}

    def receive():
        got["out"] = subprocess.run(recv, capture_output=True, timeout=60).stdout

    th = threading.Thread(target=receive)
    if mode == "caller":  # the receiver listens first
        th.start()
        time.sleep(0.5)
    sink = FfmpegSink(f"srt://127.0.0.1:{port}?mode={mode}", w, h, fps)
    if mode == "listener":
        th.start()
    # low latency for a live receiver: a keyframe every second, x264's zero-latency tuning (no
    # B-frames, no lookahead)
    assert "zerolatency" in sink.cmd and sink.cmd[sink.cmd.index("-g") + 1] == "30"
    for k in range(n):
        f = np.zeros((h, w, 3), np.uint8)
        f[:, 3 * k:3 * k + 10] = 255
        sink.write(f)
        time.sleep(1.0 / fps)
    sink.close()
    th.join(60)
    frames = np.frombuffer(got["out"], np.uint8)
    frames = frames[: len(frames) // (w * h * 3) * w * h * 3].reshape(-1, h, w, 3)
    idx = [int(np.argmax(fr[h // 2, :, 0] > 128)) // 3 for fr in frames]
    assert len(frames) >= n - 5
    assert idx == list(range(len(frames)))


class StampSink:
    def __init__(self):
        self.writes = []  # (monotonic time, the frame's value)

    def write(self, f):
        self.writes.append((time.monotonic(), int(f[0, 0, 0])))

    def close(self):
        pass


def test_live_sink_repeats_the_last_frame_on_its_own_clock():
    # repeat_s (the live show's frame period): no new frame for 1.25 periods -> the last one again,
    # then every period, so the encoder sees a constant rate while the show is busy (a build)
    period = 0.1
    sink = StampSink()
    live = LiveSink(lambda: sink, name="clock", repeat_s=period)
    try:
        for i in range(3):
            live.write(np.full((2, 2, 3), i, np.uint8))
            time.sleep(0.05)
        time.sleep(1.0)  # the show is busy: no frame for 10 periods
        t_new = time.monotonic()
        live.write(np.full((2, 2, 3), 7, np.uint8))
        time.sleep(0.05)
    finally:
        live.close()
    st = live.stats()
    values = [v for _, v in sink.writes]
    assert values[:3] == [0, 1, 2] and values[-1] == 7
    repeats = values[3:-1]
    assert set(repeats) == {2} and 7 <= len(repeats) <= 11, values  # ~one a period over 1 s
    assert st["repeats"] == len(repeats) and st["frames_written"] == 4
    times = [t for t, _ in sink.writes]
    gaps = [b - a for a, b in zip(times, times[1:])]
    assert max(gaps) < 2.2 * period, gaps  # 1.75 periods at worst by design (frames that came early), + a loaded CI machine
    t7 = next(t for t, v in sink.writes if v == 7)
    assert t7 - t_new < 0.05  # a new frame goes out at once, not on the clock's next tick


def test_live_sink_without_repeat_writes_each_frame_once():
    sink = StampSink()
    live = LiveSink(lambda: sink, name="once")
    live.write(np.full((2, 2, 3), 1, np.uint8))
    time.sleep(0.6)
    live.close()
    assert [v for _, v in sink.writes] == [1] and live.stats()["repeats"] == 0


def read_jpeg_stamps(url, seconds):
    stamps = []
    with urllib.request.urlopen(url, timeout=10) as r:
        buf, t0 = b"", time.monotonic()
        while time.monotonic() - t0 < seconds:
            buf += r.read1(65536)
            while True:
                a = buf.find(b"\xff\xd8")
                b = buf.find(b"\xff\xd9", a + 2)
                if a < 0 or b < 0:
                    break
                stamps.append(time.monotonic())
                buf = buf[b + 2:]
    return stamps


def test_mjpeg_preview_repeats_the_last_jpeg():
    period = 0.1
    with MjpegPreview(port=0, repeat_s=period) as pv:
        h, p = pv.address
        pv.write(np.zeros((16, 16, 3), np.uint8))  # one frame, then nothing: a viewer still gets one a period
        stamps = read_jpeg_stamps(f"http://{h}:{p}/stream.mjpg", 1.2)
    gaps = [b - a for a, b in zip(stamps, stamps[1:])]
    assert len(stamps) >= 6 and max(gaps) < 2 * period, gaps
    assert pv.jpegs_repeated >= 5 and pv.frames_encoded == 1  # re-sent, not encoded again


def test_output_process_serves_the_preview_and_forwards_control_posts():
    # the outputs of `ferro-art live` in their own process: frames and stats in through a pipe,
    # the preview's stats, stream (repeated on its clock) and control posts (handed back) out
    import json

    from ferro_art.io.outputs import OutputProcess

    posts = []

    def handler(address, args):
        posts.append((address, args))
        return address.startswith("/ferro/"), "" if address.startswith("/ferro/") else "unknown address"

    out = OutputProcess(10.0, 32, 16, preview=("127.0.0.1", 0))
    try:
        assert out.url.startswith("http://127.0.0.1:") and out.pid != os.getpid()
        out.set_stats({"state": "building", "building": {"preset": "a", "why": "new shape: ..."}})
        out.set_control(b"<html>control</html>", handler)
        out.write(np.full((16, 32, 3), 200, np.uint8))
        h, p = out.address
        t0 = time.monotonic()
        while time.monotonic() - t0 < 10:
            with urllib.request.urlopen(f"http://{h}:{p}/stats.json", timeout=5) as r:
                st = json.loads(r.read())
            if st.get("state") == "building":
                break
            time.sleep(0.05)
        assert st["building"]["why"] == "new shape: ..."
        stamps = read_jpeg_stamps(f"http://{h}:{p}/stream.mjpg", 1.0)
        assert len(stamps) >= 5  # one frame written, a JPEG a period
        req = urllib.request.Request(f"http://{h}:{p}/osc", data=json.dumps({"address": "/ferro/reset", "args": []}).encode(),
                                     method="POST")
        with urllib.request.urlopen(req, timeout=10) as r:
            assert json.loads(r.read())["accepted"] is True
        assert posts == [("/ferro/reset", [])]
    finally:
        out.close()
    assert out._proc.returncode == 0


def test_live_sink_repeats_fill_a_slow_show_to_its_rate_not_beyond():
    # a show slower than its rate (a frame every 1.5 periods): the repeats fill it up to the rate,
    # they do not come on top of its frames (which would run the encoder's timeline ahead)
    period = 0.1
    sink = StampSink()
    live = LiveSink(lambda: sink, name="slow-show", repeat_s=period)
    try:
        t0 = time.monotonic()
        k = 0
        while time.monotonic() - t0 < 3.0:
            live.write(np.full((2, 2, 3), k % 250, np.uint8))
            k += 1
            time.sleep(1.5 * period)
        t1 = time.monotonic()
    finally:
        live.close()
    n = sum(1 for t, _ in sink.writes if t0 <= t <= t1)
    rate = n / (t1 - t0)
    assert live.stats()["frames_written"] == k and live.stats()["repeats"] > 0
    assert 0.85 / period <= rate <= 1.15 / period, f"{rate:.2f} writes/s, the rate is {1 / period:g}"
