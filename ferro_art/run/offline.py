"""Offline commands: render a preset to a video (its Pipeline's renderer draws every frame), and
simulate it to particle frames (a Pipeline without a renderer).

Both schedule the frames of the one frame driver (run/frames.FrameDriver) and write them; the
driver watches the run with a health monitor (engine/health.py): a broken bound is printed once,
on a line of its own above the progress bar, and kept in the monitor (the command prints its
summary); ``strict=True`` stops the run there with a HealthError (exit 3), keeping every frame
written before it (the MP4 is closed as on an interrupt, so it stays playable).
"""
import sys
from pathlib import Path

import numpy as np

from ..progress import Progress


def _monitor(scene, health, bar):
    """The run's HealthMonitor (``health``: one to use, None for a new one, False for none), printing
    each new warning once through the progress bar (or on stderr)."""
    if health is False:
        return None
    from ..engine.health import HealthMonitor

    mon = health if health is not None else HealthMonitor(scene)
    say = bar.message if bar is not None else (lambda text: print(text, file=sys.stderr, flush=True))
    mon.on_warning = lambda w: say(str(w))
    return mon


def _health_note(mon) -> str:
    return f" health: {len(mon.warnings)} warning(s)" if mon is not None and mon.warnings else ""


def write_ply(path: Path, positions: np.ndarray, velocities: np.ndarray | None = None) -> None:
    """Binary little-endian PLY point cloud (x, y, z [, vx, vy, vz]) for Blender/Houdini."""
    n = len(positions)
    cols = [positions.astype("<f4")]
    props = ["x", "y", "z"]
    if velocities is not None:
        cols.append(velocities.astype("<f4"))
        props += ["vx", "vy", "vz"]
    data = np.ascontiguousarray(np.concatenate(cols, axis=1))
    head = "ply\nformat binary_little_endian 1.0\n" f"element vertex {n}\n" + "".join(f"property float {p}\n" for p in props) + "end_header\n"
    tmp = path.with_suffix(path.suffix + ".part")
    with open(tmp, "wb") as f:
        f.write(head.encode("ascii"))
        f.write(data.tobytes())
    tmp.replace(path)


def write_npz(path: Path, sim) -> None:
    arrays = dict(time=np.float64(sim.time), positions=sim.positions(), velocities=sim.velocities(), densities=sim.densities())
    h = sim.magnetic_field()
    if h is not None:
        arrays["magnetic_field"] = h
    tmp = path.with_name(path.name + ".part.npz")
    np.savez_compressed(tmp, **arrays)
    tmp.replace(path)


