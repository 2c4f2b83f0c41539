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


# ---- the choice of arch (issue 20): auto never takes a software Vulkan device -----------------------
LLVMPIPE = backend.VulkanDevice("llvmpipe (LLVM 15.0.6, 256 bits)", "cpu", "1.3.230")
RADEON = backend.VulkanDevice("AMD Radeon RX 7600", "discrete", "1.3.260")
IRIS = backend.VulkanDevice("Intel(R) Iris(R) Xe Graphics", "integrated", "1.3.255")


@pytest.mark.parametrize("devices, want", [
    ([], "cpu"),
    ([LLVMPIPE], "cpu"),              # software Vulkan: slower than the CPU backend, never auto
    ([LLVMPIPE, RADEON], "vulkan"),
    ([IRIS], "vulkan"),
])
def test_auto_prefers_a_hardware_vulkan_device_and_never_llvmpipe(monkeypatch, devices, want):
    monkeypatch.setattr(backend, "has_cuda_driver", lambda: False)
    monkeypatch.setattr(backend.sys, "platform", "linux")
    monkeypatch.setattr(backend, "vulkan_devices", lambda: list(devices))
    assert backend.auto_choice() == want


def test_auto_prefers_cuda_then_metal(monkeypatch):
    monkeypatch.setattr(backend, "vulkan_devices", lambda: [RADEON])
    monkeypatch.setattr(backend, "has_cuda_driver", lambda: True)
    assert backend.auto_choice() == "cuda"
    monkeypatch.setattr(backend, "has_cuda_driver", lambda: False)
    monkeypatch.setattr(backend.sys, "platform", "darwin")
    monkeypatch.setattr(backend.platform, "machine", lambda: "arm64")
    assert backend.auto_choice() == "metal"


def test_the_device_taichi_picks(monkeypatch):
    # Taichi 1.7's score: discrete over integrated over the rest; TI_VISIBLE_DEVICE overrides
    monkeypatch.delenv("TI_VISIBLE_DEVICE", raising=False)
    assert backend.taichi_vulkan_device([LLVMPIPE, IRIS, RADEON]) == RADEON
    assert backend.taichi_vulkan_device([LLVMPIPE, IRIS]) == IRIS
    monkeypatch.setenv("TI_VISIBLE_DEVICE", "0")
    assert backend.taichi_vulkan_device([LLVMPIPE, IRIS]) == LLVMPIPE
    assert backend.taichi_vulkan_device([]) is None


def test_the_loader_is_asked_without_taichi():
    # whatever this machine has: a list of devices with a name, a known kind and an API version
    devs = backend.vulkan_devices()
    for d in devs:
        assert d.name and d.kind in ("discrete", "integrated", "virtual", "cpu", "other")
        assert d.api.count(".") == 2 and d.api.split(".")[0] == "1"
    if (Path("/usr/share/vulkan/icd.d") / "lvp_icd.x86_64.json").exists():
        assert any(d.software for d in devs)  # lavapipe installed: seen as a software device


@pytest.mark.parametrize("arch, env, said", [
    ("metal", {}, "only on macOS"),
    ("vulkan", {"VK_ICD_FILENAMES": "/nonexistent/icd.json", "VK_DRIVER_FILES": "/nonexistent/icd.json"}, "found no device"),
])
def test_cli_refuses_an_arch_the_machine_can_not_give(tmp_path, arch, env, said):
    import os

    if arch == "metal" and sys.platform == "darwin":
        pytest.skip("this is a Mac")
    r = subprocess.run([sys.executable, "-m", "ferro_art.cli", "render", str(ROOT / "presets" / "test_small.toml"),
                        "--frames", "1", "--out", str(tmp_path / "x.mp4"), "--arch", arch],
                       capture_output=True, text=True, timeout=120, cwd=tmp_path, env={**os.environ, **env})
    assert r.returncode == 2, r.stderr[-2000:]
    assert said in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "x.mp4").exists()


@pytest.mark.skipif(not backend.vulkan_devices(), reason="no Vulkan device here (Debian: apt-get install mesa-vulkan-drivers)")
def test_cli_runs_on_vulkan_and_says_so(tmp_path):
    r = subprocess.run([sys.executable, "-m", "ferro_art.cli", "simulate", str(ROOT / "presets" / "test_small.toml"),
                        "--seconds", "0.02", "--fps", "50", "--out", str(tmp_path / "f"), "--arch", "vulkan"],
                       capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "Taichi arch vulkan (" in r.stderr and "simulate on vulkan" in r.stderr
    assert len(list((tmp_path / "f").glob("*.npz"))) >= 2
