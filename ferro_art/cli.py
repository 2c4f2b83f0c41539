"""ferro-art command line: one small function per subcommand, no physics here.

Exit codes: 0 ok, 2 bad input (preset, flags, files), 3 the simulation stopped (NaN, dt collapse,
or with --strict a health warning: engine/health.py), 130 interrupted (what was written so far is
kept and playable).
"""
import argparse
import signal
import sys
from pathlib import Path

from . import __version__
from .scene import PresetError, load_preset, section_defaults

ARCH_CHOICES = ("auto", "cuda", "metal", "vulkan", "cpu")  # engine/backend.py ARCHES (not imported here: it imports taichi)


def _fail(msg: str, code: int = 2):
    print(f"ferro-art: error: {msg}", file=sys.stderr)
    return code


class Interrupted(Exception):
    pass


def _on_signal(signum, frame):
    raise Interrupted(signal.Signals(signum).name)


def _health(scene):
    """The run's health monitor; its summary is printed when the command ends, however it ends."""
    from .engine.health import HealthMonitor

    return HealthMonitor(scene)


def cmd_simulate(args) -> int:
    if args.cache is None and (args.frames is not None or args.force):
        return _fail("--frames and --force go with --cache DIR (a frame cache)")
    if args.cache is not None and args.format != "npz":
        return _fail("--format: a frame cache has its own format (docs/cache.md); leave --format out with --cache")
    scene = load_preset(args.preset)
    from .run.offline import simulate_to_frames

    out = Path(args.out)
    fps, seconds = _rate_and_length(args, scene)
    health = _health(scene)
    if args.cache is not None:
        from .run.cache import simulate_to_cache

        # the frames `render --seconds S` renders: frame k at k / fps, k < round(S fps)
        frames = args.frames if args.frames is not None else max(1, int(round(seconds * fps)))
        try:
            m = simulate_to_cache(scene, args.preset, args.cache, frames, fps, arch=args.arch, force=args.force,
                                  health=health, strict=args.strict)
        finally:
            print(health.summary(), file=sys.stderr)
        print(f"the cache {args.cache} holds {m['frames_complete']} frames at {m['fps']:g} fps", file=sys.stderr)
        return 0
    try:
        n = simulate_to_frames(scene, out, seconds=seconds, fps=fps, arch=args.arch, fmt=args.format,
                               health=health, strict=args.strict)
    finally:
        print(health.summary(), file=sys.stderr)
    print(f"wrote {n} frames to {out}", file=sys.stderr)
    return 0


def _export(text):
    kinds = [k.strip().lower() for k in text.split(",") if k.strip()]
    bad = [k for k in kinds if k not in ("ply", "obj", "usd")]
    if not kinds or bad:
        raise argparse.ArgumentTypeError(f"expected a comma list of ply, obj, usd; got {text!r}")
    return ",".join(dict.fromkeys(kinds))


def _size(text):
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH, e.g. 640x360, got {text!r}") from None
    if not (16 <= w <= 7680 and 16 <= h <= 4320) or w % 2 or h % 2:
        raise argparse.ArgumentTypeError(f"size {w}x{h}: width 16..7680 and height 16..4320, both even (H.264)")
    return w, h


def _cluster_args(args):
    """Checks of --workers / --ray-address before anything is built; Ray missing -> exit 2."""
    if args.ray_address is not None and args.workers is None:
        return _fail("--ray-address goes with --workers N")
    if args.workers is not None:
        if args.workers < 1:
            return _fail(f"--workers must be at least 1, got {args.workers}")
        from .run.cluster import ClusterError, require_ray

        try:
            require_ray()
        except ClusterError as e:
            return _fail(str(e))
    return None


def _rate_and_length(args, scene):
    """(fps, seconds): the flags, else the preset's [render] fps and [output] seconds, else the
    schema's defaults of those sections (simulate and render alike: a cache simulated without
    --seconds holds the frames a render without it wants)."""
    fps = args.fps or (scene.render or section_defaults("render")).fps
    seconds = args.seconds if args.seconds is not None else (scene.output or section_defaults("output")).seconds
    return fps, seconds


