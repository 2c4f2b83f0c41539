"""Where frames go: video files and streams (ffmpeg), an MJPEG preview in the browser, raw stdout.

Every sink takes RGB frames, ``(height, width, 3)`` uint8 (floats in 0..1 are converted), via
``write(frame)`` and ends with ``close()``.

- :class:`FfmpegSink`  the ffmpeg binary of imageio-ffmpeg, rawvideo rgb24 on its stdin ->
  H.264 yuv420p. ``.mp4``/``.mov``/``.m4v`` are written as *fragmented* MP4 (``empty_moov``, a
  fragment per frame, packets flushed at once), so an interrupted render leaves a playable
  file (``+faststart`` would rewrite the file at the end and leave nothing playable). If the
  Python process dies, ffmpeg reads EOF and finishes the file with every frame written; if
  ffmpeg itself is killed, the frames still inside x264 are lost (its lookahead: 15 of 60
  frames at preset veryfast without B-frames, measured; ``tune="zerolatency"`` trades quality
  for none). With an ``audio`` track the two streams start together at 0 and end together
  (see :class:`FfmpegSink`). ``.ts`` and ``udp://``/``srt://`` are MPEG-TS, ``rtmp://`` is
  FLV, ``.mkv`` Matroska. URLs are encoded for low latency
  (``-tune zerolatency``, a keyframe every second). An offline render writes straight into it:
  ``write`` blocks while ffmpeg is busy, so nothing is ever dropped.
- :class:`MjpegPreview`  a small HTTP server: ``/`` a page, ``/stream.mjpg`` the frames as
  multipart JPEG, ``/stats.json`` whatever the loop last set. ``write`` never blocks.
- :class:`RawStdoutSink`  raw RGB bytes to a binary stream (``| ffplay -f rawvideo ...``).
- :class:`LiveSink`  wraps a sink factory for live use: latest frame wins, a background thread
  writes, a slow receiver never blocks the simulation (drops are counted), and a failing
  endpoint is logged and re-opened with exponential backoff while the simulation goes on.

ffprobe is not shipped with imageio-ffmpeg: :func:`probe` parses the stream list that
``ffmpeg -i FILE`` prints on stderr; exact frame counts come from decoding
(``imageio_ffmpeg.count_frames_and_secs``); :func:`mp4_timing` / :func:`stream_timing` read each
track's first presentation time and duration of an MP4 from its boxes (plain or fragmented).
"""
from __future__ import annotations

import collections
import json
import logging
import os
import re
import subprocess
import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Callable

import numpy as np

from ferro_art.io import ffmpeg_exe

log = logging.getLogger(__name__)


class SinkError(RuntimeError):
    """A sink that can not take frames (ffmpeg failed, endpoint gone, ...)."""