def contact_sheet(frames, times, columns=4, width=320):
    """One PNG-ready image of the frames (H, W, 3 uint8), ``columns`` across, each scaled to ``width``
    pixels and labelled with its time."""
    import cv2

    tiles = []
    for img, t in zip(frames, times):
        h = int(round(img.shape[0] * width / img.shape[1]))
        tile = cv2.resize(img, (width, h), interpolation=cv2.INTER_AREA)
        cv2.putText(tile, f"{t:5.1f} s", (6, h - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(tile)
    while len(tiles) % columns:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.concatenate(tiles[i:i + columns], axis=1) for i in range(0, len(tiles), columns)]
    return np.concatenate(rows, axis=0)


def render_to_video(scene, out: str, frames: int, fps: float, width=None, height=None, arch="auto",
                    export=None, progress=True, on_frame=None, still=None, health=None, strict=False,
                    still_at=None, still_size=None, sheet=None, sheet_frames=12) -> int:
    """Render ``frames`` frames (frame k at t = k / fps) to an MP4/TS/MKV file or a PNG folder.

    Deterministic: same preset + seed + arch -> the same frames. Frame k uses the audio envelope
    up to k / fps (frame-exact) and the track is muxed in, cut to the video's length. The MP4 is
    fragmented, so Ctrl-C, SIGTERM or even a kill leaves a playable file holding every frame
    written so far. ``export``: None or a comma list of "ply" (particles) and "obj" (the surface
    without spikes) per frame in a folder next to the video, "usd" (one .usdc beside it: the
    surface with spikes and the magnets, time-sampled; io/usd_export.py).
    ``health``: the HealthMonitor to report to (None: a new one; False: none), checked once per
    frame (speed and magnetization after every step too, through the Pipeline's ``step_hooks``); ``strict``: a warning stops
    the render (HealthError) before the frame is written. ``still``: a PNG of the frame at
    ``still_at`` seconds (None: the last frame), rendered again at ``still_size`` (W, H) when given
    (the same state, its own renderer); ``sheet``: a contact-sheet PNG of ``sheet_frames`` frames
    evenly over the clip (written with whatever frames there are if the render is interrupted).
    Returns the frames written.
    """
    from .frames import FrameDriver, scene_track
    from .pipeline import Pipeline

    pipe = Pipeline(scene, arch=arch, render=True, width=width, height=height, fps=fps)
    cfg = pipe.render_cfg
    audio = scene_track(scene, fps)  # before any file is opened: a track that can not be had stops here
    outp = Path(out)
    png = outp.suffix == "" or outp.suffix.lower() == ".png"
    if png:
        import imageio.v3 as iio

        folder = outp if outp.suffix == "" else outp.parent
        folder.mkdir(parents=True, exist_ok=True)
        sink = None
    else:
        from ..io.sinks import FfmpegSink

        outp.parent.mkdir(parents=True, exist_ok=True)
        sink = FfmpegSink(str(outp), cfg.width, cfg.height, fps,
                          audio=(scene.inputs.audio.file if audio else None),
                          duration=(frames / fps if audio else None))
    exp_dir = None
    usd = None
    if export:
        export = set(export.split(","))
        if export & {"ply", "obj"}:
            exp_dir = (outp.parent / (outp.stem + "_export")) if not png else folder / "export"
            exp_dir.mkdir(parents=True, exist_ok=True)
        if "usd" in export:  # one .usdc beside the video (inside the folder of a PNG sequence)
            from ..io.usd_export import UsdWriter

            usd = UsdWriter((folder / f"{folder.name}.usdc") if png else outp.with_suffix(".usdc"), fps,
                            len(scene.magnets))
    bar = Progress(frames, label="render") if progress else None
    mon = _monitor(scene, health, bar)  # per step: speed and magnetization (cheap); per frame: energy too
    driver = FrameDriver(pipe, fps, track=audio, health=mon, strict=strict)
    written = 0
    img = None
    still_k = frames - 1 if still_at is None else min(frames - 1, max(0, int(round(still_at * fps))))
    still_img = None
    sheet_ks = set(np.linspace(0, frames - 1, min(sheet_frames, frames)).round().astype(int).tolist()) if sheet else set()
    sheet_imgs = []

    def write(k, frame_img, _info):
        nonlocal img, written, still_img
        img = frame_img
        if png:
            iio.imwrite(folder / f"frame_{k:05d}.png", img)
        else:
            sink.write(img)
        if exp_dir is not None and "ply" in export:
            write_ply(exp_dir / f"frame_{k:05d}.ply", pipe.sim.positions(), pipe.sim.velocities())
        if exp_dir is not None and "obj" in export:
            from ..io.export import surface_nets, write_obj

            surf = pipe.renderer.surface
            write_obj(exp_dir / f"surface_{k:05d}.obj", *surface_nets(surf.phi.to_numpy(), surf.dx))
        if usd is not None:
            from ..io.usd_export import fluid_mesh

            usd.add_frame(k, *fluid_mesh(pipe.renderer), pipe.sim.magnet_states())
        written += 1
        if still is not None and k == still_k:
            still_img = img if still_size is None else _render_still(pipe, still_size)
        if k in sheet_ks:
            sheet_imgs.append((img.copy(), pipe.sim.time))
        if on_frame is not None:
            on_frame(k, img, pipe)
        if bar:
            mag = pipe.sim.magnetics
            warn = f" magnetization NOT converged in {mag.unconverged} solves ({mag.last_info.get('reason', '')})" if mag and mag.unconverged else ""
            bar.update(written, f"t={pipe.sim.time:.2f}s{warn}{_health_note(mon)}")

    try:
        driver.run(frames, write)
    finally:
        if sink is not None:
            sink.close()
        if usd is not None:
            usd.close()  # an interrupted render keeps the frames it exported
        if bar:
            bar.close()
        if still is not None and (still_img is not None or img is not None):
            import imageio.v3 as iio

            Path(still).parent.mkdir(parents=True, exist_ok=True)
            iio.imwrite(still, still_img if still_img is not None else img)  # interrupted early: the last frame
        if sheet and sheet_imgs:
            import imageio.v3 as iio

            Path(sheet).parent.mkdir(parents=True, exist_ok=True)
            iio.imwrite(sheet, contact_sheet([a for a, _ in sheet_imgs], [t for _, t in sheet_imgs]))
        if written < frames:
            print(f"render: {written} frames written to {out}", file=sys.stderr, flush=True)
    return written


def _render_still(pipe, size):
    """The pipeline's current state rendered at ``size`` (W, H) by a renderer of its own (the spikes
    at their steady height for the present field)."""
    from ..render.renderer import Renderer
    from .pipeline import render_settings

    sim = pipe.sim
    cfg = render_settings(pipe.scene, size[0], size[1])
    r = Renderer(cfg, pipe.scene.container.size, sim.p.cap, pipe.renderer.spike_model,
                 particle_spacing=pipe.scene.particles.spacing, aa=True)
    h = sim.magnetic_field() if sim.magnetics is not None else None
    return r.render_numpy(sim.positions(), h, dt=10.0)


def simulate_to_frames(scene, out: Path, seconds: float, fps: float, arch: str = "auto", fmt: str = "npz", progress=True,
                       health=None, strict=False) -> int:
    """Simulate and write frame 0..N (N = seconds * fps) to ``out``; returns the frames written.

    The frames of ``render`` (run/frames.FrameDriver: the same input, the track included, and the
    same steps), without a renderer: frame k's positions are those ``render`` drew at k / fps, bit
    for bit. Each frame is written atomically (temp file + rename), so an interrupted run leaves
    every frame so far complete. ``health``: the HealthMonitor to report to (None: a new one;
    False: none), fed after every step and checked at every frame; ``strict``: a warning stops
    the run (HealthError) at that step.
    """
    from .frames import FrameDriver, scene_track
    from .pipeline import Pipeline

    out.mkdir(parents=True, exist_ok=True)
    pipe = Pipeline(scene, arch=arch, render=False, fps=fps)
    track = scene_track(scene, fps)
    sim = pipe.sim
    n_frames = int(round(seconds * fps))
    bar = Progress(n_frames + 1, label="simulate") if progress else None
    mon = _monitor(scene, health, bar)
    driver = FrameDriver(pipe, fps, track=track, health=mon, strict=strict)
    written = 0

    def write(k, _img, _info):
        nonlocal written
        path = out / f"frame_{k:05d}.{fmt}"
        if fmt == "npz":
            write_npz(path, sim)
        else:
            write_ply(path, sim.positions(), sim.velocities())
        written += 1
        if bar:
            bar.update(written, f"t={sim.time:.2f}s n={sim.n} dt={sim.stats.dt:.1e}{_health_note(mon)}")

    try:
        driver.run(n_frames + 1, write)
    finally:
        if bar:
            bar.close()
        if written < n_frames + 1:
            print(f"simulate: {written} frames written to {out}", file=sys.stderr, flush=True)
    return written
