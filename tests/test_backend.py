"""Arch requests are kept: a request that can not be met is an error, never a silent CPU run."""
import ctypes.util
import subprocess
import sys
from pathlib import Path

import pytest

from ferro_art.engine import backend

ROOT = Path(__file__).resolve().parents[1]


def test_cuda_after_a_cpu_init_raises():
    assert backend.init("cpu") == "cpu"  # the session's Taichi (conftest)
    with pytest.raises(backend.BackendError, match="already runs on 'cpu'"):
        backend.init("cuda")
    from ferro_art.engine.simulation import Simulation

    with pytest.raises(backend.BackendError):
        Simulation(ROOT / "presets" / "test_small.toml", arch="cuda")
    assert backend.init("auto") == "cpu" and backend.init("cpu") == "cpu"


@pytest.mark.skipif(ctypes.util.find_library("cuda") is not None, reason="this machine has a CUDA driver")
@pytest.mark.parametrize("cmd", [["render", "--frames", "1", "--out", "{tmp}/x.mp4"], ["live", "--frames", "1", "--show", "{preset}"]])
def test_cli_arch_cuda_without_cuda_exits_2(tmp_path, cmd):
    preset = str(ROOT / "presets" / "test_small.toml")
    cmd = [c.replace("{tmp}", str(tmp_path)).replace("{preset}", preset) for c in cmd]
    r = subprocess.run([sys.executable, "-m", "ferro_art.cli", cmd[0], str(ROOT / "presets" / "test_small.toml"),
                        *cmd[1:], "--arch", "cuda"], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 2, r.stderr[-2000:]
    assert "no CUDA driver" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "x.mp4").exists()