def _clip(args, scene):
    """(fps, frames, output path) of a render: the flags, else the preset's [render] and [output],
    else the schema's defaults, to out/PRESET.mp4."""
    fps, seconds = _rate_and_length(args, scene)
    frames = args.frames if args.frames is not None else max(1, int(round(seconds * fps)))
    out = args.out or (scene.output.path if scene.output and scene.output.path else f"out/{Path(args.preset).stem}.mp4")
    return fps, frames, out


def cmd_render(args) -> int:
    bad = _cluster_args(args)
    if bad is not None:
        return bad
    if args.from_cache is not None:
        return _render_from_cache(args)
    if args.preset is None:
        return _fail("render needs a PRESET (or --from-cache DIR)")
    if args.workers is not None:
        return _render_on_workers(args)
    if args.cache is not None:
        return _fail("--cache goes with --workers N (render PRESET --workers N simulates into it first)")
    scene = load_preset(args.preset)
    from .run.offline import render_to_video

    fps, frames, out = _clip(args, scene)
    w, h = args.size if args.size else (None, None)
    health = _health(scene)
    try:
        n = render_to_video(scene, out, frames, fps, width=w, height=h, arch=args.arch, export=args.export, still=args.still,
                            health=health, strict=args.strict, still_at=args.still_at, still_size=args.still_size,
                            sheet=args.contact_sheet)
    finally:
        print(health.summary(), file=sys.stderr)
    print(f"wrote {n} frames to {out}", file=sys.stderr)
    return 0


_NOT_FROM_CACHE = ("export", "still", "still_at", "still_size", "contact_sheet", "seconds", "cache")


def _render_from_cache(args, cache=None, frames=None) -> int:
    """render --from-cache DIR: the cached frames, here or on --workers Ray workers."""
    from .run.cache import preset_hash, read_manifest

    cache = Path(cache or args.from_cache)
    if args.from_cache is not None:
        given = [n for n in _NOT_FROM_CACHE if getattr(args, n, None) not in (None, False)]
        if given:
            return _fail("with --from-cache: " + ", ".join("--" + n.replace("_", "-") for n in given) +
                         " not supported (render the preset itself for those)")
    m = read_manifest(cache)
    if args.fps is not None and float(args.fps) != float(m["fps"]):
        return _fail(f"--fps {args.fps:g}: the cache {cache} was simulated at {m['fps']:g} fps "
                     "(the frame rate is part of the simulation)")
    if args.preset is not None and args.from_cache is not None:
        scene = load_preset(args.preset)
        if preset_hash(args.preset, m["fps"], m["arch"], scene) != m["preset_hash"]:
            return _fail(f"{args.preset} is not the preset the cache {cache} was made from ({m.get('preset')}, "
                         "or its options/track changed); simulate it again with --cache DIR --force")
    frames = frames if frames is not None else args.frames
    out = args.out or f"out/{Path(m.get('preset') or cache.name).stem}.mp4"
    w, h = args.size if args.size else (None, None)
    if args.workers is None:
        from .run.cache import render_from_cache

        n = render_from_cache(cache, out, frames=frames, width=w, height=h, arch=args.arch)
    else:
        from .run.cluster import render_from_cache_ray

        n = render_from_cache_ray(cache, out, args.workers, frames=frames, width=w, height=h, arch=args.arch,
                                  address=args.ray_address)
    print(f"wrote {n} frames to {out}", file=sys.stderr)
    return 0


def _render_on_workers(args) -> int:
    """render PRESET --workers N: simulate into the cache (--cache, default beside the output), then
    render its frames on the workers."""
    for n in ("export", "still", "still_at", "still_size", "contact_sheet"):
        if getattr(args, n, None) not in (None, False):
            return _fail(f"--{n.replace('_', '-')} is not supported with --workers (render without it)")
    scene = load_preset(args.preset)
    from .run.cache import simulate_to_cache

    fps, frames, out = _clip(args, scene)
    if args.out is None:
        args.out = out
    cache = Path(args.cache) if args.cache else Path(out).with_name(Path(out).stem + ".cache")
    health = _health(scene)
    try:
        simulate_to_cache(scene, args.preset, cache, frames, fps, arch=args.arch, health=health, strict=args.strict)
    finally:
        print(health.summary(), file=sys.stderr)
    args.fps = None  # the cache's
    return _render_from_cache(args, cache=cache, frames=frames)


