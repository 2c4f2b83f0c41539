"""`ferro-art render` end to end: MP4 frame count and size, audio-reactive mux, interrupt safety."""
import re
import signal
import subprocess
import sys
import time
import wave
from pathlib import Path

import imageio_ffmpeg
import numpy as np

from ferro_art.io.sinks import probe
from ferro_art.scene.paper import to_toml

ROOT = Path(__file__).resolve().parents[1]


def small_scene(**extra):
    d = {
        "version": 1,
        "container": {"size": [0.03, 0.03, 0.03]},
        "fluid": [{"min": [0, 0, 0], "max": [0.03, 0.03, 0.006]}],
        "particles": {"spacing": 0.003},
        "magnets": [{"type": "dipole", "position": [0.015, 0.015, -0.006], "strength": 0.3}],
        "magnetization": {"method": "external"},
        "render": {"width": 160, "height": 90, "fps": 24.0, "grid": 32},
    }
    d.update(extra)
    return d


def cli(*args, **kw):
    return subprocess.run([sys.executable, "-m", "ferro_art.cli", *args], capture_output=True, text=True, timeout=600, **kw)


def test_render_mp4_has_the_frames_and_size(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text(to_toml(small_scene()))
    out = tmp_path / "o.mp4"
    still, sheet = tmp_path / "still.png", tmp_path / "sheet.png"
    r = cli("render", str(f), "--frames", "10", "--out", str(out), "--size", "128x72", "--arch", "cpu", "--export", "ply,obj",
            "--still", str(still), "--still-at", "0.2", "--still-size", "320x180", "--contact-sheet", str(sheet))
    assert r.returncode == 0, r.stderr[-2000:]
    import imageio.v3 as iio

    # the still: frame 5 (0.2 s at 24 fps) rendered again at its own size; the sheet: the 10 frames,
    # 4 across at 320 px wide (3 rows, the last two tiles empty)
    assert iio.imread(still).shape == (180, 320, 3)
    assert iio.imread(sheet).shape == (3 * 180, 4 * 320, 3)
    exp = tmp_path / "o_export"
    assert len(list(exp.glob("frame_*.ply"))) == 10 and len(list(exp.glob("surface_*.obj"))) == 10
    obj = (exp / "surface_00009.obj").read_text().splitlines()
    verts = np.array([list(map(float, l.split()[1:])) for l in obj if l.startswith("v ")])
    # the pool's surface mesh spans the container floor-wise and sits near the fluid height (6 mm)
    assert verts[:, 0].min() < 0.003 and verts[:, 0].max() > 0.027
    top = verts[(np.abs(verts[:, 0] - 0.015) < 0.005) & (np.abs(verts[:, 1] - 0.015) < 0.005), 2].max()
    assert 0.003 < top < 0.01, top
    n, _ = imageio_ffmpeg.count_frames_and_secs(str(out))
    assert n == 10
    info = probe(str(out))
    assert info["video"][0]["width"] == 128 and info["video"][0]["height"] == 72


def test_audio_reactive_render_has_video_and_audio_of_the_right_length(tmp_path):
    rate, secs = 22050, 2.0
    t = np.arange(int(rate * secs)) / rate
    tone = (0.5 * np.sin(2 * np.pi * 220 * t) * (t % 0.5 < 0.25)).astype(np.float32)
    with wave.open(str(tmp_path / "beat.wav"), "wb") as w:
        w.setnchannels(1), w.setsampwidth(2), w.setframerate(rate)
        w.writeframes((tone * 32767).astype("<i2").tobytes())
    d = small_scene(inputs={"audio": {"file": "beat.wav", "feature": "envelope", "magnet": 0,
                                      "target": "strength", "min": 0.0, "max": 1.0}})
    f = tmp_path / "a.toml"
    f.write_text(to_toml(d))
    out = tmp_path / "a.mp4"
    frames = 24  # 1 s at 24 fps: shorter than the 2 s track, so the audio is cut to the video
    r = cli("render", str(f), "--frames", str(frames), "--out", str(out), "--arch", "cpu")
    assert r.returncode == 0, r.stderr[-2000:]
    info = probe(str(out))
    assert info["video"] and info["audio"], info
    n, _ = imageio_ffmpeg.count_frames_and_secs(str(out))
    assert n == frames
    # AAC works in 1024-sample blocks: the audio may run up to ~0.1 s past the cut
    assert abs(info["duration"] - frames / 24.0) < 0.12, info["duration"]


def test_sigterm_leaves_a_playable_file_with_every_frame(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text(to_toml(small_scene()))
    out = tmp_path / "long.mp4"
    p = subprocess.Popen([sys.executable, "-m", "ferro_art.cli", "render", str(f), "--frames", "2000",
                          "--out", str(out), "--arch", "cpu"], stderr=subprocess.PIPE, text=True)
    t0 = time.monotonic()
    while time.monotonic() - t0 < 300:  # wait for the progress bar to show some frames
        line = p.stderr.readline()
        m = re.search(r"\] (\d+)/2000 frames", line)
        if m and int(m.group(1)) >= 5:
            break
    p.send_signal(signal.SIGTERM)
    err = p.stderr.read()
    p.wait(timeout=120)
    assert p.returncode == 130, err[-2000:]
    written = int(re.search(r"render: (\d+) frames written", err).group(1))
    assert written >= 5
    n, _ = imageio_ffmpeg.count_frames_and_secs(str(out))
    assert n == written
