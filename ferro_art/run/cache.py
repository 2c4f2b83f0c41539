"""Frame cache: simulate once, render the frames later, in any order, on any number of machines.

``simulate_to_cache`` runs exactly the frames of ``render`` (run/frames.FrameDriver, as
run/offline.render_to_video does: the same input, the track included, the same steps) but,
instead of ray marching, writes per frame what the ray marcher needs: particle positions, H at
the particles, the magnets' states, the renderer's spike state after that frame's update
(SpikeGrid.get_state) and the camera target. The
spike state has to be kept because the renderer integrates it frame after frame (growth and decay
with dt); with it stored, frame k is rendered from its own file alone (``CachedFrameRenderer``):
the surface built from the positions, the spike state restored, the same march. The frames are
the single-process render's, bit for bit (tests/test_cache.py).

Layout of a cache directory (docs/cache.md has the field list):

    manifest.json            format, version, preset hash, fps, frames_complete, scene, ...
    frames/frame_00000.npz   one per output frame (numpy .npz, uncompressed)
    snapshots/snap_00000.npz the full simulation state after the last complete frame

Every file is written to a temporary name and renamed into place, in the order frame, snapshot,
manifest: a frame counts only once the manifest says so, and an interrupted run resumes from the
snapshot of the last complete frame (the steps after it are simulated again, to the same bits).
"""
import hashlib
import io
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from .. import __version__
from ..progress import Progress

FORMAT = "ferro-art-frame-cache"
VERSION = 1


class CacheError(ValueError):
    """A cache directory that can not be used as asked (exit code 2); the message says why."""


# ---- atomic files ------------------------------------------------------------------------------
def _atomic_write(path: Path, data: bytes) -> None:
    # a temporary name in the same folder, then a rename: readers see the old file or the whole new one
    tmp = path.with_name(path.name + ".part")
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def npz_bytes(arrays: dict) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)  # uncompressed: positions do not compress, and reading stays ~1 ms
    return buf.getvalue()


def npz_load(data: bytes) -> dict:
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, tuple):
        return list(o)
    raise TypeError(f"not JSON: {type(o).__name__}")


# ---- the manifest ---------------------------------------------------------------------------------
def preset_hash(preset_path, fps: float, arch: str, scene=None) -> str:
    """What the frames depend on: the preset file's bytes, the audio track's bytes (its envelope
    drives a magnet), the frame rate (the frame times and the spikes' dt), the arch (CUDA rounds
    float32 differently) and the code version. Not the frame size (a render option) nor the count
    (a longer clip extends the cache)."""
    h = hashlib.sha256()
    h.update(b"preset\0" + Path(preset_path).read_bytes())
    audio = getattr(getattr(scene, "inputs", None), "audio", None) if scene is not None else None
    if audio is not None and getattr(audio, "file", None):
        h.update(b"\0audio\0" + Path(audio.file).read_bytes())
    h.update(json.dumps(dict(fps=float(fps), arch=arch, version=__version__), sort_keys=True).encode())
    return h.hexdigest()


def frame_path(cache: Path, k: int) -> Path:
    return Path(cache) / "frames" / f"frame_{k:05d}.npz"


def snapshot_path(cache: Path, k: int) -> Path:
    return Path(cache) / "snapshots" / f"snap_{k:05d}.npz"


def read_manifest(cache) -> dict:
    p = Path(cache) / "manifest.json"
    if not p.is_file():
        raise CacheError(f"{cache}: not a frame cache (no manifest.json); make one with "
                         "`ferro-art simulate PRESET --cache DIR`")
    try:
        m = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise CacheError(f"{p}: unreadable manifest: {e}") from None
    if m.get("format") != FORMAT or m.get("version") != VERSION:
        raise CacheError(f"{p}: format {m.get('format')!r} version {m.get('version')!r}; "
                         f"this ferro-art reads {FORMAT!r} version {VERSION}")
    return m


def _write_manifest(cache: Path, m: dict) -> None:
    _atomic_write(cache / "manifest.json", json.dumps(m, indent=1, default=_json_default).encode("utf-8"))


def _clear(cache: Path) -> None:
    """Remove what a cache consists of (and nothing else in the folder)."""
    for sub in ("frames", "snapshots"):
        d = cache / sub
        if d.is_dir():
            for f in d.iterdir():
                if f.name.endswith((".npz", ".part")):
                    f.unlink()
    m = cache / "manifest.json"
    if m.exists():
        m.unlink()


# ---- simulate -------------------------------------------------------------------------------------
def _frame_arrays(k, pipe, renderer, fps) -> dict:
    sim = pipe.sim
    arr = {"k": np.int64(k), "time": np.float64(sim.time), "positions": sim.positions()}
    h = sim.magnetic_field()
    if h is not None:
        arr["field"] = np.asarray(h, np.float32)
    states = [dict(vars(s)) for s in sim.magnet_states()]
    arr["magnets"] = np.array(json.dumps(states, default=_json_default))
    arr["camera_target"] = renderer.camera_target()
    for name, v in renderer.spike_grid.get_state().items():
        arr[f"spike.{name}"] = np.asarray(v)
    return arr