def cmd_sweep(args) -> int:
    bad = _cluster_args(args)
    if bad is not None:
        return bad
    from .run.sweep import parse_sets, run_sweep

    scene = load_preset(args.preset)  # the preset itself must load before any variant is tried
    axes = parse_sets(args.set)
    return run_sweep(args.preset, scene, axes, out=args.out, frames=args.frames, seconds=args.seconds,
                     size=args.size, fps=args.fps, arch=args.arch, workers=args.workers, address=args.ray_address,
                     strict=args.strict)


def cmd_live(args) -> int:
    from .run.live import parse_hostport, run_live

    for name in ("osc", "preview", "oscquery"):
        v = getattr(args, name, None)
        if v is not None:
            try:
                parse_hostport(v)
            except ValueError as e:
                return _fail(f"--{name}: {e}")
    if args.render_scale is not None and not (0.05 <= args.render_scale <= 1.0):
        return _fail(f"--render-scale must be in 0.05..1, got {args.render_scale}")
    if getattr(args, "oscquery", None) is not None and args.osc is None:
        from .scene import load_preset

        sc = load_preset(args.preset)
        if sc.inputs is None or sc.inputs.osc is None:
            return _fail(f"--oscquery describes the OSC input, and {args.preset} has none: "
                         "give --osc HOST:PORT or an [inputs.osc] section")
    return run_live(args)


def cmd_warm(args) -> int:
    from .run.live import run_warm

    if args.render_scale is not None and not (0.05 <= args.render_scale <= 1.0):
        return _fail(f"--render-scale must be in 0.05..1, got {args.render_scale}")
    return run_warm(args)


def cmd_report(args) -> int:
    import importlib

    from .report import KINDS

    mod = importlib.import_module(KINDS[args.kind])
    return mod.run(args)


