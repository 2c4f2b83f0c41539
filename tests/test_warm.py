"""`ferro-art warm`: the show a `live` command prepares, compiled ahead into Taichi's kernel cache.

The property that matters to a performer: after `warm PRESET` (same options), `live PRESET`
compiles nothing: every kernel it launches, at its preparation and in its frames, is a cache hit.
Taichi writes one file per kernel it compiles into the cache folder, so the folder's listing is
the witness (an independent one: it is Taichi's, not ferro-art's, bookkeeping)."""
import os
import subprocess
import sys
from pathlib import Path

from conftest import pool_over_dipole

from ferro_art.scene.paper import to_toml

ROOT = Path(__file__).resolve().parents[1]


def tiny_scene() -> dict:
    """The small pool over a dipole, the all-pairs solve (the default) and spikes on: every stage compiles."""
    return pool_over_dipole(render={"width": 64, "height": 48, "fps": 15.0, "grid": 24})


def cache_files(folder: Path) -> set:
    return {p.name for p in folder.rglob("*") if p.is_file() and p.suffix == ".tic"}


def run_cli(*args, env):
    return subprocess.run([sys.executable, "-m", "ferro_art.cli", *args], capture_output=True, text=True,
                          timeout=600, env=env, cwd=ROOT)


def test_live_after_warm_compiles_nothing(tmp_path):
    preset = tmp_path / "tiny.toml"
    preset.write_text(to_toml(tiny_scene()))
    cache = tmp_path / "kernel-cache"
    env = dict(os.environ, TI_OFFLINE_CACHE_FILE_PATH=str(cache))
    show = ("--show", str(preset), "--arch", "cpu")

    w = run_cli("warm", str(preset), *show, env=env)
    assert w.returncode == 0, w.stderr[-3000:]
    assert str(cache) in w.stderr  # it says where the cache lives
    warmed = cache_files(cache)
    assert len(warmed) > 20, f"warm compiled only {len(warmed)} kernels into {cache}"

    lv = run_cli("live", str(preset), *show, "--frames", "20", env=env)
    assert lv.returncode == 0, lv.stderr[-3000:]
    new = cache_files(cache) - warmed
    assert not new, f"live compiled {len(new)} kernel(s) that warm had not: the show's path compiles"
