"""Only what the scene needs: `simulate` never builds the renderer; no magnets -> no magnetics;
no input sections -> no OSC server and no audio decoder (see also test_live.py).

The time cost (a scene without magnets steps within 5 % of plain SPH) is measured by
benchmarks/bench_pruning.py, not timed here; this file checks the structure that makes it so:
the magnetics, spike and render modules are never imported, so none of their kernels compile.
"""
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

PROBE = """
import sys
from ferro_art.cli import main
rc = main(["simulate", sys.argv[1], "--seconds", "0.02", "--fps", "50", "--out", sys.argv[2], "--arch", "cpu"])
mods = sorted(m for m in sys.modules if m.startswith(("ferro_art.render", "ferro_art.spikes", "ferro_art.io",
                                                       "ferro_art.engine.magnet", "ferro_art.engine.kelvin", "cv2")))
print("RC", rc, "MODS", mods)
"""


def run_probe(preset, tmp_path):
    r = subprocess.run([sys.executable, "-c", PROBE, str(preset), str(tmp_path / "f")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    return r.stdout


def test_headless_simulate_never_initialises_the_renderer(tmp_path):
    out = run_probe(ROOT / "presets" / "live.toml", tmp_path)  # a scene WITH a magnet and a [render] section
    assert "RC 0" in out
    mods = out.split("MODS", 1)[1]
    assert "ferro_art.render" not in mods and "ferro_art.spikes" not in mods and "cv2" not in mods, out
    assert "ferro_art.engine.magnet" in mods  # ...while the magnetics it needs do run
    assert len(list((tmp_path / "f").glob("frame_*.npz"))) == 2


def test_scene_without_magnets_runs_no_magnetics(tmp_path):
    out = run_probe(ROOT / "presets" / "test_small.toml", tmp_path)
    assert "RC 0" in out and "MODS []" in out, out
