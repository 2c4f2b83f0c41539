"""Cached frames on Ray workers (run/cluster.py) and sweeps (run/sweep.py).

A local Ray of 2 CPUs is started by the code under test and shut down after each use. The frames
from the workers must equal the single-process render's bit for bit, also when a worker is killed
mid-render (its frames are rendered again by a replacement)."""
import csv
import os
import signal
import sys

import imageio.v3 as iio
import numpy as np
import pytest

from conftest import CLIP_FRAMES
from ferro_art.cli import main
from ferro_art.io.sinks import probe
from ferro_art.run.cache import open_sink, read_manifest

ray = pytest.importorskip("ray", reason='the cluster extra: pip install "ferro-art[cluster]"')


def test_workers_render_the_same_frames_and_a_killed_worker_is_replaced(cached_clip, tmp_path):
    from ferro_art.run.cluster import render_from_cache_ray

    _, cache, ref = cached_clip
    killed = []

    def on_start(pool):
        # every batch is handed out and none can be back yet (the workers compile their kernels
        # first): worker 0 dies holding two batches, frames 0-1 and 4-5
        pid = pool.pids()[0]
        os.kill(pid, signal.SIGKILL)
        killed.append(pool)

    out = tmp_path / "ray.mp4"
    n = render_from_cache_ray(cache, out, 2, progress=False, on_start=on_start, batch=2)
    assert n == CLIP_FRAMES and killed
    pool = killed[0]
    assert pool.restarts == 1 and pool.rerun_frames == 4, (pool.restarts, pool.rerun_frames)
    assert not ray.is_initialized()  # the local Ray started for the render is shut down
    # the reference: the single-process render's frames (PNG) through the same sink, track included
    m = read_manifest(cache)
    ref_mp4 = tmp_path / "ref.mp4"
    write, close, _ = open_sink(ref_mp4, 96, 64, m["fps"], CLIP_FRAMES, m)
    for k in range(CLIP_FRAMES):
        write(iio.imread(ref / f"frame_{k:05d}.png"))
    close()
    got, want = _decoded(out), _decoded(ref_mp4)
    assert len(got) == len(want) == CLIP_FRAMES
    for k, (a, b) in enumerate(zip(got, want)):
        # the same input frames in the same order give the same decoded pixels (x264 is
        # deterministic); a frame out of order or from another state would not
        assert np.array_equal(a, b), f"frame {k}: {(a != b).sum()} values differ"
    info = probe(str(out))
    assert info["audio"], info  # the track is muxed in, cut to the clip
    assert abs(info["duration"] - CLIP_FRAMES / m["fps"]) < 0.12, info["duration"]


def _decoded(path):
    import imageio_ffmpeg

    gen = imageio_ffmpeg.read_frames(str(path))
    meta = next(gen)
    w, h = meta["size"]
    return [np.frombuffer(f, np.uint8).reshape(h, w, 3) for f in gen]

def test_workers_without_ray_exit_2_with_the_install_line(cached_clip, monkeypatch, capsys, tmp_path):
    preset, cache, _ = cached_clip
    monkeypatch.setitem(sys.modules, "ray", None)  # as on a machine without the extra: import fails
    assert main(["render", "--from-cache", str(cache), "--workers", "2", "--out", str(tmp_path / "x")]) == 2
    assert 'pip install "ferro-art[cluster]"' in capsys.readouterr().err
    assert main(["sweep", str(preset), "--set", "magnets[0].strength=0.3,0.5", "--workers", "2"]) == 2
    assert not (tmp_path / "x").exists()


def test_sweep_on_workers_names_each_output_and_writes_the_summary(cached_clip, tmp_path):
    preset, _, _ = cached_clip
    out = tmp_path / "sweep"
    rc = main(["sweep", str(preset), "--set", "magnets[0].strength=0.2,0.9", "--set", "render.exposure=1.0",
               "--frames", "2", "--size", "64x48", "--arch", "cpu", "--workers", "2", "--out", str(out)])
    assert rc == 0
    rows = list(csv.DictReader((out / "summary.csv").open()))
    assert [r["magnets[0].strength"] for r in rows] == ["0.2", "0.9"]
    import imageio_ffmpeg

    for r in rows:
        assert r["status"] == "ok" and r["frames"] == "2" and float(r["wall_s"]) > 0, r
        assert os.path.basename(r["output"]) == f"strength={r['magnets[0].strength']}_exposure=1.0.mp4"
        assert imageio_ffmpeg.count_frames_and_secs(r["output"])[0] == 2
    assert "| magnets[0].strength |" in (out / "summary.md").read_text()


def test_sweep_refuses_a_bad_key_before_running_anything(cached_clip, tmp_path, capsys):
    preset, _, _ = cached_clip
    out = tmp_path / "s"
    assert main(["sweep", str(preset), "--set", "magnets[0].strenght=1,2", "--out", str(out)]) == 2
    assert "did you mean 'strength'" in capsys.readouterr().err
    assert main(["sweep", str(preset), "--set", "magnets[3].strength=1", "--out", str(out)]) == 2
    assert "out of range" in capsys.readouterr().err
    assert not out.exists()


def test_stability_report_runs_its_cases_on_workers(tmp_path, capsys):
    # the reports' many runs go through the sweeps' path (run.cluster.map_jobs): each case a Ray
    # job in a fresh process, the table in name order as from the sequential run
    # (tests/test_stability.py runs the same two cases in this process)
    import argparse
    import shutil
    from pathlib import Path

    from ferro_art.report import stability

    stress = Path(__file__).resolve().parents[1] / "presets" / "stress"
    d = tmp_path / "cases"
    d.mkdir()
    for name in ("one_particle", "max_dt_x1000_refused"):
        shutil.copy(stress / f"{name}.toml", d)
    ns = argparse.Namespace(preset_dir=str(d), out=str(tmp_path / "out"), steps=5, quick=False, arch="cpu",
                            workers=2, ray_address=None)
    assert stability.run(ns) == 0
    rows = list(csv.DictReader(open(tmp_path / "out" / "stability.csv")))
    assert [(r["case"], r["status"], r["steps"]) for r in rows] == [
        ("max_dt_x1000_refused", "refused", "0"), ("one_particle", "ok", "5")]
    assert not ray.is_initialized()  # the local Ray started for the report is shut down
    ns.workers = 0
    assert stability.run(ns) == 2
    assert "--workers must be at least 1" in capsys.readouterr().err
