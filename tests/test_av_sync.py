"""Audio/video sync of FfmpegSink files, read back three independent ways.

- :func:`ferro_art.io.sinks.stream_timing`: the MP4 boxes (tfdt/trun/elst) parsed in Python;
- the bundled ffmpeg's packet dump (``-copyts -c copy -f framecrc``) for every container;
- ``ffprobe`` when the machine has one (imageio-ffmpeg ships none; CI may lack it).

And by content: clicks in the track must be heard when the frame of that time is shown, and the
first decoded frame must be the first frame written.
"""
import shutil
import subprocess
import wave

import imageio_ffmpeg
import numpy as np
import pytest

from ferro_art.io.sinks import AAC_PRIMING, FfmpegSink, audio_filter, ffmpeg_exe, mp4_timing, stream_timing

W, H = 64, 48
CLICKS = (0.5, 1.0, 1.7, 2.5)  # seconds into the track
FFPROBE = shutil.which("ffprobe")


def click_wav(path, seconds, rate=44100, clicks=CLICKS):
    """Silence with 2 ms clicks at the given times (the first sample of each click is at round(t * rate))."""
    pcm = np.zeros(int(round(seconds * rate)), "<i2")
    for t in clicks:
        s = int(round(t * rate))
        pcm[s:s + int(0.002 * rate)] = 25000
    with wave.open(str(path), "wb") as w:
        w.setnchannels(1)
        w.setsampwidth(2)
        w.setframerate(rate)
        w.writeframes(pcm.tobytes())


def grey(i):
    """Frame i's grey level: frame 0 is bright, the rest a dark ramp (each frame tells its index)."""
    return 240 if i == 0 else 8 + (6 * i) % 200


def render(path, n, fps, audio=None, duration="auto"):
    if duration == "auto":
        duration = n / fps if audio else None
    with FfmpegSink(str(path), W, H, fps, audio=audio and str(audio), duration=duration) as s:
        for i in range(n):
            s.write(np.full((H, W, 3), grey(i), np.uint8))
    return s


def packet_timing(path):
    """{kind: (first pts s, end s = max(pts + duration), packets)} from ffmpeg's packet dump, timestamps as stored."""
    r = subprocess.run([ffmpeg_exe(), "-v", "error", "-copyts", "-i", str(path), "-map", "0", "-c", "copy",
                        "-f", "framecrc", "-"], capture_output=True, text=True, timeout=60, check=True)
    tb, kind, span = {}, {}, {}
    for line in r.stdout.splitlines():
        if line.startswith("#tb "):
            k, v = line[4:].split(":")
            num, den = v.strip().split("/")
            tb[int(k)] = int(num) / int(den)
        elif line.startswith("#media_type "):
            k, v = line[len("#media_type "):].split(":")
            kind[int(k)] = v.strip()
        elif line[:1].isdigit():
            f = [x.strip() for x in line.split(",")]
            s = int(f[0])
            pts, dur = int(f[2]) * tb[s], int(f[3]) * tb[s]
            lo, hi, c = span.get(s, (np.inf, -np.inf, 0))
            span[s] = (min(lo, pts), max(hi, pts + dur), c + 1)
    out = {}
    for s, (lo, hi, c) in sorted(span.items()):
        out.setdefault(kind[s], (lo, hi, c))
    return out


def ffprobe_timing(path):
    """{kind: (start_time, duration or None)} from ffprobe."""
    r = subprocess.run([FFPROBE, "-v", "error", "-show_entries", "stream=codec_type,start_time,duration",
                        "-of", "csv=p=0", str(path)], capture_output=True, text=True, timeout=60, check=True)
    out = {}
    for line in r.stdout.split():
        k, st, du = line.split(",")[:3]
        out.setdefault(k, (float(st), None if du == "N/A" else float(du)))
    return out


