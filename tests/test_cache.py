"""Frame cache (run/cache.py): frames identical to the single-process render, an interrupted
simulate resumes to the same bits, a cache of another preset is refused (exit 2)."""
import json

import imageio.v3 as iio
import numpy as np
import pytest

from conftest import CLIP_FPS, CLIP_FRAMES
from ferro_art.cli import main
from ferro_art.run.cache import (CachedFrameRenderer, frame_path, npz_load, read_manifest, render_from_cache,
                                 simulate_to_cache)
from ferro_art.scene import load_preset
from ferro_art.scene.paper import to_toml


def _png(folder, k):
    return iio.imread(folder / f"frame_{k:05d}.png")


def test_cached_frames_equal_the_single_process_render(cached_clip, tmp_path):
    preset, cache, ref = cached_clip
    m = read_manifest(cache)
    assert m["frames_complete"] == CLIP_FRAMES and m["fps"] == CLIP_FPS and len(m["preset_hash"]) == 64
    out = tmp_path / "from_cache"
    assert render_from_cache(cache, out, progress=False) == CLIP_FRAMES
    frames = [_png(out, k) for k in range(CLIP_FRAMES)]
    for k, img in enumerate(frames):
        # bit for bit: the surface build and the spike deposit use integer atomics and the march
        # has none, so the single-process render itself is deterministic (test_render.py)
        assert np.array_equal(img, _png(ref, k)), f"frame {k}: {(img != _png(ref, k)).sum()} values differ"
    # the clip is not trivially constant: the fluid moves and the spikes grow with the track
    assert not np.array_equal(frames[0], frames[-1])
    heights = [float(npz_load(frame_path(cache, k).read_bytes())["spike.max_height"]) for k in range(CLIP_FRAMES)]
    assert heights[0] < heights[-1] and heights[-1] > 0.0, heights
    # the audio envelope is in the cached magnet states: the strength changes over the clip
    strengths = [json.loads(str(npz_load(frame_path(cache, k).read_bytes())["magnets"]))[0]["strength"]
                 for k in range(CLIP_FRAMES)]
    assert len(set(strengths)) > 2, strengths


def test_the_stored_spike_state_is_what_makes_the_frame(cached_clip):
    # honest check of the comparison above: the last frame drawn with the first frame's spike state
    # (what a renderer without the history would draw) is a different picture
    _, cache, ref = cached_clip
    m = read_manifest(cache)
    w = CachedFrameRenderer(m)
    last = npz_load(frame_path(cache, CLIP_FRAMES - 1).read_bytes())
    first = npz_load(frame_path(cache, 0).read_bytes())
    assert np.array_equal(w.render_arrays(last), _png(ref, CLIP_FRAMES - 1))
    mixed = dict(last, **{k: v for k, v in first.items() if k.startswith("spike.")})
    assert not np.array_equal(w.render_arrays(mixed), _png(ref, CLIP_FRAMES - 1))


def _krylov_scene(tmp_path, method="krylov"):
    d = {
        "version": 1,
        "container": {"size": [0.03, 0.03, 0.03]},
        "fluid": [{"min": [0, 0, 0], "max": [0.03, 0.03, 0.006]}],
        "particles": {"spacing": 0.003},
        "magnets": [{"type": "dipole", "position": [0.015, 0.015, -0.006], "strength": 0.6}],
        # the all-pairs solve every 3rd step, warm-started: the snapshot must carry the solver's state
        "magnetization": {"method": method, "every": 3},
        "spikes": {"time_constant": 0.05},
        "render": {"width": 96, "height": 64, "fps": 24.0, "grid": 32},
    }
    f = tmp_path / "k.toml"
    f.write_text(to_toml(d))
    return f


def test_interrupted_simulate_resumes_to_the_same_bits(tmp_path):
    f = _krylov_scene(tmp_path)
    scene = load_preset(f)
    n = 5
    whole = tmp_path / "whole"
    simulate_to_cache(scene, f, whole, n, 24.0, arch="cpu", progress=False, health=False)

    class Stop(Exception):
        pass

    def stop(k):
        if k == 1:
            raise Stop

    cut = tmp_path / "cut"
    with pytest.raises(Stop):
        simulate_to_cache(scene, f, cut, n, 24.0, arch="cpu", progress=False, health=False, on_frame=stop)
    assert read_manifest(cut)["frames_complete"] == 2
    assert not any(p.name.endswith(".part") for p in (cut / "frames").iterdir())
    m = simulate_to_cache(scene, f, cut, n, 24.0, arch="cpu", progress=False, health=False)  # resumes at frame 2
    assert m["frames_complete"] == n
    for k in range(n):
        a, b = np.load(frame_path(whole, k)), np.load(frame_path(cut, k))
        assert a.files == b.files
        for name in a.files:  # positions, H, magnets, spike state, time: all of it
            assert np.array_equal(a[name], b[name], equal_nan=a[name].dtype.kind == "f"), (k, name)
    assert sorted(p.name for p in (cut / "snapshots").iterdir()) == [f"snap_{n - 1:05d}.npz"]


def test_cli_refuses_a_cache_of_another_preset(cached_clip, tmp_path, capsys):
    preset, cache, _ = cached_clip
    other = tmp_path / "other.toml"
    other.write_text(preset.read_text().replace("strength = 0.3", "strength = 0.4"))
    assert other.read_text() != preset.read_text()
    # simulate into it: refused (exit 2), nothing of the cache touched
    before = {p.name: p.stat().st_mtime_ns for p in (cache / "frames").iterdir()}
    assert main(["simulate", str(other), "--cache", str(cache), "--frames", "2", "--arch", "cpu"]) == 2
    assert "--force" in capsys.readouterr().err
    assert {p.name: p.stat().st_mtime_ns for p in (cache / "frames").iterdir()} == before
    # render it with the other preset named: refused; more frames than it holds: refused
    assert main(["render", str(other), "--from-cache", str(cache), "--out", str(tmp_path / "x")]) == 2
    assert "not the preset" in capsys.readouterr().err
    assert main(["render", "--from-cache", str(cache), "--frames", "99", "--out", str(tmp_path / "x")]) == 2
    assert "holds 8 complete frames" in capsys.readouterr().err
    assert main(["render", "--from-cache", str(tmp_path), "--out", str(tmp_path / "x")]) == 2
    assert "not a frame cache" in capsys.readouterr().err


def test_cli_force_overwrites_and_render_from_cache_writes_the_mp4(tmp_path, capsys):
    f = _krylov_scene(tmp_path, method="external")  # the applied field only: the cheapest magnetics
    cache = tmp_path / "c"
    assert main(["simulate", str(f), "--cache", str(cache), "--frames", "2", "--arch", "cpu"]) == 0
    h1 = read_manifest(cache)["preset_hash"]
    f.write_text(f.read_text().replace("strength = 0.6", "strength = 0.5"))
    assert main(["simulate", str(f), "--cache", str(cache), "--frames", "2", "--arch", "cpu"]) == 2
    assert main(["simulate", str(f), "--cache", str(cache), "--frames", "2", "--arch", "cpu", "--force"]) == 0
    m = read_manifest(cache)
    assert m["preset_hash"] != h1 and m["frames_complete"] == 2
    out = tmp_path / "o.mp4"
    assert main(["render", str(f), "--from-cache", str(cache), "--out", str(out), "--size", "64x48", "--arch", "cpu"]) == 0
    import imageio_ffmpeg

    assert imageio_ffmpeg.count_frames_and_secs(str(out))[0] == 2