def _snapshot_arrays(snap: dict) -> dict:
    out = {k: v for k, v in snap.items() if k != "meta"}
    out["meta"] = np.array(json.dumps(snap["meta"], default=_json_default))
    return out


def _snapshot_from(arrays: dict) -> dict:
    snap = {k: v for k, v in arrays.items() if k != "meta"}
    snap["meta"] = json.loads(str(arrays["meta"]))
    return snap


def simulate_to_cache(scene, preset_path, cache, frames: int, fps: float, arch="auto", force=False,
                      progress=True, health=None, strict=False, on_frame=None) -> dict:
    """Simulate frames 0..frames-1 (frame k at k / fps, as ``render`` does) into the cache ``cache``.

    An existing cache of the same preset hash is continued (nothing to do when it already holds
    ``frames``); another hash is a CacheError unless ``force`` (the cache is cleared first).
    ``on_frame(k)`` is called after frame k is complete (tests interrupt there). Returns the manifest.
    """
    from ..engine import backend
    from .frames import FrameDriver, scene_track
    from .offline import _health_note, _monitor
    from .pipeline import Pipeline

    cache = Path(cache)
    arch_used = backend.init(arch)
    digest = preset_hash(preset_path, fps, arch_used, scene)
    start = 0
    old = None
    if (cache / "manifest.json").exists():
        old = read_manifest(cache)
        if old["preset_hash"] != digest:
            if not force:
                raise CacheError(
                    f"{cache}: the cache was made from another preset or options (hash {old['preset_hash'][:12]} "
                    f"from {old.get('preset')!r} at {old.get('fps')} fps, {old.get('arch')}; now {digest[:12]}); "
                    "give --force to overwrite it, or another --cache folder")
            _clear(cache)
            old = None
        else:
            start = int(old["frames_complete"])
    (cache / "frames").mkdir(parents=True, exist_ok=True)
    (cache / "snapshots").mkdir(parents=True, exist_ok=True)

    # the renderer's surface and spike state without its ray marcher: the spikes' history is
    # integrated here exactly as render_to_video's renderer does it (the same frame driver)
    pipe = Pipeline(scene, arch=arch, render="state", fps=fps)
    renderer = pipe.renderer
    audio = scene_track(scene, fps)
    manifest = old or dict(
        format=FORMAT, version=VERSION, ferro_art=__version__, preset=str(preset_path), preset_hash=digest,
        fps=float(fps), arch=arch_used, frames_complete=0, particles=int(pipe.sim.n), capacity=int(pipe.sim.p.cap),
        spike_grid_shape=None, camera_target=None, audio=(str(scene.inputs.audio.file) if audio else None),
        scene=scene.to_dict(), created=time.strftime("%Y-%m-%dT%H:%M:%S"))
    manifest["frames_planned"] = max(int(frames), int(manifest.get("frames_planned", 0)))
    if start > 0:
        # resume: the simulation from the snapshot of the last complete frame, the spikes and the
        # camera from that frame's file
        snap_file = snapshot_path(cache, start - 1)
        if not snap_file.is_file():
            raise CacheError(f"{cache}: frame {start - 1} is complete but its snapshot {snap_file.name} is missing; "
                             "give --force to simulate again from the start")
        pipe.sim.restore(_snapshot_from(npz_load(snap_file.read_bytes())))
        last = npz_load(frame_path(cache, start - 1).read_bytes())
        renderer.aim(last["camera_target"])  # (its grids exist: built for the scene's spacing)
        renderer.spike_grid.set_state({k[6:]: v for k, v in last.items() if k.startswith("spike.")})
    if start >= frames:
        return manifest
    bar = Progress(frames - start, label="simulate") if progress else None
    mon = _monitor(scene, health, bar)
    driver = FrameDriver(pipe, fps, track=audio, health=mon, strict=strict)
    done = start

    def write(k, _img, _info):
        nonlocal done
        arrays = _frame_arrays(k, pipe, renderer, fps)
        _atomic_write(frame_path(cache, k), npz_bytes(arrays))
        _atomic_write(snapshot_path(cache, k), npz_bytes(_snapshot_arrays(pipe.sim.snapshot())))
        if manifest["camera_target"] is None:
            manifest["camera_target"] = arrays["camera_target"]
            manifest["spike_grid_shape"] = list(renderer.spike_grid.shape)
        manifest["frames_complete"] = k + 1
        _write_manifest(cache, manifest)  # now frame k counts
        if k > 0:  # only the last snapshot is kept (a resume needs no other)
            snapshot_path(cache, k - 1).unlink(missing_ok=True)
        done = k + 1
        if on_frame is not None:
            on_frame(k)
        if bar:
            bar.update(done - start, f"t={pipe.sim.time:.2f}s n={pipe.sim.n}{_health_note(mon)}")

    try:
        driver.run(frames, write, start=start)
    finally:
        if bar:
            bar.close()
        if done < frames:
            print(f"simulate: {done} of {frames} frames in the cache {cache} (run again to resume)",
                  file=sys.stderr, flush=True)
    return manifest