def _add_report_parsers(sub):
    import importlib

    from .report import KINDS

    rp = sub.add_parser("report", help="error-against-run-time and stability reports (CSV, PNG, markdown)")
    kinds = rp.add_subparsers(dest="kind", metavar="KIND", required=True)
    for kind, modname in KINDS.items():
        try:
            mod = importlib.import_module(modname)
        except ModuleNotFoundError:
            continue  # a report not written yet is not offered
        kp = kinds.add_parser(kind, help=(mod.__doc__ or kind).strip().splitlines()[0])
        kp.add_argument("--arch", choices=ARCH_CHOICES, default="auto")
        mod.add_arguments(kp)
        kp.set_defaults(func=cmd_report)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="ferro-art", description="Ferrofluid simulator for live art.")
    p.add_argument("--version", action="version", version=f"ferro-art {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")

    s = sub.add_parser("simulate", help="simulate a preset and write particle frames (no images; --cache: a frame cache)")
    s.add_argument("preset", help="preset TOML file")
    s.add_argument("--seconds", type=float, default=None, help="simulated seconds (default: output.seconds)")
    s.add_argument("--fps", type=float, default=None, help="frames per simulated second (default: render.fps)")
    s.add_argument("--out", default="out/frames", help="output directory (default: out/frames)")
    s.add_argument("--cache", default=None, metavar="DIR",
                   help="write a frame cache instead (docs/cache.md): per output frame what the renderer needs, "
                        "for `render --from-cache DIR`; an interrupted run resumes where it stopped")
    s.add_argument("--frames", type=int, default=None, help="with --cache: number of frames (default: seconds x fps)")
    s.add_argument("--force", action="store_true", help="with --cache: overwrite a cache made from another preset/options")
    s.add_argument("--format", choices=("npz", "ply"), default="npz", help="frame file format")
    s.add_argument("--arch", choices=ARCH_CHOICES, default="auto")
    s.add_argument("--strict", action="store_true",
                   help="a health warning (speed or kinetic energy above what the scene can supply, magnetization "
                        "not converging) stops the run with exit code 3, keeping the frames written so far")
    s.set_defaults(func=cmd_simulate)

    r = sub.add_parser("render", help="render a preset offline to MP4 (H.264) or a PNG sequence")
    r.add_argument("preset", nargs="?", default=None, help="preset TOML file (with --from-cache: optional, checked against the cache)")
    r.add_argument("--from-cache", default=None, metavar="DIR",
                   help="render the frames of a cache made by `simulate PRESET --cache DIR` (no simulation)")
    r.add_argument("--workers", type=int, default=None, metavar="N",
                   help="render on N Ray workers (pip install \"ferro-art[cluster]\"), a local Ray unless --ray-address; "
                        "without --from-cache the preset is simulated into --cache first")
    r.add_argument("--ray-address", default=None, metavar="ADDR", help="join this Ray cluster (e.g. auto, HOST:6379); docs/cluster.md")
    r.add_argument("--cache", default=None, metavar="DIR", help="with --workers: the frame cache to simulate into "
                   "(default: OUT.cache beside the output; a rerun resumes it)")
    r.add_argument("--out", default=None, help="output .mp4/.ts/.mkv file, or a folder (or .png) for PNG frames "
                   "(default: output.path, else out/PRESET.mp4)")
    g = r.add_mutually_exclusive_group()
    g.add_argument("--frames", type=int, default=None, help="number of frames")
    g.add_argument("--seconds", type=float, default=None, help="length in simulated seconds (default: output.seconds)")
    r.add_argument("--size", type=_size, default=None, help="frame size WxH (default: render.width x render.height)")
    r.add_argument("--fps", type=float, default=None, help="frames per second (default: render.fps)")
    r.add_argument("--export", type=_export, default=None, metavar="ply,obj,usd",
                   help="also write: particles (PLY) and the surface mesh (OBJ, without the procedural spikes) per "
                        "frame, and/or one USD file beside the video (the surface with spikes and the magnets, "
                        "time-sampled; pip install ferro-art[usd]); a comma list")
    r.add_argument("--still", default=None, metavar="PNG", help="also save a frame as a PNG (the last, or --still-at's)")
    r.add_argument("--still-at", type=float, default=None, metavar="SECONDS", help="the still's time (default: the last frame)")
    r.add_argument("--still-size", type=_size, default=None, metavar="WxH",
                   help="render the still at this size (e.g. 1920x1080) from the same state")
    r.add_argument("--contact-sheet", default=None, metavar="PNG", help="also write a contact sheet: 12 frames evenly over the clip")
    r.add_argument("--arch", choices=ARCH_CHOICES, default="auto")
    r.add_argument("--strict", action="store_true",
                   help="a health warning (speed or kinetic energy above what the scene can supply, magnetization "
                        "not converging) stops the run with exit code 3, keeping the frames written so far")
    r.set_defaults(func=cmd_render)

    lv = sub.add_parser("live", help="real-time loop: OSC / audio drive the magnets; stream or preview the picture")
    lv.add_argument("preset", help="preset TOML file (hot-reloaded when it changes)")
    lv.add_argument("--osc", default=None, metavar="HOST:PORT", help="OSC input (default: [inputs.osc] of the preset; none -> no server)")
    lv.add_argument("--oscquery", default=None, metavar="HOST:PORT",
                    help="OSCQuery: the OSC namespace as JSON over HTTP (advertised over zeroconf where installed), "
                         "127.0.0.1 unless a host is given")
    lv.add_argument("--preview", default=None, metavar="HOST:PORT", help="MJPEG-over-HTTP preview (/, /stream.mjpg, /stats.json), 127.0.0.1 unless a host is given")
    lv.add_argument("--stream", default=None, metavar="URL", help="ffmpeg output: file or URL (udp://, srt://, rtmp://, .ts, .mp4), or - for raw RGB to stdout")
    lv.add_argument("--size", type=_size, default=None, help="output size WxH (default: render size)")
    lv.add_argument("--render-scale", type=float, default=None, help="internal render size as a fraction of the output, upscaled (default: render.live_scale)")
    lv.add_argument("--fps", type=float, default=None, help="target frame rate (default: render.fps)")
    g = lv.add_mutually_exclusive_group()
    g.add_argument("--frames", type=int, default=None, help="stop after N frames (default: run until SIGINT/SIGTERM)")
    g.add_argument("--seconds", type=float, default=None, help="stop after S seconds of frames")
    lv.add_argument("--stats-file", default=None, help="also write the stats JSON here once a second")
    lv.add_argument("--show", nargs="+", default=None, metavar="PRESET",
                    help="the presets /ferro/preset may switch to, all prepared at start so that a switch takes "
                         "effect at the next frame (default: every *.toml beside the main preset)")
    lv.add_argument("--audio-in", default=None, metavar="DEVICE|-",
                    help="live sound drives the magnet of the preset's [inputs.audio] (its mapping; the file is not "
                         "read): - reads raw signed 16-bit little-endian PCM from stdin (e.g. arecord -t raw, "
                         "ffmpeg -f s16le -), DEVICE opens a PortAudio input by index or name (pip install "
                         "ferro-art[audio-in]; python -m sounddevice lists them)")
    lv.add_argument("--audio-rate", type=int, default=48000, metavar="HZ",
                    help="sample rate of --audio-in (default: 48000)")
    lv.add_argument("--audio-channels", type=int, default=1, metavar="N",
                    help="channels of --audio-in, interleaved for stdin; mixed down to mono (default: 1)")
    lv.add_argument("--profile", action="store_true",
                    help="ms per stage of the simulation and the renderer in the stats (sim.*, render.*): each "
                         "stage waits for its kernels (ti.sync), which costs time every step; without it the "
                         "stats have the frame's, the simulation's and the render's wall ms only")
    lv.add_argument("--arch", choices=ARCH_CHOICES, default="auto")
    lv.set_defaults(func=cmd_live)

    wm = sub.add_parser("warm", help="prepare the show `live PRESET` would (same options), filling the kernel "
                                     "cache, and exit: the show then starts in seconds")
    wm.add_argument("preset", help="preset TOML file: the show's first preset")
    wm.add_argument("--show", nargs="+", default=None, metavar="PRESET",
                    help="the show's other presets, as given to live (default: every *.toml beside the preset)")
    wm.add_argument("--size", type=_size, default=None, help="output size WxH, as given to live")
    wm.add_argument("--render-scale", type=float, default=None, help="as given to live")
    wm.add_argument("--fps", type=float, default=None, help="as given to live")
    wm.add_argument("--arch", choices=ARCH_CHOICES, default="auto")
    wm.set_defaults(func=cmd_warm)

    sw = sub.add_parser("sweep", help="render every combination of preset values (--set KEY=v1,v2,...), here or on Ray")
    sw.add_argument("preset", help="preset TOML file")
    sw.add_argument("--set", action="append", required=True, metavar="KEY=V1,V2,...",
                    help="a preset key (e.g. magnets[0].strength, render.fps, material.viscosity) and its values; "
                         "repeat for more keys: every combination is one job")
    sw.add_argument("--out", default="out/sweep", help="folder for the videos and summary.csv / summary.md (default: out/sweep)")
    g = sw.add_mutually_exclusive_group()
    g.add_argument("--frames", type=int, default=None, help="frames per job")
    g.add_argument("--seconds", type=float, default=None, help="seconds per job (default: output.seconds)")
    sw.add_argument("--size", type=_size, default=None, help="frame size WxH (default: the preset's)")
    sw.add_argument("--fps", type=float, default=None, help="frames per second (default: render.fps)")
    sw.add_argument("--workers", type=int, default=None, metavar="N", help="run the jobs on Ray, N at a time on this machine (default: one after another here)")
    sw.add_argument("--ray-address", default=None, metavar="ADDR", help="join this Ray cluster (docs/cluster.md)")
    sw.add_argument("--arch", choices=ARCH_CHOICES, default="auto")
    sw.add_argument("--strict", action="store_true", help="a health warning stops that job (exit 3 for the sweep)")
    sw.set_defaults(func=cmd_sweep)

    _add_report_parsers(sub)
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    if getattr(args, "frames", None) is not None and args.frames < 1:
        return _fail(f"--frames must be at least 1, got {args.frames}")
    for name in ("seconds", "fps"):
        v = getattr(args, name, None)
        if v is not None and not (v > 0 and v < 1e7):
            return _fail(f"--{name} must be a positive number, got {v}")
    old = signal.signal(signal.SIGTERM, _on_signal)
    try:
        return args.func(args)
    except PresetError as e:
        return _fail(str(e))
    except (KeyboardInterrupt, Interrupted):
        print("ferro-art: interrupted; output written so far is kept", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001 - the last line of defence prints a message, not a traceback
        from .engine.backend import BackendError
        from .engine.simulation import SimulationError

        if isinstance(e, BackendError):
            return _fail(str(e))
        if isinstance(e, SimulationError):
            return _fail(f"simulation stopped: {e}", 3)
        if isinstance(e, (OSError, ValueError)):
            return _fail(str(e))
        raise
    finally:
        signal.signal(signal.SIGTERM, old)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
