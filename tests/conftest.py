"""Session-wide test set-up: the Taichi arch, and skips for machines without imageio-ffmpeg.

``--arch cpu|cuda`` (default: ``$FERRO_ART_TEST_ARCH``, else ``cpu``) picks the arch that Taichi is
initialised with, once, for the whole session. Taichi runs one arch per process, so under
``--arch cuda`` an explicit ``arch="cpu"`` written in a test (``Simulation(..., arch="cpu")``,
``Pipeline(..., arch="cpu")``) is taken as "the session's arch" and runs on CUDA too; tests that
check a CPU session itself are skipped there (``CPU_SESSION_ONLY``). Subprocesses that a test starts
with ``--arch cpu`` still run on the CPU.

Without ``imageio_ffmpeg`` (a GPU machine that got no wheel for it), every test of a module whose
source mentions ``ffmpeg`` is skipped with a reason, instead of failing or erroring at import.
"""
import importlib.util
import os
from pathlib import Path

import pytest

ARCH_ENV = "FERRO_ART_TEST_ARCH"
ARCH_CHOICES = ("cpu", "cuda", "vulkan", "metal")

# node ids (relative to the repository root) that only make sense when the session runs on the CPU
CPU_SESSION_ONLY = {
    "tests/test_backend.py::test_cuda_after_a_cpu_init_raises": "asserts that the session's Taichi runs on the CPU",
}

HAVE_FFMPEG = importlib.util.find_spec("imageio_ffmpeg") is not None
NO_FFMPEG_REASON = ("imageio-ffmpeg is not installed (its module mentions ffmpeg); "
                    "`pip install imageio-ffmpeg` to run it")


def pytest_addoption(parser):
    parser.addoption("--arch", choices=ARCH_CHOICES, default=None,
                     help=f"Taichi arch of the whole session (default: ${ARCH_ENV}, else cpu)")


def session_arch(config) -> str:
    arch = config.getoption("--arch") or os.environ.get(ARCH_ENV) or "cpu"
    if arch not in ARCH_CHOICES:
        raise pytest.UsageError(f"{ARCH_ENV}={arch!r}: must be one of {ARCH_CHOICES}")
    return arch


def pytest_configure(config):
    arch = session_arch(config)
    os.environ[ARCH_ENV] = arch  # subprocesses and later readers see the same choice
    config.addinivalue_line("markers", "cpu_session_only: needs a session whose Taichi runs on the CPU")
    config.addinivalue_line("markers", "gpu: small scenes that also run on a GPU backend: the CI's --arch vulkan "
                                       "subset (`pytest --arch vulkan -m gpu`; tests/README.md)")


def pytest_report_header(config):
    return f"ferro-art test arch: {session_arch(config)}; imageio-ffmpeg: {'yes' if HAVE_FFMPEG else 'missing'}"


def _mentions_ffmpeg(path) -> bool:
    try:
        return "ffmpeg" in Path(path).read_text(encoding="utf-8", errors="replace").lower()
    except OSError:
        return False


@pytest.hookimpl(tryfirst=True)
def pytest_make_collect_report(collector):
    """A module that needs ffmpeg, on a machine without it, is reported skipped rather than
    imported (several import imageio_ffmpeg at the top, which would be a collection error)."""
    if HAVE_FFMPEG or not isinstance(collector, pytest.Module) or not _mentions_ffmpeg(collector.path):
        return None
    return pytest.CollectReport(collector.nodeid, "skipped", (str(collector.path), 0, f"Skipped: {NO_FFMPEG_REASON}"), [])


def pytest_collection_modifyitems(config, items):
    arch = session_arch(config)
    for item in items:
        nodeid = item.nodeid.split("[", 1)[0]
        if arch != "cpu" and nodeid in CPU_SESSION_ONLY:
            item.add_marker(pytest.mark.skip(reason=f"on --arch {arch}: {CPU_SESSION_ONLY[nodeid]}"))
        if not HAVE_FFMPEG and _mentions_ffmpeg(item.path):  # belt and braces: the module was collected anyway
            item.add_marker(pytest.mark.skip(reason=NO_FFMPEG_REASON))