def as_rgb8(frame, width: int | None = None, height: int | None = None) -> np.ndarray:
    """A C-contiguous (height, width, 3) uint8 array; floats are read as 0..1."""
    a = np.asarray(frame)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"frame must be (height, width, 3) RGB, got shape {a.shape}")
    if width is not None and (a.shape[0], a.shape[1]) != (height, width):
        raise ValueError(f"frame is {a.shape[1]}x{a.shape[0]}, sink expects {width}x{height}")
    if a.dtype != np.uint8:
        if not np.issubdtype(a.dtype, np.floating):
            raise ValueError(f"frame must be uint8 or float in 0..1, got {a.dtype}")
        a = (np.clip(a, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    return np.ascontiguousarray(a)


# ---------------------------------------------------------------------------------------
# ffmpeg
# ---------------------------------------------------------------------------------------
_URL = re.compile(r"^([a-z][a-z0-9+.-]*)://", re.I)


def container_for(target: str) -> tuple[str, bool]:
    """(ffmpeg muxer, is_live_url) for an output path or URL."""
    m = _URL.match(target)
    if m:
        scheme = m.group(1).lower()
        if scheme in ("udp", "srt", "rtp", "tcp"):
            return ("rtp_mpegts" if scheme == "rtp" else "mpegts"), True
        if scheme in ("rtmp", "rtmps"):
            return "flv", True
        if scheme == "file":
            return container_for(target[len("file://"):])
        raise ValueError(f"unsupported stream URL scheme {scheme!r} in {target!r}: use udp://, srt://, rtmp:// or a file")
    ext = os.path.splitext(target)[1].lower()
    muxers = {".mp4": "mp4", ".m4v": "mp4", ".mov": "mov", ".ts": "mpegts", ".mkv": "matroska", ".flv": "flv"}
    if ext not in muxers:
        raise ValueError(f"unsupported output file type {ext or '(none)'!r} for {target!r}: use .mp4, .mov, .ts, .mkv or .flv")
    return muxers[ext], False


AAC_PRIMING = 1024  # samples ffmpeg's native AAC encoder puts before the first input sample
_AAC_RATES = (96000, 88200, 64000, 48000, 44100, 32000, 24000, 22050, 16000, 12000, 11025, 8000, 7350)


def audio_filter(audio: str, duration: float | None = None) -> str:
    """The ``-af`` chain that puts ``audio`` in sync with video starting at 0 (see :class:`FfmpegSink`):
    drop the AAC priming's worth of samples at the start, and with ``duration`` cut or pad the
    track so that priming + track is exactly ``duration`` long. Raises :class:`SinkError` if the
    file has no audio stream."""
    streams = probe(audio)["audio"]
    if not streams:
        raise SinkError(f"no audio stream in {audio!r}")
    rate = streams[0]["rate"]
    chain = []
    if rate not in _AAC_RATES:  # the encoder would resample anyway; do it first so samples count right
        rate = 48000
        chain.append(f"aresample={rate}")
    if duration:
        total = max(AAC_PRIMING, int(round(float(duration) * rate)))
        chain += [f"atrim=start_sample={AAC_PRIMING}:end_sample={total}", f"apad=whole_len={total - AAC_PRIMING}"]
    else:
        chain.append(f"atrim=start_sample={AAC_PRIMING}")
    return ",".join(chain)


class FfmpegSink:
    """Frames -> ffmpeg -> H.264 file or stream.

    ``audio``: a file muxed in as AAC, in sync with the video: frame 0 and audio time 0 are both
    presented at time 0 (MP4: video and audio start at 0.000 as a prober reads the boxes), and
    with ``duration`` (seconds, the render length) the audio stream is exactly that long (cut,
    or padded with silence if the track is shorter). Without ``duration`` ffmpeg's ``-shortest``
    ends the output with the shorter stream, which (ffmpeg 9, measured) can lose the last 1-2
    video frames and leaves the audio up to an AAC block (23 ms) longer or shorter.

    How (measured with ffmpeg 9.0, see :func:`mp4_timing` and tests/test_av_sync.py):

    - MP4/MOV are written with ``-bf 0``: a fragmented MP4 has no edit list to hide the B-frame
      reorder delay, so with B-frames the first frame is presented 2 frames late (start 0.200 s
      at 10 fps, 0.067 s at 30 fps) while the audio starts at 0. No B-frames costs some
      bitrate at the same CRF. ``-avoid_negative_ts make_zero`` (the muxer's choice for
      fragmented MP4 anyway) is stated explicitly. The alternatives measured worse:
      ``+delay_moov`` hides the delay in an edit list (elst media_time 2 frames, 1024 samples),
      which players of fragmented MP4 honour unevenly; ``+negative_cts_offsets`` stamps frame 0
      at 0 per the spec, yet ffprobe 5.1 still reads 0.200 s. Matroska and MPEG-TS store
      presentation times and keep B-frames (MPEG-TS starts both streams at its 1.4 s offset).
    - The AAC encoder puts 1024 samples of priming before the first input sample. MP4 without an
      edit list presents them, so the track would sound 1024 samples (23 ms at 44.1 kHz) late;
      Matroska/TS would start the audio 23 ms before the video. So the first 1024 samples of the
      track are dropped (``atrim``): the priming block sits at 0 where they were, and track time
      t is presented at t in every container. The first 23 ms of the track are thus silent.
    - The cut is ``atrim`` + ``apad`` in samples at the encoder's rate, so the audio ends within
      one sample of ``duration`` (the input ``-t`` limits reading).
    """

    def __init__(self, target: str, width: int, height: int, fps: float, audio: str | None = None,
                 duration: float | None = None, crf: int = 20, preset: str = "veryfast",
                 tune: str | None = None, extra_args: tuple = ()):
        if width % 2 or height % 2:
            raise ValueError(f"H.264 yuv420p needs an even frame size, got {width}x{height}")
        if audio is not None and not os.path.isfile(audio):
            raise SinkError(f"audio file not found: {audio!r}")
        self.target, self.width, self.height, self.fps = str(target), int(width), int(height), float(fps)
        muxer, self.live = container_for(self.target)
        if not self.live:
            d = os.path.dirname(os.path.abspath(self.target))
            if not os.path.isdir(d):
                raise SinkError(f"output folder does not exist: {d!r}")
        cmd = [ffmpeg_exe(), "-hide_banner", "-nostdin", "-nostats", "-loglevel", "warning", "-y",
               "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{self.width}x{self.height}", "-r", f"{self.fps:g}",
               "-i", "pipe:0"]
        self.audio_filter = None
        if audio is not None:
            self.audio_filter = audio_filter(audio, duration)
            cmd += (["-t", f"{float(duration):.6f}"] if duration else []) + ["-i", str(audio)]
            cmd += ["-map", "0:v:0", "-map", "1:a:0", "-af", self.audio_filter, "-c:a", "aac", "-b:a", "192k"]
            if not duration:
                cmd += ["-shortest"]
        cmd += ["-c:v", "libx264", "-pix_fmt", "yuv420p", "-preset", preset, "-crf", str(crf)]
        if muxer in ("mp4", "mov"):
            # no B-frames: fragmented MP4 has no edit list to hide their reorder delay, the first
            # frame would be presented 2 frames after the audio (see the class docstring)
            cmd += ["-bf", "0", "-avoid_negative_ts", "make_zero"]
        if self.live:
            # a keyframe every second so a viewer can join; no lookahead / B-frames (latency)
            g = max(1, round(self.fps))
            cmd += ["-g", str(g), "-keyint_min", str(g)]
            tune = tune or "zerolatency"
        if tune:
            cmd += ["-tune", tune]
        if muxer in ("mp4", "mov"):
            # fragmented: the header comes first (empty moov) and a fragment closes after every
            # frame's duration, so the file is playable up to the last frame ffmpeg wrote, however
            # it ends. (frag_every_frame instead breaks with an audio track: ffmpeg 9 warns
            # "Packet duration -1024 out of range" and drops 1-2 video frames, measured.) The moov
            # is written before any packet, so the muxer writes no edit list (no delay_moov):
            # what the boxes say (tfdt + trun offsets) is what every player presents.
            frag_us = max(1, int(1e6 / self.fps))
            cmd += ["-movflags", "empty_moov+default_base_moof+frag_keyframe", "-frag_duration", str(frag_us)]
        if not self.live:
            # hand each packet to the OS at once: otherwise up to 32 KB sit in ffmpeg's buffer and a
            # killed ffmpeg leaves a file without even its header (measured: a 28-byte file).
            cmd += ["-flush_packets", "1"]
        cmd += list(extra_args) + ["-f", muxer, self.target]
        self.cmd = cmd
        try:
            # own session: a Ctrl-C in the terminal reaches Python, which closes ffmpeg in order;
            # if Python dies, ffmpeg sees EOF on its stdin and finishes the file itself.
            # unbuffered stdin: a frame is in the pipe when write() returns, none half in a buffer
            self._proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL,
                                          stderr=subprocess.PIPE, start_new_session=True, bufsize=0)
        except OSError as e:
            raise SinkError(f"can not start ffmpeg for {self.target!r}: {e}") from None
        self._stderr = collections.deque(maxlen=40)
        self._err_thread = threading.Thread(target=self._drain_stderr, daemon=True, name="ffmpeg-stderr")
        self._err_thread.start()
        self.frames_written = 0
        self.write_seconds = 0.0  # time spent blocked in write (ffmpeg back-pressure included)
        self._closed = False

    def _drain_stderr(self):
        for line in iter(self._proc.stderr.readline, b""):
            self._stderr.append(line.decode("utf-8", "replace").rstrip())

    def stderr_tail(self) -> str:
        return " | ".join(self._stderr)

    @property
    def pid(self) -> int:
        return self._proc.pid

    def write(self, frame) -> None:
        if self._closed:
            raise SinkError(f"sink {self.target!r} is closed")
        a = as_rgb8(frame, self.width, self.height)
        t = time.perf_counter()
        mv = memoryview(a).cast("B")
        try:
            while mv:  # a raw pipe write may be partial (e.g. interrupted by a signal)
                mv = mv[self._proc.stdin.write(mv):]
        except (BrokenPipeError, OSError, ValueError):
            try:
                self._proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
            self._err_thread.join(timeout=1)
            raise SinkError(f"ffmpeg stopped writing {self.target!r} (exit {self._proc.returncode}): "
                            f"{self.stderr_tail() or 'no message'}") from None
        self.write_seconds += time.perf_counter() - t
        self.frames_written += 1

    def close(self, timeout: float = 120.0) -> None:
        """Finish the file/stream; raises :class:`SinkError` if ffmpeg failed."""
        if self._closed:
            return
        self._closed = True
        try:
            self._proc.stdin.close()
        except OSError:
            pass
        try:
            rc = self._proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            rc = self._proc.wait()
        self._err_thread.join(timeout=1)
        if rc != 0:
            raise SinkError(f"ffmpeg failed on {self.target!r} (exit {rc}): {self.stderr_tail() or 'no message'}")

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def probe(path: str) -> dict:
    """Streams of a media file from ``ffmpeg -i`` (no ffprobe in imageio-ffmpeg):
    ``{"duration": s or None, "video": [{"codec", "width", "height"}], "audio": [{"codec", "rate"}]}``."""
    r = subprocess.run([ffmpeg_exe(), "-hide_banner", "-nostdin", "-i", str(path)], capture_output=True, timeout=60)
    err = r.stderr.decode("utf-8", "replace")
    out = {"duration": None, "video": [], "audio": []}
    m = re.search(r"Duration: (\d+):(\d+):(\d+\.\d+)", err)
    if m:
        out["duration"] = int(m.group(1)) * 3600 + int(m.group(2)) * 60 + float(m.group(3))
    for line in err.splitlines():
        v = re.search(r"Stream #\d+:\d+.*?: Video: (\w+).*?, (\d{2,5})x(\d{2,5})", line)
        if v:
            out["video"].append({"codec": v.group(1), "width": int(v.group(2)), "height": int(v.group(3))})
        a = re.search(r"Stream #\d+:\d+.*?: Audio: (\w+).*?(\d+) Hz", line)
        if a:
            out["audio"].append({"codec": a.group(1), "rate": int(a.group(2))})
    return out


# ---------------------------------------------------------------------------------------
# MP4 timing, read from the boxes (an independent check of what the muxer wrote)
# ---------------------------------------------------------------------------------------
_MP4_CONTAINERS = {b"moov", b"trak", b"mdia", b"minf", b"stbl", b"edts", b"mvex", b"moof", b"traf"}


def _mp4_boxes(buf: bytes, start: int, end: int):
    """(type, body_start, body_end) of the boxes in buf[start:end]; a truncated last box is cut at end."""
    off = start
    while off + 8 <= end:
        size, typ = int.from_bytes(buf[off:off + 4], "big"), buf[off + 4:off + 8]
        hdr = 8
        if size == 1:
            if off + 16 > end:
                return
            size, hdr = int.from_bytes(buf[off + 8:off + 16], "big"), 16
        elif size == 0:
            size = end - off
        if size < hdr:
            return  # garbage: stop rather than loop
        yield typ, off + hdr, min(off + size, end)
        off += size


def _u(buf, off, n):
    return int.from_bytes(buf[off:off + n], "big")


def _s(buf, off, n):
    return int.from_bytes(buf[off:off + n], "big", signed=True)


def mp4_timing(path: str) -> dict:
    """Per-track timing of an MP4/MOV file, plain or fragmented, read from its boxes.

    Returns ``{track_id: {"kind": "video"|"audio"|handler, "timescale", "samples", "start_s",
    "duration_s", "first_dts_s", "first_cto_s", "edit"}}``. ``start_s`` is the presentation time of
    the first sample as a player shows it: decode time (``stts`` / ``tfdt``) + composition offset
    (``ctts`` / ``trun``), moved by the edit list (empty edits delay the track, a media_time skips
    its start). ``duration_s`` is the presented span, first sample's start to last sample's end
    (the edit's segment_duration when the edit list gives one). A file cut off mid-box (an
    interrupted render) is read up to its last complete sample table.
    """
    with open(path, "rb") as f:
        buf = f.read()
    movie_ts = 1
    tracks: dict[int, dict] = {}
    trex: dict[int, int] = {}  # track_id -> default sample duration

    def samples_of(tid):
        return tracks.setdefault(tid, {"kind": None, "timescale": None, "edits": [], "s": []})["s"]

    def parse_trak(b0, b1):
        tid, t = None, {"kind": None, "timescale": None, "edits": [], "stts": [], "ctts": []}
        stack = [(b0, b1)]
        while stack:
            for typ, a, z in _mp4_boxes(buf, *stack.pop()):
                v = buf[a] if a < z else 0
                if typ in _MP4_CONTAINERS:
                    stack.append((a, z))
                elif typ == b"tkhd":
                    tid = _u(buf, a + (20 if v == 1 else 12), 4)
                elif typ == b"mdhd":
                    t["timescale"] = _u(buf, a + (20 if v == 1 else 12), 4)
                elif typ == b"hdlr" and t["kind"] is None:  # mdia's; a QuickTime minf has a data hdlr too
                    t["kind"] = buf[a + 8:a + 12].decode("latin1")
                elif typ == b"elst":
                    n, o = _u(buf, a + 4, 4), a + 8
                    for _ in range(n):
                        if v == 1:
                            seg, mt, o = _u(buf, o, 8), _s(buf, o + 8, 8), o + 20
                        else:
                            seg, mt, o = _u(buf, o, 4), _s(buf, o + 4, 4), o + 12
                        t["edits"].append((seg, mt))
                elif typ in (b"stts", b"ctts"):
                    n, o = _u(buf, a + 4, 4), a + 8
                    for _ in range(n):
                        if o + 8 > z:
                            break
                        cnt = _u(buf, o, 4)
                        val = _s(buf, o + 4, 4) if (typ == b"ctts" and v == 1) else _u(buf, o + 4, 4)
                        t[typ.decode()].append((cnt, val))
                        o += 8
        if tid is None:
            return
        d = tracks.setdefault(tid, {"s": []})
        d.update(kind=t["kind"], timescale=t["timescale"], edits=t["edits"])
        dts, ctts = 0, [c for cnt, c in t["ctts"] for _ in range(cnt)]
        for cnt, delta in t["stts"]:
            for _ in range(cnt):
                k = len(d["s"])
                d["s"].append((dts, delta, ctts[k] if k < len(ctts) else 0))
                dts += delta

    def parse_traf(b0, b1):
        tid, dflt, base = None, None, None
        for typ, a, z in _mp4_boxes(buf, b0, b1):
            fl = _u(buf, a + 1, 3)
            v = buf[a]
            if typ == b"tfhd":
                tid, o = _u(buf, a + 4, 4), a + 8
                o += 8 if fl & 0x1 else 0
                o += 4 if fl & 0x2 else 0
                dflt = _u(buf, o, 4) if fl & 0x8 else trex.get(tid, 0)
            elif typ == b"tfdt":
                base = _u(buf, a + 4, 8) if v == 1 else _u(buf, a + 4, 4)
            elif typ == b"trun" and tid is not None:
                s = samples_of(tid)
                if base is None:  # no tfdt: continue where the track's last sample ended
                    base = s[-1][0] + s[-1][1] if s else 0
                n, o = _u(buf, a + 4, 4), a + 8
                o += 4 if fl & 0x1 else 0
                o += 4 if fl & 0x4 else 0
                per = 4 * bin(fl & 0xF00).count("1")
                for _ in range(n):
                    if o + per > z:
                        break
                    dur = dflt
                    if fl & 0x100:
                        dur, o = _u(buf, o, 4), o + 4
                    o += 4 if fl & 0x200 else 0
                    o += 4 if fl & 0x400 else 0
                    cto = 0
                    if fl & 0x800:
                        cto, o = (_s(buf, o, 4) if v == 1 else _u(buf, o, 4)), o + 4
                    s.append((base, dur, cto))
                    base += dur

    for typ, a, z in _mp4_boxes(buf, 0, len(buf)):
        if typ == b"moov":
            for t2, a2, z2 in _mp4_boxes(buf, a, z):
                if t2 == b"mvhd":
                    movie_ts = _u(buf, a2 + (20 if buf[a2] == 1 else 12), 4) or 1
                elif t2 == b"trak":
                    parse_trak(a2, z2)
                elif t2 == b"mvex":
                    for t3, a3, _z3 in _mp4_boxes(buf, a2, z2):
                        if t3 == b"trex":
                            trex[_u(buf, a3 + 4, 4)] = _u(buf, a3 + 12, 4)
        elif typ == b"moof":
            for t2, a2, z2 in _mp4_boxes(buf, a, z):
                if t2 == b"traf":
                    parse_traf(a2, z2)

    out = {}
    for tid, d in sorted(tracks.items()):
        ts, s = d.get("timescale"), d["s"]
        if not ts:
            continue
        kind = {"vide": "video", "soun": "audio"}.get(d.get("kind"), d.get("kind"))
        info = {"kind": kind, "timescale": ts, "samples": len(s), "start_s": None, "duration_s": 0.0,
                "first_dts_s": None, "first_cto_s": None, "edit": d.get("edits") or []}
        if s:
            lo = min(dts + c for dts, _, c in s)
            hi = max(dts + c + dur for dts, dur, c in s)
            delay, media_time, seg = 0, None, None
            for sd, mt in info["edit"]:
                if mt == -1 and media_time is None:
                    delay += sd  # empty edit: the track starts later
                elif media_time is None:
                    media_time, seg = mt, sd
            shown_lo = max(lo, media_time) if media_time is not None else lo
            shift = media_time if media_time is not None else 0
            info["start_s"] = delay / movie_ts + (shown_lo - shift) / ts
            info["duration_s"] = seg / movie_ts if seg else (hi - shown_lo) / ts
            info["first_dts_s"], info["first_cto_s"] = s[0][0] / ts, s[0][2] / ts
        out[tid] = info
    return out


def stream_timing(path: str) -> dict:
    """``{"video": (start_s, duration_s, samples), "audio": (...)}`` for the first video and first
    audio track of an MP4/MOV file (see :func:`mp4_timing`); a kind that is absent is left out."""
    out = {}
    for info in mp4_timing(path).values():
        if info["kind"] in ("video", "audio") and info["kind"] not in out and info["start_s"] is not None:
            out[info["kind"]] = (info["start_s"], info["duration_s"], info["samples"])
    return out


# ---------------------------------------------------------------------------------------
# MJPEG preview
# ---------------------------------------------------------------------------------------
_PAGE = b"""<!doctype html><html><head><meta charset="utf-8"><title>ferro-art preview</title>
<style>body{margin:0;background:#111;color:#ccc;font:13px monospace}img{display:block;max-width:100vw;
max-height:80vh;margin:auto}#s{padding:4px 8px}#s div{white-space:pre-wrap;overflow-wrap:anywhere}
#s b{color:#8ab;font-weight:normal}</style></head><body><img src="/stream.mjpg" alt="stream">
<div id="s"></div><script>
// stats as text lines: the scalars on one line, then a line per nested value (a line per record
// of a list of records: "magnets #0: ..."); dicts as "key value" pairs, deeper ones in {...},
// lists of records as "#0 ... | #1 ..." in [...], lists of plain values as (x, y, z)
function isObj(v){return v!==null&&typeof v=='object'}
function fmtValue(v){
  if(v===null||v===undefined)return '-';
  if(typeof v=='number')return String(+v.toFixed(3));
  if(Array.isArray(v)){
    if(!v.some(isObj))return '('+v.map(fmtValue).join(', ')+')';
    return v.length?v.map((x,i)=>'#'+i+' '+fmtValue(x)).join('  |  '):'(none)';
  }
  if(isObj(v)){
    const e=Object.entries(v);
    return e.length?e.map(([k,x])=>k+' '+wrapped(x)).join(' \\u00b7 '):'{}';
  }
  return String(v);
}
function wrapped(x){  // a nested value inside a dict: {dict}, [records], (numbers) or a scalar
  if(Array.isArray(x))return x.some(isObj)?'['+fmtValue(x)+']':fmtValue(x);
  return isObj(x)?'{'+fmtValue(x)+'}':fmtValue(x);
}
function statsLines(j){
  const e=Object.entries(isObj(j)&&!Array.isArray(j)?j:{stats:j});
  const flat=e.filter(([k,v])=>!isObj(v)).map(([k,v])=>[k,fmtValue(v)]);
  const lines=flat.length?[flat]:[];
  for(const [k,v] of e){
    if(Array.isArray(v)&&v.length&&v.some(isObj))v.forEach((x,i)=>lines.push([[k+' #'+i+':',fmtValue(x)]]));
    else if(isObj(v))lines.push([[k+':',fmtValue(v)]]);
  }
  return lines;  // [[ [label, text], ... ], ...]: one entry per line
}
if(typeof document!='undefined'){
  const box=document.getElementById('s');
  const show=j=>box.replaceChildren(...statsLines(j).map(line=>{const d=document.createElement('div');
    line.forEach(([k,t],i)=>{const b=document.createElement('b');b.textContent=(i?'   ':'')+k+' ';d.append(b,t)});return d}));
  const poll=async()=>{try{const r=await fetch('/stats.json',{cache:'no-store'});show(await r.json())}catch(e){}};
  poll();setInterval(poll,1000);
}
</script></body></html>"""
BOUNDARY = "ferroframe"
# a viewer that goes away: closed tab, reset connection, a send that timed out
DISCONNECTS = (BrokenPipeError, ConnectionResetError, ConnectionAbortedError, TimeoutError)


class _PreviewServer(ThreadingHTTPServer):
    daemon_threads = True

    def handle_error(self, request, client_address):
        """socketserver prints a traceback on stderr for any error in a handler: here a viewer
        that disconnects is a debug line, anything else a warning (with traceback) via logging."""
        e = sys.exc_info()[1]
        if isinstance(e, DISCONNECTS):
            log.debug("preview: %s disconnected: %r", client_address[0], e)
        else:
            log.warning("preview: request from %s failed: %r", client_address[0], e, exc_info=True)


class MjpegPreview:
    """Browser preview at http://host:port/ (port 0: ephemeral, see :attr:`url`).

    ``write`` only hands the frame over (a copy and a notify); an encoder thread makes one JPEG
    per new frame when anyone is watching, and each viewer's thread sends the newest JPEG when
    it is ready for one, so a slow viewer skips frames instead of slowing anything down. A
    viewer that goes away (closed tab, reset, a send that timed out) is a ``log.debug`` line,
    never a traceback on stderr. The page shows the stats as text, nested values spelled out
    (``magnets #0: position (0.02, 0.02, -0.012) · strength 0.5 · ...``); ``/stats.json`` is
    exactly what :meth:`set_stats` got, as JSON.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 0, quality: int = 80, repeat_s: float | None = None):
        self.quality = int(quality)
        # a viewer gets the last JPEG again when no new one came on the clock of repeat_s (the live
        # show's period, the grid of LiveSink: a build that holds the frames back must not look like
        # a dead source); None: new frames only
        self.repeat_s = None if repeat_s is None else float(repeat_s)
        self.jpegs_repeated = 0
        self._cond = threading.Condition()
        self._frame = None
        self._frame_seq = 0
        self._jpeg = None
        self._jpeg_seq = 0
        self._stats_json = b"{}"
        self._viewers = 0
        self._stop = False
        self._control = None  # (page, handler): /control and POST /osc (set_control)
        self.frames_in = 0
        self.frames_encoded = 0
        preview = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.0"
            timeout = 10  # a viewer that stops reading for 10 s is dropped (its send times out)

            def log_message(self, fmt, *args):  # quiet: no line per request on stderr
                log.debug("preview: " + fmt, *args)

            def handle(self):
                try:
                    super().handle()
                except DISCONNECTS as e:  # the viewer left mid-request or mid-reply
                    log.debug("preview: %s %s left: %r", self.client_address[0], getattr(self, "path", "?"), e)

            def finish(self):
                try:
                    super().finish()  # flushes the reply: fails if the viewer is gone
                except DISCONNECTS as e:
                    log.debug("preview: %s left before the reply was flushed: %r", self.client_address[0], e)

            def do_GET(self):
                path = self.path.split("?", 1)[0]
                if path in ("/", "/index.html"):
                    self._send(200, "text/html; charset=utf-8", _PAGE)
                elif path == "/stats.json":
                    self._send(200, "application/json", preview._stats_json)
                elif path == "/stream.mjpg":
                    preview._serve_stream(self)
                elif path == "/control" and preview._control is not None:
                    self._send(200, "text/html; charset=utf-8", preview._control[0])
                else:
                    self._send(404, "text/plain", b"not found\n")

            def do_POST(self):
                # the control page's messages: {"address": "/ferro/...", "args": [...]} -> the handler
                path = self.path.split("?", 1)[0]
                if path != "/osc" or preview._control is None:
                    return self._send(404, "text/plain", b"not found\n")
                n = int(self.headers.get("Content-Length") or 0)
                if n <= 0 or n > 4096:
                    return self._send(413, "application/json", b'{"accepted": false, "reason": "size"}')
                try:
                    msg = json.loads(self.rfile.read(n))
                    ok, reason = preview._control[1](msg.get("address"), msg.get("args", []))
                except Exception as e:  # a bad post is an answer, never a traceback
                    ok, reason = False, f"bad request: {e}"
                body = json.dumps({"accepted": bool(ok), "reason": reason}).encode()
                self._send(200 if ok else 400, "application/json", body)

            def _send(self, code, ctype, body):
                self.send_response(code)
                self.send_header("Content-Type", ctype)
                self.send_header("Content-Length", str(len(body)))
                self.send_header("Cache-Control", "no-store")
                self.end_headers()
                self.wfile.write(body)

        try:
            self._server = _PreviewServer((host, int(port)), Handler)
        except OSError as e:
            raise SinkError(f"preview server can not bind {host}:{port}: {e.strerror or e}") from None
        self._http = threading.Thread(target=self._server.serve_forever, kwargs={"poll_interval": 0.2},
                                      daemon=True, name="mjpeg-http")
        self._enc = threading.Thread(target=self._encode_loop, daemon=True, name="mjpeg-encode")
        self._http.start()
        self._enc.start()

    @property
    def address(self) -> tuple[str, int]:
        return self._server.server_address[:2]

    @property
    def url(self) -> str:
        h, p = self.address
        return f"http://{h}:{p}/"

    @property
    def viewers(self) -> int:
        with self._cond:
            return self._viewers

    def write(self, frame) -> None:
        a = as_rgb8(frame)
        with self._cond:
            self._frame = a if a is not frame else a.copy()  # the caller may reuse its buffer
            self._frame_seq += 1
            self.frames_in += 1
            self._cond.notify_all()

    def set_control(self, page: bytes, handler) -> None:
        """Serve the control page at /control and hand its posts to handler(address, args) ->
        (accepted, reason) (io/control_page.py)."""
        self._control = (bytes(page), handler)

    def set_stats(self, stats: dict) -> None:
        self.set_stats_json(json.dumps(stats, default=str).encode())

    def set_stats_json(self, body: bytes) -> None:
        """What /stats.json answers, already JSON."""
        with self._cond:
            self._stats_json = bytes(body)

    def _encode_loop(self):
        import cv2

        done = 0
        while True:
            with self._cond:
                while not self._stop and (self._frame_seq == done or self._viewers == 0):
                    self._cond.wait(timeout=0.5)
                if self._stop:
                    return
                frame, done = self._frame, self._frame_seq
            ok, buf = cv2.imencode(".jpg", frame[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, self.quality])
            if not ok:  # pragma: no cover - cv2 fails only on empty input
                continue
            with self._cond:
                self._jpeg, self._jpeg_seq = buf.tobytes(), done
                self.frames_encoded += 1
                self._cond.notify_all()

    def _serve_stream(self, h):
        h.send_response(200)
        h.send_header("Content-Type", f"multipart/x-mixed-replace; boundary={BOUNDARY}")
        h.send_header("Cache-Control", "no-store")
        with self._cond:
            self._viewers += 1
            self._cond.notify_all()
        sent = 0
        due = None  # the repeat clock's grid (as LiveSink's): when the next JPEG is due
        try:
            h.end_headers()  # the headers are sent here: the viewer may already be gone
            while True:
                with self._cond:
                    while not self._stop and self._jpeg_seq == sent:
                        wait = 0.5
                        if self.repeat_s is not None and self._jpeg is not None and due is not None:
                            wait = due + LiveSink.REPEAT_GRACE * self.repeat_s - time.monotonic()
                            if wait <= 0:  # no new frame for repeat_s: the last one again
                                self.jpegs_repeated += 1
                                break
                        self._cond.wait(timeout=min(wait, 0.5))
                    if self._stop:
                        return
                    jpeg, sent = self._jpeg, self._jpeg_seq
                h.wfile.write(f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\nContent-Length: {len(jpeg)}\r\n\r\n"
                              .encode() + jpeg + b"\r\n")
                h.wfile.flush()
                if self.repeat_s is not None:
                    now = time.monotonic()
                    due = now + self.repeat_s if due is None else \
                        min(max(due + self.repeat_s, now), now + LiveSink.REPEAT_LEAD * self.repeat_s)
        except OSError as e:  # DISCONNECTS, or any other socket error: the viewer is gone
            log.debug("preview: stream viewer %s left: %r", h.client_address[0], e)
        finally:
            with self._cond:
                self._viewers -= 1

    def close(self) -> None:
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        self._server.shutdown()
        self._server.server_close()
        self._enc.join(timeout=2)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# ---------------------------------------------------------------------------------------
# raw
# ---------------------------------------------------------------------------------------
class RawStdoutSink:
    """Raw rgb24 frames, back to back, to a binary stream (default: stdout)."""

    def __init__(self, width: int, height: int, stream=None):
        self.width, self.height = int(width), int(height)
        self.stream = stream if stream is not None else sys.stdout.buffer
        self.frames_written = 0

    def write(self, frame) -> None:
        a = as_rgb8(frame, self.width, self.height)
        try:
            self.stream.write(memoryview(a).cast("B"))
        except (BrokenPipeError, OSError) as e:
            raise SinkError(f"raw output closed: {e}") from None
        self.frames_written += 1

    def close(self) -> None:
        try:
            self.stream.flush()
        except (BrokenPipeError, OSError, ValueError):
            pass


# ---------------------------------------------------------------------------------------
# live wrapper
# ---------------------------------------------------------------------------------------
class LiveSink:
    """Non-blocking hand-off to a sink made by ``open_sink()``, written from a background thread.

    ``write`` stores the frame and returns; if the writer has not taken the previous frame yet,
    that one is dropped (counted in ``drops``): the newest frame always wins. When opening or
    writing fails, the error is logged, the sink is closed, and it is re-opened after a backoff
    that doubles from ``backoff`` up to ``max_backoff`` seconds; frames meanwhile are dropped.

    ``repeat_s`` (the live show: its frame period): the writer keeps its own clock, a grid of one
    write every ``repeat_s``. A new frame is written at once; when the writes fall behind the grid
    by a quarter period (no new frame: a build, or a show slower than its rate), the last frame is
    written again (counted in ``repeats``). So the encoder sees the show's rate, neither less
    (a receiver never sees a silent source) nor more (repeats fill the gaps of a slow show, they
    do not come on top of its frames: its ffmpeg timeline stays on the wall clock). The grid never
    runs more than 1.5 periods ahead of a write, nor behind one (no burst of repeats to catch
    up after a stall). Simulated over frame intervals of 1-2 periods with jitter up to 0.6 of a
    period: at most 3 % more writes than the rate, and no gap longer than 1.75 periods, a build
    included (the lead of 1 period: up to 48 % more; 2 periods: gaps up to 2.2).
    None: new frames only (nothing is written twice).
    """

    REPEAT_GRACE = 0.25  # periods past the grid's due time before a repeat: a frame a little late is not doubled
    REPEAT_LEAD = 1.5  # periods the grid may run ahead of a write (frames that came early, a catch-up)

    def __init__(self, open_sink: Callable[[], object], name: str = "sink", backoff: float = 0.5,
                 max_backoff: float = 10.0, repeat_s: float | None = None):
        self.repeat_s = None if repeat_s is None else float(repeat_s)
        self.repeats = 0
        self._open = open_sink
        self.name = name
        self.backoff0, self.max_backoff = float(backoff), float(max_backoff)
        self._cond = threading.Condition()
        self._pending = None
        self._stop = False
        self._sink = None
        self.frames_in = 0
        self.frames_written = 0
        self.drops = 0
        self.failures = 0
        self.opens = 0
        self.last_error = ""
        self._thread = threading.Thread(target=self._run, daemon=True, name=f"live-{name}")
        self._thread.start()

    def write(self, frame) -> None:
        a = as_rgb8(frame)
        if a is frame:
            a = a.copy()  # the caller may reuse its buffer once we return
        with self._cond:
            if self._pending is not None:
                self.drops += 1
            self._pending = a
            self.frames_in += 1
            self._cond.notify()

    def stats(self) -> dict:
        with self._cond:
            return {"frames_in": self.frames_in, "frames_written": self.frames_written, "repeats": self.repeats,
                    "drops": self.drops,
                    "failures": self.failures, "opens": self.opens, "connected": self._sink is not None,
                    "last_error": self.last_error}

    def _fail(self, what, e):
        self.failures += 1
        self.last_error = f"{what}: {e}"
        log.warning("%s %s failed: %s", self.name, what, e)
        sink, self._sink = self._sink, None
        if sink is not None:
            try:
                sink.close()
            except Exception:
                pass

    def _run(self):
        delay = 0.0
        retry_at = 0.0
        last = None  # the last frame written
        due = 0.0  # when the grid wants the next write
        while True:
            repeat = False
            with self._cond:
                while not self._stop and self._pending is None:
                    wait = 0.5
                    if self.repeat_s is not None and last is not None and self._sink is not None:
                        wait = due + self.repeat_s * self.REPEAT_GRACE - time.monotonic()
                        if wait <= 0:
                            repeat = True
                            break
                    self._cond.wait(timeout=min(wait, 0.5))
                if self._stop:
                    break
                if repeat:
                    frame = last
                else:
                    frame, self._pending = self._pending, None
            if self._sink is None:
                if time.monotonic() < retry_at:
                    with self._cond:
                        self.drops += 1  # endpoint down, backing off
                    continue
                try:
                    self._sink = self._open()
                    self.opens += 1
                except Exception as e:
                    self._fail("open", e)
                    delay = min(self.max_backoff, max(self.backoff0, 2 * delay))
                    retry_at = time.monotonic() + delay
                    with self._cond:
                        self.drops += 1
                    continue
            try:
                self._sink.write(frame)
                if repeat:
                    self.repeats += 1
                else:
                    self.frames_written += 1
                delay = 0.0
                if self.repeat_s is not None:
                    now = time.monotonic()
                    due = now + self.repeat_s if last is None else \
                        min(max(due + self.repeat_s, now), now + self.REPEAT_LEAD * self.repeat_s)
                    last = frame
            except Exception as e:
                self._fail("write", e)
                delay = min(self.max_backoff, max(self.backoff0, 2 * delay))
                retry_at = time.monotonic() + delay
                with self._cond:
                    self.drops += 1
        with self._cond:
            if self._pending is not None:  # handed over but never written
                self._pending = None
                self.drops += 1
        if self._sink is not None:
            try:
                self._sink.close()
            except Exception as e:
                log.warning("%s close failed: %s", self.name, e)
            self._sink = None

    def close(self, timeout: float = 30.0) -> None:
        """Stop the writer (a frame still pending is dropped and counted) and close the sink."""
        with self._cond:
            self._stop = True
            self._cond.notify()
        self._thread.join(timeout=timeout)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
