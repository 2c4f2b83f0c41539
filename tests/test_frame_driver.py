"""The one frame driver (run/frames.py) and what a reset does to the music.

* ``simulate --out`` of an audio-driven preset writes the positions ``render`` drew, bit for bit
  (both go through FrameDriver: the same track, the same steps); the track matters, so a
  simulation that ignores it (what ``simulate --out`` did before) gives other positions.
* A reset restarts the music: offline (FrameDriver.reset) the clip after it is the clip from
  the start, bit for bit, the track read from 0 again; live file playback reads the track at 0
  in the first frame after /ferro/reset. The track is pulsed: its envelope differs at 0 and later.

Two runs compared bit for bit are runs in this process, on this machine.
"""
import time
import wave

import numpy as np
import pytest

from conftest import clip_scene_dict, write_tone
from ferro_art.scene import load_preset
from ferro_art.scene.paper import to_toml

FPS = 24.0
FRAMES = 6


def _preset(tmp_path, audio=True, **changes):
    write_tone(tmp_path / "tone.wav")
    d = clip_scene_dict(tmp_path / "tone.wav")
    if not audio:
        del d["inputs"]
    d.update(changes)
    f = tmp_path / ("clip.toml" if audio else "still.toml")
    f.write_text(to_toml(d))
    return f


def test_simulate_out_writes_the_positions_render_drew(tmp_path):
    from ferro_art.cli import main

    preset = _preset(tmp_path)
    # render: PNGs, the particles of every frame exported as PLY (pipe.sim positions, velocities)
    assert main(["render", str(preset), "--frames", str(FRAMES), "--out", str(tmp_path / "r"),
                 "--export", "ply", "--arch", "cpu"]) == 0
    # simulate --out: frames 0..N at the same times, N = seconds * fps
    assert main(["simulate", str(preset), "--seconds", str((FRAMES - 1) / FPS), "--fps", str(FPS),
                 "--out", str(tmp_path / "s"), "--format", "ply", "--arch", "cpu"]) == 0
    rendered = [(tmp_path / "r" / "export" / f"frame_{k:05d}.ply").read_bytes() for k in range(FRAMES)]
    simulated = [(tmp_path / "s" / f"frame_{k:05d}.ply").read_bytes() for k in range(FRAMES)]
    assert len(list((tmp_path / "s").glob("frame_*.ply"))) == FRAMES
    for k in range(FRAMES):
        assert simulated[k] == rendered[k], f"frame {k}: simulate --out differs from what render drew"
    assert rendered[0] != rendered[-1]  # the fluid moved

    # honest check: the track drives the magnet, so ignoring it (the old simulate --out) would fail
    # the comparison above; the same preset without [inputs.audio] (strength 0.3, the track's min)
    silent = _preset(tmp_path, audio=False)
    assert main(["simulate", str(silent), "--seconds", str((FRAMES - 1) / FPS), "--fps", str(FPS),
                 "--out", str(tmp_path / "q"), "--format", "ply", "--arch", "cpu"]) == 0
    assert (tmp_path / "q" / "frame_00000.ply").read_bytes() == rendered[0]  # the same start
    assert (tmp_path / "q" / f"frame_{FRAMES - 1:05d}.ply").read_bytes() != rendered[-1]


def _record(pipe, out):
    def consume(k, img, info):
        sim = pipe.sim
        out.append(dict(k=k, time=sim.time, strength=sim.magnet_states()[0].strength, x=sim.positions().copy(),
                        spikes={n: np.array(v, copy=True) for n, v in pipe.renderer.spike_grid.get_state().items()}))
    return consume


def test_offline_reset_restarts_the_track_and_the_clip(tmp_path):
    from ferro_art.run.frames import FrameDriver
    from ferro_art.run.pipeline import Pipeline

    scene = load_preset(_preset(tmp_path))
    pipe = Pipeline(scene, arch="cpu", render="state", fps=FPS)  # the spike state without a march
    drv = FrameDriver(pipe, FPS)
    assert drv.track is not None
    first, again = [], []
    assert drv.run(FRAMES, _record(pipe, first)) == FRAMES
    s = [f["strength"] for f in first]
    # the envelope differs at 0 and later: silence at frame 0 (min 0.3), the pulse after it
    assert s[0] == pytest.approx(0.3) and max(s) > 0.8, s
    assert s[-1] != s[0]
    drv.reset()
    assert pipe.sim.time == 0.0 and drv.next_frame == 0
    drv.run(FRAMES, _record(pipe, again))
    for a, b in zip(first, again):
        assert a["k"] == b["k"] and a["time"] == b["time"]
        assert a["strength"] == b["strength"], (a["k"], a["strength"], b["strength"])  # the track from 0
        assert np.array_equal(a["x"], b["x"]), f"frame {a['k']}: positions differ after the reset"
        for n in a["spikes"]:
            assert np.array_equal(a["spikes"][n], b["spikes"][n], equal_nan=True), (a["k"], n)
    # and going on without a reset continues the track (frame FRAMES), not from 0
    more = []
    drv.run(FRAMES + 1, _record(pipe, more))
    assert [f["k"] for f in more] == [FRAMES]
    assert more[0]["strength"] == pytest.approx(drv.track.value_at_frame(FRAMES))


def test_live_file_playback_reset_reads_the_track_from_0(tmp_path):
    """Live, wall clock: a loud tone from the start; the envelope reads 0 at t = 0 (the magnet at
    its min) and about 1 a few frames later (near its max); /ferro/reset puts it back at min."""
    from ferro_art.run.live import LiveLoop

    rate = 22050
    t = np.arange(int(rate * 3.0)) / rate
    with wave.open(str(tmp_path / "loud.wav"), "wb") as w:
        w.setnchannels(1), w.setsampwidth(2), w.setframerate(rate)
        w.writeframes((0.5 * np.sin(2 * np.pi * 220 * t) * 32767).astype("<i2").tobytes())
    d = clip_scene_dict(tmp_path / "loud.wav")
    d["render"].update(width=64, height=48, grid=16, aa=False)
    d["spikes"] = {"enabled": False}
    (tmp_path / "live.toml").write_text(to_toml(d))
    lo, hi = d["inputs"]["audio"]["min"], d["inputs"]["audio"]["max"]
    lp = LiveLoop(tmp_path / "live.toml", arch="cpu", fps=20.0, frames=0)
    try:
        def frames(n):
            got = []
            for _ in range(n):
                lp.max_frames = lp.frame + 1
                lp.run()
                got.append((lp.clock_time, lp.pipe.sim.overrides[0]["strength"]))
            return got

        got = frames(4)
        assert got[0] == (0.0, pytest.approx(lo))
        t0 = time.monotonic()
        while lp.clock_time < 0.3 and time.monotonic() - t0 < 30:
            got = frames(1)
        assert got[-1][0] >= 0.3 and got[-1][1] > lo + 0.8 * (hi - lo), got
        lp.controls.request_reset()
        got = frames(1)
        assert got[0] == (0.0, pytest.approx(lo)), got  # the track from 0: silence, the magnet at min
    finally:
        lp.close()