@pytest.fixture(scope="session", autouse=True)
def taichi_cpu(request):
    """Taichi initialised once for the whole session on ``--arch`` / ``$FERRO_ART_TEST_ARCH`` (default cpu).

    The name stays for the tests that ask for it; its value is the arch in use.
    """
    from ferro_art.engine import backend

    arch = backend.init(session_arch(request.config))
    if arch == "cpu":
        yield arch
        return
    # one arch per process: a test's literal arch="cpu" means the session's arch
    real_init = backend.init

    def init(a="auto", **kw):
        return real_init(arch if a == "cpu" else a, **kw)

    mp = pytest.MonkeyPatch()
    mp.setattr(backend, "init", init)
    try:
        yield arch
    finally:
        mp.undo()


# ---- a small cached clip (tests/test_cache.py, tests/test_cluster.py) --------------------------------
CLIP_FRAMES, CLIP_FPS = 8, 24.0


def pool_over_dipole(**sections) -> dict:
    """A 6 mm pool of six hundred particles (3 mm apart) in a 3 cm box over a point dipole: the
    small magnet scene of several tests; ``sections`` add or replace top-level sections."""
    return {
        "version": 1,
        "container": {"size": [0.03, 0.03, 0.03]},
        "fluid": [{"min": [0, 0, 0], "max": [0.03, 0.03, 0.006]}],
        "particles": {"spacing": 0.003},
        "magnets": [{"type": "dipole", "position": [0.015, 0.015, -0.006], "strength": 0.3}],
        **sections,
    }


def clip_scene_dict(audio_file):
    """Six hundred particles over a dipole whose strength follows a pulsed tone (audio-reactive, so
    the cached magnet states carry the track), spikes on within the clip (fast time constant)."""
    return pool_over_dipole(**{
        "magnetization": {"method": "external"},
        "spikes": {"time_constant": 0.05},
        "render": {"width": 96, "height": 64, "fps": CLIP_FPS, "grid": 32},
        "inputs": {"audio": {"file": str(audio_file), "feature": "envelope", "magnet": 0, "target": "strength",
                             "min": 0.3, "max": 1.0}},
    })


def write_tone(path, seconds=1.0, rate=22050):
    """A 220 Hz tone pulsed on and off every 0.125 s (16-bit mono WAV)."""
    import wave

    import numpy as np

    t = np.arange(int(rate * seconds)) / rate
    tone = (0.5 * np.sin(2 * np.pi * 220 * t) * (t % 0.25 < 0.125)).astype(np.float32)
    with wave.open(str(path), "wb") as w:
        w.setnchannels(1), w.setsampwidth(2), w.setframerate(rate)
        w.writeframes((tone * 32767).astype("<i2").tobytes())


@pytest.fixture(scope="session")
def cached_clip(tmp_path_factory, taichi_cpu):
    """(preset path, cache dir, reference PNG folder): the clip simulated into a frame cache, and the
    same clip rendered by the single-process `render` (run/offline.render_to_video) to PNGs."""
    from ferro_art.run.cache import simulate_to_cache
    from ferro_art.run.offline import render_to_video
    from ferro_art.scene import load_preset
    from ferro_art.scene.paper import to_toml

    d = tmp_path_factory.mktemp("clip")
    write_tone(d / "tone.wav")
    preset = d / "clip.toml"
    preset.write_text(to_toml(clip_scene_dict(d / "tone.wav")))
    scene = load_preset(preset)
    ref = d / "reference"
    render_to_video(scene, str(ref), CLIP_FRAMES, CLIP_FPS, arch="cpu", progress=False, health=False)
    cache = d / "cache"
    simulate_to_cache(scene, preset, cache, CLIP_FRAMES, CLIP_FPS, arch="cpu", progress=False, health=False)
    return preset, cache, ref


def pytest_terminal_summary(terminalreporter):
    """How often a Simulation or Renderer took a gone one's fields instead of compiling anew
    (ferro_art/engine/pool.py): the suite's time is mostly Taichi compiling."""
    import sys

    pool = sys.modules.get("ferro_art.engine.pool")
    if pool is not None:
        terminalreporter.write_line(f"ferro-art core pool: {pool.STATS['built']} cores built, "
                                    f"{pool.STATS['reused']} reused (in this process)")
