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
import pytest

from conftest import pool_over_dipole

from ferro_art.io.sinks import probe
from ferro_art.scene.paper import to_toml

ROOT = Path(__file__).resolve().parents[1]


def small_scene(**extra):
    return pool_over_dipole(**{"magnetization": {"method": "external"},
                               "render": {"width": 160, "height": 90, "fps": 24.0, "grid": 32}, **extra})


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
    # the pool's surface mesh spans the container floor-wise and, over the centre, covers the fluid the
    # same frame's particles show: not below the flat pool's 6 mm (the dipole below heaps it; the
    # mound's top moves 8-12 mm over 0.4-1 s, measured with either time-step limit, so no fixed height),
    # and not above the highest particle there by more than a spacing (the surface is an iso-level
    # around the particles, within about half a spacing of the outer ones)
    assert verts[:, 0].min() < 0.003 and verts[:, 0].max() > 0.027
    centre = lambda p: (np.abs(p[:, 0] - 0.015) < 0.005) & (np.abs(p[:, 1] - 0.015) < 0.005)  # noqa: E731
    top = verts[centre(verts), 2].max()
    ply = (exp / "frame_00009.ply").read_bytes()
    head, body = ply.split(b"end_header\n", 1)
    cols = head.count(b"property float")
    x = np.frombuffer(body, "<f4").reshape(-1, cols)[:, :3]
    spacing = small_scene()["particles"]["spacing"]
    assert 0.006 - 0.5 * spacing < top < x[centre(x), 2].max() + spacing, (top, x[centre(x), 2].max())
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


def test_usd_export_reads_back_closed_with_the_magnets(tmp_path):
    # issue 12.4: one .usdc beside the video: the rendered surface (spikes included) as a
    # time-sampled mesh and the magnet as a time-sampled transform, in metres at the scene's rate;
    # read back with pxr
    from pxr import Usd, UsdGeom

    d = small_scene(particles={"spacing": 0.0015})
    d["magnets"][0]["strength"] = 1.0  # spikes over the magnet
    d["magnets"][0]["keyframes"] = [{"t": 0.0, "position": [0.015, 0.015, -0.006]},
                                    {"t": 0.25, "position": [0.018, 0.015, -0.006]}]
    f = tmp_path / "u.toml"
    f.write_text(to_toml(d))
    out = tmp_path / "u.mp4"
    r = cli("render", str(f), "--frames", "6", "--out", str(out), "--arch", "cpu", "--export", "usd,obj,ply")
    assert r.returncode == 0, r.stderr[-2000:]
    stage = Usd.Stage.Open(str(tmp_path / "u.usdc"))
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0 and UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    assert stage.GetTimeCodesPerSecond() == 24.0 and stage.GetEndTimeCode() == 5
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/ferro/fluid"))
    assert mesh.GetPointsAttr().GetTimeSamples() == [0, 1, 2, 3, 4, 5]
    p = np.array(mesh.GetPointsAttr().Get(5))
    tri = np.array(mesh.GetFaceVertexIndicesAttr().Get(5)).reshape(-1, 3)
    assert set(mesh.GetFaceVertexCountsAttr().Get(5)) == {3}
    # bounds against the particles of the same frame (the PLY): the box of the mesh holds 99 % of
    # their centres (a few spray particles near a wall are below the surface's level: measured
    # 1 mm thin at x = 0.4 mm, the mesh from 2.8 mm) and reaches no further than a spacing and a
    # half beyond them, but upwards, where the spikes stand (< 12 mm over the top particle)
    raw = (tmp_path / "u_export" / "frame_00005.ply").read_bytes()
    body = raw[raw.index(b"end_header\n") + len(b"end_header\n"):]
    x = np.frombuffer(body, "<f4").reshape(-1, 6)[:, :3]
    lo, hi = p.min(0), p.max(0)
    s = 0.0015
    assert np.all(lo >= 0.0) and np.all(hi <= 0.03 + 1e-7)
    assert np.mean(np.all((x >= lo - s) & (x <= hi + s), axis=1)) > 0.99
    assert np.all(lo >= x.min(0) - 1.5 * s) and np.all(hi[:2] <= x.max(0)[:2] + 1.5 * s)
    # upwards: above the bulk (99 % of the centres; a droplet of spray may fly higher than the
    # mesh, as one did at 17.1 mm over a 14.3 mm top on another CPU), within 12 mm of the highest
    assert np.quantile(x[:, 2], 0.99) < hi[2] < x.max(0)[2] + 0.012
    # the spikes are in it: it stands above the same frame's OBJ, the surface without spikes
    # (measured: 15.2 mm against 12.8)
    obj = (tmp_path / "u_export" / "surface_00005.obj").read_text().splitlines()
    top_plain = max(float(l.split()[3]) for l in obj if l.startswith("v "))
    assert hi[2] > top_plain + 0.0005
    # closed and consistently oriented: every edge is walked as often one way as the other (no
    # boundary); surface nets joins two sheets in one cell at a few spots, so a handful of edges
    # are shared by four triangles (measured 4 of 19,656 half-edges): those are allowed, rarely
    from collections import Counter

    e = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]).tolist()
    c = Counter(map(tuple, e))
    assert all(c[(b, a)] == k for (a, b), k in c.items())
    assert sum(k > 1 for k in c.values()) <= 0.002 * len(e)
    # outward: the signed volume is positive and near the fluid's (30 x 30 x 6 mm; spikes are zero-mean)
    vol = np.einsum("ij,ij->i", p[tri[:, 0]], np.cross(p[tri[:, 1]], p[tri[:, 2]])).sum() / 6.0
    assert vol == pytest.approx(0.03 * 0.03 * 0.006, rel=0.2)
    # the magnet: translate samples follow its keyframes (x 15 -> 18 mm over 0.25 s)
    xf = UsdGeom.Xformable(stage.GetPrimAtPath("/ferro/magnet_0"))
    ops = {op.GetOpName(): op for op in xf.GetOrderedXformOps()}
    t = ops["xformOp:translate"]
    assert t.GetTimeSamples() == [0, 1, 2, 3, 4, 5]
    assert t.Get(0)[0] == pytest.approx(0.015, abs=1e-9) and t.Get(5)[0] == pytest.approx(0.015 + 0.003 * (5 / 24) / 0.25, abs=1e-6)
    assert stage.GetPrimAtPath("/ferro/magnet_0").GetAttribute("ferro:strength").Get(3) == pytest.approx(1.0)