def heard_clicks(path, rate=8000):
    """Times at which clicks are presented: the audio decoded onto its timestamps (``-copyts``, gaps
    filled and overlaps dropped by ``aresample``, sample k at k / rate from time 0)."""
    r = subprocess.run([ffmpeg_exe(), "-v", "error", "-copyts", "-i", str(path), "-map", "0:a:0", "-ac", "1",
                        "-af", f"aresample={rate}:async=1:min_hard_comp=0.0001:first_pts=0", "-f", "s16le", "pipe:1"],
                       capture_output=True, timeout=60, check=True)
    x = np.abs(np.frombuffer(r.stdout, "<i2").astype(np.float64))
    on = np.flatnonzero(x > 0.3 * x.max())
    starts = on[np.concatenate([[True], np.diff(on) > rate // 20])]
    return starts / rate


@pytest.mark.parametrize("fps", [10.0, 30.0])
def test_mp4_video_starts_at_zero_with_the_audio_and_both_end_together(tmp_path, fps):
    wav = tmp_path / "clicks.wav"
    click_wav(wav, 6.0)  # longer than the video: cut to it
    n = int(round(4 * fps))
    p = tmp_path / f"av{fps:g}.mp4"
    render(p, n, fps, audio=wav)
    t = stream_timing(p)
    (vs, vd, vn), (as_, ad, _) = t["video"], t["audio"]
    print(f"{fps:g} fps boxes: video start {vs:.4f} s dur {vd:.4f} s ({vn} samples), audio start {as_:.4f} s "
          f"dur {ad:.4f} s")
    assert vn == n and imageio_ffmpeg.count_frames_and_secs(str(p))[0] == n
    assert abs(vs) <= 1e-3  # frame 0 at time 0: no B-frame delay, no shift
    assert vd == pytest.approx(n / fps, abs=1e-3)
    # the audio starts and ends with the video within 1 ms (measured, ffmpeg 9.0: exact, both
    # streams 0.000 .. 4.000 s): the sink counts the AAC priming (1024 samples, 23 ms at 44.1 kHz)
    # into the track's length (audio_filter); a frame's worth of slack (33-100 ms) would hide it
    assert abs(as_ - vs) < 1e-3 and abs(ad - vd) < 1e-3
    info = mp4_timing(p)
    assert all(not tr["edit"] for tr in info.values())  # nothing hidden in an edit list
    # the packet dump of ffmpeg's own demuxer agrees with the boxes
    pk = packet_timing(p)
    assert pk["video"][0] == pytest.approx(vs, abs=1e-4) and pk["audio"][0] == pytest.approx(as_, abs=1e-4)
    assert pk["video"][1] - pk["video"][0] == pytest.approx(vd, abs=1e-4)
    assert pk["audio"][1] - pk["audio"][0] == pytest.approx(ad, abs=1e-4)
    if FFPROBE:
        fp = ffprobe_timing(p)
        print(f"{fps:g} fps ffprobe: {fp}")
        assert fp["video"][0] == pytest.approx(vs, abs=1e-3) and fp["audio"][0] == pytest.approx(as_, abs=1e-3)
        assert fp["video"][1] == pytest.approx(vd, abs=1e-3) and fp["audio"][1] == pytest.approx(ad, abs=1e-3)


@pytest.mark.parametrize("ext", ["mp4", "mkv", "ts"])
@pytest.mark.parametrize("fps", [10.0, 30.0])
def test_clicks_are_heard_with_their_frames(tmp_path, ext, fps):
    wav = tmp_path / "clicks.wav"
    click_wav(wav, 6.0)
    n = int(round(3 * fps))
    p = tmp_path / f"av.{ext}"
    render(p, n, fps, audio=wav)
    pk = packet_timing(p)
    v0, v1, vn = pk["video"]
    a0, a1, _ = pk["audio"]
    assert vn == n and imageio_ffmpeg.count_frames_and_secs(str(p))[0] == n
    assert abs(a0 - v0) <= 0.5 / fps and abs((a1 - a0) - (v1 - v0)) <= 1.0 / fps, pk
    if ext == "mp4":
        assert abs(v0) <= 1e-3
    if FFPROBE:  # ffprobe's durations of TS/MKV streams are estimates: compare the start times only
        fp = ffprobe_timing(p)
        assert fp["video"][0] == pytest.approx(v0, abs=1e-3) and fp["audio"][0] == pytest.approx(a0, abs=1e-3)
    heard = heard_clicks(p) - v0  # relative to the presentation of frame 0
    expect = [c for c in CLICKS if c < n / fps]
    print(f"{ext} {fps:g} fps: video {v0:.4f}..{v1:.4f} audio {a0:.4f}..{a1:.4f}, clicks heard at "
          f"{np.round(heard, 4).tolist()} for {expect}")
    assert len(heard) == len(expect)
    # measured: exact in MP4 and TS, 0.2 ms early in Matroska (millisecond timestamps)
    assert np.all(np.abs(heard - expect) <= 0.002), heard


@pytest.mark.parametrize("ext", ["mp4", "mkv", "ts"])
def test_first_decoded_frame_is_the_first_frame_written(tmp_path, ext):
    wav = tmp_path / "clicks.wav"
    click_wav(wav, 2.0)
    fps, n = 30.0, 12
    p = tmp_path / f"first.{ext}"
    render(p, n, fps, audio=wav)
    gen = imageio_ffmpeg.read_frames(str(p))
    meta = next(gen)
    frames = [np.frombuffer(f, np.uint8).reshape(meta["size"][1], meta["size"][0], 3) for f in gen]
    levels = [int(round(float(f.mean()))) for f in frames]
    assert len(frames) == n
    # frame i shows grey(i): frame 0 (bright) comes first, nothing before it, none dropped or doubled
    # (4 grey levels: H.264's rounding of a flat frame)
    assert all(abs(lv - grey(i)) <= 4 for i, lv in enumerate(levels)), levels
    if ext == "mp4":
        assert abs(stream_timing(p)["video"][0]) <= 1e-3  # ... and is presented at time 0


def test_short_track_is_padded_and_odd_rates_resampled(tmp_path):
    # a 1.3 s track under 2 s of video: the audio stream still lasts the video's 2 s (silence)
    fps, n = 10.0, 20
    wav = tmp_path / "short.wav"
    click_wav(wav, 1.3, clicks=(0.5, 1.0))
    p = tmp_path / "pad.mp4"
    render(p, n, fps, audio=wav)
    t = stream_timing(p)
    assert t["video"][:2] == pytest.approx((0.0, 2.0), abs=1e-3)
    assert t["audio"][:2] == pytest.approx((0.0, 2.0), abs=1e-3)
    assert np.abs(heard_clicks(p) - [0.5, 1.0]).max() <= 0.002
    # a rate AAC can not code (37.8 kHz) is resampled to 48 kHz before the priming is counted
    odd = tmp_path / "odd.wav"
    click_wav(odd, 3.0, rate=37800, clicks=(0.5, 1.5))
    assert audio_filter(str(odd), 2.0).startswith("aresample=48000,")
    assert audio_filter(str(wav), 2.0) == f"atrim=start_sample={AAC_PRIMING}:end_sample=88200,apad=whole_len=87176"
    p2 = tmp_path / "odd.mp4"
    render(p2, n, fps, audio=odd)
    info = {tr["kind"]: tr for tr in mp4_timing(p2).values()}
    assert info["audio"]["timescale"] == 48000
    assert info["audio"]["start_s"] == pytest.approx(0.0, abs=1e-3)
    assert info["audio"]["duration_s"] == pytest.approx(2.0, abs=1e-3)
    assert np.abs(heard_clicks(p2) - [0.5, 1.5]).max() <= 0.002


def test_mp4_reader_on_plain_edit_listed_and_cut_files(tmp_path):
    """The box reader is a reader, not a mirror of FfmpegSink: a plain (non-fragmented) MP4 with
    B-frames and an edit list, and a fragmented file cut off mid-way."""
    src = tmp_path / "src.mp4"
    # plain MP4, B-frames on: ffmpeg writes stts/ctts and an edit list that hides the 2-frame delay
    subprocess.run([ffmpeg_exe(), "-v", "error", "-f", "lavfi", "-i", "testsrc2=size=64x48:rate=25:duration=2",
                    "-f", "lavfi", "-i", "sine=frequency=440:sample_rate=48000:duration=2",
                    "-c:v", "libx264", "-bf", "2", "-c:a", "aac", "-shortest", str(src)], check=True, timeout=60)
    info = {tr["kind"]: tr for tr in mp4_timing(src).values()}
    v, a = info["video"], info["audio"]
    assert v["samples"] == 50 and v["first_cto_s"] > 0 and v["edit"] and v["edit"][0][1] > 0
    assert v["start_s"] == pytest.approx(0.0, abs=1e-3) and v["duration_s"] == pytest.approx(2.0, abs=1e-3)
    assert a["edit"] and a["edit"][0][1] == AAC_PRIMING and a["start_s"] == pytest.approx(0.0, abs=1e-3)
    if FFPROBE:
        fp = ffprobe_timing(src)
        assert fp["video"][0] == pytest.approx(v["start_s"], abs=1e-3)
        assert fp["audio"][0] == pytest.approx(a["start_s"], abs=1e-3)
    # a fragmented render cut at 60 % of its bytes (an interrupted write): read without error,
    # every whole fragment counted, the first frame still at 0
    full = tmp_path / "full.mp4"
    render(full, 30, 10.0)
    data = full.read_bytes()
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    t_full, t_cut = stream_timing(full)["video"], stream_timing(cut)["video"]
    assert t_full[2] == 30 and 5 < t_cut[2] < 30
    assert t_cut[0] == pytest.approx(0.0, abs=1e-3) and t_cut[1] == pytest.approx(t_cut[2] / 10.0, abs=1e-3)