# ---- render from the cache ------------------------------------------------------------------------
def cache_scene(manifest):
    """The scene the cache was simulated from (its paths resolved when it was made)."""
    from ..scene import load_preset

    return load_preset(manifest["scene"])


class CachedFrameRenderer:
    """Renders cached frames: one Taichi runtime and one Renderer (a Ray worker holds one of these).

    ``width``/``height``: the frame size (None: the preset's); ``threads``: Taichi CPU threads
    (None: Taichi's default, all cores); set before the first ti.init of the process.
    """

    def __init__(self, manifest: dict, width=None, height=None, arch="auto", threads=None):
        if threads is not None:
            os.environ["TI_CPU_MAX_NUM_THREADS"] = str(int(threads))  # read by ti.init
        from ..engine import backend

        self.arch = backend.init(arch)
        import taichi as ti

        from ..render.renderer import Renderer
        from .pipeline import render_settings, renderer_look

        scene = cache_scene(manifest)
        self.cfg = render_settings(scene, width, height, manifest["fps"])
        cap = int(manifest["capacity"])
        self.renderer = Renderer(self.cfg, scene.container.size, cap, particle_spacing=scene.particles.spacing,
                                 **renderer_look(scene, self.cfg))
        self.cap = cap
        self.x = ti.Vector.field(3, ti.f32, shape=max(cap, 1))
        self._buf = np.zeros((max(cap, 1), 3), np.float32)

    def render_bytes(self, data: bytes) -> np.ndarray:
        """One frame from its cache file's bytes; (H, W, 3) uint8."""
        return self.render_arrays(npz_load(data))

    def render_arrays(self, arr: dict) -> np.ndarray:
        pos = arr["positions"]
        n = len(pos)
        self._buf[:n] = pos
        self.x.from_numpy(self._buf)
        state = {k[6:]: v for k, v in arr.items() if k.startswith("spike.")}
        return self.renderer.render_state(self.x, n, state, arr["camera_target"])

    def pid(self) -> int:
        return os.getpid()


def open_sink(out, width, height, fps, frames, manifest):
    """(write(img), close(), png) for ``out``: a .mp4/.ts/.mkv file (the cache's audio muxed in,
    cut to the clip, as render_to_video does) or a PNG folder."""
    outp = Path(out)
    if outp.suffix == "" or outp.suffix.lower() == ".png":
        import imageio.v3 as iio

        folder = outp if outp.suffix == "" else outp.parent
        folder.mkdir(parents=True, exist_ok=True)
        state = {"k": 0}

        def write(img):
            # atomic per frame, like every other file here
            p = folder / f"frame_{state['k']:05d}.png"
            _atomic_write(p, iio.imwrite("<bytes>", img, extension=".png"))
            state["k"] += 1

        return write, (lambda: None), True
    from ..io.sinks import FfmpegSink

    outp.parent.mkdir(parents=True, exist_ok=True)
    audio = manifest.get("audio")
    sink = FfmpegSink(str(outp), width, height, fps, audio=audio, duration=(frames / fps if audio else None))
    return sink.write, sink.close, False


def frames_to_render(manifest, frames=None) -> int:
    have = int(manifest["frames_complete"])
    if have < 1:
        raise CacheError("the cache holds no complete frame yet")
    if frames is None:
        return have
    if frames > have:
        raise CacheError(f"--frames {frames}: the cache holds {have} complete frames "
                         f"(simulate more with `ferro-art simulate {manifest.get('preset')} --cache DIR --frames {frames}`)")
    return int(frames)


def render_from_cache(cache, out, frames=None, width=None, height=None, arch="auto", progress=True,
                      on_frame=None) -> int:
    """Render the cache's frames 0..frames-1 in this process to ``out`` (a video or a PNG folder).
    Returns the frames written."""
    cache = Path(cache)
    manifest = read_manifest(cache)
    n = frames_to_render(manifest, frames)
    worker = CachedFrameRenderer(manifest, width, height, arch)
    write, close, _ = open_sink(out, worker.cfg.width, worker.cfg.height, manifest["fps"], n, manifest)
    bar = Progress(n, label="render") if progress else None
    written = 0
    try:
        for k in range(n):
            img = worker.render_bytes(frame_path(cache, k).read_bytes())
            write(img)
            written += 1
            if on_frame is not None:
                on_frame(k, img)
            if bar:
                bar.update(written, "from cache")
    finally:
        close()
        if bar:
            bar.close()
    return written
